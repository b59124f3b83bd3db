"""Loading MVSAnywhere weights without the official package and without running pickled code.

Accepted files (all are torch zip archives written by ``torch.save``):

- the official Lightning checkpoints (``mvsanywhere_hero.ckpt``, ``mvsanywhere_dot.ckpt``):
  ``{"state_dict": ..., "hyper_parameters": {"opts": mvsanywhere.options.Options}, ...}``;
- a bare state dict (``.pt`` / ``.pth``), optionally nested under ``"state_dict"`` / ``"model"``
  or with ``model.`` / ``module.`` key prefixes;
- our own format written by :func:`save_model`:
  ``{"format": "mvsa-splat", "version": 1, "kind", "resolution": [H, W], "state_dict"}``.

**Safety.** The pickle inside the archive is read with the restricted unpickler of
:mod:`mvsa.safe_pickle`: only tensor rebuilding functions, dtypes, ``torch.Size``/``torch.device``,
``OrderedDict`` and a few plain builtin types are real. Any other class or function the pickle names
(``mvsanywhere.options.Options`` and everything else) becomes an :class:`InertRecord` - a plain
object that just stores the arguments and state it was given - so nothing from the file is ever
imported or called. Names that only exist to run code (``os.system``, ``subprocess.*``,
``builtins.eval``/``exec``/``getattr``/``__import__``, ...) are refused outright with
:class:`UnsafeCheckpointError` before anything else is read. Tensors are memory-mapped (``mmap=True``) and assigned into a model whose
parameters were never allocated, so loading holds one copy of the weights.
"""

from __future__ import annotations

import os
import threading
import warnings
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import torch
from torch import nn

from mvsa.atomic_io import atomic_path
from mvsa.safe_pickle import (
    CheckpointError,
    InertRecord,
    UnsafeCheckpointError,
    restricted_pickle_module,
    to_python,
)

__all__ = [
    "CheckpointError",
    "CheckpointNotFoundError",
    "UnsafeCheckpointError",
    "CheckpointInfo",
    "InertRecord",
    "read_checkpoint",
    "detect_kind",
    "load_model",
    "save_model",
    "FORMAT",
]

FORMAT = "mvsa-splat"
FORMAT_VERSION = 1

# Training-only buffers whose shape depends on the training resolution (the released hero
# checkpoint has mv_depth_loss.backproject.pix_coords_13N of another size: upstream #12/#22).
DROPPED_PREFIXES = ("compute_normals.", "mv_depth_loss.")
# Constant pixel grids rebuilt by the model for its own resolution.
RESOLUTION_BUFFER_SUFFIXES = ("pix_coords_13N",)
# Kinds of our own files that detect_kind cannot tell from the keys: cost volume -> variants.
_VARIANTS = {"hero": ("tiny",)}
# Top-level module prefixes every MVSAnywhere state dict has.
REQUIRED_PREFIXES = ("matching_model.", "encoder.", "cost_volume_net.", "depth_decoder.")


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
    """The checkpoint path does not exist."""


# ----------------------------------------------------------------------------- reading


@dataclass
class CheckpointInfo:
    """What :func:`read_checkpoint` found."""

    path: str
    """The file read."""
    format: str
    """``"lightning"`` (official), ``"mvsa-splat"`` (ours) or ``"state_dict"`` (bare)."""
    kind: str
    """``"hero"`` (metadata-MLP cost volume) or ``"dot"`` (dot-product cost volume)."""
    resolution: tuple[int, int] | None = None
    """(H, W) the weights were trained/saved at, when the file says so."""
    options: dict[str, Any] | None = None
    """The official ``Options`` as a plain dict (inert; nothing was imported)."""
    dropped_keys: list[str] = field(default_factory=list)
    """Training-only buffers removed from the state dict."""
    top_level_keys: list[str] = field(default_factory=list)
    """Keys of the outer dict in the file."""


def _describe_keys(keys: list[str], limit: int = 8) -> str:
    shown = ", ".join(repr(k) for k in keys[:limit])
    return f"[{shown}{', ...' if len(keys) > limit else ''}] ({len(keys)} keys)"


