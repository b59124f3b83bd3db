"""Gaussians seeded from the prior: the confident MVSA depth of the training views, back-projected,
voxel-averaged, coloured from the images and oriented flat along the MVSA normal.

Everything here is in nerfstudio's world frame and units: the views' cameras are nerfstudio's
(``camera_to_worlds`` [3, 4], OpenGL frame, turned into OpenCV with ``mvsa.camera.flip_opencv_opengl``)
and their depths are already multiplied by the datamanager's ``depth_scale``. Pixels are
back-projected through their +0.5 centres (``mvsa.camera.pixel_centre`` / ``rays_through``, as
``backproject`` does for a whole image).

Each seed Gaussian's rotation has the (voxel-averaged) MVSA normal as its third column and its
scales are ``(s, s, NORMAL_FRACTION * s)`` with ``s = TANGENT_FRACTION * spacing``, so its shortest
axis, the normal the splat losses render (``losses.gaussian_normals``), is the MVSA normal, and
neighbouring seeds overlap (``spacing`` = the larger of the voxel size and the mean pixel footprint
of the voxel's samples, i.e. the distance to the next seed).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from mvsa.camera import flip_opencv_opengl, pixel_centre, rays_through

TANGENT_FRACTION = 0.5
"""In-plane std of a seed Gaussian / seed spacing, measured: seeds of oracle maps of the synthetic room
and objects (6 views, 64 x 48, default and 5x coarser voxels) rendered at 4x with a low opacity (alpha
~ summed footprint) leave 0.3-2 % of the surface's pixels under half the median alpha at 0.5 (p1
0.45-0.63 of the median), 15-18 % at 0.3 (holes), 0.2-0.7 % at 1.0 (blurrier first renders)."""
REFINE_STEPS = 3
"""Times the default voxel is rescaled towards seed_max_points (each pass voxel-averages all views)."""
NORMAL_FRACTION = 0.1
"""Std along the normal / in-plane std: flat enough that the normal is unambiguously the shortest axis."""
MIN_NORMAL_AGREEMENT = 0.5
"""A voxel whose samples' normals average to a shorter vector (two sides of a thin wall, corners,
no normals in the maps) gets no normal and a round Gaussian."""


class SeedError(ValueError):
    """The prior cannot seed Gaussians (the message says why and what to do)."""


@dataclass(frozen=True)
class SeedShapes:
    """Shapes of the first n seed Gaussians, stored as Splatfacto stores its parameters."""

    quats: torch.Tensor
    """[n, 4] float32 (w, x, y, z), unit; the rotation's third column is the MVSA normal."""
    log_scales: torch.Tensor
    """[n, 3] float32, log of (tangent, tangent, normal) standard deviations in nerfstudio units."""

    def __post_init__(self):
        n = self.quats.shape[0]
        if self.quats.shape != (n, 4) or self.log_scales.shape != (n, 3):
            raise ValueError(f"SeedShapes: quats must be [n, 4] and log_scales [n, 3], got {tuple(self.quats.shape)}, {tuple(self.log_scales.shape)}")

    def __len__(self) -> int:
        return int(self.quats.shape[0])


@dataclass(frozen=True)
class SeedView:
    """One training view as the seeding reads it (nerfstudio frame and units, the image's size)."""

    depth: torch.Tensor
    """[H, W] z-depth in nerfstudio units, 0 = invalid."""
    normal: torch.Tensor
    """[H, W, 3] unit normals in the OpenCV camera frame, facing the camera (0 = none)."""
    confidence: torch.Tensor
    """[H, W] in [0, 1]."""
    image: torch.Tensor
    """[H, W, 3] RGB float in [0, 1]."""
    K: torch.Tensor
    """[3, 3] intrinsics at this size, +0.5 pixel centres."""
    camera_to_world: torch.Tensor
    """[3, 4] nerfstudio camera-to-world (OpenGL camera frame)."""


@dataclass(frozen=True)
class PriorSeed:
    """Seed points from the prior and the shapes of their Gaussians."""

    xyz: torch.Tensor
    """[n, 3] float32, nerfstudio frame and units."""
    rgb: torch.Tensor
    """[n, 3] uint8."""
    normals: torch.Tensor
    """[n, 3] float32 unit world-frame normals (sign: towards the cameras that saw them), 0 where
    the voxel's normals disagree (see MIN_NORMAL_AGREEMENT)."""
    shapes: SeedShapes
    voxel: float
    """The voxel size used (nerfstudio units)."""
    views: int
    """Number of views that contributed."""
    samples: int
    """Number of confident pixels before voxel averaging."""


# ----------------------------------------------------------------------------- per view


