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
