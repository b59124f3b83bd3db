"""Depth metrics on valid pixels (RMVDB / SimpleRecon definitions).

``pred`` and ``gt`` are depth maps of the same shape (``[B, H, W]``, ``[B, 1, H, W]`` or
``[H, W]``). A pixel counts when ``gt`` is finite and > 0, ``pred`` is finite and > 0, and the
optional ``mask`` is true. With ``per_image=True`` each metric is computed per batch element and
the mean over elements is returned (how RMVDB averages over a test set); otherwise all valid
pixels of the batch are pooled. A batch with no valid pixel gives NaN.
"""

from __future__ import annotations

import torch

__all__ = [
    "valid_mask",
    "abs_rel",
    "sq_rel",
    "rmse",
    "rmse_log",
    "inlier_ratio",
    "depth_metrics",
]


def valid_mask(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Bool mask of the pixels every metric uses (same shape as ``gt``)."""
    if pred.shape != gt.shape:
        raise ValueError(f"pred and gt must have the same shape, got {list(pred.shape)} and {list(gt.shape)}")
    valid = torch.isfinite(gt) & (gt > 0) & torch.isfinite(pred) & (pred > 0)
    if mask is not None:
        valid = valid & mask.to(torch.bool).reshape(gt.shape)
    return valid


def _reduce(values: torch.Tensor, valid: torch.Tensor, per_image: bool) -> torch.Tensor:
    values = torch.where(valid, values, torch.zeros_like(values))
    if not per_image or values.dim() < 3:
        return values.sum() / valid.sum()
    flat_v, flat_m = values.flatten(1), valid.flatten(1)
    return (flat_v.sum(1) / flat_m.sum(1)).mean()


def abs_rel(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None = None, per_image: bool = False) -> torch.Tensor:
    """Mean of ``|pred - gt| / gt``."""
    valid = valid_mask(pred, gt, mask)
    safe_gt = torch.where(valid, gt, torch.ones_like(gt))
    return _reduce((pred - gt).abs() / safe_gt, valid, per_image)


def sq_rel(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None = None, per_image: bool = False) -> torch.Tensor:
    """Mean of ``(pred - gt)^2 / gt``."""
    valid = valid_mask(pred, gt, mask)
    safe_gt = torch.where(valid, gt, torch.ones_like(gt))
    return _reduce((pred - gt) ** 2 / safe_gt, valid, per_image)


def rmse(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None = None, per_image: bool = False) -> torch.Tensor:
    """``sqrt(mean((pred - gt)^2))`` (per image first when ``per_image``)."""
    valid = valid_mask(pred, gt, mask)
    sq = torch.where(valid, (pred - gt) ** 2, torch.zeros_like(gt))
    if not per_image or gt.dim() < 3:
        return torch.sqrt(sq.sum() / valid.sum())
    return torch.sqrt(sq.flatten(1).sum(1) / valid.flatten(1).sum(1)).mean()


def rmse_log(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None = None, per_image: bool = False) -> torch.Tensor:
    """``sqrt(mean((log pred - log gt)^2))``."""
    valid = valid_mask(pred, gt, mask)
    one = torch.ones_like(gt)
    diff = torch.log(torch.where(valid, pred, one)) - torch.log(torch.where(valid, gt, one))
    sq = torch.where(valid, diff**2, torch.zeros_like(gt))
    if not per_image or gt.dim() < 3:
        return torch.sqrt(sq.sum() / valid.sum())
    return torch.sqrt(sq.flatten(1).sum(1) / valid.flatten(1).sum(1)).mean()


def inlier_ratio(
    pred: torch.Tensor,
    gt: torch.Tensor,
    mask: torch.Tensor | None = None,
    threshold: float = 1.03,
    per_image: bool = False,
) -> torch.Tensor:
    """Fraction of pixels with ``max(pred / gt, gt / pred) < threshold`` (RMVDB: tau < 1.03)."""
    valid = valid_mask(pred, gt, mask)
    one = torch.ones_like(gt)
    p, g = torch.where(valid, pred, one), torch.where(valid, gt, one)
    ratio = torch.maximum(p / g, g / p)
    return _reduce((ratio < threshold).to(gt.dtype), valid, per_image)


def depth_metrics(
    pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None = None, per_image: bool = False
) -> dict[str, float]:
    """All metrics as floats: ``abs_rel``, ``sq_rel``, ``rmse``, ``rmse_log``, ``inlier_1.03``,
    ``inlier_1.25`` and the number of valid pixels ``count``."""
    return {
        "abs_rel": float(abs_rel(pred, gt, mask, per_image)),
        "sq_rel": float(sq_rel(pred, gt, mask, per_image)),
        "rmse": float(rmse(pred, gt, mask, per_image)),
        "rmse_log": float(rmse_log(pred, gt, mask, per_image)),
        "inlier_1.03": float(inlier_ratio(pred, gt, mask, 1.03, per_image)),
        "inlier_1.25": float(inlier_ratio(pred, gt, mask, 1.25, per_image)),
        "count": int(valid_mask(pred, gt, mask).sum()),
    }
