"""The two phases of `mvsa_splat precompute` (depth + normals, then confidence + preview).

Each finished frame is written atomically and recorded in this rank's shard index at once, so a
killed or interrupted run loses at most the frame (batch) in flight and a rerun skips the rest.
"""

from __future__ import annotations

import time
from contextlib import contextmanager

import numpy as np
import torch

from mvsa.camera import resize_intrinsics
from mvsa_splat.precompute import maps_folder as pio
from mvsa_splat.precompute.confidence import ConsistencyThresholds, consistency_confidence
from mvsa_splat.precompute.estimator import FrameLoader, read_frame_image, upsample_depth


class PhaseTimes:
    """Wall seconds of each phase of a run, summed over its frames (``mvsa_splat precompute`` prints
    them at the end and writes them into the index: ``run.summary.phases``)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.cpu: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str):
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0
            self.cpu[name] = self.cpu.get(name, 0.0) + time.process_time() - c0

    def summary(self, frames: int) -> dict:
        """{phase: {"s": wall seconds, "cpu_s": process CPU seconds, "s_per_frame"}} in run order."""
        return {name: {"s": round(s, 3), "cpu_s": round(self.cpu[name], 3),
                       "s_per_frame": round(s / max(1, frames), 4)} for name, s in self.seconds.items()}


def phase_table(phases: dict, total_s: float) -> str:
    """The per-phase lines ``mvsa_splat precompute`` prints at the end."""
    lines = ["  phase                 wall s   s/frame   CPU s   share"]
    for name, t in phases.items():
        share = t["s"] / total_s if total_s > 0 else 0.0
        lines.append(f"  {name:20s} {t['s']:8.2f} {t['s_per_frame']:9.3f} {t['cpu_s']:7.2f} {100 * share:6.1f} %")
    rest = total_s - sum(t["s"] for t in phases.values())
    lines.append(f"  {'other (set-up, ...)':20s} {rest:8.2f}")
    return "\n".join(lines)


def progress_bar(enabled: bool):
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn,
                               TimeElapsedColumn, TimeRemainingColumn)
    from rich.text import Text

    class FramesPerSecond(ProgressColumn):
        def render(self, task) -> Text:
            speed = task.finished_speed or task.speed
            return Text("? frames/s" if speed is None else f"{speed:.2f} frames/s")

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), FramesPerSecond(),
                    TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), disable=not enabled)


def make_batches(todo: list[int], sources: dict[int, list[int]], batch_size: int) -> list[list[int]]:
    """Consecutive frames with the same number of sources, at most ``batch_size`` per batch."""
    batches: list[list[int]] = []
    for index in todo:
        if batches and len(batches[-1]) < batch_size and len(sources[batches[-1][0]]) == len(sources[index]):
            batches[-1].append(index)
        else:
            batches.append([index])
    return batches


def last_uses(steps: list[list]) -> dict:
    """Frame -> the last step that reads it (steps: the frames each step reads, in run order)."""
    last: dict[int, int] = {}
    for k, frames in enumerate(steps):
        for frame in frames:
            last[frame] = k
    return last


def camera_normals(depth: torch.Tensor, K: np.ndarray, smoothing_px: float, out_hw: tuple[int, int]) -> torch.Tensor:
    """Unit normals [H, W, 3] at ``out_hw`` from a model-resolution depth [h, w] and its K.

    ``mvsa.geometry.normals_from_depth`` (OpenCV camera frame, facing the camera) on the depth
    after an edge-preserving bilateral filter in log depth (spatial sigma ``smoothing_px`` model
    pixels, range sigma 5 %: plane-sweep depth steps between planes would otherwise dominate the
    normals), then bilinear upsampling and renormalisation. 0 where the upsampled depth is invalid.
    """
    import cv2
    import torch.nn.functional as F

    from mvsa.geometry import normals_from_depth

    depth_np = depth.float().numpy()
    valid = depth_np > 0
    if smoothing_px > 0 and valid.any():
        log_depth = np.where(valid, np.log(np.where(valid, depth_np, 1.0)), -50.0).astype(np.float32)
        diameter = 2 * int(round(smoothing_px)) + 1
        log_depth = cv2.bilateralFilter(log_depth, diameter, 0.05, float(smoothing_px))
        depth_np = np.where(valid, np.exp(log_depth), 0.0).astype(np.float32)
    K_t = torch.from_numpy(np.asarray(K, dtype=np.float32))
    normals = normals_from_depth(torch.from_numpy(depth_np), K_t)  # [3, h, w]
    if tuple(normals.shape[-2:]) != tuple(out_hw):
        normals = F.interpolate(normals[None], size=out_hw, mode="bilinear", align_corners=False)[0]
    norm = torch.linalg.norm(normals, dim=0, keepdim=True)
    normals = torch.where(norm > 0.5, normals / norm.clamp_min(1e-12), torch.zeros_like(normals))
    return normals.permute(1, 2, 0).contiguous()


def _frame_record(ctx, index: int) -> dict:
    frame = ctx.frames[index]
    return {
        "index": index,
        "image": str(frame.image_path),
        "settings_hash": ctx.settings_hash,
        "sources": [ctx.stems[s] for s in ctx.sources[index]],
        "source_indices": list(ctx.sources[index]),
        "rank": ctx.rank.rank,
    }


def phase_depth(ctx, mine: list[int]) -> tuple[int, int]:
    """Depth + normals for this rank's frames; returns (computed, skipped)."""
    known = ctx.known_entries()
    todo, skipped = [], 0
    for index in mine:
        stem = ctx.stems[index]
        entry = known.get(stem)
        if (entry and pio.STATUS_ORDER.get(entry.get("status"), 0) >= 1
                and entry.get("source_indices") == list(ctx.sources[index])
                and ctx.maps.frame_files_exist(stem, "depth")):
            ctx.entries[stem] = entry
            skipped += 1
        else:
            todo.append(index)
    config = ctx.config
    batches = make_batches(todo, ctx.sources, max(1, config.batch_size))
    loader = FrameLoader(ctx.capture, ctx.estimator.resolution_hw, ctx.cache, config.loader_threads)
    label = "depth" + (f" [rank {ctx.rank.rank}]" if ctx.rank.distributed else "")
    # a frame's image and features leave the cache after the last batch that reads them, so memory
    # holds the frames around the current one, not the whole capture (hero: ~5 MB per frame)
    reads = [[i for r in batch for i in [r, *ctx.sources[r]]] for batch in batches]
    done_after: dict[int, list[int]] = {}
    for frame, k in last_uses(reads).items():
        done_after.setdefault(k, []).append(frame)
    try:
        with progress_bar(config.progress and bool(todo)) as bar:
            task = bar.add_task(label, total=len(todo))
            for k, batch in enumerate(batches):
                for ahead in batches[k: k + 2]:
                    loader.prefetch([i for r in ahead for i in [r, *ctx.sources[r]]])
                t0 = time.perf_counter()
                predictions = ctx.estimator.predict(batch, [ctx.sources[r] for r in batch], loader, ctx.poses,
                                                    timer=ctx.phase_times)
                predict_s = (time.perf_counter() - t0) / len(batch)
                for index, prediction in zip(batch, predictions):
                    _write_depth(ctx, index, prediction, loader, predict_s)
                with ctx.phase_times("index"):
                    ctx.save_shard()
                for frame in done_after.get(k, []):
                    ctx.cache.discard(("image", frame))
                    ctx.cache.discard(("matching", frame))
                bar.advance(task, len(batch))
    finally:
        loader.close()
    return len(todo), skipped


