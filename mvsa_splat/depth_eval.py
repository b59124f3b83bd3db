"""`mvsa_splat eval-depth --data CAPTURE [--maps DIR]`: precomputed depth maps against ground-truth depth.

Ground truth: our synthetic captures' ``ground_truth/depth/<stem>.npy`` (``ground_truth.json``), or a
nerfstudio capture whose frames carry ``depth_file_path`` (``.npy`` in capture units, or 16-bit PNG
times ``--depth-unit-scale``, nerfstudio's millimetres by default). Both are z-depth, 0 = invalid.

Metrics (RMVD / :mod:`mvsa.metrics`): abs-rel and tau < 1.03 over **all** valid ground-truth pixels,
where a pixel without a prediction (depth 0) counts as a miss (abs-rel 1, outside tau); and for every
``--confidence`` threshold t the same over the pixels with confidence >= t, with their *coverage*
(the fraction of valid ground-truth pixels they are). Per frame, and the mean over frames (as RMVD
averages a test set). Written to ``--output`` (default ``MAPS/depth_eval.json``) and printed as a table.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import tyro

from mvsa.atomic_io import atomic_write_json

DEFAULT_THRESHOLDS = (0.25, 0.5, 0.75)
TAU = 1.03


class EvalDepthError(ValueError):
    """Bad input to eval-depth (the message names the file or option and the fix)."""


@dataclass
class EvalDepthConfig:
    """Compare precomputed depth maps with a capture's ground-truth depth (abs-rel, tau < 1.03, per confidence)."""

    data: Path
    """Capture folder with ground truth (ours: ground_truth.json; nerfstudio: frames with depth_file_path)."""
    maps: Optional[Path] = None
    """Maps folder of `mvsa_splat precompute` (default CAPTURE/mvsa)."""
    output: Optional[Path] = None
    """JSON file to write (default MAPS/depth_eval.json)."""
    confidence: tuple[float, ...] = DEFAULT_THRESHOLDS
    """Confidence thresholds: metrics and coverage over the pixels with confidence >= each."""
    depth_unit_scale: float = 1e-3
    """16-bit PNG ground truth (nerfstudio depth_file_path) times this = capture units (nerfstudio: millimetres)."""
    per_frame: bool = False
    """Also print one table row per frame."""


def frame_metrics(pred: np.ndarray, gt: np.ndarray, confidence: np.ndarray | None,
                  thresholds: tuple[float, ...]) -> dict:
    """Metrics of one frame: ``all`` and ``confidence`` {str(t): ...}; ``pred``, ``gt``, ``confidence`` [H, W]."""
    valid = np.isfinite(gt) & (gt > 0)
    count = int(valid.sum())
    has_pred = np.isfinite(pred) & (pred > 0)
    safe_pred = np.where(has_pred, pred, 0.0).astype(np.float64)
    safe_gt = np.where(valid, gt, 1.0).astype(np.float64)
    rel = np.abs(safe_pred - safe_gt) / safe_gt  # a missing prediction is 1
    ratio = np.where(has_pred, np.maximum(safe_pred / safe_gt, safe_gt / np.maximum(safe_pred, 1e-30)), np.inf)
    inlier = ratio < TAU

    def summary(mask: np.ndarray) -> dict:
        n = int(mask.sum())
        return {"abs_rel": float(rel[mask].mean()) if n else None,
                "tau_1.03": float(inlier[mask].mean()) if n else None,
                "coverage": n / count if count else None, "count": n}

    out = {"all": summary(valid), "confidence": {}}
    for t in thresholds:
        if confidence is None:
            continue
        out["confidence"][f"{t:g}"] = summary(valid & has_pred & (confidence >= t))
    return out


def mean_metrics(frames: dict[str, dict], thresholds: tuple[float, ...]) -> dict:
    """Mean over frames of every metric (frames where a subset is empty are left out of its mean)."""

    def mean(values: list) -> float | None:
        values = [v for v in values if v is not None]
        return float(np.mean(values)) if values else None

    def block(getter) -> dict:
        items = [getter(f) for f in frames.values()]
        items = [i for i in items if i is not None]
        return {key: mean([i[key] for i in items]) for key in ("abs_rel", "tau_1.03", "coverage")} | {
            "count": int(sum(i["count"] for i in items))}

    return {"all": block(lambda f: f["all"]),
            "confidence": {f"{t:g}": block(lambda f, t=t: f["confidence"].get(f"{t:g}")) for t in thresholds}}


