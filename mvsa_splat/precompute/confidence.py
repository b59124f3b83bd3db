"""Confidence of a depth map from multi-view geometric consistency.

A reference pixel is re-projected with its depth into each source view, the source's own predicted
depth is read there, and that source point is re-projected back into the reference (the forward /
backward check of MVSNet / COLMAP fusion). The source *agrees* when the round trip lands within
``reproj_px`` pixels of where it started and the depth it brings back is within ``rel_depth`` of the
reference depth. A source is *considered* for a pixel when the point lies in front of it and inside
its image. ``confidence = agreeing / considered`` (0 where nothing could be checked or the depth is
invalid), so it is 1 where every view that sees the point confirms it.

Conventions as in ``mvsa/``: OpenCV cameras, ``world_T_cam`` camera-to-world, K at the map
resolution with pixel centres at +0.5, depth = z, 0 = invalid.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch



@dataclass(frozen=True)
class ConsistencyThresholds:
    rel_depth: float = 0.03
    """A source agrees when the round-trip depth is within this fraction of the reference depth."""
    reproj_px: float = 1.5
    """... and the round trip lands within this many pixels (of the maps being checked)."""


def consistency_counts(
    ref_depth: torch.Tensor,  # [H, W]
    ref_K: torch.Tensor,  # [3, 3]
    ref_world_T_cam: torch.Tensor,  # [4, 4]
    src_depths: list[torch.Tensor],  # M x [Hs, Ws]
    src_Ks: list[torch.Tensor],  # M x [3, 3]
    src_world_T_cams: list[torch.Tensor],  # M x [4, 4]
    thresholds: ConsistencyThresholds = ConsistencyThresholds(),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per reference pixel: number of agreeing sources and number of considered sources, ``[H, W]`` each.

    The check of ``mvsa.geometry.geometric_consistency`` (nearest source pixel, lifted from its centre
    and brought back) on the valid reference pixels only, with each camera-to-camera map folded into
    one 3x3 matrix and a translation (a pixel ray is K^-1 [u, v, 1]): a few passes over the valid
    pixels per source instead of [H, W, 3] temporaries per step. Computed in float64 so that large
    (COLMAP-scale) coordinates cost no precision.
    """
    f64 = torch.float64
    height, width = ref_depth.shape
    depth = ref_depth.to(f64).reshape(-1)
    valid = torch.isfinite(depth) & (depth > 0)
    pixels = valid.nonzero().squeeze(1)  # [N] flat indices of the checked pixels
    d = depth[pixels]
    u = (pixels % width).to(f64) + 0.5  # +0.5 pixel centres
    v = (pixels // width).to(f64) + 0.5
    ref_K = ref_K.to(f64)
    ref_pose = ref_world_T_cam.to(f64)
    ref_K_inv = torch.linalg.inv(ref_K)
    agreeing = torch.zeros(d.shape, dtype=torch.int32)
    considered = torch.zeros(d.shape, dtype=torch.int32)
    for src_depth, src_K, src_pose in zip(src_depths, src_Ks, src_world_T_cams):
        src_K = src_K.to(f64)
        src_T_ref = torch.linalg.inv(src_pose.to(f64)) @ ref_pose  # [4, 4]
        src_h, src_w = src_depth.shape
        # source pixel of each reference point: K_s (R K_r^-1 [u, v, 1] d + t)
        us, vs, zs = _map_pixels(src_K @ src_T_ref[:3, :3] @ ref_K_inv, src_K @ src_T_ref[:3, 3], u, v, d)
        inside = (zs > 0) & (us >= 0) & (us < src_w) & (vs >= 0) & (vs < src_h)
        col = us.floor_().clamp_(0, src_w - 1)  # the nearest source pixel (clamped where not inside)
        row = vs.floor_().clamp_(0, src_h - 1)
        sampled = torch.take(src_depth.to(f64), (row * src_w + col).long())
        usable = inside & torch.isfinite(sampled) & (sampled > 0)
        sampled = torch.where(usable, sampled, torch.ones_like(sampled))
        # lift the source depth at that pixel's centre and bring it back into the reference
        ref_T_src = torch.linalg.inv(src_T_ref)
        ub, vb, zb = _map_pixels(ref_K @ ref_T_src[:3, :3] @ torch.linalg.inv(src_K), ref_K @ ref_T_src[:3, 3],
                                 col.add_(0.5), row.add_(0.5), sampled)
        reproj = torch.hypot(ub.sub_(u), vb.sub_(v))
        rel = zb.sub_(d).abs_().div_(d)
        considered += inside
        agreeing += usable & (rel < thresholds.rel_depth) & (reproj < thresholds.reproj_px)
    full = torch.zeros(2, height * width, dtype=torch.int32)
    full[0, pixels], full[1, pixels] = agreeing, considered
    return full[0].view(height, width), full[1].view(height, width)


def _map_pixels(M: torch.Tensor, m: torch.Tensor, u: torch.Tensor, v: torch.Tensor, depth: torch.Tensor,
                eps: float = 1e-8) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(u', v', z') of q = depth M [u, v, 1] + m (K of the target's last row (0, 0, 1), so z' = q_z);
    |z'| <= eps keeps q_xy undivided, as mvsa.geometry.project. u, v, depth: [N]."""
    M, m = M.tolist(), m.tolist()
    q = [(u * M[c][0]).add_(v, alpha=M[c][1]).add_(M[c][2]).mul_(depth).add_(m[c]) for c in range(3)]
    z = q[2]
    safe = torch.where(z.abs() > eps, z, torch.ones_like(z))
    return q[0].div_(safe), q[1].div_(safe), z


def consistency_confidence(
    ref_depth: torch.Tensor,  # [H, W]
    ref_K: torch.Tensor,  # [3, 3]
    ref_world_T_cam: torch.Tensor,  # [4, 4]
    src_depths: list[torch.Tensor],
    src_Ks: list[torch.Tensor],
    src_world_T_cams: list[torch.Tensor],
    thresholds: ConsistencyThresholds = ConsistencyThresholds(),
) -> torch.Tensor:
    """``agreeing / considered`` in [0, 1], float32 ``[H, W]``; 0 where no source could check the pixel."""
    agreeing, considered = consistency_counts(
        ref_depth, ref_K, ref_world_T_cam, src_depths, src_Ks, src_world_T_cams, thresholds
    )
    confidence = agreeing.to(torch.float32) / considered.clamp_min(1).to(torch.float32)
    return torch.where(considered > 0, confidence, torch.zeros_like(confidence))
