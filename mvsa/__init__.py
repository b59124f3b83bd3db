"""MVSAnywhere multi-view depth in plain PyTorch (no nerfstudio dependency).

    import mvsa
    model = mvsa.load_model("mvsanywhere_hero.ckpt")          # official checkpoint
    pred = model.predict(ref_image, src_images, K, ref_world_T_cam, src_world_T_cam)
    pred.depth                                                 # [B, H, W] in pose units
"""

from __future__ import annotations

from mvsa.model import MVSA, MVSAConfig, MVSAInputError, MVSAInputs, UnsupportedResolutionError, build_model
from mvsa.prediction import MVSAPrediction


def load_model(*args, **kwargs) -> MVSA:
    """Build an MVSA model and load a checkpoint (see ``mvsa.checkpoint.load_model``)."""
    from mvsa.checkpoint import load_model as _load_model

    return _load_model(*args, **kwargs)


__all__ = [
    "MVSA",
    "MVSAConfig",
    "MVSAInputError",
    "MVSAInputs",
    "MVSAPrediction",
    "UnsupportedResolutionError",
    "build_model",
    "load_model",
]
