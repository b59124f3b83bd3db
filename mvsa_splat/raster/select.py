"""Pick the rasteriser for a device: gsplat's CUDA kernels where they work; on the CPU our tile
rasteriser with numba-compiled compositing (`fast`) where numba works, else the pure-PyTorch one
(`tiles`, also what MPS and other devices get)."""

from __future__ import annotations

import functools
import logging
from typing import Callable, Union

import torch

from mvsa_splat.raster import fast
from mvsa_splat.raster.tiles import rasterization as cpu_rasterization

_LOG = logging.getLogger(__name__)


@functools.lru_cache(maxsize=None)
def gsplat_cuda_works(device_index: int = 0) -> bool:
    """True when gsplat's CUDA backend loads (it JIT-compiles on first use) and renders a
    one-Gaussian image on that GPU. Never touches CUDA when torch has no usable GPU."""
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat
        from gsplat.cuda._backend import _C

        if _C is None:
            return False
        dev = torch.device("cuda", device_index)
        one = lambda *shape: torch.ones(*shape, device=dev)  # noqa: E731
        K = torch.tensor([[[10.0, 0, 4], [0, 10.0, 4], [0, 0, 1]]], device=dev)
        means = torch.tensor([[0.0, 0.0, 2.0]], device=dev)
        colours, alphas, _ = gsplat.rasterization(
            means, one(1, 4), one(1, 3) * 0.1, one(1) * 0.5, one(1, 3), torch.eye(4, device=dev)[None], K, 8, 8,
            packed=False,
        )
        return bool(alphas.max() > 0)
    except Exception as error:  # any failure to build, load or run means: use the CPU rasteriser
        _LOG.warning("gsplat's CUDA backend is unavailable (%s); using the pure-PyTorch rasteriser", error)
        return False


def get_rasterization(device: Union[str, torch.device]) -> Callable:
    """`gsplat.rasterization` on a CUDA device whose gsplat backend works; on the CPU
    `mvsa_splat.raster.fast.rasterization` when its kernels compile here (`fast.available()`);
    else `mvsa_splat.raster.tiles.rasterization`. All three have one signature; pass
    `packed=False` to get the same `meta` layout from all."""
    device = torch.device(device)
    if device.type == "cuda" and gsplat_cuda_works(device.index or 0):
        import gsplat

        return gsplat.rasterization
    if device.type == "cpu" and fast.available():
        return fast.rasterization
    return cpu_rasterization
