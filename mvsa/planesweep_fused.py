"""The plane sweep's inner loop (warp, window statistics, NCC, top-k over sources) as one numba kernel.

Same rules as the PyTorch path of :class:`mvsa.planesweep.PlaneSweep` (``_plane_ncc`` and
``mvsa.planesweep_topk.mean_top_k``): bilinear sampling with border padding at the plane-induced source pixel,
zero-padded ``patch_size`` windows normalised by their pixel count, NCC with the variance floor (less the optional
window-mean term), -1 where the plane point is behind the source or outside it, the mean of the ``top_k`` best
sources. Where PyTorch makes
a dozen passes over [M, h, w] arrays per plane, this walks each (plane, source) once, row by row,
keeping the window sums in a ring of ``patch_size`` rows (a few KB, in L1): ~10x less CPU time.

Window sums and NCC are float64 (running sums in float32 would drift), so the scores agree with the
PyTorch path to its own float32 rounding. Threads take whole planes; each has its own buffers.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True, parallel=True)
def sweep_scores(
    src: np.ndarray,  # [M, h, w] float32 grey sources
    ref: np.ndarray,  # [h, w] float32 grey reference
    mean_r: np.ndarray,  # [h, w] float64 window mean of the reference
    var_r: np.ndarray,  # [h, w] float64 window variance of the reference + variance_eps
    inv_count: np.ndarray,  # [h, w] float64 1 / pixels in the window
    cols: np.ndarray,  # [D, M, 3, w] float64 column part of the homogeneous source pixel (pixel units)
    rows: np.ndarray,  # [D, M, 3, h] float64 row part
    top_k: int,
    size: int,
    variance_eps: float,
    threads: int,  # numba.get_num_threads() (called outside: inside, it would stop the cache)
    out: np.ndarray,  # [D, h, w] float32: mean of the top_k NCCs
    min_seen: int,  # >= 1 and < top_k: mean over the seen ones of the top_k, at least min_seen (-1 pads); 0: off
    mean_weights: np.ndarray,  # [h, w] float64: each NCC less mean_weights * min(|window mean difference| /
    mean_tolerance: float,  # mean_tolerance, 1); [0, 0]: plain NCC
    out_plain: np.ndarray,  # [D, h, w] float32: the same top_k sources' mean NCC without the term ([0, 0, 0]: none)
) -> None:
    num_planes, num_src = cols.shape[0], cols.shape[1]
    height, width = ref.shape
    pad = size // 2
    k = min(top_k, num_src)
    threads = max(1, min(threads, num_planes))
    use_mean = mean_weights.shape[0] == height
    plain = use_mean and out_plain.shape[0] == num_planes
    for t in nb.prange(threads):
        tops = np.empty((height, width, k), np.float32)  # per pixel, the best k so far, sorted
        terms = np.zeros((height, width, k), np.float32)  # their mean terms (use_mean)
        ring = np.zeros((size, 3, width), np.float64)  # horizontal window sums of the last rows
        seen = np.zeros((size, width), np.bool_)  # the plane point is in front of and inside the source
        colsum = np.zeros((3, width), np.float64)
        warped = np.empty(width + size, np.float64)  # one row, zero-padded by pad on both sides
        warped_sq = np.empty(width + size, np.float64)
        warped_ref = np.empty(width + size, np.float64)
        for d in range(t, num_planes, threads):
            tops[:] = -np.inf
            terms[:] = 0.0
            for m in range(num_src):
                ring[:] = 0.0
                colsum[:] = 0.0
                image = src[m]
                for yy in range(height + pad):
                    slot = yy % size
                    for x in range(width):  # the row leaving the window
                        colsum[0, x] -= ring[slot, 0, x]
                        colsum[1, x] -= ring[slot, 1, x]
                        colsum[2, x] -= ring[slot, 2, x]
                    if yy < height:
                        _warp_row(image, ref[yy], cols[d, m], rows[d, m, :, yy], pad, warped, warped_sq,
                                  warped_ref, seen[slot])
                        _window_row(warped, warped_sq, warped_ref, width, size, ring[slot])
                        for x in range(width):
                            colsum[0, x] += ring[slot, 0, x]
                            colsum[1, x] += ring[slot, 1, x]
                            colsum[2, x] += ring[slot, 2, x]
                    else:
                        ring[slot] = 0.0
                    y = yy - pad
                    if y >= 0:
                        if use_mean:
                            _ncc_mean_row(colsum, mean_r[y], var_r[y], inv_count[y], seen[y % size], variance_eps,
                                          mean_weights[y], 1.0 / mean_tolerance, tops[y], terms[y])
                        else:
                            _ncc_row(colsum, mean_r[y], var_r[y], inv_count[y], seen[y % size], variance_eps, tops[y])
            if min_seen < 1 or min_seen >= k:
                for y in range(height):
                    for x in range(width):
                        total = tops[y, x, 0]
                        for j in range(1, k):
                            total += tops[y, x, j]
                        out[d, y, x] = total / k
                        if plain:
                            for j in range(k):
                                total += terms[y, x, j]
                            out_plain[d, y, x] = total / k
            else:  # an unseen source is exactly -1 (NCC with the variance floor is > -1)
                for y in range(height):
                    for x in range(width):
                        total = np.float32(0.0)
                        term_total = np.float32(0.0)
                        count = 0
                        for j in range(k):
                            if tops[y, x, j] > -1.0:
                                total += tops[y, x, j]
                                term_total += terms[y, x, j]
                                count += 1
                        if count < min_seen:
                            total -= np.float32(min_seen - count)
                            count = min_seen
                        out[d, y, x] = total / count
                        if plain:
                            out_plain[d, y, x] = (total + term_total) / count


@nb.njit(cache=True, nogil=True, inline="always")
def _warp_row(image, ref_row, cols, row, pad, warped, warped_sq, warped_ref, seen) -> None:
    """Bilinear border sample of one reference row's plane points (grid_sample, align_corners=False)."""
    height, width = image.shape
    for x in range(pad):
        warped[x] = warped_sq[x] = warped_ref[x] = 0.0
        warped[pad + width + x] = warped_sq[pad + width + x] = warped_ref[pad + width + x] = 0.0
    px_row, py_row, pz_row = row[0], row[1], row[2]
    for x in range(width):
        px = cols[0, x] + px_row
        py = cols[1, x] + py_row
        pz = cols[2, x] + pz_row
        in_front = pz > 1e-6
        z = pz if in_front else 1.0  # behind: the un-divided point is sampled (and masked), as in PyTorch
        u = px / z
        v = py / z
        seen[x] = in_front and u >= 0.0 and u <= width and v >= 0.0 and v <= height
        ix = min(max(u - 0.5, 0.0), width - 1.0)  # +0.5 pixel centres -> indices, border padding
        iy = min(max(v - 0.5, 0.0), height - 1.0)
        x0 = int(math.floor(ix))
        y0 = int(math.floor(iy))
        wx = ix - x0
        wy = iy - y0
        x1 = min(x0 + 1, width - 1)  # its weight is 0 when clipped
        y1 = min(y0 + 1, height - 1)
        top = image[y0, x0] * (1.0 - wx) + image[y0, x1] * wx
        bottom = image[y1, x0] * (1.0 - wx) + image[y1, x1] * wx
        value = top * (1.0 - wy) + bottom * wy
        warped[pad + x] = value
        warped_sq[pad + x] = value * value
        warped_ref[pad + x] = value * ref_row[x]


