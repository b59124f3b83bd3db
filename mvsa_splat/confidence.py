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


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Homogeneous pixel centres ``[3, H*W]`` (x + 0.5, y + 0.5, 1), row-major."""
    ys, xs = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype) + 0.5,
        torch.arange(width, device=device, dtype=dtype) + 0.5,
        indexing="ij",
    )
    return torch.stack([xs.reshape(-1), ys.reshape(-1), torch.ones_like(xs).reshape(-1)])


def _project(points: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera points ``[3, N]`` -> pixels ``[2, N]`` and depth ``[N]``."""
    z = points[2]
    uv = (K[:2, :2] @ points[:2]) / z.clamp_min(1e-12) + K[:2, 2:3]
    return uv, z


def _sample_nearest(image: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Values of ``image [H, W]`` at continuous pixel positions ``uv [2, N]`` (inside the image)."""
    height, width = image.shape
    col = uv[0].floor().long().clamp(0, width - 1)
    row = uv[1].floor().long().clamp(0, height - 1)
    return image[row, col]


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

    Computed in float64 so that large (COLMAP-scale) coordinates do not cost precision.
    """
    height, width = ref_depth.shape
    dtype = torch.float64
    depth = ref_depth.to(dtype).reshape(-1)  # [N]
    valid = torch.isfinite(depth) & (depth > 0)
    pixels = pixel_grid(height, width, device=ref_depth.device, dtype=dtype)  # [3, N]
    ref_K = ref_K.to(dtype)
    rays = torch.linalg.inv(ref_K) @ pixels  # [3, N]
    ref_points = rays * depth  # [3, N] reference camera frame
    ref_T_world = torch.linalg.inv(ref_world_T_cam.to(dtype))

    agreeing = torch.zeros_like(depth, dtype=torch.int32)
    considered = torch.zeros_like(depth, dtype=torch.int32)
    for src_depth, src_K, src_world_T_cam in zip(src_depths, src_Ks, src_world_T_cams):
        src_K = src_K.to(dtype)
        src_T_ref = torch.linalg.inv(src_world_T_cam.to(dtype)) @ ref_world_T_cam.to(dtype)  # [4, 4]
        points_src = src_T_ref[:3, :3] @ ref_points + src_T_ref[:3, 3:4]  # [3, N]
        uv_src, z_src = _project(points_src, src_K)
        src_h, src_w = src_depth.shape
        inside = (
            valid
            & (z_src > 0)
            & (uv_src[0] >= 0)
            & (uv_src[0] < src_w)
            & (uv_src[1] >= 0)
            & (uv_src[1] < src_h)
        )
        sampled = _sample_nearest(src_depth.to(dtype), uv_src)  # [N]
        sampled_ok = inside & torch.isfinite(sampled) & (sampled > 0)

        # back into the reference through the source's own depth
        src_rays = torch.linalg.inv(src_K) @ torch.cat([uv_src, torch.ones_like(uv_src[:1])])  # [3, N]
        back_world = src_world_T_cam.to(dtype)[:3, :3] @ (src_rays * sampled) + src_world_T_cam.to(dtype)[:3, 3:4]
        back_ref = ref_T_world[:3, :3] @ back_world + ref_T_world[:3, 3:4]  # [3, N]
        uv_back, z_back = _project(back_ref, ref_K)
        reproj_err = torch.linalg.norm(uv_back - pixels[:2], dim=0)
        rel_err = (z_back - depth).abs() / depth.clamp_min(1e-30)
        agrees = sampled_ok & (z_back > 0) & (reproj_err <= thresholds.reproj_px) & (rel_err <= thresholds.rel_depth)

        considered += inside.to(torch.int32)
        agreeing += agrees.to(torch.int32)
    return agreeing.view(height, width), considered.view(height, width)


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
