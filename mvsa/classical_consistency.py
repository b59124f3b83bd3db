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

from mvsa.geometry import reproject_depth, sample_image

__all__ = ["seed_agreement"]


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
    (:func:`mvsa.geometry.reproject_depth`); the source agrees when the point is in front of it, inside
    its image, and the source's depth at the nearest pixel is within ``rel_tol`` of ``z_s`` (relative,
    so any scale). Computed in float64.
    """
    f64 = torch.float64
    device = depth.device
    valid = torch.isfinite(depth) & (depth > 0)
    if mask is not None:
        valid &= mask
    counts = torch.zeros(depth.shape, dtype=torch.int32, device=device)
    if not bool(valid.any()) or src_depths.shape[0] == 0:
        return counts
    ref_depth = torch.where(valid, depth.to(f64), 0.0)[None]  # [1, h, w]
    ref_pose = world_T_cam.to(device=device, dtype=f64)
    for src_depth, K_s, pose_s in zip(src_depths.to(device=device, dtype=f64), src_K.to(device=device, dtype=f64),
                                      src_world_T_cam.to(device=device, dtype=f64)):
        uv, z = reproject_depth(ref_depth, K.to(device=device, dtype=f64), ref_pose, K_s, pose_s)  # [1, h, w, 2], [1, h, w]
        clean = torch.where(torch.isfinite(src_depth) & (src_depth > 0), src_depth, 0.0)
        measured, inside = sample_image(clean[None], uv, mode="nearest")  # [1, h, w]
        agree = valid & (z[0] > 0) & inside[0] & (measured[0] > 0) & ((measured[0] - z[0]).abs() < rel_tol * z[0])
        counts += agree.to(torch.int32)
    return counts
