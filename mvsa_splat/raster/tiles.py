"""A tile-based, pure-PyTorch, differentiable 3D Gaussian-splat rasteriser for the CPU.

This is the portable path (any torch device, no compiler). On a CPU where numba works,
`mvsa_splat.raster.fast.rasterization` runs the same rules with compiled projection and
compositing (4-8x faster, tested against this one); `select.get_rasterization` picks it.

`rasterization(...)` has the signature and the returns of `gsplat.rasterization` (gsplat 1.4.0)
for pinhole cameras, so Splatfacto and gsplat's densification strategies run on it unchanged:
SH or N-D colour features (extra channels such as normals render in the same call), render
modes RGB / D / ED / RGB+D / RGB+ED, backgrounds, classic and antialiased opacity, eps2d blur,
radius clipping, near/far culling, packed and unpacked `meta` (radii, means2d, depths, conics,
opacities, tile_width/height, tiles_per_gauss, width, height, tile_size, n_cameras, camera_ids,
gaussian_ids), and `meta["means2d"].absgrad` (per-pixel absolute gradients) when `absgrad=True`.

Semantics follow gsplat's CUDA kernels: each Gaussian is composited into every pixel of every
16x16 tile its 3-sigma box touches, front to back by depth; alpha = min(0.999, o * exp(-sigma)),
alphas <= 1/255 skipped, and a pixel stops before the Gaussian that would take its
transmittance to <= 1e-4. Tiles are composited in batches, vectorised over their pixels and
over chunks of their depth-sorted lists; a tile leaves once all its pixels have stopped. The
compositing has a hand-written backward (recomputing each chunk, walking back to front); the
projection and SH stages use autograd. `rasterize_dense_reference` composites every Gaussian
against every pixel with the same rules but plain autograd: the test oracle.

Differences from gsplat: `packed` defaults to False; `channel_chunk` is accepted and unused;
meta has no isect_ids / flatten_ids / isect_offsets; gsplat's skip of sigma < 0 (reached only
by rounding at a Gaussian's centre) is not reproduced; distributed, sparse_grad and
non-pinhole cameras raise `RasterizationError`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Callable, Dict, Optional, Tuple

import torch
from torch import Tensor

from mvsa_splat.raster.project import project_gaussians, sh_colors, tile_ranges

ALPHA_MIN = 1.0 / 255.0  # gsplat skips fainter contributions
ALPHA_MAX = 0.999  # gsplat's clamp (its CUDA kernel; the Inria rasteriser uses 0.99)
T_MIN = 1e-4  # a pixel is finished once its transmittance would fall to this
RENDER_MODES = ("RGB", "D", "ED", "RGB+D", "RGB+ED")


class RasterizationError(ValueError):
    """An argument this CPU rasteriser does not support, or inputs of the wrong shape."""


@dataclass
class Splats:
    """Flat list of projected (camera, Gaussian) pairs that the compositors consume."""

    means2d: Tensor  # [M, 2]
    conics: Tensor  # [M, 3]
    opacities: Tensor  # [M]
    features: Tensor  # [M, D]
    depths: Tensor  # [M]
    camera_ids: Tensor  # [M] int64
    tile_lo: Tensor  # [M, 2] int64, tile box (x, y), half-open
    tile_hi: Tensor  # [M, 2] int64


def _alphas(dx: Tensor, dy: Tensor, conic: Tensor, opacity: Tensor) -> Tensor:
    """gsplat's per-pair alpha (autograd), zero where skipped. dx, dy [P, K]; conic [K, 3].

    gsplat also skips sigma < 0, which a positive-definite conic only reaches by rounding at the
    Gaussian's centre; both compositors here keep such pairs.
    """
    a, b, c = (conic[..., None, :, i] for i in range(3))
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    alpha = torch.clamp_max(opacity[..., None, :] * torch.exp(-sigma), ALPHA_MAX)
    return torch.where(alpha > ALPHA_MIN, alpha, torch.zeros_like(alpha))


def _front_to_back(alpha: Tensor, t_in: Tensor, t_raw_in: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """Composite weights [..., P, K] along K after transmittances t_in [..., P].

    `t_raw` is the transmittance ignoring the stop rule (no gradient): a Gaussian is used iff the
    product up to and including it stays > T_MIN, exactly gsplat's per-pixel sequential rule.
    Returns (weights, transmittance after, raw transmittance after).
    """
    if alpha.shape[-1] == 0:
        return alpha, t_in, t_raw_in
    with torch.no_grad():
        raw = t_raw_in[..., None] * torch.cumprod(1.0 - alpha, dim=-1)
        used = raw > T_MIN
    alpha = torch.where(used, alpha, torch.zeros_like(alpha))
    trans = torch.cumprod(1.0 - alpha, dim=-1)  # inclusive
    before = torch.cat([torch.ones_like(trans[..., :1]), trans[..., :-1]], dim=-1)
    weights = alpha * before * t_in[..., None]
    return weights, t_in * trans[..., -1], raw[..., -1]


def _tile_axes(tile_ids: Tensor, tile_size: int, tile_width: int, dtype) -> Tuple[Tensor, Tensor]:
    """Pixel-centre x of each tile's columns and y of its rows, [T, tile_size] each."""
    local = torch.arange(tile_size, dtype=dtype, device=tile_ids.device) + 0.5
    tx, ty = (tile_ids % tile_width).to(dtype), (tile_ids // tile_width).to(dtype)
    return tx[:, None] * tile_size + local, ty[:, None] * tile_size + local


def _intersections(s: Splats, n_tiles_cam: int, tile_width: int) -> Tuple[Tensor, Tensor]:
    """(tile id, splat id) of every intersection, sorted by tile then depth (ties: splat order)."""
    order = torch.argsort(s.depths.detach(), stable=True)
    size = (s.tile_hi - s.tile_lo)[order]  # [M, 2]
    counts = size[:, 0] * size[:, 1]
    splat = torch.repeat_interleave(order, counts)  # [I]
    local = torch.arange(len(splat), device=splat.device)
    local = local - torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)
    box_w = s.tile_hi[splat, 0] - s.tile_lo[splat, 0]
    tx = s.tile_lo[splat, 0] + local % box_w
    ty = s.tile_lo[splat, 1] + local // box_w
    tile = s.camera_ids[splat] * n_tiles_cam + ty * tile_width + tx
    by_tile = torch.argsort(tile, stable=True)
    return tile[by_tile], splat[by_tile]