def _torch_load(path: Path) -> Any:
    with open(path, "rb") as f:
        head = f.read(4)
    if not zipfile.is_zipfile(path):
        if head == b"PK\x03\x04":  # a zip's first record without its closing directory
            raise CheckpointError(
                f"{path} is incomplete: a zip archive whose end is missing ({path.stat().st_size} bytes; "
                f"a half-finished download or copy); download or copy the checkpoint again"
            )
        if head[:1] == b"\x80":
            raise CheckpointError(
                f"{path} is a plain pickle or a legacy (torch < 1.6) file, not a torch zip "
                f"archive; expected a checkpoint written by torch.save (re-save it with a recent "
                f"torch, e.g. torch.save(torch.load(old), new))"
            )
        raise CheckpointError(
            f"{path} is not a torch checkpoint (no zip archive inside; first bytes {head!r}); "
            f"expected an MVSAnywhere .ckpt/.pt file written by torch.save"
        )
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
    if not any(n.endswith("data.pkl") for n in names):
        raise CheckpointError(
            f"{path} is a zip file but not a torch checkpoint (no data.pkl inside; found "
            f"{_describe_keys(names)})"
        )
    if any(n.endswith("constants.pkl") for n in names):
        raise CheckpointError(
            f"{path} is a TorchScript archive (torch.jit.save), which would run its own code; "
            f"expected a state dict or a Lightning .ckpt"
        )
    last_error: Exception | None = None
    for use_mmap in (True, False):
        try:
            return torch.load(
                path,
                map_location="cpu",
                pickle_module=restricted_pickle_module,
                weights_only=False,
                mmap=use_mmap,
            )
        except CheckpointError as error:
            raise type(error)(f"{path}: {error}") from None
        except Exception as error:  # a corrupt archive, an inert record misused, ...
            last_error = error
            if not use_mmap:
                break
    raise CheckpointError(
        f"{path} could not be read as a torch checkpoint ({type(last_error).__name__}: "
        f"{last_error}); is the file complete?"
    ) from last_error


def _float32_and_finite(state_dict: dict[str, Any], path: Path) -> dict[str, Any]:
    """Floating tensors as float32 (fp16/bf16/fp64 converted with one warning: the model computes
    in float32); CheckpointError naming the tensors that hold NaN or inf (they would give NaN depth)."""
    converted: dict[str, int] = {}
    bad: list[str] = []
    out = {}
    for key, value in state_dict.items():
        if isinstance(value, torch.Tensor) and value.is_floating_point():
            if value.dtype != torch.float32:
                converted[str(value.dtype).replace("torch.", "")] = converted.get(str(value.dtype).replace("torch.", ""), 0) + 1
                value = value.float()
            if not bool(torch.isfinite(value).all()):
                bad.append(key)
        out[key] = value
    if bad:
        raise CheckpointError(
            f"{path} holds NaN or infinite weights in {_describe_keys(bad, 4)}; the file is damaged or "
            f"from a diverged training run: use another checkpoint"
        )
    if converted:
        kinds = ", ".join(f"{n} {dtype}" for dtype, n in converted.items())
        warnings.warn(f"{path}: converted {kinds} tensors to float32 (the model runs in float32)",
                      RuntimeWarning, stacklevel=3)
    return out


def _strip_prefix(state_dict: dict[str, Any]) -> dict[str, Any]:
    for prefix in ("model.", "module."):
        if state_dict and all(k.startswith(prefix) for k in state_dict):
            return {k[len(prefix) :]: v for k, v in state_dict.items()}
    return state_dict


def _is_state_dict(obj: Any) -> bool:
    return (
        isinstance(obj, dict)
        and len(obj) > 0
        and all(isinstance(k, str) for k in obj)
        and all(isinstance(v, torch.Tensor) for v in obj.values())
    )


def detect_kind(state_dict: dict[str, Any]) -> str:
    """``"hero"`` when the metadata MLP (``cost_volume.mlp.*``) is present, else ``"dot"``."""
    return "hero" if any(k.startswith("cost_volume.mlp.") for k in state_dict) else "dot"


def _find_options(hyper_parameters: Any) -> dict[str, Any] | None:
    if isinstance(hyper_parameters, InertRecord):
        return hyper_parameters.to_python()
    if isinstance(hyper_parameters, dict):
        for key in ("opts", "options", "run_opts"):
            if key in hyper_parameters:
                found = to_python(hyper_parameters[key])
                return found if isinstance(found, dict) else None
        return {k: to_python(v) for k, v in hyper_parameters.items()}
    return None


