"""The maps folder of `mvsa_splat precompute` (`MapsFolder`): layout, index (merged and per rank),
checked load/save of the maps, previews. Everything that reads or writes a maps folder goes through it.

Layout under the output folder (default ``CAPTURE/mvsa``)::

    depth/<stem>.npy        float32 [H, W], capture units, 0 = invalid
    normal/<stem>.npy       float16 [H, W, 3], unit vectors, OpenCV camera frame, facing the camera
    confidence/<stem>.npy   float32 [H, W] in [0, 1]
    preview/<stem>.jpg      image | depth | normals | confidence
    mvsa_index.json         settings, conventions, per-frame status, sources, depth ranges, timings
    .shards/rank-<r>.json   per-rank index while a run is going on (merged into mvsa_index.json)

Every file is written to a temporary name in the same folder and renamed into place, so a killed
run leaves either the complete file or none.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvsa.atomic_io import TMP_MARK, atomic_save_npy, atomic_write_bytes, atomic_write_json

DEFAULT_DIR_NAME = "mvsa"
"""The maps folder of a capture unless told otherwise: ``CAPTURE/mvsa``."""
INDEX_NAME = "mvsa_index.json"
SHARD_DIR = ".shards"
MAP_DIRS = {"depth": ".npy", "normal": ".npy", "confidence": ".npy", "preview": ".jpg"}
STATUS_ORDER = {"pending": 0, "depth": 1, "done": 2}
"""Per-frame status: ``depth`` = phase 1 (depth + normal) written, ``done`` = confidence + preview too."""
NORMAL_DTYPES = (np.float16, np.float32)
REWRITE = "rerun `mvsa_splat precompute --overwrite` to rewrite it"


class IndexFileError(ValueError):
    """An index file that cannot be read."""


class MapFileError(ValueError):
    """A map file that cannot be used (unreadable, wrong shape or dtype); the message names the file."""


def read_json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise IndexFileError(
            f"{path}: not a readable mvsa index ({err}); delete it or rerun with --overwrite"
        ) from None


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
        """The files a frame of that status has: depth + normal, and with "done" confidence + preview."""
        kinds = ["depth", "normal"] + (["confidence", "preview"] if status == "done" else [])
        return all(self.has(kind, stem) for kind in kinds)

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
        """Remove what an earlier run wrote (only our own folders, names and extensions)."""
        for kind, ext in MAP_DIRS.items():
            folder = self.root / kind
            if folder.is_dir():
                for path in folder.glob(f"*{ext}"):
                    path.unlink()
        self.remove_shards()
        self.index_path.unlink(missing_ok=True)

    def remove_stale_temporaries(self) -> int:
        """Delete temporaries left by killed runs (they never carry a final name)."""
        removed = 0
        for folder in [self.root, self.root / SHARD_DIR, *(self.root / name for name in MAP_DIRS)]:
            if folder.is_dir():
                for path in folder.glob(f".*{TMP_MARK}*"):
                    path.unlink(missing_ok=True)
                    removed += 1
        return removed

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
    def _load(path: Path) -> np.ndarray:
        if not path.is_file():
            raise MapFileError(f"{path}: no such map; run `mvsa_splat precompute` for this capture")
        try:
            array = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise MapFileError(f"{path}: not a readable .npy map ({err}); {REWRITE}") from None
        if not np.issubdtype(array.dtype, np.floating):
            raise MapFileError(f"{path}: expected floating-point values, got {array.dtype}; {REWRITE}")
        return array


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
