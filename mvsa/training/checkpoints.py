"""Training checkpoints: our weights format plus what a resumed run needs.

A file is :func:`mvsa.checkpoint.save_model`'s payload (``format: "mvsa-splat"``, ``kind``,
``resolution``, ``state_dict``), so ``mvsa.load_model(path)`` reads it, plus a ``training``
entry: the optimiser step, the AdamW state, the torch RNG states and the settings of the run.
Everything in it is tensors and plain Python values, so it loads through the restricted unpickler
of :mod:`mvsa.safe_pickle` (nothing in the file is imported or run). The data schedule and the
augmentation are functions of ``(seed, sample index)`` (:mod:`mvsa.training.sampling`), so
``step`` is all the data pipeline needs to continue.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mvsa.atomic_io import atomic_path
from mvsa.checkpoint import DROPPED_PREFIXES, FORMAT, FORMAT_VERSION, CheckpointError, _torch_load

__all__ = [
    "CHECKPOINT_DIR", "checkpoint_path", "save_training_checkpoint", "load_training_checkpoint", "restore_rng",
    "latest_checkpoint", "prune_checkpoints",
]

CHECKPOINT_DIR = "checkpoints"
_NAME = re.compile(r"^step_(\d{8})\.ckpt$")


def checkpoint_path(output: Path, step: int) -> Path:
    return Path(output) / CHECKPOINT_DIR / f"step_{step:08d}.ckpt"


def save_training_checkpoint(
    path: Path, model: nn.Module, optimizer: torch.optim.Optimizer | None, step: int, settings: dict[str, Any]
) -> Path:
    """Write weights + training state atomically (temporary file, then rename)."""
    state_dict = {k: v.detach().cpu() for k, v in model.state_dict().items() if not k.startswith(DROPPED_PREFIXES)}
    rng = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        rng["cuda"] = [s for s in torch.cuda.get_rng_state_all()]
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "kind": model.kind,
        "resolution": [int(x) for x in model.resolution],
        "state_dict": state_dict,
        "training": {
            "step": int(step),
            "optimizer": None if optimizer is None else _to_cpu(optimizer.state_dict()),
            "rng": rng,
            "settings": settings,
        },
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        torch.save(payload, f)
    return path


def _to_cpu(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_cpu(v) for v in obj)
    return obj


def load_training_checkpoint(path: Path) -> dict[str, Any]:
    """The whole payload (restricted unpickler); CheckpointError if it has no training state."""
    obj = _torch_load(Path(path))
    if not isinstance(obj, dict) or obj.get("format") != FORMAT or not isinstance(obj.get("training"), dict):
        raise CheckpointError(
            f"{path} is not a training checkpoint of `mvsa_splat train-mvsa` (no 'training' state); "
            "to start from its weights pass it as --init instead"
        )
    return obj


def restore_rng(rng: dict[str, Any]) -> None:
    torch.set_rng_state(rng["torch"])
    if "cuda" in rng and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])


def latest_checkpoint(output: Path) -> Path | None:
    folder = Path(output) / CHECKPOINT_DIR
    found = sorted(p for p in folder.glob("step_*.ckpt") if _NAME.match(p.name)) if folder.is_dir() else []
    return found[-1] if found else None


def prune_checkpoints(output: Path, keep: int) -> None:
    """Delete all but the ``keep`` newest step checkpoints (0 keeps all)."""
    folder = Path(output) / CHECKPOINT_DIR
    if keep <= 0 or not folder.is_dir():
        return
    found = sorted(p for p in folder.glob("step_*.ckpt") if _NAME.match(p.name))
    for old in found[:-keep]:
        old.unlink(missing_ok=True)
