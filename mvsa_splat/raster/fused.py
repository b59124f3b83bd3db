"""Numba kernels of the CPU tile rasteriser: tile binning and compositing, forward and backward.

The same rules as the pure-PyTorch compositor in `tiles.py` (and gsplat's CUDA kernels): every
Gaussian is composited into every pixel of every tile of its 3-sigma box, front to back by depth;
alpha = min(0.999, o * exp(-sigma)), alphas <= 1/255 skipped, and a pixel stops before the Gaussian
that would take its transmittance to <= 1e-4. Where the PyTorch path works on chunks of 32 Gaussians
of 256-tile batches (and recomputes each chunk backwards), these loops walk each tile's list once per
pixel and stop at the tile's last live pixel, as gsplat's CUDA threads do; tiles run in parallel.

Arrays come in as float64 whatever the render's dtype (one compiled signature per kernel), so
float32 renders are float64 renders rounded once. The backward pass recovers each transmittance by dividing
the final one by (1 - alpha) back to front (gsplat's scheme); in float64 that loses ~1e-16 per step.
Gradients of a Gaussian are summed per tile and added into one buffer per thread, so threads never
write the same memory.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

ALPHA_MIN = 1.0 / 255.0  # as tiles.ALPHA_MIN (not imported: this module must stay importable alone)
ALPHA_MAX = 0.999
T_MIN = 1e-4
# Beyond log(255 o) + this, alpha <= 1/255 for sure and exp() is not evaluated at all.
SIGMA_MARGIN = 1e-6
ROW_MARGIN = 1e-3  # pixels; float64 rounding of the chord is ~1e-12
N_GRAD = 6  # per-Gaussian gradient slots before the features: mean x, y; conic a, b, c; opacity


@nb.njit(cache=True, nogil=True)
def bin_tiles(order, lo, hi, camera_ids, n_tiles_cam, tile_width, n_tiles):  # pragma: no cover - jitted
    """CSR tile lists: offsets [n_tiles + 1] and splat ids [I] (int32), each tile's ids front to
    back. order [M] is the splats sorted by depth (stable); lo / hi [M, 2] half-open tile boxes."""
    counts = np.zeros(n_tiles + 1, np.int64)
    for s in range(order.shape[0]):
        base = camera_ids[s] * n_tiles_cam
        for ty in range(lo[s, 1], hi[s, 1]):
            for tx in range(lo[s, 0], hi[s, 0]):
                counts[base + ty * tile_width + tx + 1] += 1
    offsets = np.cumsum(counts)
    cursor = offsets[:-1].copy()
    ids = np.empty(offsets[-1], np.int32)
    for k in range(order.shape[0]):
        s = order[k]
        base = camera_ids[s] * n_tiles_cam
        for ty in range(lo[s, 1], hi[s, 1]):
            for tx in range(lo[s, 0], hi[s, 0]):
                t = base + ty * tile_width + tx
                ids[cursor[t]] = s
                cursor[t] += 1
    return offsets, ids


@nb.njit(cache=True, parallel=True, nogil=True)
def splat_params(means2d, conics, opacities):  # pragma: no cover - jitted
    """[M, 9] float64 per splat: mx, my, conic a, b, c, opacity, sigma_cut, row_reach, exp(-a).

    sigma_cut = log(255 o) (+ margin): beyond it alpha <= 1/255; -1 when the splat can never
    reach 1/255. row_reach = the ellipse sigma = sigma_cut's half height in pixels."""
    M = means2d.shape[0]
    out = np.empty((M, 9))
    for g in nb.prange(M):
        o = np.float64(opacities[g])
        a, b, c = np.float64(conics[g, 0]), np.float64(conics[g, 1]), np.float64(conics[g, 2])
        det = a * c - b * b
        cut = math.log(255.0 * o) + SIGMA_MARGIN if o > ALPHA_MIN and a > 0.0 and det > 0.0 else -1.0
        out[g, 0], out[g, 1] = means2d[g, 0], means2d[g, 1]
        out[g, 2], out[g, 3], out[g, 4], out[g, 5], out[g, 6] = a, b, c, o, cut
        out[g, 7] = math.sqrt(2.0 * cut * a / det) if cut >= 0.0 else 0.0
        out[g, 8] = math.exp(-a) if cut >= 0.0 else 0.0
    return out


@nb.njit(cache=True, inline="always")
def _rows(params, g, y0, h):  # pragma: no cover - jitted
    """Tile rows [iy0, iy1) that splat g's ellipse sigma = sigma_cut can reach (ROW_MARGIN wider)."""
    reach, my = params[g, 7] + ROW_MARGIN, params[g, 1] - y0 - 0.5
    return max(0, int(math.ceil(my - reach))), min(h, int(math.floor(my + reach)) + 1)


