"""A restricted unpickler for torch checkpoints: tensors come back real, nothing else is run.

Only tensor rebuilding functions, dtypes, ``torch.Size``/``torch.device``, ``OrderedDict`` and a
few plain builtin types are real. Any other class or function the pickle names (for example
``mvsanywhere.options.Options``) becomes an :class:`InertRecord` - a plain object that just stores
the arguments and state it was given - so nothing from the file is ever imported or called. Names
that only exist to run code (``os.system``, ``subprocess.*``, ``builtins.eval``/``exec``/
``getattr``/``__import__``, ...) are refused outright with :class:`UnsafeCheckpointError`.

    torch.load(path, pickle_module=restricted_pickle_module, weights_only=False)
"""

from __future__ import annotations

import io
import pickle
import types
from collections import OrderedDict
from typing import Any

import torch
from torch import nn

__all__ = [
    "CheckpointError",
    "UnsafeCheckpointError",
    "InertRecord",
    "to_python",
    "restricted_load",
    "restricted_loads",
    "restricted_pickle_module",
]


class CheckpointError(ValueError):
    """A checkpoint file that cannot be loaded as MVSAnywhere weights."""


class UnsafeCheckpointError(CheckpointError):
    """The pickle names a callable that can only be there to run code; nothing was executed."""


class InertRecord:
    """Stand-in for a class or function named by a pickle that we do not import.

    Constructing, calling (``REDUCE``) or building (``BUILD``) it only stores what it was given:
    ``args``, ``kwargs``, ``state``, ``items`` (dict-style ``SETITEMS``) and ``list_items``.
    The original name is on the class as ``pickled_module`` / ``pickled_name``.
    """

    pickled_module = ""
    pickled_name = ""

    def __new__(cls, *args: Any, **kwargs: Any) -> "InertRecord":
        obj = object.__new__(cls)
        obj.__dict__.update(args=args, kwargs=kwargs, state=None, items={}, list_items=[])
        return obj

    def __init__(self, *args: Any, **kwargs: Any) -> None:  # everything happened in __new__
        pass

    def __setstate__(self, state: Any) -> None:
        self.__dict__["state"] = state

    def __setitem__(self, key: Any, value: Any) -> None:
        self.items[key] = value

    def append(self, value: Any) -> None:
        self.list_items.append(value)

    def extend(self, values: Any) -> None:
        self.list_items.extend(values)

    @classmethod
    def qualified_name(cls) -> str:
        return f"{cls.pickled_module}.{cls.pickled_name}"

    def to_python(self) -> Any:
        """The recorded content as plain containers (state dict first, then args)."""
        if isinstance(self.state, dict):
            out: Any = {k: to_python(v) for k, v in self.state.items()}
        elif isinstance(self.state, tuple) and len(self.state) == 2 and isinstance(
            self.state[1], dict
        ):  # (dict_state, slots_state)
            out = {k: to_python(v) for k, v in {**(self.state[0] or {}), **self.state[1]}.items()}
        elif self.items:
            out = {k: to_python(v) for k, v in self.items.items()}
        elif len(self.args) == 1:
            out = to_python(self.args[0])
        else:
            out = [to_python(a) for a in self.args] + [to_python(v) for v in self.list_items]
        return out

    def __repr__(self) -> str:
        return f"<inert {self.qualified_name()}>"


def to_python(obj: Any) -> Any:
    """Inert records (also nested in dicts, lists, tuples) -> plain containers."""
    if isinstance(obj, InertRecord):
        return obj.to_python()
    if isinstance(obj, dict):
        return {k: to_python(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_python(v) for v in obj)
    return obj


_RECORD_TYPES: dict[tuple[str, str], type] = {}


def _record_type(module: str, name: str) -> type:
    key = (module, name)
    if key not in _RECORD_TYPES:
        _RECORD_TYPES[key] = type(
            f"Inert[{module}.{name}]",
            (InertRecord,),
            {"pickled_module": module, "pickled_name": name},
        )
    return _RECORD_TYPES[key]


_SAFE_GLOBALS: dict[tuple[str, str], Any] = {
    ("collections", "OrderedDict"): OrderedDict,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex,
    ("builtins", "bytearray"): bytearray,
    ("builtins", "slice"): slice,
    ("builtins", "range"): range,
    ("torch", "Size"): torch.Size,
    ("torch", "device"): torch.device,
    ("torch._utils", "_rebuild_tensor"): torch._utils._rebuild_tensor,
    ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): torch._utils._rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): torch._utils._rebuild_parameter_with_state,
    ("torch.nn.parameter", "Parameter"): nn.Parameter,
}
if hasattr(torch._utils, "_rebuild_tensor_v3"):
    _SAFE_GLOBALS[("torch._utils", "_rebuild_tensor_v3")] = torch._utils._rebuild_tensor_v3

# Modules whose callables only make sense in a pickle to run code or touch the system.
_UNSAFE_MODULES = {
    "os", "posix", "nt", "subprocess", "sys", "importlib", "runpy", "shutil", "socket",
    "pickle", "_pickle", "cPickle", "marshal", "ctypes", "pty", "code", "codeop", "webbrowser",
    "multiprocessing", "signal", "platform", "commands", "popen2", "pdb", "bdb", "timeit",
    "zipimport", "pydoc", "asyncio", "_posixsubprocess",
}
_UNSAFE_BUILTINS = {
    "eval", "exec", "compile", "getattr", "setattr", "delattr", "__import__", "open", "input",
    "breakpoint", "globals", "locals", "vars", "help", "exit", "quit", "memoryview", "print",
}
_UNSAFE_TORCH_PARTS = {"jit", "hub", "_dynamo", "package", "ops", "_C", "load", "compile"}


def _is_unsafe(module: str, name: str) -> bool:
    parts = module.split(".")
    if parts[0] in _UNSAFE_MODULES:
        return True
    if parts[0] in ("builtins", "__builtin__"):
        return name in _UNSAFE_BUILTINS
    if parts[0] == "torch":  # allowlisted torch names never get here
        return name in _UNSAFE_TORCH_PARTS or any(p in _UNSAFE_TORCH_PARTS for p in parts)
    return name in {"eval", "exec", "system", "popen", "__import__"}


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:  # noqa: D401 - pickle API
        safe = _SAFE_GLOBALS.get((module, name))
        if safe is not None:
            return safe
        if module == "torch" and isinstance(getattr(torch, name, None), torch.dtype):
            return getattr(torch, name)
        if _is_unsafe(module, name):
            raise UnsafeCheckpointError(
                f"the pickle refers to {module}.{name}, which only a file meant to run code "
                f"contains; refusing to load it (nothing from it was executed)"
            )
        return _record_type(module, name)


def restricted_load(file: Any, **kwargs: Any) -> Any:
    return _RestrictedUnpickler(file, **kwargs).load()


def restricted_loads(data: bytes, **kwargs: Any) -> Any:
    return _RestrictedUnpickler(io.BytesIO(data), **kwargs).load()


# torch.load(pickle_module=...) subclasses `.Unpickler` and keeps our find_class for everything it
# does not handle itself (it maps "*Storage" names to dtypes).
restricted_pickle_module = types.ModuleType("mvsa_restricted_pickle")
restricted_pickle_module.Unpickler = _RestrictedUnpickler  # type: ignore[attr-defined]
restricted_pickle_module.load = restricted_load  # type: ignore[attr-defined]
restricted_pickle_module.loads = restricted_loads  # type: ignore[attr-defined]
restricted_pickle_module.UnpicklingError = pickle.UnpicklingError  # type: ignore[attr-defined]
