"""The CPU tile rasteriser with its projection and compositing in numba kernels (`fused_project.py`,
`fused.py`): `rasterization` has the signature, the rules and the returns of `tiles.rasterization`
(which stays the portable pure-PyTorch path: MPS, or machines where numba is missing or fails to
compile), and is what `select.get_rasterization` gives on a CPU.

Projection (forward and hand-written backward), binning and compositing (forward and backward) run
compiled; SH colours, background and render modes stay the autograd code of `tiles` / `project`.
The projection falls back to `project.project_gaussians` when covariances are given instead of
quats / scales or when the cameras need gradients (a camera optimiser). `available()` says whether
the compiled path works here (it compiles, or loads from numba's cache, and renders a tiny scene
once per process).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import sys
import threading
from dataclasses import dataclass
from typing import Dict, Iterator, Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from mvsa_splat.raster import project as project_module
from mvsa_splat.raster import tiles

_LOG = logging.getLogger(__name__)
# numba's default (workqueue) threading layer must not be entered by two threads at once (a
# viewer thread can render while training does); kernels run one at a time.
_KERNEL_LOCK = threading.Lock()


@contextlib.contextmanager
def _exclusive_kernels() -> Iterator[None]:
    """Around every kernel call: hold _KERNEL_LOCK, set numba's threads to torch's, and keep this
    thread's trace hook off. nerfstudio's viewer renders under a ``sys.settrace`` hook that raises
    to interrupt a render when the camera or the output type changes. Raised on the line event
    CPython emits for a ``with`` statement's exit (before ``__exit__`` runs) it would leave the lock
    held, every later render waiting on it forever; raised inside the Python code numba's
    dispatcher calls back (``_numba_unpickle``) it becomes a SystemError that ends the viewer's
    render thread."""
    trace = sys.gettrace()
    sys.settrace(None)
    try:
        with _KERNEL_LOCK:
            _set_threads()
            yield
    finally:
        sys.settrace(trace)


@dataclass
class _Bins:
    """CSR tile lists of one render and the geometry the kernels need."""

    offsets: np.ndarray  # [n_tiles + 1] int64
    ids: np.ndarray  # [I] int32 splat ids, each tile front to back
    n_cameras: int
    width: int
    height: int
    tile_size: int
    tile_width: int
    n_tiles_cam: int


def _numpy(x: Tensor) -> np.ndarray:
    return x.detach().contiguous().numpy()


def _f64(x: Tensor) -> np.ndarray:
    """float64 arrays for every kernel: one compiled signature each (a cold numba cache compiles
    each kernel once, not per dtype), and float64 arithmetic inside anyway."""
    return x.detach().to(torch.float64).contiguous().numpy()


def _set_threads() -> None:
    import numba

    numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))


def _bin(s: tiles.Splats, n_cameras: int, width: int, height: int, tile_size: int) -> _Bins:
    from mvsa_splat.raster import fused

    tw, th = math.ceil(width / tile_size), math.ceil(height / tile_size)
    order = torch.argsort(s.depths.detach(), stable=True)  # ties: splat order, as tiles._intersections
    arrays = [_numpy(x) for x in (order, s.tile_lo, s.tile_hi, s.camera_ids)]
    with _exclusive_kernels():
        offsets, ids = fused.bin_tiles(*arrays, tw * th, tw, n_cameras * tw * th)
    return _Bins(offsets, ids, n_cameras, width, height, tile_size, tw, tw * th)


class _FusedComposite(torch.autograd.Function):
    """Front-to-back compositing by `fused.composite_forward`, backward by `fused.composite_backward`."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, features, bins: _Bins, abs_sink: Optional[Tensor]):
        from mvsa_splat.raster import fused

        C, H, W, D = bins.n_cameras, bins.height, bins.width, features.shape[-1]
        feats = _f64(features)
        colour = np.zeros((C, H, W, D))
        trans = np.ones((C, H, W))  # float64: the backward divides it back
        last = np.zeros((C, H, W), np.int32)
        with _exclusive_kernels():
            params = fused.splat_params(_f64(means2d), _f64(conics), _f64(opacities))  # [M, 9]
            fused.composite_forward(bins.offsets, bins.ids, params, feats, W, H, bins.tile_size, bins.tile_width,
                                    bins.n_tiles_cam, colour, trans, last)
        ctx.bins, ctx.arrays, ctx.trans, ctx.last, ctx.abs_sink = bins, (params, feats), trans, last, abs_sink
        ctx.dtype = means2d.dtype
        return torch.from_numpy(colour).to(features.dtype), torch.from_numpy(trans).to(features.dtype)

    @staticmethod
    def backward(ctx, g_colour: Tensor, g_trans: Tensor):
        import numba

        from mvsa_splat.raster import fused

        bins, arrays = ctx.bins, ctx.arrays
        M, D = arrays[1].shape
        with_abs = ctx.abs_sink is not None
        with _exclusive_kernels():
            grads = np.zeros((numba.get_num_threads(), M, fused.N_GRAD + D + 2 * with_abs))
            fused.composite_backward(
                bins.offsets, bins.ids, *arrays, bins.width, bins.height, bins.tile_size, bins.tile_width,
                bins.n_tiles_cam, ctx.trans, ctx.last, _f64(g_colour), _f64(g_trans), grads, with_abs,
            )
        total = torch.from_numpy(grads.sum(0) if grads.shape[0] > 1 else grads[0])  # [M, F] float64
        if with_abs:
            ctx.abs_sink[:M] += total[:, fused.N_GRAD + D :].to(ctx.abs_sink.dtype)
        out = lambda lo, hi: total[:, lo:hi].to(ctx.dtype)  # noqa: E731
        return out(0, 2), out(2, 5), out(5, 6)[:, 0], out(6, 6 + D), None, None