@dataclass
class _TilePlan:
    """Depth-sorted per-tile Gaussian lists of the non-empty tiles, padded to a table.

    A tile's P = S * S pixels are laid out row-major; offsets to a Gaussian are separable
    (dx depends on the column only, dy on the row only), which the compositor exploits.
    """

    table: Tensor  # [T, K_max] splat ids, padded with the transparent splat M
    counts: Tensor  # [T] list lengths
    col_x: Tensor  # [T, S] pixel-centre x of each tile column
    row_y: Tensor  # [T, S] pixel-centre y of each tile row
    t_raw: Tensor  # [T, P] 1 for image pixels, 0 for the padding beyond the image border
    chunk: int  # Gaussians per tile composited in one step
    tile_batch: int  # tiles composited in one step


def _chunk_alphas(plan: _TilePlan, a: Tensor, ids: Tensor, means2d: Tensor, conics: Tensor,
                  opacities: Tensor, t_raw_in: Tensor):
    """Alphas (no autograd, in place) of tiles `a` [A] against their slots `ids` [A, K].

    Returns dx [A, 1, S, K], dy [A, S, 1, K], alpha [A, P, K] with the stop rule applied, the
    inclusive transmittance product within the chunk [A, P, K], the raw transmittance after
    the chunk [A, P], and a mask of alphas clamped at ALPHA_MAX (None when there are none).
    """
    m, q, o = means2d[ids], conics[ids], opacities[ids]  # [A, K, 2], [A, K, 3], [A, K]
    A, K = ids.shape
    dx = (plan.col_x[a, :, None] - m[:, None, :, 0])[:, None]  # [A, 1, S, K]
    dy = (plan.row_y[a, :, None] - m[:, None, :, 1])[:, :, None]  # [A, S, 1, K]
    q = q[:, None, None]  # [A, 1, 1, K, 3]
    # -sigma = -(a dx^2 / 2 + b dx dy + c dy^2 / 2), only the cross term is full size
    neg_sigma = torch.add(dx * dx * (-0.5 * q[..., 0]), dy * dy * (-0.5 * q[..., 2]))
    neg_sigma.addcmul_(dx * -q[..., 1], dy)
    # exp(-30) * o is far below ALPHA_MIN; the clamp keeps exp away from slow denormals
    alpha = neg_sigma.clamp_min_(-30.0).exp_().mul_(o[:, None, None, :]).view(A, -1, K)
    clamped = alpha > ALPHA_MAX if bool((o > ALPHA_MAX).any()) else None
    torch.threshold_(alpha.clamp_max_(ALPHA_MAX), ALPHA_MIN, 0.0)
    trans = torch.cumprod(torch.rsub(alpha, 1.0), dim=-1)
    raw_out = t_raw_in * trans[..., -1]
    # Pixels that stop in (or stopped before) this chunk drop what follows. Off-image pixels
    # (t_raw 0) are skipped here: their outputs are cropped and they get no gradient.
    if bool(((raw_out <= T_MIN) & (t_raw_in > 0)).any()):
        used = torch.relu_(trans * t_raw_in[..., None] - T_MIN).sign_()
        alpha.mul_(used)
        trans = torch.cumprod(torch.rsub(alpha, 1.0), dim=-1)
    return dx, dy, alpha, trans, raw_out, clamped


