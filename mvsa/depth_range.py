"""Test-time depth range of MVSAnywhere: the pose heuristic, the cascade rule and the planes.

All functions are batched over reference frames and follow the official test-time path exactly
(see ``../shared/parity/README.md``); tensors keep the official ``[B, 1, 1, 1]`` range shape so that
they broadcast against ``[B, 1, H, W]`` depth maps.
"""

from __future__ import annotations

import torch


def heuristic_depth_range(
    cur_world_T_cam: torch.Tensor,  # [B, 4, 4]
    src_cam_T_world: torch.Tensor,  # [B, M, 4, 4]
    full_res_fx: torch.Tensor,  # [B] fx of the first source view at image resolution
    image_width: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth range from the baselines alone: a disparity of one pixel ... 1 % of the width.

    With ``d_i`` the distance between the reference and source camera centres,
    ``min = min_i(d_i) * fx / W`` and ``max = max_i(d_i) * fx / (0.01 * W)``. Both scale with
    the poses, so the range is in the units of the capture. Returns ``[B, 1, 1, 1]`` each.
    """
    src_cam_T_cur_cam = src_cam_T_world @ cur_world_T_cam.unsqueeze(1)  # [B, M, 4, 4]
    baselines = torch.linalg.norm(src_cam_T_cur_cam[:, :, :3, 3], dim=-1)  # [B, M]
    fx = full_res_fx.reshape(-1)
    min_depth = baselines.min(dim=1).values * fx / image_width
    max_depth = baselines.max(dim=1).values * fx / (0.01 * image_width)
    return min_depth.view(-1, 1, 1, 1), max_depth.view(-1, 1, 1, 1)


def refine_depth_range(
    depth: torch.Tensor,  # [B, 1, H, W] depth of the previous pass
    min_depth: torch.Tensor,  # [B, 1, 1, 1]
    max_depth: torch.Tensor,  # [B, 1, 1, 1]
) -> tuple[torch.Tensor, torch.Tensor]:
    """The cascade rule: shrink the range to the 5 %/95 % quantiles of the previous depth.

    ``new_min = max(min, 0.75 q05)`` and ``new_max = min(max, 1.25 q95)``; when more than 5 % of
    the pixels sit near an end of the old range (above 0.95 max / below 1.05 min) the estimate
    was clipped there, so that end is widened instead (2 max / 0.5 min).
    """
    flat = depth.flatten(1)  # [B, N]
    q = torch.tensor([0.05, 0.95], dtype=flat.dtype, device=flat.device)
    quantiles = torch.quantile(flat, q, dim=1)  # [2, B]
    new_min = torch.maximum(min_depth, 0.75 * quantiles[0].view(-1, 1, 1, 1))
    new_max = torch.minimum(max_depth, 1.25 * quantiles[1].view(-1, 1, 1, 1))

    near_far = (flat > 0.95 * max_depth.flatten(1)).float().mean(dim=1).view(-1, 1, 1, 1)
    near_near = (flat < 1.05 * min_depth.flatten(1)).float().mean(dim=1).view(-1, 1, 1, 1)
    new_max = torch.where(near_far > 0.05, 2.0 * max_depth, new_max)
    new_min = torch.where(near_near > 0.05, 0.5 * min_depth, new_min)
    return new_min, new_max


def depth_planes(
    min_depth: torch.Tensor,  # [B, 1, 1, 1] or [B]
    max_depth: torch.Tensor,  # [B, 1, 1, 1] or [B]
    num_planes: int = 64,
) -> torch.Tensor:
    """Log-spaced plane depths ``exp(log min + log(max/min) * linspace(0, 1, D))``: [B, D]."""
    lo = min_depth.reshape(-1, 1)
    hi = max_depth.reshape(-1, 1)
    ramp = torch.linspace(0, 1, num_planes, dtype=lo.dtype, device=lo.device).view(1, -1)
    return torch.exp(torch.log(lo) + torch.log(hi / lo) * ramp)


def depth_from_logits(
    logits: torch.Tensor,  # [B, 1, H, W]
    min_depth: torch.Tensor,  # [B, 1, 1, 1]
    max_depth: torch.Tensor,  # [B, 1, 1, 1]
) -> torch.Tensor:
    """``exp(log min + log(max/min) * sigmoid(x))``: the network's depth parametrisation."""
    return torch.exp(torch.log(min_depth) + torch.log(max_depth / min_depth) * torch.sigmoid(logits))
