"""Atomic file writes: write a hidden temporary beside the target, then ``os.replace`` it.

A reader, or a run killed half-way, sees either the old complete file or the new complete one,
never a partial write. The temporary lives in the target's folder (``os.replace`` is only atomic
within one file system), keeps the target's suffix so writers that choose the format from the
extension (open3d, matplotlib, PIL, cv2) still work, and carries :data:`TMP_MARK` and the process
id in its name, e.g. ``.depth.tmp-4242-0.npy`` for ``depth.npy``; leftovers of a killed process
match ``folder.glob(f".*{TMP_MARK}*")``.

    with atomic_path(mesh_path) as tmp:        # any writer that takes a path
        o3d.io.write_triangle_mesh(str(tmp), mesh)
    atomic_write_json(folder / "index.json", index)
"""

from __future__ import annotations

import itertools
import json
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "TMP_MARK",
    "temporary_path",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "atomic_save_npy",
]

TMP_MARK = ".tmp-"
"""Part of every temporary's name (never of a final name written through this module)."""

# Threads of one process may write the same target at once: the pid alone would collide.
_SERIAL = itertools.count()


def temporary_path(path: str | os.PathLike) -> Path:
    """A fresh hidden name beside ``path`` with the same suffix: ``.<stem>.tmp-<pid>-<n><suffix>``."""
    path = Path(path)
    return path.with_name(f".{path.stem}{TMP_MARK}{os.getpid()}-{next(_SERIAL)}{path.suffix}")


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDWR if os.name == "nt" else os.O_RDONLY)  # Windows cannot fsync read-only
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: str | os.PathLike, *, fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary path to write ``path``'s new content to; rename it over ``path`` on success.

    The parent folder is created. If the block raises (or is interrupted), the temporary is removed
    and ``path`` keeps its old content. ``fsync`` flushes the new file to disk before the rename, so
    that a crash cannot leave an empty file under the final name.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path)
    try:
        yield tmp
        if not tmp.is_file():
            raise FileNotFoundError(f"{path}: the writer did not create its temporary file {tmp.name}")
        if fsync:
            _fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, fsync: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically; returns ``path``."""
    with atomic_path(path, fsync=fsync) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(
    path: str | os.PathLike, text: str, encoding: str = "utf-8", *, fsync: bool = True
) -> Path:
    """Write ``text`` to ``path`` atomically; returns ``path``."""
    with atomic_path(path, fsync=fsync) as tmp, open(tmp, "w", encoding=encoding) as handle:
        handle.write(text)
    return Path(path)


def atomic_write_json(
    path: str | os.PathLike,
    obj: Any,
    compact: bool = False,
    *,
    indent: int = 1,
    default: Callable[[Any], Any] | None = None,
    fsync: bool = True,
) -> Path:
    """``json.dumps(obj)`` plus a newline, atomically; ``compact`` drops all optional whitespace."""
    if compact:
        text = json.dumps(obj, separators=(",", ":"), default=default)
    else:
        text = json.dumps(obj, indent=indent, default=default)
    return atomic_write_text(path, text + "\n", fsync=fsync)


def atomic_save_npy(
    path: str | os.PathLike, array: np.ndarray, *, allow_pickle: bool = False, fsync: bool = True
) -> Path:
    """``np.save`` to ``path`` atomically (object arrays refused unless ``allow_pickle``)."""
    with atomic_path(path, fsync=fsync) as tmp, open(tmp, "wb") as handle:
        np.save(handle, array, allow_pickle=allow_pickle)
    return Path(path)
