"""A plane sweep parallel to the ground, for :mod:`mvsa.classical` (Gallup et al. 2007, multiple sweep directions).

A fronto-parallel sweep matches a ground patch seen at a grazing angle badly: between two views that move
forward the patch is stretched along the image's vertical axis, so a 7x7 NCC window never fits, even on a
fully textured road (outdoor street, 16 views 320x240: sweep depths of the ground within 3 % on < 5 % of its
pixels). Sweeping planes *parallel to the ground* warps those patches exactly.

The ground's direction comes from the cameras themselves: a hand-held, walking or driving camera is upright
(no roll), so every camera's x axis is horizontal and "down" is the direction orthogonal to all of them
(``ground_normal``); where the x axes do not span the horizontal (a camera that never turns) the mean of the
cameras' y axes (OpenCV: down) is taken instead. No gravity, no scale: any units, any world frame.

Plane d of a view is ``{X : n . X = c_d}`` in its camera frame (n = down, c = the height of the camera above
the plane); a pixel with ray r (z = 1) meets it at depth ``c_d / (n . r)``, behind the camera where n . r <= 0
(above the horizon: no hypothesis). Two passes as the fronto sweep: heights log-spaced over the range that puts
the lowest image row's depth inside the view's depth range, then the 5 / 95 % quantiles of the first pass's
heights (``mvsa.depth_range.refine_depth_range``, in heights).

Conventions as ``mvsa/``: OpenCV cameras, ``world_T_cam``, K with pixel centres at +0.5, z-depth.
"""

from __future__ import annotations

import torch

from mvsa.camera import camera_rays
from mvsa.depth_range import depth_planes, refine_depth_range
from mvsa.planesweep import PlaneSweep, pass_grids
from mvsa.sweep_brightness import brightness_gains, unambiguous_matches, with_gains

__all__ = ["ground_normal", "ground_sweep"]

MIN_RAY_DOT = 0.02
"""Rays with n . r below this (within ~1 degree of the horizon, depth > 50 x the camera height) get no ground
hypothesis: the depth there is beyond any view's range and the plane's warp degenerates."""


def ground_normal(world_T_cam: torch.Tensor, min_spread: float = 0.01) -> torch.Tensor:
    """The world's down direction [3] (float64, unit) from N upright cameras' poses ``world_T_cam`` [N, 4, 4].

    Down is orthogonal to every camera's x axis (upright cameras: no roll), taken as the eigenvector of the
    smallest eigenvalue of sum x x^T, signed to agree with the cameras' mean y axis; when the x axes barely
    span a plane (second eigenvalue < ``min_spread`` x N: a camera that never turns), the mean y axis itself.
    """
    R = world_T_cam[..., :3, :3].double()  # [N, 3, 3]
    x_axes, y_axes = R[..., 0], R[..., 1]  # [N, 3] in world
    mean_down = y_axes.mean(0)
    values, vectors = torch.linalg.eigh(x_axes.T @ x_axes)  # ascending
    if float(values[1]) < min_spread * R.shape[0]:
        return mean_down / mean_down.norm().clamp_min(1e-12)
    down = vectors[:, 0]
    return down if float(down @ mean_down) >= 0 else -down