def confident_pixels(view: SeedView, min_confidence: float) -> torch.Tensor:
    """[H, W] bool: valid, finite depth with confidence >= min_confidence."""
    depth = view.depth
    return torch.isfinite(depth) & (depth > 0) & (view.confidence >= min_confidence)


def pixel_footprints(view: SeedView, keep: torch.Tensor) -> torch.Tensor:
    """[m] the side of each kept pixel on a fronto-parallel surface: depth / fx (nerfstudio units)."""
    return view.depth[keep] / view.K[0, 0]


def surface_footprints(points_cam: torch.Tensor, normals_cam: torch.Tensor, footprints: torch.Tensor) -> torch.Tensor:
    """[m] side of a pixel's square of the same area on its surface: footprint [m] / sqrt(|cos|) of
    the angle between the ray (points_cam [m, 3]) and the normal [m, 3] (a tilted surface stretches
    one side by 1 / cos); |cos| is floored at 1/4 (at most 2x) and taken as 1 without a normal."""
    cos = (F.normalize(points_cam, dim=-1) * normals_cam).sum(dim=-1).abs()  # [m]
    cos = torch.where(normals_cam.norm(dim=-1) > 0.5, cos, torch.ones_like(cos))
    return footprints / cos.clamp_min(0.25).sqrt()


