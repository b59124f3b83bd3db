"""The few numpy globals a nerfstudio checkpoint holds, allow-listed for torch's weights-only loading.

nerfstudio 1.1.5 saves its schedulers' learning rates as numpy float64 scalars (ExponentialDecay
and its warm-up compute them with numpy; they land in ``optimizers/*/param_groups/*/lr`` and
``schedulers/*/_last_lr``), and loads checkpoints with a bare ``torch.load``, which since torch 2.6
means ``weights_only=True``: every ``ns-viewer`` / ``ns-export`` / ``ns-render`` / ``ns-eval`` (and
``ns-train --load-dir``) then stops with "Unsupported global: GLOBAL numpy.core.multiarray.scalar".

A float64 scalar pickles as ``numpy.core.multiarray.scalar(numpy.dtype("f8"), b"...")`` and the
dtype's class is ``numpy.dtypes.Float64DType`` (numpy >= 1.25), so exactly those three are allowed
— no other dtype, nothing that could run code; everything else in a checkpoint stays refused.
``register_checkpoint_globals`` runs when nerfstudio imports the plugin's entry point
(``mvsa_splat.splat.method_configs``), which every nerfstudio command does before it loads a
checkpoint; ``mvsa_splat mesh`` calls it too.
"""

from __future__ import annotations

from typing import List

import numpy as np
import torch


def checkpoint_globals() -> List[object]:
    """The numpy reconstructor and dtypes of the scalars nerfstudio writes into a checkpoint."""
    # numpy 2 moved numpy.core to numpy._core; a checkpoint names the module of the numpy that wrote it
    multiarray = np._core.multiarray if int(np.__version__.split(".")[0]) >= 2 else np.core.multiarray  # type: ignore[attr-defined]
    allowed: List[object] = [multiarray.scalar, np.dtype]
    dtypes = getattr(np, "dtypes", None)  # numpy < 1.25 pickles the dtype without its class
    if dtypes is not None:
        allowed.append(dtypes.Float64DType)
    return allowed


def register_checkpoint_globals() -> None:
    """Allow :func:`checkpoint_globals` in every later ``torch.load(weights_only=True)`` (idempotent)."""
    registered = torch.serialization.get_safe_globals()
    missing = [g for g in checkpoint_globals() if g not in registered]
    if missing:
        torch.serialization.add_safe_globals(missing)


__all__ = ["checkpoint_globals", "register_checkpoint_globals"]
