"""The PyTorch path's per-plane helpers of :class:`mvsa.planesweep.PlaneSweep` (the fallback where numba is
missing): reusable buffers and the mean of the best ``top_k`` sources' NCC per pixel."""

from __future__ import annotations

import math

import torch


class SweepBuffers:
    """The per-plane working arrays of one sweep, allocated once and reused for every plane."""

    def __init__(self, num_src: int, height: int, width: int, top_k: int) -> None:
        self.p = torch.empty(num_src, 3, height, width)  # homogeneous source pixels (scaled x, y; z)
        self.grid = torch.empty(num_src, height, width, 2)
        self.products = torch.empty(2, num_src, height, width)  # warped^2, warped * ref
        self.sums = torch.empty(3, num_src, height, width)  # window sums -> mean, variance, NCC
        self.outside = torch.empty(num_src, height, width, dtype=torch.bool)
        self.tops = [torch.empty(height, width) for _ in range(top_k)]
        self.spare = torch.empty(height, width)


def mean_top_k_with_terms(ncc: torch.Tensor, terms: torch.Tensor, top_k: int, out: torch.Tensor,
                          out_plain: torch.Tensor, min_seen: int = 0) -> None:
    """:func:`mean_top_k` of ``ncc`` [M, h, w] (the scores less their window-mean ``terms`` [M, h, w]) into ``out``
    [h, w], and the same sources' scores without the terms into ``out_plain``."""
    best, index = ncc.topk(min(top_k, ncc.shape[0]), dim=0)  # [k, h, w]
    best_terms = terms.gather(0, index)
    if 1 <= min_seen < best.shape[0]:
        seen = best > -1.0  # an unseen source is exactly -1
        count = seen.sum(0).clamp_min(min_seen)
        total = torch.where(seen, best, torch.zeros_like(best)).sum(0) - (min_seen - seen.sum(0)).clamp_min(0)
        torch.div(total, count, out=out)
        torch.div(total + torch.where(seen, best_terms, torch.zeros_like(best_terms)).sum(0), count, out=out_plain)
        return
    torch.mean(best, dim=0, out=out)
    torch.mean(best + best_terms, dim=0, out=out_plain)


def mean_top_k(ncc: torch.Tensor, top_k: int, out: torch.Tensor, buf: SweepBuffers, min_seen: int = 0) -> None:
    """Mean over the ``top_k`` largest of ``ncc`` [M, h, w] along M, into ``out`` [h, w] (with ``min_seen``:
    over the seen ones among them, at least ``min_seen``; see ``PlaneSweepConfig.min_seen``).

    An insertion network of max/min on [h, w] slices (2 top_k - 1 ops per source) instead of
    ``topk``, which is several times slower on CPU for these shapes; ``ncc`` is overwritten.
    """
    num_src = ncc.shape[0]
    if 1 <= min_seen < min(top_k, num_src):
        best = ncc.topk(min(top_k, num_src), dim=0).values  # [k, h, w]
        seen = best > -1.0  # an unseen source is exactly -1
        count = seen.sum(0)
        total = torch.where(seen, best, torch.zeros_like(best)).sum(0) - (min_seen - count).clamp_min(0)
        torch.div(total, count.clamp_min(min_seen), out=out)
        return
    if top_k >= num_src:
        torch.mean(ncc, dim=0, out=out)
        return
    tops = buf.tops
    for t in tops:
        t.fill_(-math.inf)
    for m in range(num_src):
        x = ncc[m]
        for j in range(top_k - 1):
            torch.maximum(tops[j], x, out=buf.spare)
            torch.minimum(tops[j], x, out=x)  # what falls to the next level
            tops[j], buf.spare = buf.spare, tops[j]
        torch.maximum(tops[-1], x, out=tops[-1])
    out.copy_(tops[0])
    for t in tops[1:]:
        out.add_(t)
    out.div_(top_k)