@nb.njit(cache=True, inline="always")
def _row_span(dy, mx, a, b, c, cut, x0, w):  # pragma: no cover - jitted
    """Columns [ix0, ix1) of a tile row at offset dy whose pixels can have sigma <= cut: the
    chord of the ellipse 0.5 (a dx^2 + 2 b dx dy + c dy^2) = cut, widened by ROW_MARGIN pixels so
    that rounding never drops a pixel (each pixel is still tested exactly). Empty: ix0 >= ix1.
    The conic is positive definite (splat_params gives the others no sigma_cut)."""
    disc = b * b * dy * dy - a * (c * dy * dy - 2.0 * cut)
    if disc < 0.0:
        return 0, 0
    r = math.sqrt(disc) / a
    centre = mx - b * dy / a - x0 - 0.5  # the chord's centre, in column units
    ix0 = max(0, int(math.ceil(centre - r - ROW_MARGIN)))
    ix1 = min(w, int(math.floor(centre + r + ROW_MARGIN)) + 1)
    return ix0, ix1


@nb.njit(cache=True, inline="always")
def _row_start(dx, dy, a, b, c, o, n):  # pragma: no cover - jitted
    """(o exp(-sigma), exp(-(sigma' - sigma))) at the first pixel dx of a row of n pixels: along
    the row sigma grows by a dx + a / 2 + b dy from one pixel to the next, and that step by a,
    so o exp(-sigma) walks the row with two multiplications per pixel (exp(-a) the second
    factor). Inside the chord sigma stays in [0, cut], so no factor overflows; ~1e-15 drift
    over a row. Rows of one pixel need no step (0)."""
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    return o * math.exp(-sigma), (math.exp(-(a * dx + 0.5 * a + b * dy)) if n > 1 else 0.0)


