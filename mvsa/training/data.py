"""Training data as plain records: scenes of posed views with ground-truth depth, and their samples.

``mvsa/`` reads no capture format: ``mvsa_splat.train_mvsa`` turns captures into :class:`Scene`
records (image path, K, pose, depth file and its scale, what an invalid depth pixel means).

A training *item* is (scene, reference view); its candidate sources are chosen once per scene with
:func:`mvsa.frames.select_sources` (scale-free DVMVS policy, the ``num_sources`` best). Every
sample is a pure function of ``(seed, flat sample index, number of sources)`` - the sampler of
:mod:`mvsa.training.sampling` hands those out - so any process can build any sample, a resumed run
sees the same data, and N ranks see exactly the samples one process would.

Conventions: OpenCV camera frame, ``world_T_cam`` camera-to-world, K at the image's resolution with
pixel centres at +0.5; depth is z in pose units, 0 = invalid.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mvsa.frames import select_sources, translation_unit
from mvsa.training.augment import AugmentConfig, color_jitter, crop_box, perturbed_depth_range

__all__ = ["TrainingDataError", "View", "Scene", "Item", "TrainingData", "read_image", "read_depth"]


class TrainingDataError(ValueError):
    """A scene or view that cannot be trained on (the message names the file and the fix)."""


@dataclass(frozen=True)
class View:
    """One posed image with ground-truth depth."""

    image_path: Path
    """RGB image file (any format PIL reads)."""
    K: np.ndarray
    """[3, 3] intrinsics at the image's own size, pixel centres at +0.5."""
    world_T_cam: np.ndarray
    """[4, 4] camera-to-world, OpenCV camera frame, pose units."""
    depth_path: Path | None
    """z-depth file: .npy float (pose units after ``depth_scale``) or 16-bit .png; None = no label."""
    depth_scale: float = 1.0
    """Stored depth value x this = pose units (e.g. 0.001 for millimetre PNGs in a metric capture)."""
    invalid_is_sky: bool = False
    """True when a pixel without depth is sky (synthetic ground truth: rays that hit nothing); False
    when it is unknown (sensor holes), so the sky head gets no label there."""


@dataclass
class Scene:
    """The views of one capture, in capture order (source selection walks that order)."""

    name: str
    views: list[View]
    val_views: set[int] = field(default_factory=set)
    """Indices held out of training (never a training reference nor source)."""


@dataclass(frozen=True)
class Item:
    scene: int
    ref: int
    sources: tuple[int, ...]
    """Candidate sources, best first (a sample uses a random subset)."""


@functools.lru_cache(maxsize=256)
def read_image(path: Path) -> torch.Tensor:
    """uint8 [3, H, W] RGB of an image file (cached: tuples share frames)."""
    from PIL import Image

    try:
        with Image.open(path) as img:
            array = np.asarray(img.convert("RGB"))
    except (OSError, ValueError) as err:
        raise TrainingDataError(f"{path}: cannot be read as an image ({err}); fix or remove the frame") from err
    return torch.from_numpy(array.copy()).permute(2, 0, 1).contiguous()


@functools.lru_cache(maxsize=256)
def read_depth(path: Path, scale: float) -> torch.Tensor:
    """float32 [H, W] depth in pose units, 0 where invalid (non-finite, <= 0)."""
    try:
        if path.suffix.lower() == ".npy":
            depth = np.load(path).astype(np.float32)
        else:
            from PIL import Image

            with Image.open(path) as img:
                depth = np.asarray(img).astype(np.float32)
    except (OSError, ValueError) as err:
        raise TrainingDataError(f"{path}: cannot be read as a depth map ({err}); fix or remove the frame") from err
    if depth.ndim != 2:
        raise TrainingDataError(f"{path}: depth must be a single-channel [H, W] map, got shape {depth.shape}")
    depth = depth * np.float32(scale)
    depth[~np.isfinite(depth) | (depth <= 0)] = 0.0
    return torch.from_numpy(depth)


def _sample_generator(seed: int, index: int, stream: int = 0) -> torch.Generator:
    """A generator for one sample: seeds mixed by SeedSequence so nearby indices are unrelated."""
    state = np.random.SeedSequence([seed, index, stream]).generate_state(2, dtype=np.uint32)
    return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))