def _weights(alpha: Tensor, trans: Tensor, t_in: Tensor) -> Tensor:
    """alpha_i * T_i [A, P, K] from the inclusive products of a chunk and its entry T [A, P]."""
    w = torch.empty_like(alpha)
    w[..., 0] = t_in
    torch.mul(trans[..., :-1], t_in[..., None], out=w[..., 1:])
    return w.mul_(alpha)


class _TileComposite(torch.autograd.Function):
    """Front-to-back compositing of all tiles with a hand-written backward.

    The backward recomputes each chunk from the transmittances saved at its entry and walks the
    chunks back to front (as gsplat's CUDA backward walks Gaussians), so memory stays O(pixels).
    """

    @staticmethod
    def forward(ctx, means2d, conics, opacities, features, plan: _TilePlan, abs_sink):
        T, P = plan.t_raw.shape
        t_raw = plan.t_raw.clone()
        trans = torch.ones_like(t_raw)
        accum = torch.zeros(T, P, features.shape[-1], dtype=features.dtype, device=features.device)
        steps = []
        for k0 in range(0, int(plan.counts.max()) if T else 0, plan.chunk):
            active = torch.nonzero((plan.counts > k0) & (t_raw > T_MIN).any(dim=1)).squeeze(1)
            if active.numel() == 0:
                break  # every tile is out of Gaussians or saturated: later chunks have none either
            for a in active.split(plan.tile_batch):
                ids = plan.table[a, k0 : k0 + plan.chunk]
                t_in, t_raw_in = trans[a], t_raw[a]
                _, _, alpha, tr, raw_out, _ = _chunk_alphas(plan, a, ids, means2d, conics, opacities, t_raw_in)
                accum.index_add_(0, a, torch.bmm(_weights(alpha, tr, t_in), features[ids]))
                trans[a] = t_in * tr[..., -1]
                t_raw[a] = raw_out
                steps.append((k0, a, t_in, t_raw_in))
        ctx.plan, ctx.steps, ctx.abs_sink = plan, steps, abs_sink
        ctx.save_for_backward(means2d, conics, opacities, features, trans)
        return accum, trans

    @staticmethod
    def backward(ctx, g_colour: Tensor, g_trans: Tensor):
        means2d, conics, opacities, features, t_final = ctx.saved_tensors
        plan = ctx.plan
        g_means, g_conics = torch.zeros_like(means2d), torch.zeros_like(conics)
        g_opac, g_feat = torch.zeros_like(opacities), torch.zeros_like(features)
        later = torch.zeros_like(t_final)  # sum over later chunks of w_j (G . c_j), per pixel
        g_colour = g_colour.contiguous()
        # dL/dT_final reaches every alpha of its pixel as -dL/dT * T_final / (1 - alpha)
        tail = g_trans * t_final
        S = plan.col_x.shape[1]
        for k0, a, t_in, t_raw_in in reversed(ctx.steps):
            ids = plan.table[a, k0 : k0 + plan.chunk]
            (A, K), flat = ids.shape, ids.reshape(-1)
            dx, dy, alpha, tr, _, clamped = _chunk_alphas(plan, a, ids, means2d, conics, opacities, t_raw_in)
            w = _weights(alpha, tr, t_in)
            g, feat = g_colour[a], features[ids]  # [A, P, D], [A, K, D]
            g_feat.index_add_(0, flat, torch.bmm(w.transpose(1, 2), g).reshape(A * K, -1))
            wgc = torch.bmm(g, feat.transpose(1, 2)).mul_(w)  # w_i (G . c_i)
            chunk_total = wgc.sum(-1)  # [A, P]
            # suffix_i = sum_{j > i} w_j (G . c_j) over this and the later chunks, plus the tail
            suffix = torch.cumsum(wgc, dim=-1).neg_().add_((later[a] + chunk_total + tail[a])[..., None])
            later[a] += chunk_total
            # dL/dsigma = -alpha dL/dalpha = alpha / (1 - alpha) * suffix - w (G . c)
            g_sigma = suffix.mul_(alpha).div_(torch.rsub(alpha, 1.0)).sub_(wgc)
            if clamped is not None:
                g_sigma.masked_fill_(clamped, 0.0)
            g_sigma = g_sigma.view(A, S, S, K)
            g_cols, g_rows = g_sigma.sum(1), g_sigma.sum(2)  # [A, S, K] summed over rows / columns
            g_cross = (g_sigma * dy).sum(1)  # [A, S(x), K]: sum over rows of g dy
            dxs, dys = dx[:, 0], dy[:, :, 0]  # [A, S, K]
            s_1 = g_cols.sum(1)  # [A, K]
            s_dx, s_dy = (g_cols * dxs).sum(1), (g_rows * dys).sum(1)
            g_q = torch.stack([0.5 * (g_cols * dxs * dxs).sum(1), (g_cross * dxs).sum(1),
                               0.5 * (g_rows * dys * dys).sum(1)], dim=-1)  # [A, K, 3]
            q = conics[ids]  # [A, K, 3]
            g_conics.index_add_(0, flat, g_q.reshape(-1, 3))
            g_opac.index_add_(0, flat, (-s_1 / opacities[ids].clamp(min=1e-30)).reshape(-1))
            g_mx = -(q[..., 0] * s_dx + q[..., 1] * s_dy)
            g_my = -(q[..., 1] * s_dx + q[..., 2] * s_dy)
            g_means.index_add_(0, flat, torch.stack([g_mx, g_my], -1).reshape(-1, 2))
            if ctx.abs_sink is not None:  # sum over pixels of |per-pixel gradient| (absgrad)
                qb = q[:, None, None]  # [A, 1, 1, K, 3]
                abs_x = (torch.add(dx * qb[..., 0], dy * qb[..., 1]) * g_sigma).abs_().sum((1, 2))
                abs_y = (torch.add(dx * qb[..., 1], dy * qb[..., 2]) * g_sigma).abs_().sum((1, 2))
                ctx.abs_sink.index_add_(0, flat, torch.stack([abs_x, abs_y], -1).reshape(-1, 2))
        return g_means, g_conics, g_opac, g_feat, None, None


