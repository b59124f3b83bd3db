"""The official optimiser: AdamW in three parameter groups with their own schedules; freezing.

Official ``DepthModel.configure_optimizers`` (three AdamW optimisers, weight decay 1e-4; one
AdamW with three groups is the same update):

| group | modules | lr | schedule |
|---|---|---|---|
| ``matching`` | ``matching_model``, ``cost_volume`` | 1e-4 | x1, x0.1 from step 70000, x0.01 from 80000 |
| ``mono_encoder`` | ``encoder`` (DINOv2) | 5e-6 | linear from x1 to x0.001 over 70000 steps |
| ``decoder`` | ``depth_decoder``, ``cost_volume_net`` | 5e-5 | linear from x1 to x0.001 over 70000 steps |

Steps are optimiser steps. ``decay_steps`` rescales the schedule for shorter runs (the milestones
become ``decay_steps`` and ``8/7 decay_steps``). The learning rate is a pure function of the
step, so a resumed run needs no scheduler state.
"""

from __future__ import annotations

from typing import Iterable

import torch
from torch import nn

from mvsa.training.config import TrainingError

__all__ = ["GROUPS", "FREEZABLE", "freeze", "parameter_groups", "lr_factor", "set_learning_rates"]

GROUPS = {
    "matching": ("matching_model.", "cost_volume."),
    "mono_encoder": ("encoder.",),
    "decoder": ("depth_decoder.", "cost_volume_net."),
}

FREEZABLE = {
    "mono-encoder": ("encoder.",),
    "matching-encoder": ("matching_model.",),
    "cost-volume": ("cost_volume.",),
    "cv-encoder": ("cost_volume_net.",),
    "decoder": ("depth_decoder.",),
}
"""``--freeze`` choices -> the state-dict prefixes they stop training."""


def freeze(model: nn.Module, parts: Iterable[str]) -> list[str]:
    """``requires_grad_(False)`` on the parameters of ``parts`` (names of :data:`FREEZABLE`);
    returns the frozen module prefixes. Frozen modules are kept in eval mode by the trainer, so
    their batch-norm statistics do not move either."""
    prefixes: list[str] = []
    for part in parts:
        if part not in FREEZABLE:
            raise TrainingError(f"--freeze {part!r}: choose from {', '.join(FREEZABLE)}")
        prefixes += FREEZABLE[part]
    for name, param in model.named_parameters():
        if name.startswith(tuple(prefixes)):
            param.requires_grad_(False)
    return prefixes


def parameter_groups(model: nn.Module, lrs: dict[str, float], weight_decay: float) -> list[dict]:
    """AdamW groups of the trainable parameters (groups left empty by freezing are dropped)."""
    groups = []
    for group, prefixes in GROUPS.items():
        params = [p for n, p in model.named_parameters() if n.startswith(prefixes) and p.requires_grad]
        if params:
            groups.append({"params": params, "lr": lrs[group], "base_lr": lrs[group], "name": group,
                           "weight_decay": weight_decay})
    if not groups:
        raise TrainingError("every parameter is frozen: nothing to train (drop some --freeze parts)")
    return groups


def lr_factor(group: str, step: int, decay_steps: int) -> float:
    """The official schedule's multiplier of ``group``'s base learning rate at optimiser step ``step``."""
    if group == "matching":
        if step < decay_steps:
            return 1.0
        return 0.1 if step < decay_steps * 8 / 7 else 0.01
    progress = min(step, decay_steps) / decay_steps
    return 1.0 + (0.001 - 1.0) * progress


def set_learning_rates(optimizer: torch.optim.Optimizer, step: int, decay_steps: int) -> dict[str, float]:
    lrs = {}
    for group in optimizer.param_groups:
        group["lr"] = group["base_lr"] * lr_factor(group["name"], step, decay_steps)
        lrs[group["name"]] = group["lr"]
    return lrs
