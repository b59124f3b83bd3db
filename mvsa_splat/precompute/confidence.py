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

from mvsa.geometry import geometric_consistency, reproject_depth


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

    Computed in float64 so that large (COLMAP-scale) coordinates cost no precision.
    """
    f64 = torch.float64
    depth = ref_depth.to(f64)[None]  # [1, H, W]
    ref_K = ref_K.to(f64)[None]
    ref_pose = ref_world_T_cam.to(f64)[None]
    valid = torch.isfinite(depth) & (depth > 0)
    agreeing = torch.zeros(depth.shape, dtype=torch.int32)
    considered = torch.zeros(depth.shape, dtype=torch.int32)
    for src_depth, src_K, src_pose in zip(src_depths, src_Ks, src_world_T_cams):
        src_K = src_K.to(f64)[None]
        src_pose = src_pose.to(f64)[None]
        uv, z = reproject_depth(depth, ref_K, ref_pose, src_K, src_pose)  # [1, H, W, 2], [1, H, W]
        src_h, src_w = src_depth.shape
        inside = (valid & (z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] < src_w)
                  & (uv[..., 1] >= 0) & (uv[..., 1] < src_h))
        consistent, _, _ = geometric_consistency(
            depth, ref_K, ref_pose, src_depth.to(f64)[None], src_K, src_pose,
            relative_depth_threshold=thresholds.rel_depth, pixel_threshold=thresholds.reproj_px,
        )
        considered += inside.to(torch.int32)
        agreeing += (consistent & inside).to(torch.int32)
    return agreeing[0], considered[0]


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
