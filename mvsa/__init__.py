"""MVSAnywhere multi-view depth in plain PyTorch (no nerfstudio dependency).

    import mvsa
    model = mvsa.load_model("mvsanywhere_hero.ckpt")          # official checkpoint
    pred = model.predict(ref_image, src_images, K, ref_world_T_cam, src_world_T_cam)
    pred.depth                                                 # [B, H, W] in pose units

The names below are imported on first use, so that torch-free helpers such as
``mvsa.atomic_io`` do not pull in torch and the network code.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_LAZY = {
    "MVSA": "mvsa.model",
    "MVSAConfig": "mvsa.config",
    "MVSAInputError": "mvsa.config",
    "MVSAInputs": "mvsa.inputs",
    "UnsupportedResolutionError": "mvsa.config",
    "build_model": "mvsa.model",
    "MVSAPrediction": "mvsa.prediction",
    "Classical": "mvsa.classical",
    "ClassicalConfig": "mvsa.classical",
}

if TYPE_CHECKING:
    from mvsa.config import MVSAConfig, MVSAInputError, UnsupportedResolutionError
    from mvsa.inputs import MVSAInputs
    from mvsa.model import MVSA, build_model
    from mvsa.prediction import MVSAPrediction
    from mvsa.classical import Classical, ClassicalConfig


def load_model(*args, **kwargs) -> MVSA:
    """Build an MVSA model and load a checkpoint (see ``mvsa.checkpoint.load_model``)."""
    from mvsa.checkpoint import load_model as _load_model

    return _load_model(*args, **kwargs)


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'mvsa' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = sorted([*_LAZY, "load_model"])
