"""Which samples each rank trains on at each micro-step: a stateless, shardable schedule.

Micro-step ``u`` (``u = step * accumulation + k``) consumes the flat sample indices
``u * G ... u * G + G - 1`` of an endless stream, ``G = per-rank batch x world size``; rank ``r``
takes the ``r``-th block of ``B`` of them. Flat index ``f`` is item ``perm_e[f mod N]`` of epoch
``e = f div N`` (a fresh permutation of the ``N`` training items per epoch). The batch's number
of sources ``M`` (uniform in ``1..max``, the paper's view-count-agnostic training) and its
flip coin come from ``(seed, u)`` too, so every rank agrees on them. Nothing here has state: a
resumed run, or one process doing the whole ``G``, gets exactly the same samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["BatchPlan", "plan_batch", "epoch_permutation"]


@dataclass(frozen=True)
class BatchPlan:
    micro_step: int
    indices: tuple[int, ...]
    """Flat sample indices of this rank's part of the batch."""
    items: tuple[int, ...]
    """Training item of each index."""
    num_sources: int
    flip: bool


def _generator(seed: int, *keys: int) -> torch.Generator:
    state = np.random.SeedSequence([seed, *keys]).generate_state(2, dtype=np.uint32)
    return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))


def epoch_permutation(seed: int, epoch: int, num_items: int) -> torch.Tensor:
    return torch.randperm(num_items, generator=_generator(seed, 7, epoch))


def plan_batch(
    seed: int,
    micro_step: int,
    num_items: int,
    batch_size: int,
    rank: int = 0,
    world_size: int = 1,
    max_sources: int = 7,
    min_sources: int = 1,
    flip_probability: float = 0.5,
) -> BatchPlan:
    """This rank's samples of micro-step ``micro_step`` (see the module docstring)."""
    global_batch = batch_size * world_size
    start = micro_step * global_batch + rank * batch_size
    indices = tuple(range(start, start + batch_size))
    perms: dict[int, torch.Tensor] = {}
    items = []
    for f in indices:
        epoch = f // num_items
        if epoch not in perms:
            perms[epoch] = epoch_permutation(seed, epoch, num_items)
        items.append(int(perms[epoch][f % num_items]))
    gen = _generator(seed, 11, micro_step)
    lo, hi = max(1, min_sources), max(1, max_sources)
    num_sources = int(torch.randint(min(lo, hi), hi + 1, (), generator=gen))
    flip = bool(torch.rand((), generator=gen) < flip_probability)
    return BatchPlan(micro_step, indices, tuple(items), num_sources, flip)
