"""One validator of captures and of the maps made for them, used by `mvsa_splat precompute` and by
the mvsa-splatfacto datamanager (so ns-train refuses what precompute refuses).

- :func:`validate_capture`: the capture reads (``load_capture``: finite rigid poses, positive focal
  lengths, a supported camera model, unique image stems, every image present at the stated size)
  and, with ``decode_images``, every image decodes completely (a truncated download is named);
- :func:`capture_fingerprint`: what the maps of a capture depend on (stems, poses, intrinsics),
  recorded in ``mvsa_index.json`` as ``settings.capture``;
- :func:`check_maps`: whether a maps folder belongs to the capture: its index exists, was made for
  this capture (fingerprint), every view has depth, normal and confidence at its image's size,
  made with the settings the index records; the problems name the frames and the command that
  recomputes only those.
"""

from __future__ import annotations

import hashlib
import json
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .capture import Capture, CaptureError
from .load import load_capture

INDEX_FORMAT = "mvsa_index/1"
PRECOMPUTE_DEFAULTS = {"num_sources": 7, "confidence_rel_depth": 0.03, "confidence_reproj_px": 1.5,
                       "sky_threshold": 0.5, "normal_smoothing": 3.0, "normal_dtype": "float16",
                       "precision": "fp32", "keep_aspect": True}
"""Precompute's defaults of the settings in the index (a recompute command repeats the others)."""


def capture_fingerprint(poses: np.ndarray, Ks: list[np.ndarray], stems: list[str]) -> str:
    """16 hex digits of sha256 over the stems, poses [N, 4, 4] and intrinsics [N, 3, 3] (float64)."""
    digest = hashlib.sha256()
    digest.update(json.dumps(stems).encode())
    digest.update(np.ascontiguousarray(poses, dtype=np.float64).tobytes())
    digest.update(np.ascontiguousarray(np.stack(Ks), dtype=np.float64).tobytes())
    return digest.hexdigest()[:16]


def fingerprint_of(capture: Capture) -> str:
    """:func:`capture_fingerprint` of a capture's frames (the order precompute uses)."""
    stems = [frame.stem for frame in capture.frames]
    poses = np.stack([np.asarray(frame.world_T_cam, dtype=np.float64) for frame in capture.frames])
    return capture_fingerprint(poses, [np.asarray(frame.K) for frame in capture.frames], stems)


def check_image_decodes(path: Path) -> None:
    """Decode the whole image (PIL); CaptureError naming it when it is truncated or corrupt."""
    from PIL import Image

    try:
        with Image.open(path) as image:
            image.load()
    except (OSError, SyntaxError, ValueError) as err:
        raise CaptureError(f"{path}: the image cannot be decoded ({err}; truncated or corrupt); "
                           f"replace the file") from None


def validate_capture(path: str | Path, decode_images: bool = True, min_frames: int = 1) -> Capture:
    """The capture at ``path`` after every check (see the module docstring); CaptureError otherwise."""
    capture = load_capture(path)
    if len(capture.frames) < min_frames:
        raise CaptureError(f"{path}: needs at least {min_frames} posed frames, found {len(capture.frames)}")
    if decode_images:
        for frame in capture.frames:
            check_image_decodes(frame.image_path)
    return capture


# ---------------------------------------------------------------------------------------------
# maps


@dataclass
class MapsCheck:
    """What :func:`check_maps` found; ``problem`` is None when the maps can be used."""

    foreign: str | None = None
    """Why the whole folder does not belong to the capture (no index, other capture, bad index)."""
    missing: list[str] = field(default_factory=list)
    """Stems without a complete set of maps made by a finished precompute frame."""
    bad: dict[str, str] = field(default_factory=dict)
    """Stem -> what is wrong with its files (naming the file)."""
    command: str = ""
    """The precompute command that (re)computes exactly the missing and bad frames."""
    views: int = 0
    """Number of views checked."""
    folder: str = ""
    """The maps folder checked."""

    @property
    def ok(self) -> bool:
        return self.foreign is None and not self.missing and not self.bad

    @property
    def frames(self) -> list[str]:
        return sorted(set(self.missing) | set(self.bad))

    def problem(self) -> str | None:
        if self.foreign is not None:
            return self.foreign
        if not self.frames:
            return None
        shown = ", ".join(self.frames[:8]) + (", ..." if len(self.frames) > 8 else "")
        reasons = list(self.bad.values())[:3]
        detail = f" ({'; '.join(reasons)}{'; ...' if len(self.bad) > 3 else ''})" if reasons else ""
        return (f"{len(self.frames)} of {self.views} training views have no complete MVSA maps in {self.folder}: "
                f"{shown}{detail}; recompute only those with `{self.command}`")


