"""The MVSAnywhere / SimpleRecon training losses as plain functions.

The official ``DepthModel.compute_losses`` trains with

    loss = multiscale_log_l1 + 0.1 * sky_bce + inverse_depth_gradient_loss + normal_loss

- :func:`multiscale_log_l1`: L1 between log depths; every decoder scale is upsampled (nearest) to
  the ground-truth resolution and weighted ``1 / 2^i``.
- :func:`inverse_depth_gradient_loss`: L1 between the spatial gradients (normalised Sobel) of
  ``1 / (D + 1e-6)`` of prediction and ground truth, summed over a 4-level pyramid.
- :func:`normal_loss`: ``0.5 (1 - cos)`` between normals computed from the predicted and the
  ground-truth depth (:func:`normal_loss_from_depth` uses :func:`mvsa.geometry.normals_from_depth`;
  the official code smooths the depth first and orients normals away from the camera - the loss
  does not depend on the orientation as long as both sides use the same one).
- :func:`sky_loss`: BCE with logits over the scales where the sky label is known.

Depths are ``[B, 1, H, W]`` or ``[B, H, W]``; ground-truth pixels that are 0, negative or
non-finite are ignored, and so are pixels where the optional ``mask`` is false. A loss with no
valid pixel is 0 (and keeps the graph), so a batch without labels does not produce NaN.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F

from mvsa.geometry import normals_from_depth

__all__ = [
    "multiscale_log_l1",
    "spatial_gradient",
    "inverse_depth_gradient_loss",
    "normal_loss",
    "normal_loss_from_depth",
    "sky_loss",
    "mvsa_loss",
]


def _as_b1hw(x: torch.Tensor) -> torch.Tensor:
    if x.dim() == 2:
        return x[None, None]
    if x.dim() == 3:
        return x.unsqueeze(1)
    if x.dim() == 4 and x.shape[1] == 1:
        return x
    raise ValueError(f"expected a depth map [B, 1, H, W], [B, H, W] or [H, W], got {list(x.shape)}")


def _valid(gt: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    valid = torch.isfinite(gt) & (gt > 0)
    if mask is not None:
        valid = valid & _as_b1hw(mask).to(torch.bool)
    return valid


def _masked_mean(values: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    count = valid.sum()
    total = torch.where(valid, values, torch.zeros_like(values)).sum()
    return total / count.clamp_min(1)


def multiscale_log_l1(
    pred_depths: Sequence[torch.Tensor] | torch.Tensor,
    gt_depth: torch.Tensor,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """``sum_i mean |log gt - log up(pred_i)| / 2^i`` over valid ground-truth pixels.

    ``pred_depths``: one depth map or a list, finest first (``s0``, ``s1``, ...); each is upsampled
    to the ground truth's size with nearest-neighbour interpolation, as the official loss does.
    """
    if isinstance(pred_depths, torch.Tensor):
        pred_depths = [pred_depths]
    gt = _as_b1hw(gt_depth)
    valid = _valid(gt, mask)
    log_gt = torch.log(torch.where(valid, gt, torch.ones_like(gt)))
    total = gt.new_zeros(())
    for scale, pred in enumerate(pred_depths):
        pred = _as_b1hw(pred)
        if pred.shape[-2:] != gt.shape[-2:]:
            pred = F.interpolate(pred, size=gt.shape[-2:], mode="nearest")
        ok = valid & torch.isfinite(pred) & (pred > 0)
        log_pred = torch.log(torch.where(ok, pred, torch.ones_like(pred)))
        total = total + _masked_mean((log_gt - log_pred).abs(), ok) / 2**scale
    return total


def spatial_gradient(x: torch.Tensor) -> torch.Tensor:
    """Normalised Sobel gradients (kernel / 8, replicate border) of [B, 1, H, W]: [B, 2, H, W] (d/du, d/dv)."""
    sobel_u = torch.tensor(
        [[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]], dtype=x.dtype, device=x.device
    ) / 8.0
    kernel = torch.stack((sobel_u, sobel_u.t())).unsqueeze(1)  # [2, 1, 3, 3]
    return F.conv2d(F.pad(x, (1, 1, 1, 1), mode="replicate"), kernel)


def inverse_depth_gradient_loss(
    pred_depth: torch.Tensor,
    gt_depth: torch.Tensor,
    mask: torch.Tensor | None = None,
    num_scales: int = 4,
) -> torch.Tensor:
    """``sum_scales mean |grad(1 / pred) - grad(1 / gt)|`` (inverse depth plus 1e-6, as official).

    The pyramid halves the resolution by taking every second pixel (so invalid ground truth is
    never blended into valid depth); a gradient counts where its whole 3x3 ground-truth window is
    valid.
    """
    pred = _as_b1hw(pred_depth)
    gt = _as_b1hw(gt_depth)
    valid = _valid(gt, mask)
    total = gt.new_zeros(())
    for _ in range(num_scales):
        inv_gt = torch.where(valid, 1.0 / (gt + 1e-6), torch.full_like(gt, float("nan")))
        grad_gt = spatial_gradient(inv_gt)
        grad_pred = spatial_gradient(1.0 / (pred + 1e-6))
        ok = torch.isfinite(grad_gt) & torch.isfinite(grad_pred)
        total = total + _masked_mean((grad_pred - torch.nan_to_num(grad_gt)).abs(), ok)
        if min(gt.shape[-2:]) < 6:
            break
        pred, gt, valid = pred[..., ::2, ::2], gt[..., ::2, ::2], valid[..., ::2, ::2]
    return total


def normal_loss(
    pred_normals: torch.Tensor, gt_normals: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """``mean 0.5 (1 - n_pred . n_gt)`` over pixels where both normals are finite and non-zero.

    Normals are ``[B, 3, H, W]`` unit vectors (invalid ones zero or NaN); the loss is 0 for equal
    normals, 0.5 at 90 degrees and 1 for opposite ones.
    """
    ok = (
        torch.isfinite(pred_normals).all(1, keepdim=True)
        & torch.isfinite(gt_normals).all(1, keepdim=True)
        & (torch.nan_to_num(gt_normals).abs().sum(1, keepdim=True) > 0)
        & (torch.nan_to_num(pred_normals).abs().sum(1, keepdim=True) > 0)
    )
    if mask is not None:
        ok = ok & _as_b1hw(mask).to(torch.bool)
    cos = (torch.nan_to_num(pred_normals) * torch.nan_to_num(gt_normals)).sum(1, keepdim=True)
    return _masked_mean(0.5 * (1.0 - cos), ok)


def normal_loss_from_depth(
    pred_depth: torch.Tensor,
    gt_depth: torch.Tensor,
    K: torch.Tensor,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """:func:`normal_loss` between the normals of the predicted and of the ground-truth depth.

    ``K`` [B, 3, 3] or [3, 3] at the depth maps' resolution (+0.5 pixel centres).
    """
    pred = _as_b1hw(pred_depth)[:, 0]
    gt = _as_b1hw(gt_depth)
    gt_clean = torch.where(_valid(gt, None), gt, torch.zeros_like(gt))[:, 0]
    return normal_loss(normals_from_depth(pred, K), normals_from_depth(gt_clean, K), mask)


def sky_loss(
    sky_logits: Sequence[torch.Tensor] | torch.Tensor, sky_gt: torch.Tensor
) -> torch.Tensor:
    """``sum_i BCE(logit_i, sky) / 2^i`` where the sky label is finite (NaN = unknown).

    ``sky_logits`` are raw logits (before the sigmoid), finest first; ``sky_gt`` is 1 for sky.
    """
    if isinstance(sky_logits, torch.Tensor):
        sky_logits = [sky_logits]
    gt = _as_b1hw(sky_gt).float()
    known = torch.isfinite(gt)
    total = gt.new_zeros(())
    for scale, logits in enumerate(sky_logits):
        logits = _as_b1hw(logits)
        if logits.shape[-2:] != gt.shape[-2:]:
            logits = F.interpolate(logits, size=gt.shape[-2:], mode="nearest")
        bce = F.binary_cross_entropy_with_logits(logits, torch.nan_to_num(gt), reduction="none")
        total = total + _masked_mean(bce, known) / 2**scale
    return total


def mvsa_loss(
    pred_depths: Sequence[torch.Tensor],
    gt_depth: torch.Tensor,
    K: torch.Tensor,
    mask: torch.Tensor | None = None,
    sky_logits: Sequence[torch.Tensor] | None = None,
    sky_gt: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """The official training combination; returns every term and ``loss`` (their weighted sum).

    ``pred_depths`` finest first (``pred_depths[0]`` at the ground truth's resolution gives the
    gradient and normal terms); ``K`` at that resolution.
    """
    ms = multiscale_log_l1(pred_depths, gt_depth, mask)
    grad = inverse_depth_gradient_loss(pred_depths[0], gt_depth, mask)
    normals = normal_loss_from_depth(pred_depths[0], gt_depth, K, mask)
    terms = {"ms_loss": ms, "grad_loss": grad, "normals_loss": normals}
    loss = ms + grad + normals
    if sky_logits is not None and sky_gt is not None:
        terms["sky_loss"] = sky_loss(sky_logits, sky_gt)
        loss = loss + 0.1 * terms["sky_loss"]
    terms["loss"] = loss
    return terms
