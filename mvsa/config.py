"""MVSA architecture configuration and resolution rules; the reader of the ``configs/`` files.

The architecture values are written once, in ``configs/mvsa_<kind>.yaml``; :class:`MVSAConfig`
says what each key means (its field docstrings) and :func:`load_config` fills it from the file.
:func:`read_config_file` is the one lookup of a ``configs/`` file (the installed ``mvsa_configs``
package, else the repository's folder), also used by ``mvsa_splat`` for its loss defaults.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Literal, Sequence

RESOLUTION_MULTIPLE = 16
"""Model input sides must be multiples of this (1/16 token grid; 1/4 matching grid)."""

CONFIGS_PACKAGE = "mvsa_configs"
"""The repository's ``configs/`` folder as installed (pyproject.toml maps the package onto it)."""


class MVSAInputError(ValueError):
    """Inputs of the wrong shape, type, range or resolution."""


class UnsupportedResolutionError(MVSAInputError):
    """A model resolution the network cannot run at."""


class ConfigFileError(ValueError):
    """A file of ``configs/`` is missing, is not YAML, or lacks / misspells a key."""


# ---------------------------------------------------------------------------------------------
# The configs/ files
# ---------------------------------------------------------------------------------------------


def config_file(name: str) -> Path:
    """Where ``configs/<name>`` is: the installed ``mvsa_configs`` package, else the repository."""
    try:
        candidate = resources.files(CONFIGS_PACKAGE) / name
        if candidate.is_file():
            return Path(str(candidate))
    except (ModuleNotFoundError, TypeError):
        pass
    return Path(__file__).resolve().parents[1] / "configs" / name


def read_config_file(name: str) -> tuple[dict[str, Any], str]:
    """(mapping, where) of the YAML file ``configs/<name>``; ConfigFileError naming the path and
    the fix when it is missing, is not YAML or is not a mapping."""
    import yaml  # only the config readers need it

    path = config_file(name)
    if not path.is_file():
        raise ConfigFileError(
            f"configs/{name} not found (looked in the installed {CONFIGS_PACKAGE} package and at {path}); "
            "restore it from the repository and reinstall mvsa-splat (`pip install -e .`)"
        )
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as err:
        raise ConfigFileError(f"{path}: not valid YAML ({err}); restore the file from the repository") from err
    if not isinstance(data, dict):
        raise ConfigFileError(f"{path}: expected a mapping of keys, got {type(data).__name__}; restore the file from the repository")
    return data, str(path)


_FIX_VALUE = "; correct it, or restore the file from the repository"


