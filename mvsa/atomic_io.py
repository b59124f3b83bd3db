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

import errno
import itertools
import json
import os
import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "TMP_MARK",
    "WriteError",
    "temporary_path",
    "temporary_owner",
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

_FULL = (errno.ENOSPC, errno.EDQUOT)
_DENIED = (errno.EACCES, errno.EPERM, errno.EROFS)


class WriteError(OSError):
    """A file could not be written; the message names it and says why (disk full, permission denied)."""

    def __init__(self, code: int | None, message: str) -> None:
        super().__init__(message)
        self.errno = code
        self.message = message

    def __str__(self) -> str:  # OSError would print "[Errno N] None" once errno is set
        return self.message


def describe_write_error(path: Path, err: OSError) -> str:
    """One line for a failed write of ``path``: disk full / permission denied / the OS's words.

    numpy's ``tofile`` reports a full disk as ``"N requested and M written"`` without an errno, so
    a short write is also read as a full disk when the file system has little space left.
    """
    folder = path.parent if path.parent.exists() else Path(".")
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        free = None
    short_write = err.errno is None and "requested and" in str(err) and "written" in str(err)
    if err.errno in _FULL or short_write:
        room = "" if free is None else f" ({free / 2**20:.1f} MiB free)"
        return f"{path}: the disk is full{room}; free some space or write to another folder, then rerun"
    if err.errno in _DENIED:
        what = "read-only file system" if err.errno == errno.EROFS else "permission denied"
        return f"{path}: cannot write here ({what}); fix the folder's permissions or write to another folder"
    return f"{path}: cannot be written ({err.strerror or err}); check the folder and the disk"


def temporary_owner(path: str | os.PathLike) -> int | None:
    """The process id in a temporary's name (``.<stem>.tmp-<pid>-<n><suffix>``), or None."""
    name = Path(path).name
    if TMP_MARK not in name:
        return None
    digits = name.split(TMP_MARK, 1)[1].split("-", 1)[0].split(".", 1)[0]
    return int(digits) if digits.isdigit() else None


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
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise WriteError(err.errno, describe_write_error(path, err)) from None
    tmp = temporary_path(path)
    try:
        yield tmp
        if not tmp.is_file():
            raise FileNotFoundError(f"{path}: the writer did not create its temporary file {tmp.name}")
        if fsync:
            _fsync_file(tmp)
        os.replace(tmp, path)
    except WriteError:
        tmp.unlink(missing_ok=True)
        raise
    except OSError as err:
        tmp.unlink(missing_ok=True)
        if isinstance(err, FileNotFoundError) and not path.parent.exists():
            raise WriteError(err.errno, f"{path}: its folder was removed while it was written; rerun") from None
        if isinstance(err, FileNotFoundError):
            raise
        raise WriteError(err.errno, describe_write_error(path, err)) from None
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