def _composite_tiles(
    s: Splats, n_cameras: int, width: int, height: int, tile_size: int,
    abs_sink: Optional[Tensor] = None, chunk: int = 32, tile_batch: int = 256,
) -> Tuple[Tensor, Tensor]:
    """Tile compositor -> (colours [C, H, W, D], alphas [C, H, W, 1]), background not applied."""
    tw, th = math.ceil(width / tile_size), math.ceil(height / tile_size)
    n_tiles_cam, P, D = tw * th, tile_size * tile_size, s.features.shape[-1]
    dtype, device = s.means2d.dtype, s.means2d.device
    tile, splat = _intersections(s, n_tiles_cam, tw)
    counts = torch.bincount(tile, minlength=n_cameras * n_tiles_cam)
    busy = torch.nonzero(counts).squeeze(1)  # tiles with at least one Gaussian
    n_busy, M = len(busy), s.means2d.shape[0]
    rank = torch.zeros_like(counts)
    rank[busy] = torch.arange(n_busy, device=device)
    slot = torch.arange(len(tile), device=device) - (torch.cumsum(counts, 0) - counts)[tile]
    table = torch.full((n_busy, int(counts.max()) if n_busy else 1), M, dtype=torch.long, device=device)
    table[rank[tile], slot] = splat
    col_x, row_y = _tile_axes(busy % n_tiles_cam, tile_size, tw, dtype)  # [n_busy, S]
    on_image = (row_y[:, :, None] < height) & (col_x[:, None, :] < width)  # [n_busy, S, S]
    plan = _TilePlan(table, counts[busy], col_x, row_y, on_image.reshape(n_busy, P).to(dtype), chunk, tile_batch)
    pad = lambda x: torch.cat([x, torch.zeros_like(x[:1])], dim=0)  # noqa: E731
    accum, trans = _TileComposite.apply(
        pad(s.means2d), pad(s.conics), pad(s.opacities), pad(s.features), plan, abs_sink
    )
    full_c = torch.zeros(n_cameras * n_tiles_cam, P, D, dtype=dtype, device=device).index_copy(0, busy, accum)
    full_t = torch.ones(n_cameras * n_tiles_cam, P, dtype=dtype, device=device).index_copy(0, busy, trans)

    def untile(x: Tensor) -> Tensor:  # [C * th * tw, P, X] -> [C, H, W, X]
        x = x.reshape(n_cameras, th, tw, tile_size, tile_size, -1).permute(0, 1, 3, 2, 4, 5)
        return x.reshape(n_cameras, th * tile_size, tw * tile_size, -1)[:, :height, :width]

    return untile(full_c), 1.0 - untile(full_t[..., None])