def recompute_command(data: Path, maps_root: Path, index: dict | None, stems: list[str] | None,
                      default_root: Path) -> str:
    """The `mvsa_splat precompute` command with the index's settings for ``stems`` (all if None)."""
    args = ["mvsa_splat", "precompute", "--data", str(data)]
    settings = (index or {}).get("settings", {}) if isinstance(index, dict) else {}
    model = (index or {}).get("model", {}) if isinstance(index, dict) else {}
    if settings.get("model_kind") in ("planesweep", "classical"):
        args += ["--model", settings["model_kind"]]
    elif isinstance(model, dict) and isinstance(model.get("checkpoint"), dict) and model["checkpoint"].get("path"):
        args += ["--checkpoint", str(model["checkpoint"]["path"])]
    if Path(maps_root).resolve() != Path(default_root).resolve():
        args += ["--output", str(maps_root)]
    hw = settings.get("model_resolution_hw")
    if isinstance(hw, list) and len(hw) == 2:
        args += ["--resolution", f"{hw[1]}x{hw[0]}"]
    for key, default in PRECOMPUTE_DEFAULTS.items():
        value = settings.get(key, default)
        if value != default:
            flag = "--" + key.replace("_", "-")
            args += [flag] if value is True else [f"--no-{key.replace('_', '-')}"] if value is False else [flag, str(value)]
    if stems:
        args += ["--frames", ",".join(stems)]
    return " ".join(shlex.quote(a) for a in args)


def check_maps(maps, capture: Capture, data: Path, stems: list[str] | None = None) -> MapsCheck:
    """Whether ``maps`` (a MapsFolder) belongs to ``capture`` for the views ``stems`` (default all).

    A view is usable when the index lists it as done with the index's settings and its depth,
    normal and confidence are complete, finite and at the image's size."""
    data = Path(data)
    default_root = (data.parent if data.suffix == ".json" else data) / "mvsa"
    frames = {frame.stem: frame for frame in capture.frames}
    wanted = list(frames) if stems is None else list(stems)
    check = MapsCheck(views=len(wanted), folder=str(maps.root))
    try:
        index = maps.read_index()
    except ValueError as err:  # the maps folder's IndexFileError (captures cannot import precompute)
        check.foreign = f"{err}"
        return check
    full = recompute_command(data, maps.root, None, None, default_root)
    if index is None:
        check.foreign = (f"{maps.index_path} not found: the maps in {maps.root} were not made by a finished "
                         f"`mvsa_splat precompute` of this capture; run `{full}`")
        return check
    if not isinstance(index, dict) or not isinstance(index.get("frames"), dict):
        check.foreign = f"{maps.index_path}: not an mvsa index (no 'frames'); rerun `{full} --overwrite`"
        return check
    settings = index.get("settings") if isinstance(index.get("settings"), dict) else {}
    recorded = settings.get("capture")
    expected = fingerprint_of(capture)
    if recorded != expected:
        check.foreign = (f"{maps.index_path}: the maps were made for another capture (fingerprint {recorded}, this "
                         f"capture's poses, intrinsics and image names give {expected}); recompute them with "
                         f"`{recompute_command(data, maps.root, index, None, default_root)} --overwrite`")
        return check
    digest = index.get("settings_hash")
    for stem in wanted:
        entry = index["frames"].get(stem)
        if not isinstance(entry, dict) or entry.get("status") != "done":
            check.missing.append(stem)
            continue
        if digest is not None and entry.get("settings_hash") != digest:
            check.bad[stem] = f"{stem} was made with other settings than {maps.index_path} records"
            continue
        frame = frames.get(stem)
        image_hw = None if frame is None else (frame.height, frame.width)
        problem = maps.frame_problem(stem, "done", image_hw)
        if problem is not None and not problem.endswith(": missing"):  # previews are not needed
            check.bad[stem] = re.sub(r";\s+(re)?run .*$", "", problem)
    if check.frames:
        check.command = recompute_command(data, maps.root, index, check.frames, default_root)
    return check


__all__ = ["MapsCheck", "capture_fingerprint", "check_image_decodes", "check_maps", "fingerprint_of",
           "recompute_command", "validate_capture"]
