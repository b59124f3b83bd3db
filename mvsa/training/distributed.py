"""torchrun for training: the process group, the rank's device, DDP, reductions for logging.

``torchrun --nproc-per-node N -m mvsa_splat train-mvsa ...`` (or multi-node torchrun) sets
``WORLD_SIZE``/``RANK``/``LOCAL_RANK``; without them one process trains and no group is created.
nccl on CUDA, gloo on CPU. (The same rules as ``mvsa_splat.precompute.distributed``, which
``mvsa/`` cannot import.)
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist
from torch import nn

__all__ = ["Rank", "setup", "wrap", "mean_over_ranks", "barrier", "teardown"]


@dataclass(frozen=True)
class Rank:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: str = "cpu"

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def setup(device: str, timeout_minutes: float = 60.0) -> Rank:
    """Join torchrun's process group (if launched by it); ``cuda`` becomes ``cuda:LOCAL_RANK``."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", str(rank)))
    if world > 1 and not 0 <= rank < world:
        raise ValueError(f"RANK={rank} is outside WORLD_SIZE={world}; launch through torchrun")
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError("--device cuda: no CUDA device is visible; use --device cpu")
        if world > 1 or device == "cuda":
            device = f"cuda:{local}" if world > 1 else "cuda:0" if device == "cuda" else device
        torch.cuda.set_device(torch.device(device))
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if device.startswith("cuda") else "gloo"
        # rank 0 validates and writes checkpoints while the others wait in the next all-reduce
        dist.init_process_group(backend=backend, timeout=timedelta(minutes=timeout_minutes))
    return Rank(rank=rank, world_size=max(world, 1), local_rank=local, device=device)


def wrap(module: nn.Module, info: Rank) -> nn.Module:
    """DistributedDataParallel around ``module`` when there are several ranks."""
    if not info.distributed:
        return module
    from torch.nn.parallel import DistributedDataParallel

    ids = [torch.device(info.device).index] if info.device.startswith("cuda") else None
    return DistributedDataParallel(module, device_ids=ids, find_unused_parameters=False)


def mean_over_ranks(values: dict[str, float], info: Rank) -> dict[str, float]:
    """Each value averaged over the ranks (for logging; every rank must call it)."""
    if not info.distributed or not values:
        return values
    keys = sorted(values)
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=info.device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return {k: float(v) / info.world_size for k, v in zip(keys, t.tolist())}


def barrier(info: Rank) -> None:
    if info.distributed and dist.is_initialized():
        if dist.get_backend() == "nccl":
            dist.barrier(device_ids=[torch.cuda.current_device()])
        else:
            dist.barrier()


def teardown(info: Rank) -> None:
    if info.distributed and dist.is_initialized():
        dist.destroy_process_group()