class _FusedProjection(torch.autograd.Function):
    """project.project_gaussians by `fused_project.project_forward` / `project_backward`."""

    @staticmethod
    def forward(ctx, means, quats, scales, viewmats, Ks, width, height, eps2d, near, far, radius_clip):
        from mvsa_splat.raster import fused_project

        C, N = viewmats.shape[0], means.shape[0]
        arrays = [_f64(x) for x in (means, quats, scales)]
        cams = [_f64(x) for x in (viewmats, Ks)]
        means2d, conics = np.empty((C, N, 2)), np.empty((C, N, 3))
        depths, comps, radii = np.empty((C, N)), np.empty((C, N)), np.empty((C, N), np.int32)
        with _exclusive_kernels():
            fused_project.project_forward(*arrays, *cams, width, height, eps2d, near, far, radius_clip,
                                          means2d, depths, conics, comps, radii)
        radii = torch.from_numpy(radii)
        ctx.mark_non_differentiable(radii)
        ctx.arrays, ctx.cams, ctx.size, ctx.eps2d, ctx.radii = arrays, cams, (width, height), eps2d, radii
        ctx.dtype = means.dtype
        out = lambda x: torch.from_numpy(x).to(means.dtype)  # noqa: E731
        return out(means2d), out(depths), out(conics), out(comps), radii

    @staticmethod
    def backward(ctx, v_means2d, v_depths, v_conics, v_comps, _):
        from mvsa_splat.raster import fused_project

        N = ctx.arrays[0].shape[0]
        grads = [np.zeros((N, k)) for k in (3, 4, 3)]  # float64
        with _exclusive_kernels():
            fused_project.project_backward(*ctx.arrays, *ctx.cams, *ctx.size, ctx.eps2d, _numpy(ctx.radii),
                                           _f64(v_means2d), _f64(v_depths), _f64(v_conics), _f64(v_comps), *grads)
        return (*(torch.from_numpy(g).to(ctx.dtype) for g in grads), None, None, None, None, None, None, None, None)


def project(means: Tensor, quats: Optional[Tensor], scales: Optional[Tensor], viewmats: Tensor, Ks: Tensor,
            width: int, height: int, eps2d: float = 0.3, near_plane: float = 0.01, far_plane: float = 1e10,
            radius_clip: float = 0.0, calc_compensations: bool = False,
            covars: Optional[Tensor] = None) -> project_module.Projection:
    """`project.project_gaussians`, compiled where it can be (quats / scales given, cameras constant)."""
    if covars is not None or quats is None or scales is None or viewmats.requires_grad or Ks.requires_grad:
        return project_module.project_gaussians(
            means, quats, scales, viewmats, Ks, width, height, eps2d=eps2d, near_plane=near_plane,
            far_plane=far_plane, radius_clip=radius_clip, calc_compensations=calc_compensations, covars=covars)
    means2d, depths, conics, comps, radii = _FusedProjection.apply(
        means, quats, scales, viewmats, Ks, width, height, eps2d, near_plane, far_plane, radius_clip)
    return project_module.Projection(radii, means2d, depths, conics, comps if calc_compensations else None)


def _composite_fused(
    s: tiles.Splats, n_cameras: int, width: int, height: int, tile_size: int, abs_sink: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor]:
    """Compiled compositor -> (colours [C, H, W, D], alphas [C, H, W, 1]), background not applied."""
    bins = _bin(s, n_cameras, width, height, tile_size)
    colour, trans = _FusedComposite.apply(s.means2d, s.conics, s.opacities, s.features, bins, abs_sink)
    return colour, 1.0 - trans[..., None]


def rasterization(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, colors: Tensor,
                  viewmats: Tensor, Ks: Tensor, width: int, height: int, **kwargs) -> Tuple[Tensor, Tensor, Dict]:
    """`tiles.rasterization` with compiled compositing (CPU tensors only): same keyword arguments,
    same returns (render_colors [C, H, W, X], render_alphas [C, H, W, 1], meta)."""
    if means.device.type != "cpu":
        raise tiles.RasterizationError(f"the compiled rasteriser runs on the CPU; got tensors on {means.device}")
    return tiles._render(_composite_fused, means, quats, scales, opacities, colors, viewmats, Ks,
                         width, height, projector=project, **kwargs)


@functools.lru_cache(maxsize=None)
def available() -> bool:
    """True when numba imports and the kernels compile and render one Gaussian like the PyTorch path."""
    try:
        import numba  # noqa: F401

        one = lambda *shape: torch.ones(*shape)  # noqa: E731
        K = torch.tensor([[[10.0, 0, 4], [0, 10.0, 4], [0, 0, 1]]])
        args = (torch.tensor([[0.0, 0.0, 2.0]]), one(1, 4), one(1, 3) * 0.1, one(1) * 0.5, one(1, 3),
                torch.eye(4)[None], K, 8, 8)
        ours, theirs = rasterization(*args)[1], tiles.rasterization(*args)[1]
        return bool(ours.max() > 0) and bool((ours - theirs).abs().max() < 1e-5)
    except Exception as error:  # no numba, no LLVM for this CPU, a failed compile: the PyTorch path
        _LOG.warning("the compiled CPU rasteriser is unavailable (%s); using the pure-PyTorch one", error)
        return False
