"""numba kernels of :mod:`mvsa.classical_segments`: connected components and geodesic label growth.

The PyTorch versions are data-parallel rounds over the whole image (min-label propagation, one pixel of growth
per round), which is what a GPU wants but costs a CPU hundreds of full-image passes on a large face. These
walk each pixel a few times (union-find; a breadth-first front) and give exactly the same labels, so
:mod:`mvsa.classical_segments` uses them for CPU tensors where numba is installed (the same compiled path as
:mod:`mvsa.planesweep_fused` and the rasteriser) and keeps the PyTorch rounds everywhere else.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def _root(parent: np.ndarray, x: int) -> int:
    while parent[x] != x:
        parent[x] = parent[parent[x]]  # path halving
        x = parent[x]
    return x


@nb.njit(cache=True, nogil=True)
def components(right: np.ndarray, down: np.ndarray, out: np.ndarray) -> None:
    """Component ids 0..K-1 in order of first pixel into ``out`` [H, W] int64, from the links ``right``
    [H, W - 1] and ``down`` [H - 1, W] (bool). A component's root is its smallest pixel index."""
    height, width = out.shape
    parent = np.arange(height * width)
    for y in range(height):
        for x in range(width):
            p = y * width + x
            if x + 1 < width and right[y, x]:
                a, b = _root(parent, p), _root(parent, p + 1)
                if a != b:
                    parent[max(a, b)] = min(a, b)
            if y + 1 < height and down[y, x]:
                a, b = _root(parent, p), _root(parent, p + width)
                if a != b:
                    parent[max(a, b)] = min(a, b)
    ids = np.full(height * width, -1, np.int64)
    count = 0
    for p in range(height * width):  # the root comes first in its component
        r = _root(parent, p)
        if ids[r] < 0:
            ids[r] = count
            count += 1
        out.flat[p] = ids[r]


@nb.njit(cache=True, nogil=True)
def grow_labels(labels: np.ndarray, region: np.ndarray, max_rounds: int) -> None:
    """``mvsa.classical_segments.propagate_labels`` in place on ``labels`` [H, W] int64: breadth-first from the
    labelled pixels, one front per round; a pixel reached in a round takes the largest label among its labelled
    4-neighbours of the same ``region`` id."""
    height, width = labels.shape
    n = height * width
    flat = labels.reshape(n)
    reg = region.reshape(n)
    front = np.empty(n, np.int64)
    size = 0
    for p in range(n):
        if flat[p] >= 0:
            front[size] = p
            size += 1
    nxt = np.empty(n, np.int64)
    best = np.full(n, -1, np.int64)
    queued = np.zeros(n, np.bool_)
    for _ in range(max_rounds):
        count = 0
        for i in range(size):
            p = front[i]
            y, x = p // width, p % width
            for k in range(4):
                if k == 0:
                    if x + 1 >= width:
                        continue
                    q = p + 1
                elif k == 1:
                    if x == 0:
                        continue
                    q = p - 1
                elif k == 2:
                    if y + 1 >= height:
                        continue
                    q = p + width
                else:
                    if y == 0:
                        continue
                    q = p - width
                if flat[q] >= 0 or reg[q] != reg[p]:
                    continue
                if flat[p] > best[q]:
                    best[q] = flat[p]
                if not queued[q]:
                    queued[q] = True
                    nxt[count] = q
                    count += 1
        if count == 0:
            break
        for i in range(count):
            flat[nxt[i]] = best[nxt[i]]
        front, nxt = nxt, front
        size = count


@nb.njit(cache=True, nogil=True, parallel=True)
def visible_costs(
    image: np.ndarray,  # [3, h, w] float32 reference colours
    src: np.ndarray,  # [M, 3, hs, ws] float32 source colours
    A: np.ndarray,  # [M, h, w, 3] float32 (mvsa.classical_select.depth_warp)
    b: np.ndarray,  # [M, 3] float32
    depths: np.ndarray,  # [K, h, w] float32 candidate depths / unit (<= 0 = none)
    src_depth: np.ndarray,  # [M, hd, wd] float32 the sources' depths / unit (0 = none); ignored without votes
    votes: bool,
    truncation: float,
    rel_tol: float,
    far_ratio: float,
    out: np.ndarray,  # [K, M, h, w] float32 per-source cost (NaN = not seen, inf = no depth)
    agree: np.ndarray,  # [K, h, w] int32
    against: np.ndarray,  # [K, h, w] int32
    hidden_all: np.ndarray,  # [K, h, w] bool
) -> None:
    """``mvsa.classical_select.visible_source_costs`` walking each (candidate, pixel) once over the sources:
    the same projection, bilinear colour (grid_sample's zero padding, +0.5 pixel centres) and nearest depth
    (round half to even, as grid_sample), in float32."""
    num, height, width = depths.shape
    num_src, _, hs, ws = src.shape
    hd, wd = src_depth.shape[1], src_depth.shape[2]
    sx, sy = wd / ws, hd / hs
    for row in nb.prange(num * height):
        k, y = row // height, row % height
        for x in range(width):
            d = depths[k, y, x]
            valid = d > 0
            if not valid:
                for m in range(num_src):
                    out[k, m, y, x] = np.inf
                agree[k, y, x] = 0
                against[k, y, x] = 0
                hidden_all[k, y, x] = False
                continue
            n_agree, n_against, any_seen, any_hidden = 0, 0, False, False
            for m in range(num_src):
                p0 = d * A[m, y, x, 0] + b[m, 0]
                p1 = d * A[m, y, x, 1] + b[m, 1]
                z = d * A[m, y, x, 2] + b[m, 2]
                if z > 1e-9:
                    u, v = p0 / z, p1 / z
                else:
                    u, v = p0, p1
                seen = (z > 0) and (u >= 0) and (u <= ws) and (v >= 0) and (v <= hs)
                if not seen:
                    out[k, m, y, x] = np.nan
                    continue
                if votes:
                    ix = int(np.rint(u * sx - 0.5))
                    iy = int(np.rint(v * sy - 0.5))
                    measured = src_depth[m, iy, ix] if (0 <= ix < wd and 0 <= iy < hd) else 0.0
                    if measured > 0:
                        if abs(measured - z) < rel_tol * z:
                            n_agree += 1
                        if measured > (1.0 + rel_tol) * z:
                            n_against += 1
                        if measured < (1.0 - rel_tol) * z:
                            if measured < far_ratio * z:
                                any_hidden = True
                            out[k, m, y, x] = np.nan
                            continue
                any_seen = True
                fx, fy = u - 0.5, v - 0.5
                x0, y0 = int(np.floor(fx)), int(np.floor(fy))
                wx, wy = fx - x0, fy - y0
                diff = 0.0
                for c in range(3):
                    value = 0.0
                    for dy in range(2):
                        yy = y0 + dy
                        if yy < 0 or yy >= hs:
                            continue
                        wgt_y = wy if dy else 1.0 - wy
                        for dx in range(2):
                            xx = x0 + dx
                            if xx < 0 or xx >= ws:
                                continue
                            value += (wx if dx else 1.0 - wx) * wgt_y * src[m, c, yy, xx]
                    diff = max(diff, abs(value - image[c, y, x]))
                out[k, m, y, x] = min(diff, truncation)
            agree[k, y, x] = n_agree
            against[k, y, x] = n_against
            hidden_all[k, y, x] = any_hidden and not any_seen
