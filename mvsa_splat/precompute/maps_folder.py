"""The maps folder of `mvsa_splat precompute` (`MapsFolder`): layout, index (merged and per rank),
checked load/save of the maps, previews. Everything that reads or writes a maps folder goes through it.

Layout under the output folder (default ``CAPTURE/mvsa``)::

    depth/<stem>.npy        float32 [H, W], capture units, 0 = invalid
    normal/<stem>.npy       float16 [H, W, 3], unit vectors, OpenCV camera frame, facing the camera
    confidence/<stem>.npy   float32 [H, W] in [0, 1]
    preview/<stem>.jpg      image | depth | normals | confidence
    mvsa_index.json         settings, conventions, per-frame status, sources, depth ranges, timings
    .shards/rank-<r>.json   per-rank index while a run is going on (merged into mvsa_index.json)
    .lock                   {"pid", "host", "started", "command"} of the one precompute writing here

Every file is written to a temporary name in the same folder and renamed into place, so a killed
run leaves either the complete file or none; ``--overwrite`` replaces each frame's files as the new
ones are written, never by deleting first. One writer per folder: :meth:`MapsFolder.writer_lock`.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvsa.atomic_io import TMP_MARK, atomic_save_npy, atomic_write_bytes, atomic_write_json, temporary_owner

DEFAULT_DIR_NAME = "mvsa"
"""The maps folder of a capture unless told otherwise: ``CAPTURE/mvsa``."""
INDEX_NAME = "mvsa_index.json"
SHARD_DIR = ".shards"
MAP_DIRS = {"depth": ".npy", "normal": ".npy", "confidence": ".npy", "preview": ".jpg"}
STATUS_ORDER = {"pending": 0, "depth": 1, "done": 2}
"""Per-frame status: ``depth`` = phase 1 (depth + normal) written, ``done`` = confidence + preview too."""
NORMAL_DTYPES = (np.float16, np.float32)
MAP_DTYPES = {"depth": (np.float32,), "normal": NORMAL_DTYPES, "confidence": (np.float32,)}
LOCK_NAME = ".lock"
REWRITE = "rerun the same `mvsa_splat precompute` command: it redoes only the frames whose maps are bad"


class IndexFileError(ValueError):
    """An index file that cannot be read."""


class MapFileError(ValueError):
    """A map file that cannot be used (unreadable, wrong shape or dtype); the message names the file."""


class MapsLockedError(RuntimeError):
    """Another precompute is writing the same maps folder."""


def read_json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        content = json.loads(path.read_text())
    except (OSError, ValueError) as err:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise IndexFileError(
            f"{path}: not a readable mvsa index ({err}); delete it or rerun with --overwrite"
        ) from None
    if not isinstance(content, dict):
        raise IndexFileError(f"{path}: not an mvsa index (a JSON {type(content).__name__}, expected an object); "
                             f"delete it or rerun with --overwrite")
    return content


@dataclass(frozen=True)
class MapsFolder:
    """One maps folder: where each file lives, the index, and the checked load/save of every map."""

    root: Path
    """The folder (``CAPTURE/mvsa`` by default, or ``precompute --output``)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @classmethod
    def of_capture(cls, capture_root: Path) -> MapsFolder:
        """The default maps folder of a capture directory."""
        return cls(Path(capture_root) / DEFAULT_DIR_NAME)

    # ----------------------------------------------------------------------------------- layout

    def path(self, kind: str, stem: str) -> Path:
        """``<root>/<kind>/<stem>.<ext>`` for kind depth, normal, confidence or preview."""
        if kind not in MAP_DIRS:
            raise ValueError(f"unknown map kind {kind!r}; one of {', '.join(MAP_DIRS)}")
        return self.root / kind / f"{stem}{MAP_DIRS[kind]}"

    def has(self, kind: str, stem: str) -> bool:
        return self.path(kind, stem).is_file()

    def has_depth_folder(self) -> bool:
        return (self.root / "depth").is_dir()

    def stems(self, kind: str = "depth") -> list[str]:
        """Sorted stems of the frames that have a map of ``kind``."""
        folder = self.root / kind
        return sorted(path.stem for path in folder.glob(f"*{MAP_DIRS[kind]}")) if folder.is_dir() else []

    def frame_files_exist(self, stem: str, status: str) -> bool:
        """The files a frame of that status has, complete and valid (:meth:`frame_problem` is None):
        depth + normal, and with "done" confidence + preview. A resumed run redoes the others."""
        return self.frame_problem(stem, status) is None

    def frame_problem(self, stem: str, status: str = "done", image_hw: tuple[int, int] | None = None) -> str | None:
        """Why the maps of ``stem`` cannot be used (first problem, naming the file), or None.

        Checks presence, the .npy header against the file size (truncation), dtype, shape (all maps
        at one (H, W), ``image_hw`` when given) and finite values; a missing preview counts only
        for "done"."""
        kinds = ["depth", "normal"] + (["confidence"] if status == "done" else [])
        hw = None if image_hw is None else tuple(int(v) for v in image_hw)
        problem = self._frame_problem(stem, kinds, hw, image_hw)
        if problem is None and status == "done" and not self.has("preview", stem):
            return f"{self.path('preview', stem)}: missing"
        return problem

    def _frame_problem(self, stem: str, kinds: list[str], hw, image_hw) -> str | None:
        for kind in kinds:
            path = self.path(kind, stem)
            try:
                array = self._load(path, kind)
            except MapFileError as err:
                return str(err)
            shape = array.shape[:2]
            expected_ndim = 3 if kind == "normal" else 2
            if array.ndim != expected_ndim or (kind == "normal" and array.shape[-1] != 3):
                return f"{path}: {kind} has shape {list(array.shape)}, expected {_layout(kind)}"
            if hw is None:
                hw = shape
            elif shape != hw:
                source = "the image" if image_hw is not None else f"depth/{stem}.npy"
                return f"{path}: {kind} is {shape[1]}x{shape[0]} but {source} is {hw[1]}x{hw[0]}"
            if not np.isfinite(array).all():
                return f"{path}: {kind} holds NaN or infinite values"
            if kind == "confidence" and (array.min() < 0 or array.max() > 1):
                return f"{path}: confidence outside [0, 1]"
        return None

    # ------------------------------------------------------------------------------------ index

    @property
    def index_path(self) -> Path:
        return self.root / INDEX_NAME

    def shard_path(self, rank: int) -> Path:
        return self.root / SHARD_DIR / f"rank-{rank}.json"

    def shard_paths(self) -> list[Path]:
        shard_dir = self.root / SHARD_DIR
        return sorted(shard_dir.glob("rank-*.json")) if shard_dir.is_dir() else []

    def read_index(self) -> dict | None:
        """The merged index, or None when there is none."""
        return read_json(self.index_path)

    def write_index(self, index: dict) -> None:
        atomic_write_json(self.index_path, index)

    def write_shard(self, rank: int, index: dict) -> None:
        atomic_write_json(self.shard_path(rank), index, compact=True)

    def read_all_indices(self) -> list[tuple[Path, dict]]:
        """The merged index and every shard index present, as (path, content)."""
        found = []
        for path in [self.index_path, *self.shard_paths()]:
            content = read_json(path)
            if content is not None:
                found.append((path, content))
        return found

    def remove_shards(self) -> None:
        for path in self.shard_paths():
            path.unlink(missing_ok=True)

    def clear(self) -> None:
        """Remove what an earlier run wrote (only our own folders, names and extensions). Precompute
        never calls this (``--overwrite`` replaces frame by frame); it is for tests and tools."""
        for kind, ext in MAP_DIRS.items():
            folder = self.root / kind
            if folder.is_dir():
                for path in folder.glob(f"*{ext}"):
                    path.unlink()
        self.remove_shards()
        self.index_path.unlink(missing_ok=True)

    def remove_stale_temporaries(self) -> int:
        """Delete temporaries left by killed runs (they never carry a final name); a temporary
        whose writer (the pid in its name) still runs on this machine is left alone."""
        removed = 0
        for folder in [self.root, self.root / SHARD_DIR, *(self.root / name for name in MAP_DIRS)]:
            if folder.is_dir():
                for path in folder.glob(f".*{TMP_MARK}*"):
                    owner = temporary_owner(path)
                    if owner is not None and owner != os.getpid() and process_alive(owner):
                        continue
                    path.unlink(missing_ok=True)
                    removed += 1
        return removed

    # ------------------------------------------------------------------------------------- lock

    @property
    def lock_path(self) -> Path:
        return self.root / LOCK_NAME

    def lock_holder(self) -> dict | None:
        """The live writer recorded in the lock file, or None (no lock, or its process is gone)."""
        try:
            holder = json.loads(self.lock_path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError):
            holder = {}
        if not isinstance(holder, dict):
            holder = {}
        if holder.get("host") == socket.gethostname() and not process_alive(int(holder.get("pid", -1))):
            return None  # its writer died (SIGKILL, power loss): the lock is stale
        if not holder:  # unreadable and so of unknown age: stale after a minute
            age = time.time() - self.lock_path.stat().st_mtime if self.lock_path.exists() else 1e9
            return None if age > 60 else {"pid": "?", "host": "?", "started": "?"}
        return holder

    @contextmanager
    def writer_lock(self) -> Iterator[None]:
        """Hold ``<root>/.lock`` (pid, host, start time, command) while writing; MapsLockedError when
        a live process holds it. A lock whose process is gone on this host is taken over."""
        self.root.mkdir(parents=True, exist_ok=True)
        record = {"pid": os.getpid(), "host": socket.gethostname(), "started": now(),
                  "command": " ".join(sys.argv)}
        for _ in range(3):
            try:
                fd = os.open(self.lock_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                holder = self.lock_holder()
                if holder is not None:
                    raise MapsLockedError(_locked_message(self.root, holder)) from None
                self.lock_path.unlink(missing_ok=True)  # stale; the O_EXCL create decides who wins
                continue
            with os.fdopen(fd, "w") as handle:
                json.dump(record, handle)
            break
        else:
            raise MapsLockedError(_locked_message(self.root, self.lock_holder() or {}))
        try:
            yield
        finally:
            try:
                if json.loads(self.lock_path.read_text()).get("pid") == record["pid"]:
                    self.lock_path.unlink()
            except (OSError, ValueError):
                pass

    # ------------------------------------------------------------------------------------- maps

    def save_depth(self, stem: str, depth: np.ndarray) -> None:
        """depth [H, W], capture units, 0 = invalid -> float32."""
        atomic_save_npy(self.path("depth", stem), _checked(depth, 2, "depth", stem).astype(np.float32))

    def save_normal(self, stem: str, normal: np.ndarray, dtype=np.float16) -> None:
        """normal [H, W, 3], unit, OpenCV camera frame, facing the camera -> float16 (or float32)."""
        if np.dtype(dtype) not in NORMAL_DTYPES:
            raise ValueError(f"normal maps are stored as float16 or float32, not {np.dtype(dtype)}")
        atomic_save_npy(self.path("normal", stem), _checked(normal, 3, "normal", stem).astype(dtype))

    def save_confidence(self, stem: str, confidence: np.ndarray) -> None:
        """confidence [H, W] in [0, 1] -> float32."""
        atomic_save_npy(self.path("confidence", stem), _checked(confidence, 2, "confidence", stem).astype(np.float32))

    def save_preview(self, stem: str, jpeg: bytes) -> None:
        atomic_write_bytes(self.path("preview", stem), jpeg)

    def load_frame(self, stem: str, image_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(depth [H, W], normal [H, W, 3], confidence [H, W]) float32 of ``stem``, each checked against
        the image's (H, W); MapFileError naming the file at fault (missing, truncated, wrong size)."""
        problem = self.frame_problem(stem, "done", image_hw)
        if problem is not None and not problem.endswith(": missing"):  # a missing preview is no reason
            raise MapFileError(problem if REWRITE in problem else f"{problem}; {REWRITE}")
        hw = tuple(image_hw)
        return (self.load_depth(stem), self.load_normal(stem, hw), self.load_confidence(stem, hw))

    def load_depth(self, stem: str) -> np.ndarray:
        """depth [H, W] float32 (a stored [H, W, 1] is accepted); MapFileError for anything else."""
        path = self.path("depth", stem)
        depth = self._load(path)
        if depth.ndim == 3 and depth.shape[-1] == 1:
            depth = depth[..., 0]
        if depth.ndim != 2:
            raise MapFileError(f"{path}: depth must be [H, W], got shape {list(depth.shape)}; {REWRITE}")
        return depth.astype(np.float32, copy=False)

    def load_normal(self, stem: str, height_width: tuple[int, int]) -> np.ndarray | None:
        """normal [H, W, 3] float32 at the depth's (H, W), or None when the frame has none."""
        return self._load_matching("normal", stem, (*height_width, 3))

    def load_confidence(self, stem: str, height_width: tuple[int, int]) -> np.ndarray | None:
        """confidence [H, W] float32 at the depth's (H, W), or None when the frame has none."""
        return self._load_matching("confidence", stem, tuple(height_width))

    def _load_matching(self, kind: str, stem: str, shape: tuple[int, ...]) -> np.ndarray | None:
        path = self.path(kind, stem)
        if not path.is_file():
            return None
        array = self._load(path)
        if array.shape != shape:
            raise MapFileError(f"{path}: {kind} must be {list(shape)} like the depth of {stem}, "
                               f"got {list(array.shape)}; {REWRITE}")
        return array.astype(np.float32, copy=False)

    @staticmethod
    def _load(path: Path, kind: str | None = None) -> np.ndarray:
        """The array in ``path``; with ``kind``, its dtype must be the one precompute writes."""
        if not path.is_file():
            raise MapFileError(f"{path}: no such map; run `mvsa_splat precompute` for this capture")
        header = npy_header(path)
        if isinstance(header, str):
            raise MapFileError(f"{path}: {header}; {REWRITE}")
        try:
            with _NPY_PARSE_LOCK:  # the header; the maps are small, so the read may share the lock
                array = np.load(path, allow_pickle=False)
        except Exception as err:  # noqa: BLE001 - numpy's header parser raises many kinds on garbage
            raise MapFileError(f"{path}: not a readable .npy map ({err}); {REWRITE}") from None
        if not np.issubdtype(array.dtype, np.floating):
            raise MapFileError(f"{path}: expected floating-point values, got {array.dtype}; {REWRITE}")
        if kind is not None and array.dtype not in [np.dtype(d) for d in MAP_DTYPES[kind]]:
            allowed = " or ".join(np.dtype(d).name for d in MAP_DTYPES[kind])
            raise MapFileError(f"{path}: {kind} is {array.dtype}, precompute writes {allowed}; {REWRITE}")
        return array


_NPY_PARSE_LOCK = threading.Lock()
"""Held while numpy parses a map's .npy header (``ast.literal_eval``). nerfstudio's image cache loads the
maps from a thread pool, and CPython 3.11's AST construction is not thread-safe: concurrent headers
failed now and then with "SystemError: AST constructor recursion depth mismatch", which read as a
corrupt map (seen once in tests/test_plugin.py)."""


def npy_header(path: Path) -> tuple[tuple[int, ...], np.dtype] | str:
    """(shape, dtype) from a .npy header, or what is wrong with the file (not .npy, truncated)."""
    try:
        with open(path, "rb") as handle, _NPY_PARSE_LOCK:
            version = np.lib.format.read_magic(handle)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _, dtype = read(handle)
            offset = handle.tell()
    except Exception as err:  # noqa: BLE001 - ValueError, SyntaxError, tokenize.TokenError, ... on garbage
        return f"not a readable .npy map ({type(err).__name__}: {err})"
    expected = offset + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    size = path.stat().st_size
    if size < expected:
        return f"truncated ({size} of {expected} bytes; a killed writer or a full disk)"
    return tuple(shape), dtype


def _layout(kind: str) -> str:
    return "[H, W, 3]" if kind == "normal" else "[H, W]"


def process_alive(pid: int) -> bool:
    """Whether a process with this id runs on this machine."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


def _locked_message(root: Path, holder: dict) -> str:
    return (f"{root} is being written by another precompute (pid {holder.get('pid', '?')} on "
            f"{holder.get('host', '?')}, started {_when(holder.get('started'))}); wait for it to finish, "
            f"use another --output, or delete {root / LOCK_NAME} if that process is gone")


def _when(stamp) -> str:
    try:
        return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(stamp)))
    except (TypeError, ValueError):
        return "at an unknown time"


def _checked(array: np.ndarray, ndim: int, kind: str, stem: str) -> np.ndarray:
    array = np.asarray(array)
    if array.ndim != ndim or (ndim == 3 and array.shape[-1] != 3):
        expected = "[H, W, 3]" if ndim == 3 else "[H, W]"
        raise ValueError(f"{kind} of {stem} must be {expected}, got shape {list(array.shape)}")
    return array


def merge_frame_entries(indices: list[dict], settings_hash: str) -> dict[str, dict]:
    """Per stem the most advanced entry made with ``settings_hash`` (latest wins on ties)."""
    merged: dict[str, dict] = {}
    for index in indices:
        for stem, entry in index.get("frames", {}).items():
            if entry.get("settings_hash") != settings_hash:
                continue
            old = merged.get(stem)
            rank_new = (STATUS_ORDER.get(entry.get("status"), 0), entry.get("updated", 0.0))
            if old is None or rank_new > (STATUS_ORDER.get(old.get("status"), 0), old.get("updated", 0.0)):
                merged[stem] = entry
    return merged


def changed_settings(old: dict, new: dict) -> list[str]:
    """Human-readable ``key: old -> new`` for every differing setting."""
    keys = sorted(set(old) | set(new))
    return [f"{key}: {old.get(key)!r} -> {new.get(key)!r}" for key in keys if old.get(key) != new.get(key)]


def now() -> float:
    return round(time.time(), 3)


# ---------------------------------------------------------------------------------------------
# previews

def _to_u8(rgb01: np.ndarray) -> np.ndarray:
    return (np.clip(rgb01, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def colourise_depth(depth: np.ndarray) -> np.ndarray:
    """Inverse depth through the turbo colour map, robust to outliers; invalid pixels black. [H,W,3] u8 RGB."""
    import cv2

    valid = np.isfinite(depth) & (depth > 0)
    out = np.zeros(depth.shape + (3,), np.uint8)
    if not valid.any():
        return out
    inv = np.zeros_like(depth, dtype=np.float32)
    inv[valid] = 1.0 / depth[valid]
    lo, hi = np.percentile(inv[valid], [2, 98])
    scaled = np.clip((inv - lo) / max(hi - lo, 1e-12), 0, 1)
    bgr = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[valid] = bgr[..., ::-1][valid]
    return out


def colourise_normals(normal: np.ndarray) -> np.ndarray:
    """OpenCV camera-frame normals shown as ``(-n + 1) / 2``: a wall facing the camera is blue-ish."""
    normal = normal.astype(np.float32)
    valid = np.linalg.norm(normal, axis=-1) > 0.5
    rgb = _to_u8((-normal + 1.0) * 0.5)
    rgb[~valid] = 0
    return rgb


def colourise_confidence(confidence: np.ndarray) -> np.ndarray:
    import cv2

    u8 = (np.clip(confidence, 0, 1) * 255).astype(np.uint8)
    return cv2.applyColorMap(u8, cv2.COLORMAP_VIRIDIS)[..., ::-1]


def preview_jpeg(
    image_rgb: np.ndarray, depth: np.ndarray, normal: np.ndarray, confidence: np.ndarray, max_width: int = 256
) -> bytes:
    """One row of four panels (image | depth | normals | confidence), each at most ``max_width`` wide."""
    import cv2

    height, width = depth.shape
    scale = min(1.0, max_width / width)
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    image = image_rgb
    if image.shape[:2] != (height, width):
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    panels = [image, colourise_depth(depth), colourise_normals(normal), colourise_confidence(confidence)]
    panels = [cv2.resize(p, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_NEAREST) for p in panels]
    row = np.concatenate(panels, axis=1)
    ok, encoded = cv2.imencode(".jpg", row[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 85])
    if not ok:
        raise RuntimeError("OpenCV could not encode the preview JPEG")
    return encoded.tobytes()
