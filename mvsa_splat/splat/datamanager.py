"""Training data of mvsa-splatfacto: nerfstudio's full-image datamanager plus the MVSA maps.

Each batch gets, next to ``image`` [H, W, 3]:
- ``mvsa_depth`` [H, W, 1] float32, z-depth in **nerfstudio units** (the capture's units from
  ``mvsa_splat precompute`` times the scale of ``mvsa_splat.captures.dataparser.dataparser_map``,
  the factor nerfstudio's dataparser applied to the capture's poses), 0 = invalid (sky, no match);
- ``mvsa_normal`` [H, W, 3] float32, unit vectors in the frame the model renders normals in (the
  OpenCV camera frame of gsplat's view matrices), facing the camera, 0 = invalid;
- ``mvsa_confidence`` [H, W, 1] float32 in [0, 1], 0 where the depth is invalid.

Maps are attached only when they belong to the capture (``mvsa_splat.captures.validate.check_maps``:
the index's capture fingerprint, every training view done with the index's settings, depth, normal and
confidence complete, finite and at the image's size); otherwise ``MapsCoverage.problem()`` names the
frames and the `mvsa_splat precompute --frames ...` command that recomputes only those.

The maps are stored at the capture's image size; they are resized to the size of the image the
dataset loads (nerfstudio's ``downscale_factor`` / ``camera_res_scale_factor``), and during training
the model area-averages them with the same factor as Splatfacto's 1/4 -> full resolution schedule.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Dict, Literal, Optional, Tuple, Type, Union

import numpy as np
import torch
import torch.nn.functional as F

from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager, FullImageDatamanagerConfig
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from nerfstudio.data.datasets.base_dataset import InputDataset

from mvsa_splat.captures.dataparser import dataparser_map
from mvsa_splat.captures.validate import MapsCheck, check_maps, fingerprint_of, validate_capture
from mvsa_splat.precompute.maps_folder import IndexFileError, MapFileError, MapsFolder
from mvsa_splat.splat.seeding import SEED_SHAPES_KEY, SeedError, SeedView, merge_seed_points, resolve_seed_mode, seed_from_views

MAP_KEYS = ("mvsa_depth", "mvsa_normal", "mvsa_confidence")


class MissingMVSAMapsError(FileNotFoundError):
    """A training view has no precomputed MVSA depth."""


class BadMVSAMapError(ValueError):
    """The precomputed maps cannot be used with these cameras (the message says why and what to do)."""


MAPS_COVERAGE_KEY = "mvsa_maps_coverage"
"""Key of the training dataset's metadata (handed to the model) holding its MapsCoverage."""


@dataclass(frozen=True)
class MapsCoverage:
    """Which training views have usable MVSA maps. The datamanager attaches maps where they exist and
    records this; the model, which alone knows whether it needs them, raises ``problem()``."""

    folder: Path
    """The maps folder looked in."""
    capture: Path
    """The capture (``--data``)."""
    views: int
    """Number of training views."""
    missing: Tuple[Path, ...]
    """The depth maps of training views that do not exist."""
    distorted: bool
    """The cameras are distorted (nerfstudio undistorts and crops their images; maps cannot line up)."""
    check: Optional[MapsCheck] = None
    """Whether the maps belong to the capture (captures.validate.check_maps), when a maps folder exists."""

    def problem(self) -> Optional[Exception]:
        """The error to raise when training needs the maps; None when every training view has them."""
        plain = "or train plain Splatfacto with --pipeline.model.regularise False"
        if self.distorted:
            return BadMVSAMapError(
                f"{self.capture}: distorted cameras are not supported by mvsa-splatfacto yet; undistort the "
                f"capture to PINHOLE first (e.g. COLMAP image_undistorter), then run `mvsa_splat precompute` ({plain})"
            )
        if self.check is not None and self.check.foreign is not None:
            return BadMVSAMapError(f"{self.check.foreign} ({plain})")
        if self.check is not None and self.check.problem() is not None:
            return MissingMVSAMapsError(f"{self.check.problem()} ({plain})")
        if self.missing:
            return MissingMVSAMapsError(
                f"{len(self.missing)} of {self.views} training views have no MVSA depth in {self.folder} "
                f"(first: {self.missing[0]}); run `mvsa_splat precompute --data {self.capture}` first, "
                f"pass the maps folder with --pipeline.datamanager.mvsa-dir, {plain}"
            )
        return None


