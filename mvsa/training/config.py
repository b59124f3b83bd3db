"""Settings of a training run (a tyro-ready dataclass; ``mvsa_splat train-mvsa`` adds the data).

Defaults are the official MVSAnywhere recipe where it has one (``options.py`` and
``configs/models/mvsanywhere_model.yaml`` of nianticlabs/mvsanywhere): AdamW, weight decay 1e-4,
learning rates 1e-4 / 5e-6 / 5e-5, schedule over 70000 steps, gradient accumulation 2, 7 sources,
16-bit precision on GPUs, 640x480. The official run used batch 16 per GPU on two A100s.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional, Tuple

__all__ = ["TrainConfig", "TrainingError", "RESUME_KEYS"]


class TrainingError(ValueError):
    """A run that cannot start or continue (the message names the option and the fix)."""

FreezePart = Literal["mono-encoder", "matching-encoder", "cost-volume", "cv-encoder", "decoder"]


@dataclass
class TrainConfig:
    output: Path = Path("outputs/train-mvsa")
    """Run folder: checkpoints/, model.ckpt (final weights, `mvsa.load_model`), metrics.jsonl,
    tensorboard/, train_summary.json. A folder with checkpoints is resumed from the newest."""
    kind: Optional[Literal["hero", "dot", "tiny"]] = None
    """Architecture (configs/mvsa_<kind>.yaml); default: that of --init, else hero."""
    init: Optional[Path] = None
    """Start from these weights (official mvsanywhere_hero.ckpt / _dot.ckpt, or ours) to fine-tune;
    default: random initialisation."""
    resolution: Optional[str] = None
    """Model input WxH, multiples of 16 (e.g. 640x480); default: the kind's (hero/dot 640x480, tiny
    128x96) or the size --init was trained at."""
    max_steps: int = 1000
    """Optimiser steps to train (a resumed run continues up to this many)."""
    time_budget_minutes: Optional[float] = None
    """Stop (with a checkpoint, validation and model.ckpt) once training has run this long; None = no limit."""
    batch_size: int = 2
    """References per micro-batch on each rank (official: 16 per GPU)."""
    grad_accumulation: int = 2
    """Micro-batches per optimiser step (official: 2)."""
    num_sources: int = 7
    """Most source views per reference; each batch draws its count uniformly in
    [min-sources, num-sources] (view-count-agnostic training)."""
    min_sources: int = 1
    """Fewest source views per batch."""
    lr: float = 1e-4
    """Learning rate of the matching encoder and the cost volume (official 1e-4)."""
    lr_mono_encoder: float = 5e-6
    """Learning rate of the DINOv2 mono encoder (official 5e-6)."""
    lr_decoder: float = 5e-5
    """Learning rate of the cost-volume ViT and the DPT decoder (official 5e-5)."""
    weight_decay: float = 1e-4
    """AdamW weight decay of every group (official 1e-4)."""
    adam_eps: float = 1e-8
    """AdamW epsilon (official: PyTorch's default 1e-8)."""
    lr_decay_steps: int = 70000
    """Schedule length: the ViT/decoder rates fall linearly to 0.001x over it, the matching rate
    drops to 0.1x after it and 0.01x after 8/7 of it (official 70000; use ~max-steps for short runs)."""
    freeze: Tuple[FreezePart, ...] = ()
    """Parts that do not train (their BN statistics stay too), e.g. --freeze mono-encoder."""
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    """bf16 autocast (geometry and the DPT head stay fp32) or fp32; auto = bf16 on CUDA, fp32 on CPU."""
    gradient_checkpointing: bool = False
    """Recompute the ViT blocks in the backward pass (less GPU memory, ~30 % more compute)."""
    batch_norm: Literal["train", "frozen"] = "train"
    """Matching-encoder batch norm: train (official; each frame normalised by its own statistics,
    running statistics updated) or frozen (eval mode; one batched encoder call)."""
    flip_probability: float = 0.5
    """Chance per batch that the image-prior branch sees mirrored images (official 0.5)."""
    augment: bool = True
    """Random resized crops and colour jitter (official values, mvsa.training.augment)."""
    seed: int = 0
    """Seed of the initialisation, the data order and every augmentation."""
    device: str = "cpu"
    """cpu or cuda (under torchrun cuda means cuda:LOCAL_RANK)."""
    val_every: int = 500
    """Validate on the held-out frames every this many steps (and at the start and the end); 0 = never."""
    val_frames: int = 16
    """Held-out frames used per validation (spread over all of them)."""
    val_previews: int = 4
    """Depth previews logged per validation."""
    checkpoint_every: int = 500
    """Write a resumable checkpoint every this many steps (and at the end)."""
    keep_checkpoints: int = 3
    """Newest step checkpoints kept (0 = all)."""
    log_every: int = 10
    """Log the losses every this many steps."""
    overwrite: bool = False
    """Delete an earlier run in --output (checkpoints, logs) and start again."""
    num_threads: Optional[int] = None
    """torch CPU threads (default: torch's choice)."""
    loader_threads: int = 0
    """Threads that build the next micro-batch while the network runs (0 = inline)."""
    tensorboard: bool = True
    """Write TensorBoard logs (metrics.jsonl is always written)."""


RESUME_KEYS = (
    "kind", "resolution", "batch_size", "grad_accumulation", "num_sources", "min_sources", "lr",
    "lr_mono_encoder", "lr_decoder", "weight_decay", "adam_eps", "lr_decay_steps", "freeze", "batch_norm",
    "flip_probability", "augment", "seed", "world_size", "data",
)
"""Settings a resumed run must share with the checkpoint (the data schedule depends on them)."""