@nb.njit(cache=True, inline="always")
def _tile_box(t, n_tiles_cam, tile_width, tile_size, width, height):  # pragma: no cover - jitted
    """(camera, x0, y0, w, h) of tile t: its first pixel and its size inside the image."""
    cam, local = t // n_tiles_cam, t % n_tiles_cam
    x0, y0 = (local % tile_width) * tile_size, (local // tile_width) * tile_size
    return cam, x0, y0, min(tile_size, width - x0), min(tile_size, height - y0)


@nb.njit(cache=True, parallel=True, nogil=True)
def composite_forward(offsets, ids, params, features, width, height, tile_size,
                      tile_width, n_tiles_cam, colour, trans, last):  # pragma: no cover - jitted
    """Fills colour [C, H, W, D] (zeros in), trans [C, H, W] float64 (ones in) and last [C, H, W]
    int32 (zeros in: 1 + the list position of each pixel's last composited Gaussian)."""
    D = features.shape[1]
    for t in nb.prange(offsets.shape[0] - 1):
        start, end = offsets[t], offsets[t + 1]
        if start == end:
            continue
        cam, x0, y0, w, h = _tile_box(t, n_tiles_cam, tile_width, tile_size, width, height)
        P = w * h
        T = np.ones(P)
        acc = np.zeros((P, D))
        n_last = np.zeros(P, np.int32)
        live = np.ones(P, np.bool_)
        n_live = P
        for k in range(start, end):
            g = ids[k]
            mx, my, a, b, c, o, cut = params[g, 0], params[g, 1], params[g, 2], params[g, 3], params[g, 4], \
                params[g, 5], params[g, 6]
            if cut < 0.0:
                continue
            iy0, iy1 = _rows(params, g, y0, h)
            step_a = params[g, 8]
            for iy in range(iy0, iy1):
                dy = y0 + iy + 0.5 - my
                ix0, ix1 = _row_span(dy, mx, a, b, c, cut, x0, w)
                if ix0 >= ix1:
                    continue
                e, f = _row_start(x0 + ix0 + 0.5 - mx, dy, a, b, c, o, ix1 - ix0)
                for ix in range(ix0, ix1):
                    p = iy * w + ix
                    alpha = min(ALPHA_MAX, e)
                    e *= f
                    f *= step_a
                    if not live[p] or alpha <= ALPHA_MIN:
                        continue
                    t_next = T[p] * (1.0 - alpha)
                    if t_next <= T_MIN:
                        live[p] = False
                        n_live -= 1
                        continue
                    weight = alpha * T[p]
                    for d in range(D):
                        acc[p, d] += weight * features[g, d]
                    T[p] = t_next
                    n_last[p] = k - start + 1
            if n_live == 0:
                break
        for p in range(P):
            y, x = y0 + p // w, x0 + p % w
            trans[cam, y, x] = T[p]
            last[cam, y, x] = n_last[p]
            for d in range(D):
                colour[cam, y, x, d] = acc[p, d]


@nb.njit(cache=True, parallel=True, nogil=True)
def composite_backward(offsets, ids, params, features, width, height, tile_size,
                       tile_width, n_tiles_cam, trans, last, g_colour, g_trans, grads,
                       with_abs):  # pragma: no cover - jitted
    """Adds dL/d(means2d, conics, opacities, features) and, with_abs, the per-pixel absolute
    means2d gradients into grads [threads, M, N_GRAD + D (+ 2)] (zeros in), from dL/dcolour
    [C, H, W, D] and dL/dtrans [C, H, W]; trans and last as composite_forward left them."""
    D = features.shape[1]
    for t in nb.prange(offsets.shape[0] - 1):
        start = offsets[t]
        if start == offsets[t + 1]:
            continue
        tid = nb.get_thread_id()
        cam, x0, y0, w, h = _tile_box(t, n_tiles_cam, tile_width, tile_size, width, height)
        P = w * h
        T = np.empty(P)
        tail = np.empty(P)  # dL/dT_final * T_final: reaches every alpha as -tail / (1 - alpha)
        later = np.zeros(P)  # sum over the later Gaussians j of w_j (G . c_j)
        G = np.empty((P, D))
        n_last = np.empty(P, np.int32)
        k_end = 0
        for p in range(P):
            y, x = y0 + p // w, x0 + p % w
            T[p] = trans[cam, y, x]
            tail[p] = g_trans[cam, y, x] * T[p]
            n_last[p] = last[cam, y, x]
            k_end = max(k_end, n_last[p])
            for d in range(D):
                G[p, d] = g_colour[cam, y, x, d]
        g_feat = np.empty(D)
        for k in range(k_end - 1, -1, -1):
            g = ids[start + k]
            mx, my, a, b, c, o, cut = params[g, 0], params[g, 1], params[g, 2], params[g, 3], params[g, 4], \
                params[g, 5], params[g, 6]
            if cut < 0.0:
                continue
            iy0, iy1 = _rows(params, g, y0, h)
            g_mx = g_my = g_a = g_b = g_c = g_o = abs_x = abs_y = 0.0
            g_feat[:] = 0.0
            hit = False
            step_a = params[g, 8]
            for iy in range(iy0, iy1):
                dy = y0 + iy + 0.5 - my
                ix0, ix1 = _row_span(dy, mx, a, b, c, cut, x0, w)
                if ix0 >= ix1:
                    continue
                e, f = _row_start(x0 + ix0 + 0.5 - mx, dy, a, b, c, o, ix1 - ix0)
                for ix in range(ix0, ix1):
                    p = iy * w + ix
                    raw = e
                    e *= f
                    f *= step_a
                    alpha = min(ALPHA_MAX, raw)
                    if k >= n_last[p] or alpha <= ALPHA_MIN:
                        continue
                    dx = x0 + ix + 0.5 - mx
                    hit = True
                    one_minus = 1.0 - alpha
                    T[p] /= one_minus  # the transmittance in front of this Gaussian
                    weight = alpha * T[p]
                    gc = 0.0
                    for d in range(D):
                        gc += G[p, d] * features[g, d]
                        g_feat[d] += weight * G[p, d]
                    wgc = weight * gc
                    # dL/dsigma = -alpha dL/dalpha; zero where alpha is clamped at ALPHA_MAX
                    g_sigma = 0.0 if raw > ALPHA_MAX else alpha / one_minus * (later[p] + tail[p]) - wgc
                    later[p] += wgc
                    g_a += 0.5 * g_sigma * dx * dx
                    g_b += g_sigma * dx * dy
                    g_c += 0.5 * g_sigma * dy * dy
                    g_o -= g_sigma
                    ax, ay = (a * dx + b * dy) * g_sigma, (b * dx + c * dy) * g_sigma
                    g_mx -= ax
                    g_my -= ay
                    if with_abs:
                        abs_x += abs(ax)
                        abs_y += abs(ay)
            if not hit:
                continue
            out = grads[tid, g]
            out[0] += g_mx
            out[1] += g_my
            out[2] += g_a
            out[3] += g_b
            out[4] += g_c
            out[5] += g_o / max(o, 1e-30)  # dL/do = -dL/dsigma / o (alpha = o exp(-sigma))
            for d in range(D):
                out[N_GRAD + d] += g_feat[d]
            if with_abs:
                out[N_GRAD + D] += abs_x
                out[N_GRAD + D + 1] += abs_y