def _write_depth(ctx, index: int, prediction, loader: FrameLoader, predict_s: float) -> None:
    t0 = time.perf_counter()
    stem = ctx.stems[index]
    K = loader.full_K[index]
    width, height = loader.full_wh[index]
    with ctx.phase_times("upsample"):
        depth = upsample_depth(prediction.depth.float(), (height, width))  # [H, W]
    with ctx.phase_times("normals"):
        model_K = resize_intrinsics(K, (height, width), tuple(prediction.depth.shape))
        normals = camera_normals(prediction.depth, model_K, ctx.config.normal_smoothing, (height, width))
        normals = torch.where(depth[..., None] > 0, normals, torch.zeros_like(normals))  # [H, W, 3]
    normal_dtype = np.float16 if ctx.config.normal_dtype == "float16" else np.float32
    with ctx.phase_times("write maps"):
        ctx.maps.save_depth(stem, depth.numpy())
        ctx.maps.save_normal(stem, normals.numpy(), normal_dtype)
    valid = depth > 0
    entry = _frame_record(ctx, index)
    entry.update(
        status="depth",
        updated=pio.now(),
        image_hw=[height, width],
        K=np.asarray(K, dtype=np.float64).tolist(),
        undistorted=bool(loader.undistorted.get(index, False)),
        depth_ranges=[[lo, hi] for lo, hi in prediction.depth_ranges],
        valid_fraction=round(float(valid.float().mean()), 6),
        depth_median=float(depth[valid].median()) if valid.any() else 0.0,
        timings={"predict_s": round(predict_s, 4), "write_s": round(time.perf_counter() - t0, 4)},
    )
    ctx.entries[stem] = entry