@nb.njit(cache=True, nogil=True, inline="always")
def _window_row(warped, warped_sq, warped_ref, width, size, out) -> None:
    """Sums over ``size`` consecutive padded values, per channel: out [3, w]."""
    s0 = s1 = s2 = 0.0
    for x in range(size - 1):
        s0 += warped[x]
        s1 += warped_sq[x]
        s2 += warped_ref[x]
    for x in range(width):
        s0 += warped[x + size - 1]
        s1 += warped_sq[x + size - 1]
        s2 += warped_ref[x + size - 1]
        out[0, x] = s0
        out[1, x] = s1
        out[2, x] = s2
        s0 -= warped[x]
        s1 -= warped_sq[x]
        s2 -= warped_ref[x]


@nb.njit(cache=True, nogil=True, inline="always")
def _ncc_row(colsum, mean_r, var_r, inv_count, seen, variance_eps, tops) -> None:
    """NCC of one output row, inserted into the sorted top-k of each pixel, ``tops`` [w, k]."""
    width, k = tops.shape
    for x in range(width):
        if seen[x]:
            mean_s = colsum[0, x] * inv_count[x]
            var_s = max(colsum[1, x] * inv_count[x] - mean_s * mean_s, 0.0) + variance_eps
            ncc = np.float32((colsum[2, x] * inv_count[x] - mean_s * mean_r[x]) / math.sqrt(var_s * var_r[x]))
        else:
            ncc = np.float32(-1.0)
        for j in range(k):  # insertion without branches: the largest k stay, in order
            best = tops[x, j]
            tops[x, j] = max(best, ncc)
            ncc = min(best, ncc)


@nb.njit(cache=True, nogil=True, inline="always")
def _ncc_mean_row(colsum, mean_r, var_r, inv_count, seen, variance_eps, mean_weights, inv_tolerance, tops,
                  terms) -> None:
    """As :func:`_ncc_row` with each NCC less its window-mean term ``mean_weights[x] * min(|mean_s - mean_r| *
    inv_tolerance, 1)``; the terms move with their scores in ``terms`` [w, k]."""
    width, k = tops.shape
    for x in range(width):
        if seen[x]:
            mean_s = colsum[0, x] * inv_count[x]
            var_s = max(colsum[1, x] * inv_count[x] - mean_s * mean_s, 0.0) + variance_eps
            score = (colsum[2, x] * inv_count[x] - mean_s * mean_r[x]) / math.sqrt(var_s * var_r[x])
            # a seen source stays above -1, the mark of an unseen one (min_seen)
            term = np.float32(min(mean_weights[x] * min(abs(mean_s - mean_r[x]) * inv_tolerance, 1.0), score + 0.999))
            ncc = np.float32(score) - term
        else:
            ncc = np.float32(-1.0)
            term = np.float32(0.0)
        if ncc <= tops[x, k - 1]:  # most sources after the first few: not among the best k
            continue
        j = k - 1  # insertion from the end, the terms with their scores
        while j > 0 and ncc > tops[x, j - 1]:
            tops[x, j] = tops[x, j - 1]
            terms[x, j] = terms[x, j - 1]
            j -= 1
        tops[x, j] = ncc
        terms[x, j] = term
