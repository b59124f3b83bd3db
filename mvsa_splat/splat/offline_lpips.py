"""LPIPS without the network: torchmetrics downloads AlexNet when LPIPS is built; without the
weights in the torch hub cache mvsa-splatfacto skips LPIPS with one warning instead."""

from __future__ import annotations

import contextlib
import warnings
from pathlib import Path
from typing import Iterator

import torch


class UnavailableLPIPS(torch.nn.Module):
    """Stands in for LPIPS when its AlexNet weights are not on disk: returns NaN (dropped later)."""

    available = False

    def forward(self, *args, **kwargs) -> torch.Tensor:  # noqa: ARG002
        return torch.tensor(float("nan"))


def alexnet_weights_path() -> Path:
    """Where torchvision keeps AlexNet's ImageNet weights (the torch hub cache)."""
    from torchvision.models import AlexNet_Weights

    return Path(torch.hub.get_dir()) / "checkpoints" / Path(AlexNet_Weights.IMAGENET1K_V1.url).name


@contextlib.contextmanager
def offline_lpips() -> Iterator[None]:
    """While Splatfacto builds its metrics: build LPIPS only if AlexNet's weights are cached."""
    import torchmetrics.image.lpip as lpip_module

    real = lpip_module.LearnedPerceptualImagePatchSimilarity

    def build(*args, **kwargs):
        if alexnet_weights_path().is_file():
            return real(*args, **kwargs)
        warnings.warn(
            f"LPIPS skipped: AlexNet weights not found at {alexnet_weights_path()} and they cannot be "
            "downloaded offline (copy them there to get LPIPS in evaluations)",
            RuntimeWarning,
            stacklevel=2,
        )
        return UnavailableLPIPS()

    lpip_module.LearnedPerceptualImagePatchSimilarity = build
    try:
        yield
    finally:
        lpip_module.LearnedPerceptualImagePatchSimilarity = real
