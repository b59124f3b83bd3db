"""Training augmentation: random resized crop, colour jitter, the ground-truth depth-range perturbation.

The official values (MVSAnywhere ``generic_mvs_dataset.py`` / ``sr_depth_model.py``):

- crop: ``RandomResizedCrop(scale=(0.75, 1.0), ratio=(4/3, 4/3))``: a box of the model's aspect
  covering 75-100 % of the image, drawn per frame, K shifted and scaled with it;
- colour: kornia ``ColorJiggle(0.2, 0.2, 0.2, 0.2)`` per image: brightness, contrast and saturation
  factors in [0.8, 1.2], hue shift in [-0.2, 0.2] of the colour circle (here with torchvision's
  functional ops, in that fixed order);
- depth range: the cost volume's planes span ``[min_gt * U(0.5, 1), max_gt * U(1, 2)]`` of the
  reference's valid ground truth (10 for both when it has none), so that the network never learns
  that the true depth fills the whole plane range;
- the flip of the image-prior branch (50 % per batch) lives in :mod:`mvsa.training.step`.

Every random draw comes from the ``torch.Generator`` handed in (one per sample); ``None`` = no
augmentation (validation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["AugmentConfig", "crop_box", "color_jitter", "perturbed_depth_range"]


@dataclass(frozen=True)
class AugmentConfig:
    crop_scale: tuple[float, float] = (0.75, 1.0)
    """Area of the random crop relative to the largest box of the model's aspect (official 0.75-1)."""
    brightness: float = 0.2
    """Brightness factor drawn in [1 - b, 1 + b] (official 0.2)."""
    contrast: float = 0.2
    """Contrast factor drawn in [1 - c, 1 + c]."""
    saturation: float = 0.2
    """Saturation factor drawn in [1 - s, 1 + s]."""
    hue: float = 0.2
    """Hue shift drawn in [-h, h] (fraction of the colour circle, at most 0.5)."""
    min_range_factor: tuple[float, float] = (0.5, 1.0)
    """The plane range starts at the smallest true depth times U(a, b) (official 0.5-1)."""
    max_range_factor: tuple[float, float] = (1.0, 2.0)
    """... and ends at the largest true depth times U(a, b) (official 1-2)."""


def _uniform(gen: torch.Generator, low: float, high: float) -> float:
    return low + (high - low) * float(torch.rand((), generator=gen))


def crop_box(
    image_hw: tuple[int, int], model_hw: tuple[int, int], gen: torch.Generator | None, scale: tuple[float, float]
) -> tuple[int, int, int, int]:
    """(top, left, height, width) of a crop with the model's aspect, at integer pixel edges.

    The largest box of the model's aspect that fits the image, shrunk to an area fraction
    U(scale) and placed at random; without a generator the centred largest box.
    """
    h, w = image_hw
    H, W = model_hw
    aspect = W / H
    bh, bw = (h, h * aspect) if h * aspect <= w else (w / aspect, w)
    if gen is not None:
        s = math.sqrt(_uniform(gen, *scale))
        bh, bw = bh * s, bw * s
    ch, cw = max(1, min(h, int(round(bh)))), max(1, min(w, int(round(bw))))
    if gen is None:
        return (h - ch) // 2, (w - cw) // 2, ch, cw
    top = int(torch.randint(0, h - ch + 1, (), generator=gen))
    left = int(torch.randint(0, w - cw + 1, (), generator=gen))
    return top, left, ch, cw


def color_jitter(image: torch.Tensor, gen: torch.Generator, config: AugmentConfig) -> torch.Tensor:
    """Brightness, contrast, saturation and hue jitter of a float [3, H, W] image in [0, 1]."""
    from torchvision.transforms.v2 import functional as TF

    b = _uniform(gen, 1 - config.brightness, 1 + config.brightness)
    c = _uniform(gen, 1 - config.contrast, 1 + config.contrast)
    s = _uniform(gen, 1 - config.saturation, 1 + config.saturation)
    hue = _uniform(gen, -config.hue, config.hue)
    image = TF.adjust_brightness(image, b)
    image = TF.adjust_contrast(image, c)
    image = TF.adjust_saturation(image, s)
    return TF.adjust_hue(image, hue) if config.hue > 0 else image


def perturbed_depth_range(
    depth: torch.Tensor, gen: torch.Generator | None, config: AugmentConfig
) -> tuple[float, float]:
    """(min, max) plane range for a reference with true ``depth`` [H, W] (0 = invalid)."""
    valid = depth[depth > 0]
    lo, hi = (float(valid.min()), float(valid.max())) if valid.numel() else (10.0, 10.0)
    if gen is None:
        return lo, max(hi, lo * 1.01)
    lo = lo * _uniform(gen, *config.min_range_factor)
    hi = hi * _uniform(gen, *config.max_range_factor)
    return lo, max(hi, lo * 1.01)  # a flat or empty reference still needs min < max