def ground_sweep(sweep: PlaneSweep, ref_image: torch.Tensor, src_images: torch.Tensor, K: torch.Tensor,
                 src_K: torch.Tensor, ref_pose: torch.Tensor, src_pose: torch.Tensor, down: torch.Tensor,
                 depth_range: tuple[torch.Tensor, torch.Tensor], num_refinements: int = 1
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth and aggregated NCC [B, h, w] (the sweep's working grid; depth 0 and score -1 where the ray misses the
    ground planes) of ``sweep``'s matching with planes orthogonal to ``down``.

    ``ref_image`` [B, 3, H, W] and ``src_images`` [B, M, 3, H, W] float in [0, 1]; ``K`` [B, 3, 3] and ``src_K``
    [B, M, 3, 3] at (H, W); poses ``world_T_cam`` [B, 4, 4], [B, M, 4, 4]; ``down`` [3] world direction;
    ``depth_range`` (min, max) [B] of the view's fronto sweep (its first pass).
    """
    f64 = torch.float64
    cfg = sweep.config
    batch = src_images.shape[0]
    ref_pose, src_pose = ref_pose.to(f64), src_pose.to(f64)
    grids = pass_grids(ref_image.float(), src_images.float(), K.to(f64), src_K.to(f64), ref_pose, src_pose, cfg,
                       num_refinements)
    normals = torch.einsum("bij,i->bj", ref_pose[:, :3, :3], down.to(f64))  # [B, 3] down in each camera frame
    lo, hi = (torch.as_tensor(v, dtype=f64).reshape(-1).expand(batch) for v in depth_range)
    min_c = max_c = None

    height_map = None
    for pass_index, grid in enumerate(grids):
        if pass_index > 0:
            if cfg.mean_weight > 0:  # as PlaneSweep.predict: exposure changes out before the mean term
                grid = with_gains(grid, brightness_gains(grids[pass_index - 1], _depth_of(height_map, dot, hits),
                                                         reliable & hits))
            # the heights of the last pass's better half of the ground pixels (the quantile rule of the cascade)
            good = hits & (score > 0)
            fill = torch.where(good.flatten(1).any(1), height_map.flatten(1).where(good.flatten(1), torch.nan)
                               .nanmedian(1).values, min_c.flatten()).view(-1, 1, 1)
            min_c, max_c = refine_depth_range(torch.where(good, height_map, fill).unsqueeze(1).double(), min_c, max_c)
        ref_grey, src_grey, K_w, src_KR_t = grid
        h, w = ref_grey.shape[-2:]  # the pass's grid
        rays = camera_rays(K_w, h, w)  # [B, h, w, 3], z = 1
        dot = torch.einsum("bhwc,bc->bhw", rays, normals)  # [B, h, w] n . r
        hits = dot > MIN_RAY_DOT
        if min_c is None:
            top = dot.flatten(1).amax(1).clamp_min(MIN_RAY_DOT)  # [B]: the steepest ray (the lowest row)
            min_c, max_c = (lo * top).view(-1, 1, 1, 1), (hi * top).view(-1, 1, 1, 1)
        planes = depth_planes(min_c, max_c, cfg.num_planes)  # [B, D] heights
        scores = _scores_below_horizon(sweep, grid, planes, normals, hits)  # [B, D, h, w] (ranking, plain)
        height_map, score = PlaneSweep._winner_take_all(scores, planes)  # the sub-plane refined height
        if cfg.mean_weight > 0 and pass_index + 1 < len(grids):
            reliable = unambiguous_matches(scores[0], score)
        del scores
        height_map = height_map.double()
        score = torch.where(hits, score, torch.full_like(score, -1.0))
    return _depth_of(height_map, dot, hits).float(), score


def _scores_below_horizon(sweep: PlaneSweep, grid: tuple, planes: torch.Tensor, normals: torch.Tensor,
                          hits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``sweep._scores`` of the ground planes [B, D] on ``grid`` (see working_inputs), swept only from the first
    row with a ray that ``hits`` [B, h, w] them, less half a window (so that every window there is whole): an
    upright camera's horizon is a row, and above it no pixel has a ground hypothesis (outdoors about half the
    image). The rows above get -1."""
    rows_hit = hits.any(2).any(0).nonzero()
    first_row = max(0, int(rows_hit[0]) - sweep.config.patch_size // 2) if len(rows_hit) else 0
    return sweep._scores(*grid, planes, normals=normals, first_row=first_row)


def _depth_of(height: torch.Tensor, dot: torch.Tensor, hits: torch.Tensor) -> torch.Tensor:
    """[B, h, w] z-depth of the ground planes at ``height`` (0 where the ray misses them): c / (n . r)."""
    return torch.where(hits, height / dot.clamp_min(MIN_RAY_DOT), torch.zeros_like(height))