def _checked_value(value: Any, hint: Any, where: str) -> Any:
    """``value`` as a field of type ``hint`` holds it (YAML lists -> tuples, ints -> floats,
    mappings -> nested dataclasses); ConfigFileError for another type (a quoted number, a
    misspelt choice), which would otherwise surface far from the file."""
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        return value if isinstance(value, hint) else dataclass_from_mapping(hint, value, where)
    if origin is typing.Literal:
        if value not in typing.get_args(hint):
            raise ConfigFileError(f"{where} must be one of {typing.get_args(hint)}, got {value!r}{_FIX_VALUE}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigFileError(f"{where} must be a list, got {value!r}{_FIX_VALUE}")
        return tuple(value)
    if hint is float:
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise ConfigFileError(f"{where} must be a number, got {value!r}{_FIX_VALUE}")
        return float(value)
    if hint in (int, bool, str) and type(value) is not hint:
        raise ConfigFileError(f"{where} must be {hint.__name__}, got {value!r}{_FIX_VALUE}")
    return value


def dataclass_from_mapping(cls: type, data: dict[str, Any], where: str) -> Any:
    """``cls(**data)`` for a mapping read from a ``configs/`` file: every field without a default
    required, no unknown key, each value of its field's type (see :func:`_checked_value`)."""
    if not isinstance(data, dict):
        raise ConfigFileError(f"{where}: expected a mapping with the keys of {cls.__name__}, got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    missing = sorted(
        name for name, f in fields.items()
        if name not in data and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    )
    if unknown or missing:
        raise ConfigFileError(
            f"{where}: unknown keys {unknown}, missing keys {missing} (the keys of {cls.__name__} are "
            f"{sorted(fields)}); restore the file from the repository"
        )
    hints = typing.get_type_hints(cls)
    return cls(**{k: _checked_value(v, hints[k], f"{where}: {k}") for k, v in data.items()})


# ---------------------------------------------------------------------------------------------
# Configuration (values: configs/mvsa_hero.yaml, configs/mvsa_dot.yaml, configs/mvsa_tiny.yaml)
# ---------------------------------------------------------------------------------------------


@dataclass
class VitConfig:
    embed_dim: int
    """Token width of both ViTs (768: ViT-B)."""
    depth: int
    """Number of transformer blocks."""
    num_heads: int
    """Attention heads."""
    mlp_ratio: float
    """Hidden width of the block MLP / embed_dim."""
    patch_size: int
    """DINOv2 patch size."""
    pos_grid: int
    """Side of the learned position-embedding grid (DINOv2's training grid: 518 px / 14)."""
    interpolate_offset: float
    """DINOv2's offset added to the token grid when resizing the position embedding."""


@dataclass
class MVSAConfig:
    kind: Literal["hero", "dot", "tiny"]
    """Model name ("tiny": the hero code paths with a small ViT, for CPU training and tests)."""
    cost_volume: Literal["view_agnostic_mlp", "dot"]
    """Cost volume: "view_agnostic_mlp" (hero: per-source metadata MLP, softmax over sources) or
    "dot" (mean over sources of the masked feature dot product)."""
    resolution: tuple[int, int]
    """Model input (H, W) in pixels; multiples of 16. Images are resized to it."""
    num_depth_planes: int
    """Log-spaced planes in the cost volume."""
    matching_scale: float
    """Resolution of the matching features / cost volume relative to the input."""
    matching_feature_dims: int
    """Channels of the matching features."""
    mlp_channels: tuple[int, ...]
    """Hero MLP widths (input = 2 x features + 14 metadata channels; output (score, weight));
    empty for "dot"."""
    vit: VitConfig
    """The two DINOv2 ViTs."""
    mono_layers: tuple[int, ...]
    """Mono ViT blocks returned (after the final norm); the first two feed the patchifier, the
    rest the fusers."""
    fused_blocks: tuple[int, ...]
    """CV-ViT blocks that get mono features (mono_layers[2:], in order) added before them."""
    cv_output_blocks: tuple[int, ...]
    """CV-ViT blocks whose tokens feed the DPT head."""
    patch_embed_channels: tuple[int, ...]
    """Patchifier widths at 1/4 and 1/8."""
    patch_embed_projections: tuple[int, ...]
    """Widths of the mono features injected at 1/4 and 1/8."""
    dpt_features: int
    """DPT fusion width."""
    dpt_out_channels: tuple[int, ...]
    """DPT reassemble widths."""
    dpt_head_features: int
    """Hidden width of each output head."""
    prediction_scale: float
    """Output s0 resolution relative to the input."""
    max_cost_volume_chunk: int = 1 << 16
    """Samples (batch x sources x planes x pixels) the cost volume processes at once: a memory
    bound, not part of the architecture, hence not in the YAML files."""

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "MVSA config") -> MVSAConfig:
        """The config of a mapping as ``configs/mvsa_<kind>.yaml`` holds it (``vit`` nested)."""
        return dataclass_from_mapping(cls, data, where)


KINDS = ("hero", "dot", "tiny")
"""Architectures with a ``configs/mvsa_<kind>.yaml``."""


def load_config(kind: str = "hero") -> MVSAConfig:
    """The architecture of ``configs/mvsa_<kind>.yaml`` (kind "hero", "dot" or "tiny")."""
    if kind not in KINDS:
        raise ValueError(f"unknown MVSA kind {kind!r}: use 'hero', 'dot' or 'tiny'")
    data, where = read_config_file(f"mvsa_{kind}.yaml")
    return MVSAConfig.from_dict(data, where)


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
