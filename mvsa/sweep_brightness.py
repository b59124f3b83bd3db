"""Exposure changes between views, measured for the plane sweep's window-mean term (``PlaneSweepConfig.mean_weight``).

NCC ignores a window's brightness; the mean term compares it, which holds only where the views share one exposure.
A pass's unambiguous matches give each source's gain (source / reference intensity), and the next pass divides the
source by it. Grids are :func:`mvsa.planesweep.working_inputs` tuples; K at the grid, +0.5 pixel centres.
"""

from __future__ import annotations

import math

import torch

from mvsa.camera import camera_rays
from mvsa.geometry import sample_image


def unambiguous_matches(
    scores: torch.Tensor,  # [B, D, h, w] a pass's ranking scores
    score: torch.Tensor,  # [B, h, w] the winner's score
    min_score: float = 0.5,
    min_margin: float = 0.1,
    planes_apart: int | None = None,
) -> torch.Tensor:
    """[B, h, w] bool: the winner scores at least ``min_score`` and beats every plane ``planes_apart`` (default: an
    eighth of the planes, at least 3) or more planes away from it by ``min_margin`` (a row of equal edges also
    matches one edge further on: two peaks)."""
    planes_apart = planes_apart or max(3, scores.shape[1] // 8)
    best = scores.argmax(1, keepdim=True)  # [B, 1, h, w]
    index = torch.arange(scores.shape[1]).view(1, -1, 1, 1)
    others = scores.masked_fill((index - best).abs() < planes_apart, -math.inf).amax(1)
    return (score >= min_score) & (scores.gather(1, best).squeeze(1) - others >= min_margin)


def brightness_gains(
    grid: tuple,  # a pass's working inputs (see working_inputs)
    depth: torch.Tensor,  # [B, h, w] that pass's depth (0: none)
    reliable: torch.Tensor,  # [B, h, w] bool: the pixels to measure on (see unambiguous_matches)
    min_pixels: int = 64,
) -> torch.Tensor:
    """Each source's brightness relative to the reference, [B, M]: the median of source / reference intensity over
    the ``reliable`` pixels at ``depth`` where both are above 0.02 (1 where fewer than ``min_pixels`` remain). An
    exposure change between views scales intensities; the window-mean term of ``PlaneSweepConfig.mean_weight``
    compares the sources divided by these gains."""
    ref_grey, src_grey, K_w, (KR, Kt) = grid
    batch, num_src, _, h, w = src_grey.shape
    points = camera_rays(K_w, h, w) * depth.double().unsqueeze(-1)  # [B, h, w, 3] reference camera frame
    p = torch.einsum("bmij,bhwj->bmhwi", KR, points) + Kt[:, :, None, None, :]  # [B, M, h, w, 3]
    z = p[..., 2]
    front = z > 1e-6
    uv = p[..., :2] / torch.where(front, z, torch.ones_like(z)).unsqueeze(-1)  # [B, M, h, w, 2] +0.5 pixels
    sampled, inside = sample_image(src_grey.flatten(0, 1), uv.flatten(0, 1), padding="border")  # [B * M, 1, h, w]
    sampled, inside = sampled.view(batch, num_src, h, w), front & inside.view(batch, num_src, h, w)
    ref = ref_grey[:, 0].unsqueeze(1)  # [B, 1, h, w]
    usable = inside & (depth > 0).unsqueeze(1) & reliable.unsqueeze(1) & (ref > 0.02) & (sampled > 0.02)
    ratio = torch.where(usable, sampled / ref.clamp_min(0.02), torch.full_like(sampled, torch.nan))
    gains = ratio.flatten(2).nanmedian(2).values  # [B, M]
    enough = usable.flatten(2).sum(2) >= min_pixels
    return torch.where(enough & torch.isfinite(gains), gains, torch.ones_like(gains))


def with_gains(grid: tuple, gains: torch.Tensor) -> tuple:
    """``grid`` (see working_inputs) with each source divided by its gain [B, M] (see brightness_gains)."""
    ref_grey, src_grey, K_w, src_KR_t = grid
    return ref_grey, src_grey / gains.to(src_grey.dtype)[:, :, None, None, None], K_w, src_KR_t
