"""The estimator side of `mvsa_splat precompute`: loading the model, frames, batched prediction.

``FrameLoader`` reads, undistorts and resizes images in background threads (so decoding overlaps
the network), ``Estimator`` wraps MVSA (or the plane sweep) and feeds it cached per-frame matching
features, so that a frame used as a source by several references is encoded once.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import hashlib
import os
import sys
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mvsa.camera import resize_intrinsics
from mvsa_splat.precompute.feature_cache import FeatureCache

CHECKPOINT_ENV = "MVSA_CHECKPOINT"
OFFICIAL_WEIGHTS = (
    "https://storage.googleapis.com/niantic-lon-static/research/mvsanywhere/mvsanywhere_hero.ckpt",
    "https://storage.googleapis.com/niantic-lon-static/research/mvsanywhere/mvsanywhere_dot.ckpt",
)


class MissingCheckpointError(FileNotFoundError):
    """No MVSAnywhere checkpoint was given or found."""


def missing_checkpoint_message(path: Path | None) -> str:
    what = f"checkpoint {path} does not exist" if path else "no MVSAnywhere checkpoint given"
    return (
        f"mvsa_splat precompute: {what}.\n"
        "  Get the official weights (see https://github.com/nianticlabs/mvsanywhere, README 'Models'):\n"
        f"    {OFFICIAL_WEIGHTS[0]}  (hero, recommended)\n"
        f"    {OFFICIAL_WEIGHTS[1]}  (dot, faster)\n"
        f"  then pass them with --checkpoint PATH or set {CHECKPOINT_ENV}=PATH.\n"
        "  For a weights-free run use --model classical (plane sweep + planar completion) or --model planesweep."
    )


def file_sha256(path: Path, chunk: int = 1 << 22) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            digest.update(block)
    return digest.hexdigest()


def resolve_checkpoint(checkpoint: Path | None) -> Path:
    if checkpoint is None and os.environ.get(CHECKPOINT_ENV):
        checkpoint = Path(os.environ[CHECKPOINT_ENV])
    if checkpoint is None or not Path(checkpoint).is_file():
        raise MissingCheckpointError(missing_checkpoint_message(checkpoint))
    return Path(checkpoint).expanduser().resolve()


# ---------------------------------------------------------------------------------------------
# frames


def frame_stem(frame) -> str:
    return Path(frame.image_path).stem


class FrameImageError(FileNotFoundError):
    """An image of the capture that cannot be read."""


def read_frame_image(capture, index: int, with_flag: bool = False):
    """Frame ``index`` as the depth maps see it: RGB uint8 [H, W, 3] and its K [3, 3] (float64).

    Distorted cameras are undistorted (``mvsa_splat.captures.undistort``); K is then the
    undistorted pinhole K, which is what the written maps refer to.
    """
    import cv2

    from mvsa_splat.captures.undistort import undistort_frame

    frame = capture.frames[index]
    bgr = cv2.imread(str(frame.image_path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FrameImageError(f"{frame.image_path}: cannot read this image (missing or not an image file)")
    image, K = undistort_frame(frame, np.ascontiguousarray(bgr[..., ::-1]))
    image, K = np.ascontiguousarray(image), np.asarray(K, dtype=np.float64)
    return (image, K, bool(frame.is_distorted)) if with_flag else (image, K)


def resize_for_model(image: np.ndarray, resolution_hw: tuple[int, int]) -> torch.Tensor:
    """RGB uint8 [H, W, 3] -> uint8 [3, h, w] at the model resolution (area filter when shrinking)."""
    import cv2

    height, width = resolution_hw
    if image.shape[:2] != (height, width):
        shrink = width < image.shape[1] and height < image.shape[0]
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).contiguous()


class FrameLoader:
    """Model-resolution images, read ahead in background threads and kept in the feature cache."""

    def __init__(self, capture, resolution_hw: tuple[int, int], cache: FeatureCache, threads: int = 1) -> None:
        self.capture = capture
        self.resolution_hw = resolution_hw
        self.cache = cache
        self.pool = ThreadPoolExecutor(max_workers=max(1, threads), thread_name_prefix="mvsa-load")
        self.pending: dict[int, Future] = {}
        self.full_K: dict[int, np.ndarray] = {}  # K of the saved maps (undistorted K if distorted)
        self.full_wh: dict[int, tuple[int, int]] = {}
        self.undistorted: dict[int, bool] = {}

    def _load(self, index: int):
        image, K, undistorted = read_frame_image(self.capture, index, with_flag=True)
        return resize_for_model(image, self.resolution_hw), K, (image.shape[1], image.shape[0]), undistorted

    def prefetch(self, indices) -> None:
        for index in indices:
            if index not in self.pending and ("image", index) not in self.cache:
                self.pending[index] = self.pool.submit(self._load, index)

    def model_image(self, index: int) -> tuple[torch.Tensor, np.ndarray]:
        """uint8 [3, h, w] and K [3, 3] at the model resolution."""

        def compute():
            future = self.pending.pop(index, None) or self.pool.submit(self._load, index)
            image, K, full_wh, undistorted = future.result()
            self.full_K[index], self.full_wh[index], self.undistorted[index] = K, full_wh, undistorted
            model_K = resize_intrinsics(K, (full_wh[1], full_wh[0]), self.resolution_hw)
            return image, torch.from_numpy(model_K)

        image, K = self.cache.get_or_compute(("image", index), compute)
        return image, K.numpy()

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


# ---------------------------------------------------------------------------------------------
# the estimator


@dataclass
class FramePrediction:
    depth: torch.Tensor  # [h, w] float32 at the model resolution, 0 = invalid
    depth_ranges: list[tuple[float, float]]


_MALLOC_TRIM = None  # glibc's malloc_trim, False where there is none; looked up once


def release_freed_heap() -> bool:
    """Hand the pages glibc keeps from freed blocks back to the OS (``malloc_trim(0)``, every arena).

    A forward of the hero network frees ~0.4 GB of activations; glibc keeps part of it mapped and
    fragmented, so peak RSS crept up frame after frame over a 40-frame precompute (2.05 GB vs one
    forward's 1.90 GB). No-op (False) where the C library has no ``malloc_trim`` (macOS, Windows, musl).
    """
    global _MALLOC_TRIM
    if _MALLOC_TRIM is None:
        _MALLOC_TRIM = False
        if sys.platform.startswith("linux"):
            try:
                libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
                trim = getattr(libc, "malloc_trim", None)
                if trim is not None:
                    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
                    _MALLOC_TRIM = trim
            except OSError:
                pass
    if _MALLOC_TRIM is False:
        return False
    _MALLOC_TRIM(0)
    return True


class Estimator:
    """MVSA (hero / dot) or the plane sweep behind one batched call with cached matching features."""

    def __init__(self, model, kind: str, checkpoint: dict | None, resolution_hw, device, precision: str,
                 sky_threshold: float, cache: FeatureCache) -> None:
        self.model = model
        self.kind = kind
        self.checkpoint = checkpoint
        self.resolution_hw = tuple(resolution_hw)
        self.device = torch.device(device)
        self.precision = precision
        self.sky_threshold = sky_threshold
        self.cache = cache
        self.uses_features = hasattr(model, "matching_features")

    def _autocast(self):
        if self.precision == "bf16":
            return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _matching(self, index: int, image: torch.Tensor) -> torch.Tensor:
        """Matching features of one frame, as ``predict`` would compute them, cached per frame."""

        def compute():
            with self._autocast():
                normalised = self.model.preprocess_images(image[None].to(self.device))  # [1, 3, h, w]
                return self.model.matching_features(normalised)[0]  # [C, h/4, w/4]

        return self.cache.get_or_compute(("matching", index), compute)

    @torch.inference_mode()
    def predict(self, refs: list[int], sources: list[list[int]], loader: FrameLoader,
                poses: np.ndarray, timer=None) -> list[FramePrediction]:
        """Depth at the model resolution for the reference frames ``refs`` (same number of sources each);
        ``timer``: a ``phases.PhaseTimes`` that gets the time spent waiting for images and predicting."""
        timer = timer or (lambda name: contextlib.nullcontext())
        with timer("load images"):
            ref_imgs, ref_Ks, src_imgs, src_Ks = [], [], [], []
            for ref, srcs in zip(refs, sources):
                image, K = loader.model_image(ref)
                ref_imgs.append(image)
                ref_Ks.append(K)
                loaded = [loader.model_image(s) for s in srcs]
                src_imgs.append(torch.stack([img for img, _ in loaded]))
                src_Ks.append(np.stack([k for _, k in loaded]))
        with timer("predict"):
            predictions = self._predict(refs, sources, poses, ref_imgs, ref_Ks, src_imgs, src_Ks)
        if self.uses_features and self.device.type == "cpu":
            # the network's freed activations back to the OS between frames (the plane sweep frees
            # little and runs a frame in < 1 s: trimming there would only add page faults)
            with timer("trim heap"):
                release_freed_heap()
        return predictions

    def _predict(self, refs, sources, poses, ref_imgs, ref_Ks, src_imgs, src_Ks) -> list[FramePrediction]:
        dev = self.device
        kwargs = {}
        if self.uses_features:  # MVSA: cached matching features; its own autocast, geometry in fp32
            kwargs["ref_matching_feats"] = torch.stack(
                [self._matching(r, img) for r, img in zip(refs, ref_imgs)]).to(dev)  # [B, C, h/4, w/4]
            kwargs["src_matching_feats"] = torch.stack(
                [torch.stack([self._matching(s, img) for s, img in zip(srcs, imgs)])
                 for srcs, imgs in zip(sources, src_imgs)]).to(dev)  # [B, M, C, h/4, w/4]
            kwargs["precision"] = self.precision
        if hasattr(self.model, "frame_kwargs"):  # a capture-level model (two-stage --model classical)
            kwargs.update(self.model.frame_kwargs(refs, sources))
        pred = self.model.predict(
            torch.stack(ref_imgs).to(dev),  # [B, 3, h, w] uint8
            torch.stack(src_imgs).to(dev),  # [B, M, 3, h, w]
            torch.from_numpy(np.stack(ref_Ks)).float().to(dev),  # [B, 3, 3]
            torch.from_numpy(poses[refs]).float().to(dev),  # [B, 4, 4]
            torch.from_numpy(np.stack([poses[s] for s in sources])).float().to(dev),  # [B, M, 4, 4]
            num_refinements=1,
            src_K=torch.from_numpy(np.stack(src_Ks)).float().to(dev),  # [B, M, 3, 3]
            **kwargs,
        )
        depth = pred.depth.float()
        if depth.dim() == 2:
            depth = depth[None]
        valid = torch.isfinite(depth) & (depth > 0)
        if pred.sky is not None and self.sky_threshold < 1.0:
            valid &= pred.sky.float().reshape(depth.shape) <= self.sky_threshold
        depth = torch.where(valid, depth, torch.zeros_like(depth)).cpu()
        ranges = [(lo.reshape(-1).float().cpu(), hi.reshape(-1).float().cpu()) for lo, hi in pred.depth_ranges]
        return [
            FramePrediction(depth[b], [(float(lo[b]), float(hi[b])) for lo, hi in ranges])
            for b in range(len(refs))
        ]


def cpu_bf16_features() -> list[str]:
    """This CPU's native bf16 features: /proc/cpuinfo flags amx_bf16 / avx512_bf16, torch's capability
    (AMX-BF16 / AVX512-BF16 kernels) and oneDNN's own check; empty where bf16 is emulated (AVX2)."""
    from mvsa.inputs import cpu_has_native_bf16

    found = []
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
        found += [flag for flag in ("amx_bf16", "avx512_bf16") if flag in flags]
    except OSError:  # not Linux
        pass
    capability = torch.backends.cpu.get_cpu_capability()  # e.g. "AVX512", "AVX512_BF16", "AMX_BF16"...
    if "BF16" in capability.upper() or "AMX" in capability.upper():
        found.append(f"torch {capability}")
    if found and not cpu_has_native_bf16():
        return []  # the CPU has it but oneDNN would still emulate it
    if not found and cpu_has_native_bf16():
        found.append("oneDNN bf16")
    return found


def resolve_precision(precision: str, device: str, model_name: str) -> tuple[str, str]:
    """(fp32 | bf16, why) for --precision: auto = bf16 on GPUs and on CPUs with native bf16
    (AVX512-BF16 / AMX), fp32 elsewhere (emulated bf16 was 34x slower than fp32 on an AVX2 CPU);
    the plane sweep has no network and always runs in fp32."""
    if model_name != "mvsa":
        return "fp32", f"--model {model_name} has no network"
    if precision != "auto":
        return precision, "as given"
    if torch.device(device).type == "cuda":
        return "bf16", "GPU"
    features = cpu_bf16_features()
    if features:
        return "bf16", "CPU with native bf16: " + ", ".join(features)
    return "fp32", f"CPU without native bf16 (torch capability {torch.backends.cpu.get_cpu_capability()})"


def sweep_working_pixels(resolution_hw) -> int:
    """Pixel budget of the plane sweep's matching grid at a model resolution (recorded in the settings)."""
    from mvsa.planesweep import PlaneSweepConfig

    return min(PlaneSweepConfig.max_working_pixels, int(resolution_hw[0] * resolution_hw[1]))


def build_estimator(model_name: str, checkpoint: Path | None, resolution_hw, device: str, precision: str,
                    sky_threshold: float, cache: FeatureCache, model=None, model_info: dict | None = None
                    ) -> Estimator:
    """Load MVSA from a checkpoint (or build the plane sweep) on ``device`` at ``resolution_hw``.

    ``model`` (with ``model_info`` = {"name", "sha256"} describing its weights) skips loading:
    the benchmark passes models filled with synthetic weights this way.
    """
    if model is not None:
        kind, info = getattr(model, "kind", "mvsa"), dict(model_info or {"name": "in-memory", "sha256": None})
    elif model_name == "planesweep":
        from mvsa.planesweep import PlaneSweep, PlaneSweepConfig

        # the sweep's own matching grid (at most 160x120 pixels, as the network's at 640x480), depth then
        # upsampled to the model resolution: matching on the model resolution itself was 16x the work at
        # 640x480 and less accurate (room, 640x480 images, 5 frames: median abs-rel 0.55 % on the
        # 160x120 grid, 0.58 % on 320x240, 1.49 % on 640x480; benchmarks/bench_precompute.py --sweep-grids)
        model = PlaneSweep(PlaneSweepConfig(max_working_pixels=sweep_working_pixels(resolution_hw)))
        kind, info = "planesweep", None
    elif model_name == "classical":
        from mvsa.classical import Classical

        model = Classical()  # sweep on 160x120, completion on <= 320x240, planes evaluated at the model size
        kind, info = "classical", None
    else:
        from mvsa.checkpoint import load_model

        path = resolve_checkpoint(checkpoint)
        info = {"name": path.name, "path": str(path), "sha256": file_sha256(path)}
        model = load_model(path, device=device, resolution=tuple(resolution_hw))
        kind = getattr(model, "kind", "mvsa")
    if hasattr(model, "resolution"):
        model.resolution = tuple(resolution_hw)
    if hasattr(model, "to"):
        model = model.to(device)
    if hasattr(model, "eval"):
        model.eval()
    return Estimator(model, kind, info, resolution_hw, device, precision, sky_threshold, cache)


def upsample_depth(depth: torch.Tensor, size_hw: tuple[int, int]) -> torch.Tensor:
    """Bilinear upsampling of ``[h, w]`` depth to ``size_hw`` that never blends into invalid pixels."""
    if tuple(depth.shape) == tuple(size_hw):
        return depth
    valid = (depth > 0).float()[None, None]
    up = F.interpolate(depth[None, None], size=size_hw, mode="bilinear", align_corners=False)
    up_valid = F.interpolate(valid, size=size_hw, mode="bilinear", align_corners=False)
    return torch.where(up_valid > 0.999, up, torch.zeros_like(up))[0, 0]
