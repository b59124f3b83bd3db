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

from mvsa.camera import camera_rays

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

    The pixel is lifted with its depth, moved into each source camera (depth ``z_s``) and projected; the
    source agrees when the point is in front of it, inside its image, and the source's depth at the
    nearest pixel is within ``rel_tol`` of ``z_s`` (relative, so any scale). Computed in float64.
    """
    f64 = torch.float64
    h, w = depth.shape
    device = depth.device
    valid = torch.isfinite(depth) & (depth > 0)
    if mask is not None:
        valid &= mask
    index = valid.flatten().nonzero().squeeze(1)  # [N]
    counts = torch.zeros(h * w, dtype=torch.int32, device=device)
    if index.numel() == 0 or src_depths.shape[0] == 0:
        return counts.view(h, w)
    rays = camera_rays(K.to(device=device, dtype=f64), h, w).reshape(-1, 3)[index]  # [N, 3], z = 1
    points = rays * depth.flatten()[index].to(f64)[:, None]  # reference camera frame
    ref_pose = world_T_cam.to(device=device, dtype=f64)
    agree = torch.zeros(index.shape, dtype=torch.int32, device=device)
    for src_depth, K_s, pose_s in zip(src_depths, src_K.to(device=device, dtype=f64),
                                      src_world_T_cam.to(device=device, dtype=f64)):
        src_T_ref = torch.linalg.inv(pose_s) @ ref_pose  # [4, 4]
        q = points @ src_T_ref[:3, :3].T + src_T_ref[:3, 3]  # [N, 3] in the source camera
        z = q[:, 2]
        front = z > 1e-9
        uvw = q @ K_s.T
        safe = torch.where(front, z, torch.ones_like(z))
        u, v = uvw[:, 0] / safe, uvw[:, 1] / safe  # continuous pixel coordinates (centres at +0.5)
        hs, ws = src_depth.shape
        inside = front & (u >= 0) & (u < ws) & (v >= 0) & (v < hs)
        col = u.floor().clamp(0, ws - 1).long()
        row = v.floor().clamp(0, hs - 1).long()
        measured = src_depth.to(f64)[row, col]
        ok = inside & torch.isfinite(measured) & (measured > 0)
        agree += ok & ((measured - z).abs() < rel_tol * z)
    counts[index] = agree
    return counts.view(h, w)