def _dense_pixels(pix: Tensor, means2d: Tensor, conics: Tensor, opacities: Tensor, features: Tensor,
                  lo: Tensor, hi: Tensor, width: int, tile_size: int) -> Tuple[Tensor, Tensor]:
    """Colours [p, D] and alphas [p, 1] of pixels `pix` from depth-sorted splats (autograd)."""
    x, y = pix % width, pix // width
    tx, ty = (x // tile_size)[:, None], (y // tile_size)[:, None]
    inside = (lo[:, 0] <= tx) & (tx < hi[:, 0]) & (lo[:, 1] <= ty) & (ty < hi[:, 1])  # [p, Ns]
    dx = (x.to(means2d.dtype) + 0.5)[:, None] - means2d[:, 0]  # [p, Ns]
    dy = (y.to(means2d.dtype) + 0.5)[:, None] - means2d[:, 1]
    alpha = torch.where(inside, _alphas(dx, dy, conics, opacities), torch.zeros_like(dx))
    ones = torch.ones(len(pix), dtype=means2d.dtype, device=means2d.device)
    weights, t_end, _ = _front_to_back(alpha, ones, ones)
    return weights @ features, 1.0 - t_end[:, None]


def _composite_dense(
    s: Splats, n_cameras: int, width: int, height: int, tile_size: int,
    abs_sink: Optional[Tensor] = None, pixel_chunk: int = 1024, checkpoint: bool = False,
) -> Tuple[Tensor, Tensor]:
    """Every Gaussian against every pixel -> (colours [C, H, W, D], alphas [C, H, W, 1]).

    `checkpoint` recomputes each pixel chunk in the backward pass instead of storing it.
    """
    if abs_sink is not None:
        raise RasterizationError("absgrad is implemented by the tile rasteriser only")
    pixel_ids = torch.arange(width * height, device=s.means2d.device)
    colours, alphas = [], []
    for cam in range(n_cameras):
        sel = torch.nonzero(s.camera_ids == cam).squeeze(1)
        sel = sel[torch.argsort(s.depths[sel].detach(), stable=True)]
        cam_c, cam_a = [], []
        for pix in pixel_ids.split(pixel_chunk):
            args = (pix, s.means2d[sel], s.conics[sel], s.opacities[sel], s.features[sel],
                    s.tile_lo[sel], s.tile_hi[sel], width, tile_size)
            if checkpoint and torch.is_grad_enabled():  # bounded memory: recompute in backward
                c, a = torch.utils.checkpoint.checkpoint(_dense_pixels, *args, use_reentrant=False)
            else:
                c, a = _dense_pixels(*args)
            cam_c.append(c)
            cam_a.append(a)
        colours.append(torch.cat(cam_c))
        alphas.append(torch.cat(cam_a))
    shape = (n_cameras, height, width, -1)
    return torch.stack(colours).reshape(shape), torch.stack(alphas).reshape(shape)


def _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, sh_degree, covars) -> None:
    N, C = means.shape[0], viewmats.shape[0]
    problems = []
    if means.shape != (N, 3):
        problems.append(f"means {tuple(means.shape)} != [N, 3]")
    if covars is None and (quats is None or quats.shape != (N, 4)):
        problems.append(f"quats {None if quats is None else tuple(quats.shape)} != [{N}, 4]")
    if covars is None and (scales is None or scales.shape != (N, 3)):
        problems.append(f"scales {None if scales is None else tuple(scales.shape)} != [{N}, 3]")
    if covars is not None and covars.shape != (N, 3, 3):
        problems.append(f"covars {tuple(covars.shape)} != [{N}, 3, 3]")
    if opacities.shape != (N,):
        problems.append(f"opacities {tuple(opacities.shape)} != [{N}]")
    if viewmats.shape != (C, 4, 4) or Ks.shape != (C, 3, 3):
        problems.append(f"viewmats {tuple(viewmats.shape)} / Ks {tuple(Ks.shape)} != [C, 4, 4] / [C, 3, 3]")
    if sh_degree is None:
        if not ((colors.dim() == 2 and colors.shape[0] == N) or (colors.dim() == 3 and colors.shape[:2] == (C, N))):
            problems.append(f"colors {tuple(colors.shape)} != [N, D] or [C, N, D] (sh_degree=None)")
    elif not (
        (colors.dim() == 3 and colors.shape[0] == N and colors.shape[2] == 3)
        or (colors.dim() == 4 and colors.shape[:2] == (C, N) and colors.shape[3] == 3)
    ) or (sh_degree + 1) ** 2 > colors.shape[-2]:
        problems.append(f"colors {tuple(colors.shape)} != [N, K>={(sh_degree + 1) ** 2}, 3] SH coefficients")
    if problems:
        raise RasterizationError("rasterization: " + "; ".join(problems))