def pixel_lattice(height: int, width: int, step: int) -> torch.Tensor:
    """[H, W] bool: every step-th pixel along rows and columns (the centre one of each step x step block)."""
    lattice = torch.zeros(height, width, dtype=torch.bool)
    lattice[step // 2::step, step // 2::step] = True
    return lattice


def view_samples(view: SeedView, keep: torch.Tensor, step: int = 1) -> torch.Tensor:
    """[m, 10] per kept pixel: world point (3), world normal (3), colour (3), surface footprint (1).

    step > 1: only the pixels of pixel_lattice(step), each standing for its step x step block
    (footprint x step)."""
    if step > 1:
        keep = keep & pixel_lattice(*keep.shape, step)
    camera_cv = flip_opencv_opengl(view.camera_to_world.to(torch.float32))  # [3, 4]
    R, t = camera_cv[:, :3], camera_cv[:, 3]
    rows, cols = torch.nonzero(keep, as_tuple=True)  # [m], [m]: only these pixels, not the whole image
    uv = pixel_centre(cols.to(torch.float32), rows.to(torch.float32))  # [m, 2] +0.5 centres
    points_cam = rays_through(uv, view.K.to(torch.float32)) * view.depth.to(torch.float32)[keep][:, None]  # [m, 3]
    normals_cam = F.normalize(view.normal.to(torch.float32)[keep], dim=-1, eps=1e-12)  # [m, 3]
    footprints = surface_footprints(points_cam, normals_cam, pixel_footprints(view, keep)) * step  # [m]
    colours = view.image.to(torch.float32)[keep]  # [m, 3]
    return torch.cat([points_cam @ R.T + t, normals_cam @ R.T, colours, footprints[:, None]], dim=-1)


# ----------------------------------------------------------------------------- voxels


CELL_BITS = 21
"""Bits per axis of a packed voxel key (3 x 21 = 63: one int64, sorted fast by torch.unique)."""


def voxel_keys(points: torch.Tensor, voxel: float) -> torch.Tensor:
    """[m] int64 packed integer cell (x, y, z) of each point [m, 3] in a grid of cubes of side voxel
    (origin 0); -1 for points 2^20 or more cells from the origin along an axis (or not finite)."""
    half = 1 << (CELL_BITS - 1)
    cells = torch.floor(points.to(torch.float64) / voxel)  # [m, 3]
    inside = torch.isfinite(cells).all(dim=-1) & (cells.abs() < half).all(dim=-1)  # [m]
    cells = (torch.where(inside[:, None], cells, torch.zeros_like(cells)) + half).to(torch.int64)
    keys = (cells[:, 0] << (2 * CELL_BITS)) | (cells[:, 1] << CELL_BITS) | cells[:, 2]
    return torch.where(inside, keys, torch.full_like(keys, -1))


def voxel_sums(keys: torch.Tensor, values: torch.Tensor, counts: Optional[torch.Tensor] = None
               ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sum values [m, C] (each standing for counts [m] samples, default 1) per distinct key [m]
    (key -1 = dropped: out of the grid).

    Returns (keys [v], sums [v, C], counts [v]); sums/counts are the per-voxel means. Sums of sums
    merge exactly, so views are reduced one at a time and then together."""
    if counts is None:
        counts = torch.ones(keys.shape[0], dtype=values.dtype)
    kept = keys >= 0
    keys, values, counts = keys[kept], values[kept], counts[kept]
    unique, inverse = torch.unique(keys, return_inverse=True)  # [v], [m]
    sums = torch.zeros(unique.shape[0], values.shape[1], dtype=values.dtype).index_add_(0, inverse, values)
    totals = torch.zeros(unique.shape[0], dtype=values.dtype).index_add_(0, inverse, counts)
    return unique, sums, totals


def default_voxel(median_footprint: float, samples: int, max_points: int) -> float:
    """The median pixel footprint times the stride sqrt(samples / max_points) (at least 1): the voxel
    at which the samples of one non-overlapping surface would leave about max_points seeds."""
    if median_footprint <= 0 or not np.isfinite(median_footprint):
        raise SeedError(f"the prior's median pixel footprint is {median_footprint}; no valid depth to seed from")
    return float(median_footprint * max(1.0, np.sqrt(samples / max(max_points, 1))))


def voxel_average(samples: Sequence[torch.Tensor], voxel: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """Voxel means [v, 10] (point, normal, colour, footprint as in view_samples) and counts [v] of
    the samples [m_i, 10] of every view, reduced view by view, then together."""
    parts = []
    for view_sample in samples:
        parts.append(voxel_sums(voxel_keys(view_sample[:, :3], voxel), view_sample.to(torch.float64)))
    keys = torch.cat([p[0] for p in parts])
    sums, counts = voxel_sums(keys, torch.cat([p[1] for p in parts]), torch.cat([p[2] for p in parts]))[1:]
    return sums / counts[:, None], counts


# ----------------------------------------------------------------------------- shapes


def quats_from_normals(normals: torch.Tensor) -> torch.Tensor:
    """[n, 4] unit (w, x, y, z) rotations whose third column is the unit normal [n, 3].

    The shortest arc z -> n, ``(1 + n_z, -n_y, n_x, 0)``, where n_z >= 0; elsewhere the shortest arc
    -z -> n after a half turn about x, ``(-n_y, 1 - n_z, 0, n_x)`` (no division near n = -z)."""
    n = F.normalize(normals.to(torch.float32), dim=-1)
    nx, ny, nz = n.unbind(-1)
    zero = torch.zeros_like(nx)
    upper = torch.stack([1.0 + nz, -ny, nx, zero], dim=-1)
    lower = torch.stack([-ny, 1.0 - nz, zero, nx], dim=-1)
    return F.normalize(torch.where((nz >= 0)[:, None], upper, lower), dim=-1)


def seed_shapes(normals: torch.Tensor, spacing: torch.Tensor) -> SeedShapes:
    """Flat Gaussians along unit normals [n, 3] with in-plane std TANGENT_FRACTION x spacing [n];
    a zero normal (no direction: none in the maps, or opposite sides cancelled) gives a round one."""
    tangent = torch.log(TANGENT_FRACTION * spacing.to(torch.float32).clamp_min(1e-12))  # [n]
    flat = normals.norm(dim=-1) > 0.5  # [n]
    along_normal = torch.where(flat, tangent + float(np.log(NORMAL_FRACTION)), tangent)
    log_scales = torch.stack([tangent, tangent, along_normal], dim=-1)
    return SeedShapes(quats=quats_from_normals(normals), log_scales=log_scales)


# ----------------------------------------------------------------------------- all views


def cap_points(count: int, max_points: int, seed: int = 0) -> Optional[torch.Tensor]:
    """Indices of a fixed random subset of max_points out of count (sorted), or None if count fits."""
    if count <= max_points:
        return None
    generator = torch.Generator().manual_seed(seed)
    return torch.randperm(count, generator=generator)[:max_points].sort().values


def seed_from_views(views: Iterable[SeedView], min_confidence: float = 0.5, voxel: Optional[float] = None,
                    max_points: int = 200_000, voxel_pixels: float = 1.0) -> PriorSeed:
    """Seed Gaussians from the confident depth of views (nerfstudio frame and units).

    voxel None: :func:`default_voxel` of the median footprint, then rescaled by sqrt(count left /
    max_points) (a surface's seed count goes as 1 / voxel^2; views that overlap get a finer voxel)
    up to REFINE_STEPS times until 0.8 max_points <= count <= max_points, never finer than
    ``voxel_pixels`` median footprints (the seed density: Splatfacto densifies where the images ask
    for more, and every seed costs rasterisation time from the first step); a fixed random subset caps what is still over max_points (or over it with a
    given voxel). Views are sampled every ``step = voxel / (2 x median footprint)`` pixels (at
    least 1), so the work stays about 4 x max_points samples per covering of the scene."""
    if max_points < 1:
        raise SeedError(f"seed_max_points must be >= 1, got {max_points}")
    if not voxel_pixels > 0:
        raise SeedError(f"seed_voxel_pixels must be > 0, got {voxel_pixels}")
    if voxel is not None and not voxel > 0:
        raise SeedError(f"seed_voxel must be > 0 (nerfstudio units) or None for the default, got {voxel}")
    views = list(views)
    keeps = [confident_pixels(view, min_confidence) for view in views]
    samples = int(sum(int(k.sum()) for k in keeps))
    if samples == 0:
        raise SeedError(f"no pixel of {len(views)} views has valid depth with confidence >= {min_confidence}; "
                        "lower --pipeline.datamanager.seed-min-confidence or seed from the sparse points")
    footprints = torch.cat([pixel_footprints(view, keep) for view, keep in zip(views, keeps)])
    median = float(footprints.median())
    finest = median * float(voxel_pixels)
    given = voxel is not None
    voxel = float(voxel) if given else default_voxel(finest, samples, max_points)
    step = max(1, int(voxel / median) // 2)  # >= 2 x 2 samples per voxel per view where it faces the view
    points = [view_samples(view, keep, step) for view, keep in zip(views, keeps)]  # [m_i, 10] each
    means, _ = voxel_average(points, voxel)
    if not given:
        for _ in range(REFINE_STEPS):
            count = means.shape[0]
            if count > max_points:  # a random subset leaves holes; a coarser voxel does not
                voxel *= 1.02 * float(np.sqrt(count / max_points))
            elif count < 0.8 * max_points and voxel > finest:
                voxel = max(finest, voxel * float(np.sqrt(count / max_points)))
            else:
                break
            means, _ = voxel_average(points, voxel)
    subset = cap_points(means.shape[0], max_points)
    if subset is not None:
        means = means[subset]
    means = means.to(torch.float32)
    mean_normal = means[:, 3:6]  # [n, 3]
    directed = (mean_normal.norm(dim=-1, keepdim=True) >= MIN_NORMAL_AGREEMENT).to(torch.float32)
    normals = F.normalize(mean_normal, dim=-1, eps=1e-12) * directed  # [n, 3], 0 = no direction
    spacing = torch.maximum(means[:, 9], torch.full_like(means[:, 9], float(voxel)))  # [n]
    rgb = (means[:, 6:9].clamp(0.0, 1.0) * 255.0).round().to(torch.uint8)
    return PriorSeed(xyz=means[:, :3].contiguous(), rgb=rgb, normals=normals, shapes=seed_shapes(normals, spacing),
                     voxel=float(voxel), views=sum(1 for k in keeps if bool(k.any())), samples=samples)


# ----------------------------------------------------------------------------- modes


SEED_SHAPES_KEY = "mvsa_seed_shapes"
"""Key of the training dataset's metadata (handed to the model) holding the SeedShapes of the first
n seed points."""


def resolve_seed_mode(mode: str, maps_problem: Optional[Exception]) -> str:
    """The seed mode to use: "auto" -> "prior+sparse" when every training view has maps
    (maps_problem None), "sparse" otherwise; "prior"/"prior+sparse" without maps raise SeedError."""
    if mode not in ("auto", "sparse", "prior", "prior+sparse"):
        raise SeedError(f"--pipeline.datamanager.seed must be auto, sparse, prior or prior+sparse, got {mode!r}")
    if mode == "auto":
        return "sparse" if maps_problem is not None else "prior+sparse"
    if mode != "sparse" and maps_problem is not None:
        raise SeedError(f"--pipeline.datamanager.seed {mode} seeds from the precomputed maps of every training view, "
                        f"but: {maps_problem}. To seed from the sparse points instead pass --pipeline.datamanager.seed "
                        "sparse (also needed with --pipeline.model.regularise False)")
    return mode


def merge_seed_points(seed: PriorSeed, sparse_xyz: Optional[torch.Tensor], sparse_rgb: Optional[torch.Tensor],
                      keep_sparse: bool) -> Tuple[torch.Tensor, torch.Tensor]:
    """(xyz [N, 3] float32, rgb [N, 3] uint8): the prior's seed points first, then (keep_sparse) the
    sparse points [M, 3] / [M, 3] that were there, if any."""
    xyz, rgb = seed.xyz.to(torch.float32), seed.rgb.to(torch.uint8)
    if not keep_sparse or sparse_xyz is None or sparse_rgb is None or len(sparse_xyz) == 0:
        return xyz, rgb
    return (torch.cat([xyz, torch.as_tensor(sparse_xyz).to(torch.float32).reshape(-1, 3)]),
            torch.cat([rgb, torch.as_tensor(sparse_rgb).to(torch.uint8).reshape(-1, 3)]))
