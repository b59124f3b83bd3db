"""Files of `mvsa_splat precompute`: atomic writes, the index (merged and per rank), previews.

Layout under the output folder (default ``CAPTURE/mvsa``)::

    depth/<stem>.npy        float32 [H, W], capture units, 0 = invalid
    normal/<stem>.npy       float16 [H, W, 3], unit vectors, OpenCV camera frame, facing the camera
    confidence/<stem>.npy   float32 [H, W] in [0, 1]
    preview/<stem>.jpg      image | depth | normals | confidence
    mvsa_index.json         settings, conventions, per-frame status, sources, depth ranges, timings
    .shards/rank-<r>.json   per-rank index while a run is going on (merged into mvsa_index.json)

Every file is written to a temporary name in the same folder and renamed into place, so a killed
run leaves either the complete file or none.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from mvsa.atomic_io import TMP_MARK, atomic_save_npy, atomic_write_bytes, atomic_write_json  # noqa: F401  (re-exported)

INDEX_NAME = "mvsa_index.json"
SHARD_DIR = ".shards"
MAP_DIRS = {"depth": ".npy", "normal": ".npy", "confidence": ".npy", "preview": ".jpg"}
STATUS_ORDER = {"pending": 0, "depth": 1, "done": 2}
"""Per-frame status: ``depth`` = phase 1 (depth + normal) written, ``done`` = confidence + preview too."""


def remove_stale_temporaries(output: Path) -> int:
    """Delete temporaries left by killed runs (they never carry a final name)."""
    removed = 0
    for folder in [output, output / SHARD_DIR, *(output / name for name in MAP_DIRS)]:
        if folder.is_dir():
            for path in folder.glob(f".*{TMP_MARK}*"):
                path.unlink(missing_ok=True)
                removed += 1
    return removed


def map_path(output: Path, kind: str, stem: str) -> Path:
    return Path(output) / kind / f"{stem}{MAP_DIRS[kind]}"


def frame_files_exist(output: Path, stem: str, status: str) -> bool:
    kinds = ["depth", "normal"] + (["confidence", "preview"] if status == "done" else [])
    return all(map_path(output, kind, stem).is_file() for kind in kinds)


# ---------------------------------------------------------------------------------------------
# index

class IndexFileError(ValueError):
    """An index file that cannot be read."""


def read_json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise IndexFileError(
            f"{path}: not a readable mvsa index ({err}); delete it or rerun with --overwrite"
        ) from None


def shard_path(output: Path, rank: int) -> Path:
    return Path(output) / SHARD_DIR / f"rank-{rank}.json"


def read_all_indices(output: Path) -> list[tuple[Path, dict]]:
    """The merged index and every shard index present, as (path, content)."""
    output = Path(output)
    found = []
    main = read_json(output / INDEX_NAME)
    if main is not None:
        found.append((output / INDEX_NAME, main))
    shard_dir = output / SHARD_DIR
    if shard_dir.is_dir():
        for path in sorted(shard_dir.glob("rank-*.json")):
            content = read_json(path)
            if content is not None:
                found.append((path, content))
    return found


def merge_frame_entries(indices: list[dict], settings_hash: str) -> dict[str, dict]:
    """Per stem the most advanced entry made with ``settings_hash`` (latest wins on ties)."""
    merged: dict[str, dict] = {}
    for index in indices:
        for stem, entry in index.get("frames", {}).items():
            if entry.get("settings_hash") != settings_hash:
                continue
            old = merged.get(stem)
            rank_new = (STATUS_ORDER.get(entry.get("status"), 0), entry.get("updated", 0.0))
            if old is None or rank_new > (STATUS_ORDER.get(old.get("status"), 0), old.get("updated", 0.0)):
                merged[stem] = entry
    return merged


def changed_settings(old: dict, new: dict) -> list[str]:
    """Human-readable ``key: old -> new`` for every differing setting."""
    keys = sorted(set(old) | set(new))
    return [f"{key}: {old.get(key)!r} -> {new.get(key)!r}" for key in keys if old.get(key) != new.get(key)]


def clear_outputs(output: Path) -> None:
    """Remove what an earlier run wrote (only our own folders, names and extensions)."""
    output = Path(output)
    for kind, ext in MAP_DIRS.items():
        folder = output / kind
        if folder.is_dir():
            for path in folder.glob(f"*{ext}"):
                path.unlink()
    shard_dir = output / SHARD_DIR
    if shard_dir.is_dir():
        for path in shard_dir.glob("rank-*.json"):
            path.unlink()
    (output / INDEX_NAME).unlink(missing_ok=True)


def now() -> float:
    return round(time.time(), 3)


# ---------------------------------------------------------------------------------------------
# previews

def _to_u8(rgb01: np.ndarray) -> np.ndarray:
    return (np.clip(rgb01, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def colourise_depth(depth: np.ndarray) -> np.ndarray:
    """Inverse depth through the turbo colour map, robust to outliers; invalid pixels black. [H,W,3] u8 RGB."""
    import cv2

    valid = np.isfinite(depth) & (depth > 0)
    out = np.zeros(depth.shape + (3,), np.uint8)
    if not valid.any():
        return out
    inv = np.zeros_like(depth, dtype=np.float32)
    inv[valid] = 1.0 / depth[valid]
    lo, hi = np.percentile(inv[valid], [2, 98])
    scaled = np.clip((inv - lo) / max(hi - lo, 1e-12), 0, 1)
    bgr = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[valid] = bgr[..., ::-1][valid]
    return out


def colourise_normals(normal: np.ndarray) -> np.ndarray:
    """OpenCV camera-frame normals shown as ``(-n + 1) / 2``: a wall facing the camera is blue-ish."""
    normal = normal.astype(np.float32)
    valid = np.linalg.norm(normal, axis=-1) > 0.5
    rgb = _to_u8((-normal + 1.0) * 0.5)
    rgb[~valid] = 0
    return rgb


def colourise_confidence(confidence: np.ndarray) -> np.ndarray:
    import cv2

    u8 = (np.clip(confidence, 0, 1) * 255).astype(np.uint8)
    return cv2.applyColorMap(u8, cv2.COLORMAP_VIRIDIS)[..., ::-1]


def preview_jpeg(
    image_rgb: np.ndarray, depth: np.ndarray, normal: np.ndarray, confidence: np.ndarray, max_width: int = 256
) -> bytes:
    """One row of four panels (image | depth | normals | confidence), each at most ``max_width`` wide."""
    import cv2

    height, width = depth.shape
    scale = min(1.0, max_width / width)
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    image = image_rgb
    if image.shape[:2] != (height, width):
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    panels = [image, colourise_depth(depth), colourise_normals(normal), colourise_confidence(confidence)]
    panels = [cv2.resize(p, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_NEAREST) for p in panels]
    row = np.concatenate(panels, axis=1)
    ok, encoded = cv2.imencode(".jpg", row[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 85])
    if not ok:
        raise RuntimeError("OpenCV could not encode the preview JPEG")
    return encoded.tobytes()