def read_checkpoint(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], CheckpointInfo]:
    """The MVSAnywhere state dict inside ``path`` and what else the file says.

    Returns ``(state_dict, info)``: the state dict with nesting and ``model.``/``module.``
    prefixes removed and the training-only buffers (``compute_normals.*``, ``mv_depth_loss.*``)
    dropped; tensors are memory-mapped from the file where possible. Raises
    :class:`CheckpointNotFoundError`, :class:`UnsafeCheckpointError` or :class:`CheckpointError`
    (with what was found and what was expected).
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointNotFoundError(
            f"checkpoint {path} does not exist; download the official weights "
            f"(mvsanywhere_hero.ckpt / mvsanywhere_dot.ckpt from the MVSAnywhere GitHub page) "
            f"and pass their path"
        )
    if path.is_dir():
        raise CheckpointError(f"checkpoint path {path} is a directory; pass the .ckpt file itself")

    obj = _torch_load(path)
    top_keys = [str(k) for k in obj.keys()] if isinstance(obj, dict) else []
    options = None
    resolution = None
    if isinstance(obj, dict) and obj.get("format") == FORMAT:
        fmt = "mvsa-splat"
        state_dict = obj.get("state_dict")
        if obj.get("resolution") is not None:
            resolution = tuple(int(x) for x in obj["resolution"])
    elif isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
        fmt = "lightning" if "hyper_parameters" in obj or "hparams_name" in obj else "state_dict"
        state_dict = obj["state_dict"]
        options = _find_options(obj.get("hyper_parameters"))
    elif isinstance(obj, dict) and "model" in obj and _is_state_dict(obj["model"]):
        fmt, state_dict = "state_dict", obj["model"]
    elif _is_state_dict(obj):
        fmt, state_dict = "state_dict", obj
    else:
        what = (
            f"a dict with top-level keys {_describe_keys(top_keys)}"
            if isinstance(obj, dict)
            else f"a pickled {type(obj).__name__}"
        )
        hint = ""
        if {"pipeline", "optimizers", "step"} & set(top_keys):
            hint = " (this looks like a nerfstudio training checkpoint)"
        raise CheckpointError(
            f"{path} holds {what}{hint}; expected an MVSAnywhere checkpoint: a Lightning .ckpt "
            f"with 'state_dict' and 'hyper_parameters', a bare state dict, or a file written by "
            f"mvsa.checkpoint.save_model"
        )

    if not _is_state_dict(state_dict):
        raise CheckpointError(
            f"{path}: 'state_dict' is not a mapping of names to tensors; the file is damaged or "
            f"not an MVSAnywhere checkpoint"
        )
    state_dict = _strip_prefix(dict(state_dict))
    missing_parts = [p for p in REQUIRED_PREFIXES if not any(k.startswith(p) for k in state_dict)]
    if missing_parts:
        raise CheckpointError(
            f"{path} is a torch state dict but not MVSAnywhere weights: it has "
            f"{_describe_keys(list(state_dict))}, expected keys under "
            f"{', '.join(repr(p + '*') for p in REQUIRED_PREFIXES)} (missing "
            f"{', '.join(missing_parts)})"
        )
    dropped = [k for k in state_dict if k.startswith(DROPPED_PREFIXES)]
    for k in dropped:
        del state_dict[k]
    state_dict = _float32_and_finite(state_dict, path)

    if resolution is None and options:
        h, w = options.get("image_height"), options.get("image_width")
        if isinstance(h, int) and isinstance(w, int):
            resolution = (h, w)
    kind = detect_kind(state_dict)
    if fmt == "mvsa-splat" and obj.get("kind") in _VARIANTS.get(kind, ()):
        kind = obj["kind"]  # an architecture variant of that cost volume (configs/mvsa_tiny.yaml)
    if fmt == "mvsa-splat" and obj.get("kind") not in (None, kind):
        raise CheckpointError(
            f"{path} says kind={obj.get('kind')!r} but its weights are a {kind!r} model"
        )
    info = CheckpointInfo(
        path=str(path),
        format=fmt,
        kind=kind,
        resolution=resolution,
        options=options,
        dropped_keys=dropped,
        top_level_keys=top_keys,
    )
    return state_dict, info


# ----------------------------------------------------------------------------- building and loading


_META_LOCK = threading.Lock()


@contextmanager
def _parameters_on_meta() -> Iterator[None]:
    """Create parameters on the meta device while a model is built (buffers stay real).

    Initialisers then touch no memory, and the weights loaded afterwards with ``assign=True``
    are the only copy (measured: a hero load peaks ~15 MB above the process's RSS before it, in
    under a second, against several seconds and ~150 MB more for ``build_model(init="empty")``).
    ``nn.Module.register_parameter`` is patched for the duration, under a lock; modules built by
    other threads at the same moment would get meta parameters too.
    """
    _META_LOCK.acquire()
    original = nn.Module.register_parameter

    def register(module: nn.Module, name: str, param: nn.Parameter | None) -> None:
        original(module, name, param)
        if param is not None and param.device.type != "meta":
            module._parameters[name] = nn.Parameter(
                param.to("meta"), requires_grad=param.requires_grad
            )

    nn.Module.register_parameter = register  # type: ignore[method-assign]
    try:
        yield
    finally:
        nn.Module.register_parameter = original  # type: ignore[method-assign]
        _META_LOCK.release()


def _build(kind: str, resolution: tuple[int, int] | None, empty: bool) -> nn.Module:
    from mvsa.model import build_model  # late: loading a file must not need the network code

    kwargs = {} if resolution is None else {"resolution": tuple(resolution)}
    if not empty:
        return build_model(kind, **kwargs)
    with _parameters_on_meta():
        return build_model(kind, **kwargs)


def _load_state(model: nn.Module, state_dict: dict[str, torch.Tensor], path: str) -> None:
    own = model.state_dict(keep_vars=True)
    state = dict(state_dict)
    # constant pixel grids are the model's own business (they depend on its resolution)
    for key in list(state):
        if key.endswith(RESOLUTION_BUFFER_SUFFIXES) and key in own:
            if tuple(state[key].shape) != tuple(own[key].shape):
                del state[key]
    for key in list(state):
        if key.endswith(RESOLUTION_BUFFER_SUFFIXES) and key not in own:
            del state[key]
    mismatched = [
        f"{k}: file {list(v.shape)} vs model {list(own[k].shape)}"
        for k, v in state.items()
        if k in own and tuple(v.shape) != tuple(own[k].shape)
    ]
    unexpected = [k for k in state if k not in own]
    allowed_missing = {k for k in own if k.startswith(DROPPED_PREFIXES)} | {
        k for k in own if k.endswith(RESOLUTION_BUFFER_SUFFIXES)
    }
    missing = [k for k in own if k not in state and k not in allowed_missing]
    if mismatched or unexpected or missing:
        parts = []
        if missing:
            parts.append(f"missing {_describe_keys(missing, 5)}")
        if unexpected:
            parts.append(f"unexpected {_describe_keys(unexpected, 5)}")
        if mismatched:
            parts.append(f"shape mismatch {mismatched[:5]}")
        raise CheckpointError(f"{path} does not fit the model: " + "; ".join(parts))
    result = model.load_state_dict(state, strict=False, assign=True)
    assert not result.unexpected_keys, result.unexpected_keys  # checked above
    leftover = [
        name
        for name, t in list(model.named_parameters()) + list(model.named_buffers())
        if t.device.type == "meta"
    ]
    if leftover:
        raise CheckpointError(f"{path} left model tensors without values: {leftover[:5]}")


def load_model(
    path: str | os.PathLike,
    device: str | torch.device = "cpu",
    kind: str | None = None,
    resolution: tuple[int, int] | None = None,
) -> nn.Module:
    """Build the MVSA model the checkpoint describes and load its weights (eval mode).

    Args:
        path: an official ``.ckpt``, a bare state dict, or a file from :func:`save_model`.
        device: where the model goes (``"cpu"``, ``"cuda"``, ...).
        kind: ``"hero"`` / ``"dot"`` to insist on a kind (default: detected from the keys).
        resolution: (H, W) the model runs at (default: what the file says, else 480x640).
    """
    state_dict, info = read_checkpoint(path)
    if kind is not None and kind != info.kind:
        raise CheckpointError(
            f"{path} holds a {info.kind!r} model (cost_volume.mlp.* "
            f"{'present' if info.kind == 'hero' else 'absent'}), but kind={kind!r} was requested"
        )
    resolution = resolution or info.resolution
    try:
        model = _build(info.kind, resolution, empty=True)
    except Exception:  # an initialiser that needs real values: build normally instead
        model = _build(info.kind, resolution, empty=False)
    _load_state(model, state_dict, str(path))
    model.eval()
    return model.to(device)


def save_model(
    model: nn.Module,
    path: str | os.PathLike,
    kind: str | None = None,
    resolution: tuple[int, int] | None = None,
) -> Path:
    """Write ``model``'s weights in our format, atomically (temp file + rename).

    ``kind`` / ``resolution`` default to the model's ``kind`` / ``resolution`` attributes.
    The training-only buffers are not written.
    """
    path = Path(path)
    state_dict = {
        k: v.detach().cpu()
        for k, v in model.state_dict().items()
        if not k.startswith(DROPPED_PREFIXES)
    }
    kind = kind or getattr(model, "kind", None) or detect_kind(state_dict)
    resolution = resolution or getattr(model, "resolution", None)
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "kind": kind,
        "resolution": None if resolution is None else [int(x) for x in resolution],
        "state_dict": state_dict,
    }
    # Through a file object: torch names the zip's folder after a path it is given (the temporary).
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        torch.save(payload, f)
    return path