def _render(
    compositor: Callable, means: Tensor, quats: Optional[Tensor], scales: Optional[Tensor],
    opacities: Tensor, colors: Tensor, viewmats: Tensor, Ks: Tensor, width: int, height: int,
    near_plane: float = 0.01, far_plane: float = 1e10, radius_clip: float = 0.0, eps2d: float = 0.3,
    sh_degree: Optional[int] = None, packed: bool = False, tile_size: int = 16,
    backgrounds: Optional[Tensor] = None, render_mode: str = "RGB", sparse_grad: bool = False,
    absgrad: bool = False, rasterize_mode: str = "classic", channel_chunk: int = 32,
    distributed: bool = False, camera_model: str = "pinhole", covars: Optional[Tensor] = None,
    projector: Callable = project_gaussians,
) -> Tuple[Tensor, Tensor, Dict]:
    if render_mode not in RENDER_MODES:
        raise RasterizationError(f"render_mode {render_mode!r} is not one of {RENDER_MODES}")
    if rasterize_mode not in ("classic", "antialiased"):
        raise RasterizationError(f"rasterize_mode {rasterize_mode!r} is not 'classic' or 'antialiased'")
    if camera_model != "pinhole":
        raise RasterizationError(f"camera_model {camera_model!r}: the CPU rasteriser supports 'pinhole' only")
    if distributed or sparse_grad:
        raise RasterizationError("distributed=True / sparse_grad=True need gsplat's CUDA backend; pass False")
    _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, sh_degree, covars)
    C, N = viewmats.shape[0], means.shape[0]
    proj = projector(
        means, quats, scales, viewmats, Ks, width, height, eps2d=eps2d, near_plane=near_plane,
        far_plane=far_plane, radius_clip=radius_clip,
        calc_compensations=rasterize_mode == "antialiased", covars=covars,
    )
    opac = opacities.expand(C, N)  # [C, N]
    if proj.compensations is not None:
        opac = opac * proj.compensations
    if sh_degree is None:
        feats = colors.expand(C, N, -1) if colors.dim() == 2 else colors  # [C, N, D]
    else:
        feats = sh_colors(sh_degree, colors, means, viewmats, proj.radii)  # [C, N, 3]
    if render_mode in ("RGB+D", "RGB+ED"):
        feats = torch.cat([feats, proj.depths[..., None]], dim=-1)
    elif render_mode in ("D", "ED"):
        feats = proj.depths[..., None]
    if backgrounds is not None and render_mode != "RGB":
        zero = torch.zeros(C, 1, dtype=backgrounds.dtype, device=backgrounds.device)
        backgrounds = zero if render_mode in ("D", "ED") else torch.cat([backgrounds, zero], -1)

    tw, th = math.ceil(width / tile_size), math.ceil(height / tile_size)
    lo, hi = tile_ranges(proj.means2d, proj.radii, tile_size, tw, th)  # [C, N, 2]
    cam_grid = torch.arange(C, device=means.device)[:, None].expand(C, N)
    meta: Dict = {}
    if packed:
        camera_ids, gaussian_ids = torch.nonzero(proj.radii > 0, as_tuple=True)
        pick = lambda x: x[camera_ids, gaussian_ids]  # noqa: E731
        means2d = pick(proj.means2d)  # [nnz, 2], what meta exposes and compositing reads
        splats = Splats(means2d, pick(proj.conics), pick(opac), pick(feats), pick(proj.depths),
                        camera_ids, pick(lo), pick(hi))
        radii, depths, conics, opac_out = pick(proj.radii), splats.depths, splats.conics, splats.opacities
    else:
        camera_ids = gaussian_ids = None
        means2d = proj.means2d  # [C, N, 2]
        flat = lambda x: x.reshape(C * N, *x.shape[2:])  # noqa: E731
        splats = Splats(flat(means2d), flat(proj.conics), flat(opac), flat(feats), flat(proj.depths),
                        flat(cam_grid), flat(lo), flat(hi))
        radii, depths, conics, opac_out = proj.radii, proj.depths, proj.conics, opac
    abs_sink = None
    if absgrad:
        # one extra row receives the (ignored) padding slots of the tile tables
        abs_sink = torch.zeros(splats.means2d.shape[0] + 1, 2, dtype=means2d.dtype, device=means.device)
        means2d.absgrad = abs_sink[:-1].view(means2d.shape)  # filled in place by the backward pass
    render_colors, render_alphas = compositor(splats, C, width, height, tile_size, abs_sink)
    if backgrounds is not None:
        render_colors = render_colors + backgrounds[:, None, None, :] * (1.0 - render_alphas)
    if render_mode in ("ED", "RGB+ED"):
        expected = render_colors[..., -1:] / render_alphas.clamp(min=1e-10)
        render_colors = torch.cat([render_colors[..., :-1], expected], dim=-1)
    meta.update(
        camera_ids=camera_ids, gaussian_ids=gaussian_ids, radii=radii, means2d=means2d,
        depths=depths, conics=conics, opacities=opac_out, tile_width=tw, tile_height=th,
        tiles_per_gauss=(splats.tile_hi - splats.tile_lo).prod(-1).int().reshape(radii.shape),
        width=width, height=height, tile_size=tile_size, n_cameras=C,
    )
    return render_colors, render_alphas, meta


