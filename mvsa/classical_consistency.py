"""Cross-view consistency of plane seeds for :mod:`mvsa.classical` (COLMAP / ACMM geometric consistency).

A confident sweep depth beside an occluder often carries the occluder's depth: the sweep's window sees
the occluder's textured edge and matches it, so the seed lies in free space just outside the occluder's
silhouette. Seen from another view that wrong point usually lands where that view's *own* sweep found a
different depth (the face behind, or its own edge), while a correct seed lands on the same surface the
other view measured. ``seed_agreement`` counts, per reference pixel, the source views whose own sweep
depth at the reprojected point agrees with the point's depth in that view; ``mvsa.classical`` keeps a
seed only where enough sources agree.

Conventions as ``mvsa/``: OpenCV cameras, ``world_T_cam``, K at each map's own resolution with pixel
centres at +0.5, z-depth, 0 = no depth.
"""

from __future__ import annotations

import torch

from mvsa.classical_select import depth_warp
from mvsa.geometry import sample_image

__all__ = ["seed_agreement", "visibility_votes"]


def seed_agreement(
    depth: torch.Tensor,  # [h, w] reference depth (0 = none)
    K: torch.Tensor,  # [3, 3] at (h, w)
    world_T_cam: torch.Tensor,  # [4, 4]
    src_depths: torch.Tensor,  # [M, hs, ws] each source's own depth (0 = none)
    src_K: torch.Tensor,  # [M, 3, 3] at (hs, ws)
    src_world_T_cam: torch.Tensor,  # [M, 4, 4]
    rel_tol: float = 0.015,
    mask: torch.Tensor | None = None,  # [h, w] bool: only these pixels are checked (the rest get 0)
) -> torch.Tensor:
    """Per reference pixel the number of sources that agree with its depth, ``[h, w]`` int32.

    The pixel is lifted with its depth, moved into each source camera (depth ``z_s``) and projected
    (:func:`mvsa.classical_select.depth_warp`); the source agrees when the point is in front of it, inside
    its image, and the source's depth at the nearest pixel is within ``rel_tol`` of ``z_s`` (relative,
    so any scale). Computed in float64.
    """
    if mask is not None:
        depth = torch.where(mask, depth, torch.zeros_like(depth))
    agree, _ = _votes(depth[None], K, world_T_cam, src_depths, src_K, src_world_T_cam, rel_tol, torch.float64)
    return agree[0]


def visibility_votes(
    depths: torch.Tensor,  # [K, h, w] candidate depth maps of the reference (0 = none)
    K: torch.Tensor,  # [3, 3] at (h, w)
    world_T_cam: torch.Tensor,  # [4, 4]
    src_depths: torch.Tensor,  # [M, hs, ws] the sources' own completed depths (0 = none)
    src_K: torch.Tensor,  # [M, 3, 3] at (hs, ws)
    src_world_T_cam: torch.Tensor,  # [M, 4, 4]
    rel_tol: float = 0.03,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per candidate and pixel, how many sources confirm its depth and how many see *through* it: ``(agree,
    against)``, each ``[K, h, w]`` int32 (ACMM's geometric consistency, with COLMAP's free-space reasoning).

    The point is moved into each source (depth ``z_s``) as in :func:`seed_agreement`. The source's own depth
    ``d`` there agrees when within ``rel_tol`` of ``z_s``. It is against when ``d > z_s (1 + rel_tol)``: the
    source saw a surface behind the point, so the point would have hidden it. A nearer ``d`` is an occluder in
    that view and says nothing about the point. Computed in float32 (a 3 % tolerance; K candidates x M sources
    reprojections per view).
    """
    return _votes(depths, K, world_T_cam, src_depths, src_K, src_world_T_cam, rel_tol, torch.float32)


def _votes(depths, K, world_T_cam, src_depths, src_K, src_world_T_cam, rel_tol: float, dtype: torch.dtype
           ) -> tuple[torch.Tensor, torch.Tensor]:
    """(agree, against) [K, h, w] int32 of ``depths`` [K, h, w] against each source's depth, in ``dtype``."""
    device = depths.device
    num = depths.shape[0]
    agree = torch.zeros(depths.shape, dtype=torch.int32, device=device)
    against = torch.zeros_like(agree)
    valid = torch.isfinite(depths) & (depths > 0)
    if not bool(valid.any()) or src_depths.shape[0] == 0:
        return agree, against
    ref_depth = torch.where(valid, depths.to(dtype), 0.0)  # [K, h, w]
    h, w = depths.shape[-2:]
    # a point at depth d on a pixel's ray lands at d * A + b in each source (homogeneous pixels), the same A, b
    # for every candidate
    A, b, _ = depth_warp(K.to(device), src_K.to(device), world_T_cam.to(device), src_world_T_cam.to(device), h, w,
                         1.0, dtype)  # [M, h, w, 3], [M, 3]
    for src_depth, A_s, b_s in zip(src_depths.to(device=device, dtype=dtype), A, b):
        homog = ref_depth[..., None] * A_s + b_s  # [K, h, w, 3]
        z = homog[..., 2]
        uv = homog[..., :2] / torch.where(z.abs() > 1e-12, z, torch.ones_like(z))[..., None]
        clean = torch.where(torch.isfinite(src_depth) & (src_depth > 0), src_depth, 0.0)
        measured, inside = sample_image(clean[None].expand(num, -1, -1).contiguous(), uv, mode="nearest")  # [K, h, w]
        usable = valid & (z > 0) & inside & (measured > 0)
        agree += (usable & ((measured - z).abs() < rel_tol * z)).to(torch.int32)
        against += (usable & (measured > (1.0 + rel_tol) * z)).to(torch.int32)
    return agree, against