def _read_gt(frame, capture, scale: float) -> np.ndarray | None:
    truth = capture.ground_truth
    if truth is not None and truth.depth_dir is not None:
        path = Path(truth.depth_dir) / f"{frame.stem}.npy"
        return np.load(path).astype(np.float32) if path.is_file() else None
    path = frame.depth_path
    if path is None or not Path(path).is_file():
        return None
    if Path(path).suffix == ".npy":
        return np.load(path).astype(np.float32)
    import cv2

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise EvalDepthError(f"{path}: cannot read this depth image; fix or remove its depth_file_path")
    return raw.astype(np.float32) * np.float32(scale)


def _resize_nearest(x: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    if x.shape[:2] == hw:
        return x
    import cv2

    return cv2.resize(x, (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST)


def evaluate(config: EvalDepthConfig) -> dict:
    """Evaluate every frame that has both ground truth and a depth map; the JSON payload."""
    from mvsa_splat.captures import load_capture
    from mvsa_splat.precompute.maps_folder import MapFileError, MapsFolder

    capture = load_capture(config.data, check_images=False)
    folder = MapsFolder(config.maps) if config.maps else MapsFolder.of_capture(capture.root)
    if not folder.has_depth_folder():
        raise EvalDepthError(f"{folder.root}: no depth maps; run `mvsa_splat precompute --data {config.data}` "
                             "or pass --maps DIR")
    thresholds = tuple(sorted(config.confidence))
    frames, no_gt, no_map = {}, 0, 0
    for frame in capture.frames:
        gt = _read_gt(frame, capture, config.depth_unit_scale)
        if gt is None:
            no_gt += 1
            continue
        if not folder.has("depth", frame.stem):
            no_map += 1
            continue
        try:
            pred = folder.load_depth(frame.stem)
            confidence = folder.load_confidence(frame.stem, pred.shape)
        except MapFileError as err:
            raise EvalDepthError(str(err)) from None
        pred = _resize_nearest(pred, gt.shape)
        confidence = None if confidence is None else _resize_nearest(confidence, gt.shape)
        frames[frame.stem] = frame_metrics(pred, gt, confidence, thresholds)
    if not frames:
        what = "ground-truth depth" if no_gt == len(capture.frames) else "depth maps for the frames with ground truth"
        raise EvalDepthError(f"{config.data}: no frame has both; missing {what} (synthetic captures have "
                             "ground_truth.json, nerfstudio frames need depth_file_path)")
    index = folder.read_index() or {}
    return {
        "capture": str(capture.root), "maps": str(folder.root),
        "model": (index.get("model") or {}).get("kind") if isinstance(index.get("model"), dict) else None,
        "tau": TAU, "thresholds": list(thresholds), "frames_evaluated": len(frames),
        "frames_without_ground_truth": no_gt, "frames_without_maps": no_map,
        "definitions": {"all": "every valid ground-truth pixel; a missing prediction counts as abs-rel 1, outside tau",
                        "confidence": "pixels with confidence >= threshold (and a prediction)",
                        "coverage": "fraction of the valid ground-truth pixels in the subset",
                        "mean": "mean over frames of the per-frame values"},
        "mean": mean_metrics(frames, thresholds), "frames": frames,
    }


def _fmt(value, percent: bool = True) -> str:
    return "–" if value is None else (f"{100 * value:.1f}" if percent else f"{value:.4f}")


def format_table(result: dict, per_frame: bool = False) -> str:
    """Markdown table: abs-rel % and tau % over all pixels, then tau % and coverage % per confidence threshold."""
    thresholds = [f"{t:g}" for t in result["thresholds"]]
    head = ["frame", "abs-rel % (all)", "τ<1.03 % (all)"]
    for t in thresholds:
        head += [f"abs-rel % (c≥{t})", f"τ % (c≥{t})", f"coverage % (c≥{t})"]
    rows = [("mean", result["mean"])] + (list(result["frames"].items()) if per_frame else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, m in rows:
        cells = [name, _fmt(m["all"]["abs_rel"]), _fmt(m["all"]["tau_1.03"])]
        for t in thresholds:
            c = m["confidence"].get(t) or {}
            cells += [_fmt(c.get("abs_rel")), _fmt(c.get("tau_1.03")), _fmt(c.get("coverage"))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None, prog: str = "mvsa_splat eval-depth") -> None:
    config = tyro.cli(EvalDepthConfig, args=argv, prog=prog)
    try:
        result = evaluate(config)
    except (EvalDepthError, FileNotFoundError, ValueError) as err:
        print(f"{prog}: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    output = config.output or Path(result["maps"]) / "depth_eval.json"
    atomic_write_json(output, result)
    print(format_table(result, config.per_frame))
    print(f"{result['frames_evaluated']} frames evaluated ({result['frames_without_ground_truth']} without ground "
          f"truth, {result['frames_without_maps']} without maps) -> {output}")


if __name__ == "__main__":
    main()
