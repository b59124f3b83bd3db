"""MVSA architecture configuration (``configs/mvsa_<kind>.yaml``) and resolution rules."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Sequence

RESOLUTION_MULTIPLE = 16
"""Model input sides must be multiples of this (1/16 token grid; 1/4 matching grid)."""


class MVSAInputError(ValueError):
    """Inputs of the wrong shape, type, range or resolution."""


class UnsupportedResolutionError(MVSAInputError):
    """A model resolution the network cannot run at."""


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------


@dataclass
class VitConfig:
    embed_dim: int = 768
    """Token width of both ViTs (ViT-B)."""
    depth: int = 12
    """Number of transformer blocks."""
    num_heads: int = 12
    """Attention heads."""
    mlp_ratio: float = 4.0
    """Hidden width of the block MLP / embed_dim."""
    patch_size: int = 14
    """DINOv2 patch size."""
    pos_grid: int = 37
    """Side of the learned position-embedding grid (518 px / 14)."""
    interpolate_offset: float = 0.1
    """DINOv2's offset added to the token grid when resizing the position embedding."""


@dataclass
class MVSAConfig:
    kind: str = "hero"
    """Model name: "hero" or "dot"."""
    cost_volume: str = "view_agnostic_mlp"
    """Cost volume: "view_agnostic_mlp" (hero metadata MLP) or "dot" (mean dot product)."""
    resolution: tuple[int, int] = (480, 640)
    """Model input (H, W) in pixels; multiples of 16. Images are resized to it."""
    num_depth_planes: int = 64
    """Log-spaced planes in the cost volume."""
    matching_scale: float = 0.25
    """Resolution of the matching features / cost volume relative to the input."""
    matching_feature_dims: int = 16
    """Channels of the matching features."""
    mlp_channels: tuple[int, ...] = (46, 32, 32, 2)
    """Hero MLP widths (input = 2 x features + 14 metadata channels); unused by "dot"."""
    vit: VitConfig = field(default_factory=VitConfig)
    """The two DINOv2 ViTs."""
    mono_layers: tuple[int, ...] = (0, 2, 4, 5, 8, 11)
    """Mono ViT blocks returned; the first two feed the patchifier, the rest the fusers."""
    fused_blocks: tuple[int, ...] = (2, 5, 8, 11)
    """CV-ViT blocks that get mono features added before them."""
    cv_output_blocks: tuple[int, ...] = (2, 5, 8, 11)
    """CV-ViT blocks whose tokens feed the DPT head."""
    patch_embed_channels: tuple[int, ...] = (128, 256)
    """Patchifier widths at 1/4 and 1/8."""
    patch_embed_projections: tuple[int, ...] = (96, 192)
    """Widths of the mono features injected at 1/4 and 1/8."""
    dpt_features: int = 128
    """DPT fusion width."""
    dpt_out_channels: tuple[int, ...] = (96, 192, 384, 768)
    """DPT reassemble widths."""
    dpt_head_features: int = 32
    """Hidden width of each output head."""
    prediction_scale: float = 1.0
    """Output s0 resolution relative to the input."""
    max_cost_volume_chunk: int = 1 << 16
    """Samples (batch x sources x planes x pixels) the cost volume processes at once."""

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MVSAConfig:
        data = dict(data)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown MVSA config keys {sorted(unknown)}; known: {sorted(known)}")
        if "vit" in data:
            data["vit"] = VitConfig(**data["vit"])
        for key in ("resolution", "mlp_channels", "mono_layers", "fused_blocks", "cv_output_blocks",
                    "patch_embed_channels", "patch_embed_projections", "dpt_out_channels"):
            if key in data:
                data[key] = tuple(data[key])
        return cls(**data)


def config_path(kind: str) -> Path:
    """The packaged ``configs/mvsa_<kind>.yaml``."""
    name = f"mvsa_{kind}.yaml"
    try:
        candidate = resources.files("mvsa_configs") / name
        if candidate.is_file():
            return Path(str(candidate))
    except (ModuleNotFoundError, TypeError):
        pass
    return Path(__file__).resolve().parents[1] / "configs" / name


def load_config(kind: str = "hero") -> MVSAConfig:
    import yaml

    path = config_path(kind)
    if not path.is_file():
        raise FileNotFoundError(f"no MVSA config for kind {kind!r} at {path}; kinds are 'hero' and 'dot'")
    with open(path) as f:
        return MVSAConfig.from_dict(yaml.safe_load(f))


def check_resolution(resolution: Sequence[int]) -> tuple[int, int]:
    if len(resolution) != 2:
        raise UnsupportedResolutionError(f"resolution must be (H, W), got {resolution!r}")
    h, w = (int(v) for v in resolution)
    if h <= 0 or w <= 0 or h % RESOLUTION_MULTIPLE or w % RESOLUTION_MULTIPLE or min(h, w) < 64:
        raise UnsupportedResolutionError(
            f"MVSA resolution {h}x{w} (HxW) is not supported: both sides must be multiples of "
            f"{RESOLUTION_MULTIPLE} and at least 64 (e.g. 480x640, 384x512)"
        )
    return h, w