USER_ERRORS = (BadMVSAMapError, MissingMVSAMapsError, MapFileError, IndexFileError, SeedError)
"""Errors of ours whose message says what is wrong and how to fix it (and captures.CaptureError)."""


def install_one_line_errors() -> None:
    """Print our input errors as one line under ns-train (set MVSA_DEBUG=1 for the traceback).

    ns-train lets exceptions from the datamanager and the model reach the interpreter, which would
    print nerfstudio's whole call stack above the one line that matters."""
    import os
    import sys

    previous = sys.excepthook
    if getattr(previous, "_mvsa_one_line", False) or os.environ.get("MVSA_DEBUG"):
        return

    def hook(kind, error, trace):
        from mvsa_splat.captures import CaptureError

        if isinstance(error, (CaptureError, *USER_ERRORS)):
            print(f"mvsa-splatfacto: {error}  (MVSA_DEBUG=1 shows the traceback)", file=sys.stderr)
        else:
            previous(kind, error, trace)

    hook._mvsa_one_line = True  # type: ignore[attr-defined]
    sys.excepthook = hook


def cameras_distorted(cameras) -> bool:
    """True when any of nerfstudio's cameras has a non-zero distortion coefficient."""
    return cameras.distortion_params is not None and bool(torch.any(cameras.distortion_params != 0))


# ----------------------------------------------------------------------------- pure helpers