def phase_confidence(ctx, mine: list[int]) -> tuple[int, int]:
    """Confidence + preview for this rank's frames (all depths exist now); returns (computed, skipped)."""
    known = ctx.known_entries()
    available = {stem for stem, e in known.items()
                 if pio.STATUS_ORDER.get(e.get("status"), 0) >= 1 and ctx.maps.frame_files_exist(stem, "depth")}
    todo, skipped = [], 0
    for index in mine:
        stem = ctx.stems[index]
        entry = known.get(stem)
        if entry is None or stem not in available:
            raise RuntimeError(f"frame {stem}: no depth after the first phase (see the errors above)")
        checked = [ctx.stems[s] for s in ctx.sources[index] if ctx.stems[s] in available]
        if (entry.get("status") == "done" and entry.get("confidence_sources") == checked
                and ctx.maps.frame_files_exist(stem, "done")):
            ctx.entries[stem] = entry
            skipped += 1
        else:
            todo.append((index, checked))
    label = "confidence" + (f" [rank {ctx.rank.rank}]" if ctx.rank.distributed else "")
    model_width = ctx.estimator.resolution_hw[1]
    last_read = last_uses([[ctx.stems[index], *checked] for index, checked in todo])
    with progress_bar(ctx.config.progress and bool(todo)) as bar:
        task = bar.add_task(label, total=len(todo))
        for step, (index, checked) in enumerate(todo):
            t0 = time.perf_counter()
            stem = ctx.stems[index]
            entry = dict(known[stem])
            timer = ctx.phase_times
            with timer("read maps"):
                depth = _cached_depth(ctx, stem)
                src_depths = [_cached_depth(ctx, s) for s in checked]
            scale = depth.shape[1] / model_width  # thresholds are in model pixels
            thresholds = ConsistencyThresholds(ctx.thresholds.rel_depth, ctx.thresholds.reproj_px * scale)
            with timer("confidence"):
                confidence = consistency_confidence(
                    depth,
                    torch.tensor(entry["K"], dtype=torch.float64),
                    torch.from_numpy(ctx.poses[index]),
                    src_depths,
                    [torch.tensor(known[s]["K"], dtype=torch.float64) for s in checked],
                    [torch.from_numpy(ctx.poses[ctx.stems.index(s)]) for s in checked],
                    thresholds,
                )
                confidence = torch.where(depth > 0, confidence, torch.zeros_like(confidence)).numpy()
            with timer("read maps"):
                normals = ctx.maps.load_normal(stem, tuple(depth.shape))  # [H, W, 3], present: frame_files_exist
            with timer("write maps"):
                ctx.maps.save_confidence(stem, confidence)
            with timer("preview"):
                image, _ = read_frame_image(ctx.capture, index)
                ctx.maps.save_preview(stem, pio.preview_jpeg(image, depth.numpy(), normals, confidence,
                                                             ctx.config.preview_width))
            entry.update(
                status="done",
                updated=pio.now(),
                confidence_sources=checked,
                mean_confidence=round(float(confidence.mean()), 6),
                confident_fraction=round(float((confidence >= 0.5).mean()), 6),
                timings=dict(entry.get("timings", {}), confidence_s=round(time.perf_counter() - t0, 4)),
            )
            ctx.entries[stem] = entry
            with timer("index"):
                ctx.save_shard()
            for name in [stem, *checked]:
                if last_read[name] == step:
                    ctx.cache.discard(("depth", name))
            bar.advance(task)
    return len(todo), skipped


def _cached_depth(ctx, stem: str) -> torch.Tensor:
    def load():
        return torch.from_numpy(ctx.maps.load_depth(stem))

    return ctx.cache.get_or_compute(("depth", stem), load)