class TrainingData:
    """Scenes -> items -> samples at the model resolution (see the module docstring)."""

    def __init__(
        self,
        scenes: list[Scene],
        resolution: tuple[int, int],
        num_sources: int,
        augment: AugmentConfig,
        seed: int = 0,
        for_training: bool = True,
    ) -> None:
        if not scenes:
            raise TrainingDataError("no training scene: pass at least one capture with ground-truth depth")
        self.scenes = scenes
        self.resolution = (int(resolution[0]), int(resolution[1]))
        self.num_sources = int(num_sources)
        self.augment = augment
        self.seed = int(seed)
        self.items = self._items(train=True)
        if not self.items and for_training:
            raise TrainingDataError("no training frame left after holding out the validation frames; hold out fewer")

    def _items(self, train: bool) -> list[Item]:
        items = []
        for s, scene in enumerate(self.scenes):
            usable = [i for i, v in enumerate(scene.views) if i not in scene.val_views or not train]
            if train and not usable or not train and not scene.val_views:
                continue  # a scene held out whole (validation only), or one without held-out frames
            if len(usable) < 2:
                raise TrainingDataError(
                    f"scene {scene.name}: {len(usable)} usable views; a training tuple needs a reference and a source"
                )
            poses = np.stack([scene.views[i].world_T_cam for i in usable])
            unit = translation_unit(poses)
            refs = [j for j, i in enumerate(usable) if (i not in scene.val_views) == train]
            for j in refs:
                if scene.views[usable[j]].depth_path is None:
                    continue
                chosen = select_sources(poses, j, self.num_sources, mode="scale_free", translation_scale=unit)
                items.append(Item(s, usable[j], tuple(usable[c] for c in chosen)))
        return items

    def validation_items(self) -> list[Item]:
        """Held-out references with sources from every view of their scene (best first)."""
        return self._items(train=False) if any(s.val_views for s in self.scenes) else []

    # -- samples -----------------------------------------------------------------------------

    def _frame(self, view: View, gen: torch.Generator | None, with_depth: bool):
        """(image float [3, H, W] in [0, 1], K [3, 3], depth [H, W] or None) at the model size."""
        image = read_image(view.image_path)
        h, w = image.shape[-2:]
        H, W = self.resolution
        top, left, ch, cw = crop_box((h, w), (H, W), gen, self.augment.crop_scale if gen is not None else (1.0, 1.0))
        crop = image[:, top : top + ch, left : left + cw].float() / 255
        crop = F.interpolate(crop[None], size=(H, W), mode="bilinear", align_corners=False, antialias=True)[0]
        K = torch.as_tensor(view.K, dtype=torch.float64).clone()
        K[0, 2] -= left  # +0.5 convention: a crop at integer pixel edges shifts the centre exactly
        K[1, 2] -= top
        K[0] *= W / cw
        K[1] *= H / ch
        depth = None
        if with_depth:
            full = read_depth(view.depth_path, float(view.depth_scale))
            if full.shape != (h, w):
                raise TrainingDataError(
                    f"{view.depth_path}: depth is {tuple(full.shape)} but its image {view.image_path} is {(h, w)}; "
                    "store depth at the image's size"
                )
            # nearest: never blend a foreground depth into the background
            depth = F.interpolate(full[None, None, top : top + ch, left : left + cw], size=(H, W), mode="nearest")[0, 0]
        if gen is not None:
            crop = color_jitter(crop, gen, self.augment)
        return crop.clamp(0, 1), K.float(), depth

    def sample(self, item: Item, index: int, num_sources: int, augment: bool = True) -> dict[str, torch.Tensor]:
        """The sample of flat index ``index`` (its random choices come from ``(seed, index)``).

        Returns ref_image [3, H, W] and src_images [M, 3, H, W] (float in [0, 1]), K [3, 3] and
        src_K [M, 3, 3] (+0.5 at H x W), ref_world_T_cam [4, 4], src_world_T_cam [M, 4, 4],
        depth [H, W] (0 = invalid), sky [H, W] (1 sky, 0 not, NaN unknown), min_depth / max_depth
        (the perturbed ground-truth range).
        """
        gen = _sample_generator(self.seed, index) if augment else None
        scene = self.scenes[item.scene]
        candidates = list(item.sources)
        if gen is not None and len(candidates) > num_sources:
            keep = torch.randperm(len(candidates), generator=gen)[:num_sources].sort().values
            candidates = [candidates[int(k)] for k in keep]
        # fewer candidates than the batch's M: cycle (a view-agnostic volume sees a repeat as one more vote)
        sources = [candidates[k % len(candidates)] for k in range(num_sources)]
        ref_view = scene.views[item.ref]
        ref_image, K, depth = self._frame(ref_view, gen, with_depth=True)
        src = [self._frame(scene.views[s], gen, with_depth=False) for s in sources]
        valid = depth > 0
        if ref_view.invalid_is_sky:
            sky = (~valid).float()
        else:
            sky = torch.where(valid, torch.zeros_like(depth), torch.full_like(depth, float("nan")))
        min_depth, max_depth = perturbed_depth_range(depth, gen, self.augment)
        return {
            "ref_image": ref_image,
            "src_images": torch.stack([s[0] for s in src]),
            "K": K,
            "src_K": torch.stack([s[1] for s in src]),
            "ref_world_T_cam": torch.as_tensor(ref_view.world_T_cam, dtype=torch.float32),
            "src_world_T_cam": torch.stack(
                [torch.as_tensor(scene.views[s].world_T_cam, dtype=torch.float32) for s in sources]
            ),
            "depth": depth,
            "sky": sky,
            "min_depth": torch.tensor(min_depth, dtype=torch.float32),
            "max_depth": torch.tensor(max_depth, dtype=torch.float32),
        }


def collate(samples: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack samples (same M) into a batch: every key gains a leading B axis."""
    return {key: torch.stack([s[key] for s in samples]) for key in samples[0]}
