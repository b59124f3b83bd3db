"""Sharding `mvsa_splat precompute` over torchrun ranks (gloo on CPU, nccl on CUDA).

``torchrun --nproc-per-node N -m mvsa_splat precompute ...`` (or multi-node torchrun) sets
``WORLD_SIZE``/``RANK``/``LOCAL_RANK``; each rank takes a contiguous block of the frames (so the
frames it uses as sources are mostly its own and its feature cache stays warm), writes its own
files and its own shard index; rank 0 merges the index at the end. Without those variables
everything runs in one process and no process group is created.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class RankInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def rank_from_env() -> RankInfo:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", str(rank)))
    if not 0 <= rank < max(world, 1):
        raise ValueError(f"RANK={rank} is outside WORLD_SIZE={world}; launch through torchrun")
    return RankInfo(rank=rank, world_size=max(world, 1), local_rank=local)


def setup(device: str, timeout_hours: float = 12.0) -> RankInfo:
    """Join the process group when launched by torchrun; returns this process's rank.

    The timeout is long because the barrier between the two phases waits for the slowest rank's
    whole first phase (hours for a big capture on CPUs).
    """
    info = rank_from_env()
    if not info.distributed:
        return info
    if device.startswith("cuda"):
        torch.cuda.set_device(info.local_rank)
        backend = "nccl"
    else:
        backend = "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, timeout=timedelta(hours=timeout_hours))
    return info


def rank_device(device: str, info: RankInfo) -> str:
    """``cuda`` -> ``cuda:<local rank>`` under torchrun; anything else unchanged."""
    if device == "cuda" and info.distributed:
        return f"cuda:{info.local_rank}"
    return device


def barrier(info: RankInfo) -> None:
    if info.distributed and dist.is_initialized():
        if dist.get_backend() == "nccl":
            dist.barrier(device_ids=[torch.cuda.current_device()])
        else:
            dist.barrier()


def all_ok(info: RankInfo, ok: bool) -> bool:
    """True on every rank only when ``ok`` on every rank (so that one rank's failure stops all)."""
    if not (info.distributed and dist.is_initialized()):
        return ok
    device = torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else "cpu"
    flag = torch.tensor([0 if ok else 1], dtype=torch.int32, device=device)
    dist.all_reduce(flag, op=dist.ReduceOp.SUM)
    return int(flag.item()) == 0


def shard(items: list, info: RankInfo) -> list:
    """This rank's contiguous block of ``items`` (sizes differ by at most one)."""
    n, world = len(items), info.world_size
    start = (n * info.rank) // world
    stop = (n * (info.rank + 1)) // world
    return items[start:stop]


def teardown(info: RankInfo) -> None:
    if info.distributed and dist.is_initialized():
        dist.destroy_process_group()