def masked_area_downscale(value: torch.Tensor, valid: torch.Tensor, factor: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """Average value [H, W, C] over the valid [H, W] pixels of each factor x factor block, exactly
    the blocks of Splatfacto's ``resize_image`` (stride = kernel = factor, output [H//f, W//f]).

    Returns (value [H//f, W//f, C], valid fraction [H//f, W//f]); blocks without a valid pixel get 0.
    """
    if factor == 1:
        return value, valid.to(value.dtype)
    w = valid.to(value.dtype)[None, None]  # [1, 1, H, W]
    v = (value * valid[..., None].to(value.dtype)).permute(2, 0, 1)[None]  # [1, C, H, W]
    total = F.avg_pool2d(v, factor, stride=factor)[0].permute(1, 2, 0)  # [h, w, C]
    frac = F.avg_pool2d(w, factor, stride=factor)[0, 0]  # [h, w]
    mean = total / frac.clamp_min(1e-12)[..., None]
    return torch.where(frac[..., None] > 0, mean, torch.zeros_like(mean)), frac


def downscale_maps(
    depth: torch.Tensor, normal: torch.Tensor, confidence: torch.Tensor, factor: int
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The MVSA maps at 1/factor: depth [H, W, 1], normal [H, W, 3], confidence [H, W, 1] ->
    [H//f, W//f, *]. Depth and normals are averaged over valid pixels (normals renormalised);
    a block is valid when at least half its pixels are; confidence is averaged with invalid = 0."""
    if factor == 1:
        return depth, normal, confidence
    valid = depth[..., 0] > 0
    small_depth, frac = masked_area_downscale(depth, valid, factor)
    small_normal, _ = masked_area_downscale(normal, valid, factor)
    small_conf, _ = masked_area_downscale(confidence * valid[..., None], torch.ones_like(valid), factor)
    keep = (frac >= 0.5)[..., None]
    small_depth = torch.where(keep, small_depth, torch.zeros_like(small_depth))
    small_normal = torch.where(keep, F.normalize(small_normal, dim=-1, eps=1e-12), torch.zeros_like(small_normal))
    small_conf = torch.where(keep, small_conf, torch.zeros_like(small_conf))
    return small_depth, small_normal, small_conf


def resize_maps(
    depth: torch.Tensor, normal: torch.Tensor, confidence: torch.Tensor, size: Tuple[int, int]
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The maps resized to size = (H, W) for a dataset that loads images at another size.

    An integer downscale uses :func:`downscale_maps`; anything else takes the nearest map pixel
    (depth must not be blended across depth edges)."""
    height, width = depth.shape[:2]
    if (height, width) == tuple(size):
        return depth, normal, confidence
    fy, fx = height / size[0], width / size[1]
    factor = int(round(fy))
    if factor >= 2 and abs(fy - factor) < 1e-6 and abs(fx - factor) < 1e-6:
        return downscale_maps(depth, normal, confidence, factor)
    return nearest_resize(depth, size), nearest_resize(normal, size), nearest_resize(confidence, size)


def nearest_resize(value: torch.Tensor, size: Tuple[int, int]) -> torch.Tensor:
    """value [H, W, C] at size (H', W'), each output pixel taking the input pixel under its centre."""
    height, width = value.shape[:2]
    if (height, width) == tuple(size):
        return value
    rows = ((torch.arange(size[0], dtype=torch.float64) + 0.5) * height / size[0]).floor().long().clamp_max(height - 1)
    cols = ((torch.arange(size[1], dtype=torch.float64) + 0.5) * width / size[1]).floor().long().clamp_max(width - 1)
    return value[rows.to(value.device)][:, cols.to(value.device)]


def capture_root(data: Path) -> Path:
    """The capture directory of a ``--data`` path (a directory or its transforms.json)."""
    return data.parent if data.suffix == ".json" else data


# ----------------------------------------------------------------------------- dataset


class MVSADataset(InputDataset):
    """An InputDataset whose items carry the MVSA maps of their image (see the module docstring)."""

    exclude_batch_keys_from_device = InputDataset.exclude_batch_keys_from_device + list(MAP_KEYS)

    def __init__(
        self,
        dataparser_outputs: DataparserOutputs,
        scale_factor: float = 1.0,
        maps_dir: Optional[Path] = None,
        depth_scale: float = 1.0,
    ):
        super().__init__(dataparser_outputs, scale_factor)
        self.maps = None if maps_dir is None else MapsFolder(maps_dir)
        self.depth_scale = float(depth_scale)
        self.map_sizes: Dict[str, Tuple[int, int]] = {}
        """stem -> (H, W) of the capture's image, the size precompute writes the maps at."""

    def map_size(self, idx: int) -> Tuple[int, int]:
        """(H, W) the maps of image idx must have: the capture's image size (before the dataset's
        downscale; the maps are resized to the loaded image in get_metadata)."""
        stem = self._stem(idx)
        if stem in self.map_sizes:
            return self.map_sizes[stem]
        from PIL import Image

        with Image.open(self.image_filenames[idx]) as image:
            return image.size[1], image.size[0]

    def _stem(self, idx: int) -> str:
        """The key of image idx in the maps folder."""
        return Path(self.image_filenames[idx]).stem

    def load_maps(self, idx: int) -> Optional[Dict[str, torch.Tensor]]:
        """The maps of image idx at the map resolution, converted (depth x depth_scale, normals in
        the render frame), or None when this view has none."""
        stem = self._stem(idx)
        if self.maps is None or not self.maps.has("depth", stem):
            return None
        # every map checked against the image's own size (the capture's, before any downscale)
        depth, normal, confidence = self.maps.load_frame(stem, self.map_size(idx))  # [H, W], [H, W, 3], [H, W]
        depth = np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0)
        depth_t = torch.from_numpy(np.ascontiguousarray(depth))[..., None] * self.depth_scale  # [H, W, 1]
        depth_t = torch.where(depth_t > 0, depth_t, torch.zeros_like(depth_t))
        normal_t = torch.from_numpy(np.nan_to_num(normal.astype(np.float32)))  # [H, W, 3]
        normal_t = F.normalize(normal_t, dim=-1, eps=1e-12)  # OpenCV frame, the one the model renders in
        conf_t = torch.from_numpy(np.nan_to_num(confidence.astype(np.float32)))[..., None].clamp(0.0, 1.0)
        conf_t = torch.where(depth_t > 0, conf_t, torch.zeros_like(conf_t))  # invalid depth: no confidence
        return {"mvsa_depth": depth_t, "mvsa_normal": normal_t, "mvsa_confidence": conf_t}

    def get_metadata(self, data: Dict) -> Dict:
        maps = self.load_maps(data["image_idx"])
        if maps is None:
            return {}
        size = tuple(data["image"].shape[:2])
        depth, normal, confidence = resize_maps(maps["mvsa_depth"], maps["mvsa_normal"], maps["mvsa_confidence"], size)
        return {"mvsa_depth": depth, "mvsa_normal": normal, "mvsa_confidence": confidence}


# ----------------------------------------------------------------------------- datamanager


@dataclass
class MVSADatamanagerConfig(FullImageDatamanagerConfig):
    """FullImageDatamanager that attaches the maps of `mvsa_splat precompute` to every batch."""

    _target: Type = field(default_factory=lambda: MVSADatamanager)
    mvsa_dir: Optional[Path] = None
    """Folder with the precomputed maps (depth/, normal/, confidence/); default: DATA/mvsa."""
    seed: Literal["auto", "sparse", "prior", "prior+sparse"] = "auto"
    """Initial Gaussians. sparse: the capture's sparse points (sparse_pc.ply, as plain Splatfacto; random
    without them); prior: from the precomputed maps (confident depth back-projected, voxel-averaged,
    coloured from the images, flat along the MVSA normal) instead; prior+sparse: both, the prior's
    first; auto: prior+sparse when every training view has maps, sparse otherwise."""
    seed_every: int = 1
    """Seed from every k-th training view (1 = all)."""
    seed_min_confidence: float = 0.5
    """Seed only from pixels whose MVSA confidence is at least this."""
    seed_voxel: Optional[float] = None
    """Voxel of the prior's seed (nerfstudio units); None: seed-voxel-pixels median pixel footprints
    (depth / fx), coarser if that leaves more than seed-max-points seeds."""
    seed_voxel_pixels: float = 3.0
    """Default voxel in pixel footprints at the median depth: the seed density (every seed costs
    rasterisation time from the first step; Splatfacto densifies where the images need more)."""
    seed_max_points: int = 200_000
    """At most this many seed points from the prior (a fixed random subset beyond)."""


class MVSADatamanager(FullImageDatamanager[MVSADataset]):
    """Full-image datamanager with MVSA maps; also trains on a CPU-only machine."""

    config: MVSADatamanagerConfig

    def __init__(self, config: MVSADatamanagerConfig, device: Union[torch.device, str] = "cpu",
                 test_mode: Literal["test", "val", "inference"] = "val", world_size: int = 1, local_rank: int = 0,
                 **kwargs):
        install_one_line_errors()
        # the checks precompute makes (rigid finite poses, camera model, unique images that decode at
        # their stated size), before nerfstudio's dataparser, whose errors name no file
        data = Path(config.data if config.data is not None else config.dataparser.data)  # as nerfstudio resolves it
        self.capture = validate_capture(data, decode_images=test_mode == "val")
        super().__init__(config, device=device, test_mode=test_mode, world_size=world_size, local_rank=local_rank,
                         **kwargs)
        # only training ("val", nerfstudio's Trainer) starts from seeds; "test" (ns-eval, ns-render,
        # the benchmarks' evaluation) and "inference" restore the Gaussians from a checkpoint
        if test_mode == "val":
            self.seed_gaussians()

    def seed_gaussians(self) -> None:
        """Put the prior's seed points first in the dataparser outputs' points3D_xyz/rgb (which
        VanillaPipeline hands Splatfacto as seed_points) and their SeedShapes in the training
        dataset's metadata (SEED_SHAPES_KEY), as --pipeline.datamanager.seed says."""
        from nerfstudio.utils.rich_utils import CONSOLE

        config = self.config
        if config.seed_every < 1 or not 0.0 <= config.seed_min_confidence <= 1.0:
            raise SeedError(f"--pipeline.datamanager.seed-every must be >= 1 and seed-min-confidence in [0, 1], "
                            f"got {config.seed_every} and {config.seed_min_confidence}")
        mode = resolve_seed_mode(config.seed, self.train_dataset.metadata[MAPS_COVERAGE_KEY].problem())
        if mode == "sparse":
            return
        indices = range(0, len(self.train_dataset), config.seed_every)
        seed = seed_from_views((self.seed_view(i) for i in indices), config.seed_min_confidence, config.seed_voxel,
                               config.seed_max_points, config.seed_voxel_pixels)
        metadata = self.train_dataparser_outputs.metadata
        sparse = len(metadata.get("points3D_xyz", ())) if mode == "prior+sparse" else 0
        xyz, rgb = merge_seed_points(seed, metadata.get("points3D_xyz"), metadata.get("points3D_rgb"),
                                     keep_sparse=mode == "prior+sparse")
        for target in (metadata, self.train_dataset.metadata):
            target["points3D_xyz"], target["points3D_rgb"] = xyz, rgb
        self.train_dataset.metadata[SEED_SHAPES_KEY] = seed.shapes
        CONSOLE.log(f"seed ({mode}): {len(seed.xyz)} points from the prior of {seed.views} views "
                    f"({seed.samples} confident pixels, voxel {seed.voxel:.4g} nerfstudio units) + {sparse} sparse points")

    def seed_view(self, index: int) -> SeedView:
        """Training view index as the seeding reads it: the cached image and the maps the dataset
        attached to it (at the image's size, nerfstudio units), and its nerfstudio camera."""
        data = self.cached_train[index]
        if "mvsa_depth" not in data:
            raise SeedError(f"training view {self.train_dataset.image_filenames[index]} has no MVSA maps in {self.maps.root}")
        image = data["image"][..., :3].cpu()
        image = image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
        camera = self.train_dataset.cameras[index]
        return SeedView(depth=data["mvsa_depth"][..., 0].cpu(), normal=data["mvsa_normal"].cpu(),
                        confidence=data["mvsa_confidence"][..., 0].cpu(), image=image,
                        K=camera.get_intrinsics_matrices().reshape(3, 3).cpu(),
                        camera_to_world=camera.camera_to_worlds.reshape(3, 4).cpu())

    @cached_property
    def maps(self) -> MapsFolder:
        """--pipeline.datamanager.mvsa-dir, or the capture's default maps folder (DATA/mvsa)."""
        if self.config.mvsa_dir is not None:
            return MapsFolder(Path(self.config.mvsa_dir))
        return MapsFolder.of_capture(capture_root(Path(self.config.dataparser.data)))

    @cached_property
    def depth_scale(self) -> float:
        """Capture units -> nerfstudio units: the scale nerfstudio's dataparser applied to the poses."""
        return dataparser_map(self.capture, self.train_dataparser_outputs)[1]

    @cached_property
    def maps_check(self) -> Optional[MapsCheck]:
        """Whether the maps folder belongs to the capture (captures.validate.check_maps over the
        training views); None without a maps folder."""
        if not self.maps.root.is_dir():
            return None
        stems = [Path(name).stem for name in self.train_dataparser_outputs.image_filenames]
        return check_maps(self.maps, self.capture, Path(self.config.dataparser.data), stems)

    def _make_dataset(self, outputs: DataparserOutputs) -> MVSADataset:
        """A dataset that attaches the maps when they belong to the capture (not to distorted
        cameras: nerfstudio undistorts and crops their images, so the maps would no longer line up)."""
        check = self.maps_check
        attach = check is not None and check.ok and not cameras_distorted(outputs.cameras)
        dataset = MVSADataset(
            dataparser_outputs=outputs,
            scale_factor=self.config.camera_res_scale_factor,
            maps_dir=self.maps.root if attach else None,
            depth_scale=self.depth_scale if attach else 1.0,  # no maps: no capture to read
        )
        dataset.map_sizes = {frame.stem: (frame.height, frame.width) for frame in self.capture.frames}
        return dataset

    def create_train_dataset(self) -> MVSADataset:
        """The training dataset, its metadata saying which views have maps (MAPS_COVERAGE_KEY): the
        model, which alone knows whether it needs them, checks that before training starts."""
        dataset = self._make_dataset(self.train_dataparser_outputs)
        folder = self.maps
        stems = [Path(name).stem for name in dataset.image_filenames]
        dataset.metadata[MAPS_COVERAGE_KEY] = MapsCoverage(
            folder=folder.root,
            capture=Path(self.config.dataparser.data),
            views=len(stems),
            missing=tuple(folder.path("depth", stem) for stem in stems if not folder.has("depth", stem)),
            distorted=cameras_distorted(self.train_dataparser_outputs.cameras),
            check=self.maps_check,
        )
        return dataset

    def create_eval_dataset(self) -> MVSADataset:
        return self._make_dataset(self.dataparser.get_dataparser_outputs(split=self.test_split))

    def _load_images(self, split: Literal["train", "eval"], cache_images_device: Literal["cpu", "gpu"]):
        # nerfstudio's "cpu" cache pins memory, which needs a CUDA driver; without one the training
        # device is the CPU, where the "gpu" branch (cache on the training device) is the same thing.
        if cache_images_device == "cpu" and not torch.cuda.is_available():
            cache_images_device = "gpu"
        return super()._load_images(split, cache_images_device)


def write_maps_from_ground_truth(
    capture: Path,
    relative_noise: float = 0.0,
    normal_noise_deg: float = 0.0,
    seed: int = 0,
    output: Optional[Path] = None,
    outlier_fraction: float = 0.0,
) -> Path:
    """Write oracle "precomputed" maps (the precompute layout) from a synthetic capture's ground
    truth, optionally with MVSA-like errors; returns the maps folder (default CAPTURE/mvsa).

    Depth is multiplied by ``1 + e`` where ``e`` has std ``relative_noise``, half of its variance
    smooth over the image (a bilinear 8 x 6 field, like a multi-view depth's low-frequency bias) and
    half per pixel; normals get isotropic noise of about ``normal_noise_deg`` degrees per pixel;
    confidence is 1 where the true depth is valid. ``outlier_fraction`` of the valid pixels, in
    blobs of ~13 pixels (:func:`~mvsa_splat.captures.synthetic.map_errors.outlier_blobs`), get a
    gross error as a failed match leaves it: the true depth x one factor per blob in [0.7, 0.9] or
    [1.1, 1.4], and a low confidence, uniform in [0, 0.2] per pixel; the smooth noise keeps
    confidence 1 (a network cannot see its own low-frequency bias). For tests and benchmarks.
    """
    from mvsa_splat.captures.ground_truth import read_ground_truth
    from mvsa_splat.captures.synthetic.map_errors import outlier_blobs

    if not 0.0 <= outlier_fraction < 1.0:
        raise ValueError(f"write_maps_from_ground_truth: outlier_fraction={outlier_fraction} must be in [0, 1)")

    root = capture_root(Path(capture))
    truth = read_ground_truth(root)
    if truth is None or truth.depth_dir is None:
        raise FileNotFoundError(f"{root}/ground_truth.json not found; only synthetic captures (`mvsa_splat synth`) have ground truth")
    maps = MapsFolder(Path(output)) if output is not None else MapsFolder.of_capture(root)
    capture = validate_capture(root, decode_images=False)
    rng = np.random.default_rng(seed)
    stems = sorted(p.stem for p in truth.depth_dir.glob("*.npy"))
    sigma = float(relative_noise) / np.sqrt(2.0)
    for stem in stems:
        depth = truth.load_depth(stem)  # [H, W]
        normals = truth.load_normals(stem)  # [H, W, 3]
        height, width = depth.shape
        valid = depth > 0
        coarse = torch.from_numpy(rng.standard_normal((1, 1, 6, 8)).astype(np.float32))
        smooth = F.interpolate(coarse, size=(height, width), mode="bilinear", align_corners=False)[0, 0].numpy()
        noise = sigma * (smooth + rng.standard_normal((height, width)).astype(np.float32))
        noisy_depth = np.where(valid, depth * np.clip(1.0 + noise, 0.5, 1.5), 0.0).astype(np.float32)
        jitter = np.tan(np.deg2rad(normal_noise_deg)) * rng.standard_normal(normals.shape).astype(np.float32)
        noisy_normals = normals + jitter * valid[..., None]
        noisy_normals /= np.maximum(np.linalg.norm(noisy_normals, axis=-1, keepdims=True), 1e-12)
        noisy_normals = np.where(valid[..., None], noisy_normals, 0.0).astype(np.float32)
        confidence = valid.astype(np.float32)  # [H, W]
        if outlier_fraction > 0:  # drawn last: without outliers, the noise is what it always was
            wrong, factor = outlier_blobs(valid, outlier_fraction, rng)  # [H, W] bool, [H, W]
            noisy_depth = np.where(wrong, depth * factor, noisy_depth).astype(np.float32)
            low = rng.uniform(0.0, 0.2, size=(height, width)).astype(np.float32)
            confidence = np.where(wrong, low, confidence)
        maps.save_depth(stem, noisy_depth)
        maps.save_normal(stem, noisy_normals, np.float32)
        maps.save_confidence(stem, confidence)
    index = {
        "format": "mvsa_index/1",
        "settings": {"model_kind": "ground_truth", "capture": fingerprint_of(capture)},
        "model": "ground_truth",
        "relative_noise": relative_noise,
        "normal_noise_deg": normal_noise_deg,
        "outlier_fraction": outlier_fraction,
        "seed": seed,
        "frames": {stem: {"status": "done", "image_hw": list(truth.load_depth(stem).shape)} for stem in stems},
        "units": "capture units (the poses' units); multiply by the dataparser scale for nerfstudio",
        "normal_frame": "OpenCV camera frame, unit, facing the camera (n . p <= 0), 0 = invalid",
    }
    maps.write_index(index)
    return maps.root


def batch_maps(batch: Dict, device: Union[torch.device, str]) -> Optional[Dict[str, torch.Tensor]]:
    """The MVSA maps of a batch on device, or None when the batch has none."""
    if "mvsa_depth" not in batch:
        return None
    return {key: batch[key].to(device) for key in MAP_KEYS}