def rasterization(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, colors: Tensor,
                  viewmats: Tensor, Ks: Tensor, width: int, height: int, **kwargs) -> Tuple[Tensor, Tensor, Dict]:
    """`gsplat.rasterization` on the CPU (tile-based); keyword arguments as gsplat's (near_plane,
    far_plane, radius_clip, eps2d, sh_degree, packed=False, tile_size, backgrounds, render_mode,
    absgrad, rasterize_mode, covars, ...; see the module docstring for the differences).

    Returns (render_colors [C, H, W, X], render_alphas [C, H, W, 1], meta) as gsplat does.
    """
    return _render(_composite_tiles, means, quats, scales, opacities, colors, viewmats, Ks,
                   width, height, **kwargs)


def rasterize_dense_reference(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor,
                              colors: Tensor, viewmats: Tensor, Ks: Tensor, width: int, height: int,
                              checkpoint: bool = False, **kwargs) -> Tuple[Tensor, Tensor, Dict]:
    """`rasterization` with every Gaussian tested against every pixel: the slow test oracle.

    Same culling and compositing rules, but no tile lists, no chunking, no early exit, and
    gradients by plain autograd. `checkpoint=True` bounds its memory for large scenes (each
    1024-pixel chunk is recomputed in the backward pass). absgrad is not supported here.
    """
    compositor = functools.partial(_composite_dense, checkpoint=checkpoint)
    return _render(compositor, means, quats, scales, opacities, colors, viewmats, Ks,
                   width, height, **kwargs)
