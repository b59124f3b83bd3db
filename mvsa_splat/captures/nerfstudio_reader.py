"""Read and write nerfstudio `transforms.json` captures.

The keys are interpreted as nerfstudio's own `Nerfstudio` dataparser does (shared or per-frame
`fl_x, fl_y, cx, cy, w, h`, distortion `k1..k4, p1, p2` or `distortion_params`, `camera_model`,
OpenGL `transform_matrix`, `mask_path`, `depth_file_path`, `applied_transform`, `applied_scale`,
`ply_file_path`), with nerfstudio's `camera_utils.get_distortion_params` for the distortion order.
Poses are kept in the file's world frame (the one *after* `applied_transform`) and converted to
OpenCV camera-to-world. Frames are sorted by file name, as nerfstudio sorts them.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from mvsa.camera import flip_opencv_opengl

from .capture import (
    CAMERA_MODELS,
    Capture,
    CaptureError,
    CaptureFileNotFoundError,
    Frame,
    check_pose,
    intrinsics_matrix,
)
from .ground_truth import atomic_write_text, read_ground_truth

_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
NERFSTUDIO_COLMAP_APPLIED_TRANSFORM = [[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, -1, 0]]
"""The ``applied_transform`` nerfstudio's dataparser assumes when a capture with ``colmap/sparse/0``
has none (``NerfstudioDataParser._generate_dataparser_outputs``)."""
_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h")


def _distortion(source: dict[str, Any], where: str) -> np.ndarray:
    """[k1, k2, k3, k4, p1, p2], the order of nerfstudio's camera_utils.get_distortion_params.

    (Built here rather than through that function to keep torch out of reading a json; a test checks
    that the two agree.)
    """
    if "distortion_params" in source:
        params = _numbers(source["distortion_params"], where, "distortion_params").ravel()
        if params.shape != (6,) or not np.isfinite(params).all():
            raise CaptureError(f"{where}: distortion_params must be 6 finite numbers [k1, k2, k3, k4, p1, p2]; fix it")
        return params
    params = np.array([_number(source.get(key, 0.0), where, key) for key in _DISTORTION_KEYS], dtype=np.float64)
    if not np.isfinite(params).all():
        raise CaptureError(f"{where}: distortion k1..k4/p1/p2 are not finite; fix them")
    return params


def _camera_model(meta: dict[str, Any], distortion: np.ndarray, where: str) -> str:
    """Our camera model for a frame, following nerfstudio's CAMERA_MODEL_TO_TYPE."""
    name = meta.get("camera_model")
    if name is None or name in ("PINHOLE", "SIMPLE_PINHOLE", "OPENCV", "SIMPLE_RADIAL", "RADIAL"):
        # nerfstudio treats all of these as PERSPECTIVE and applies whatever distortion is given
        return "OPENCV" if np.any(distortion != 0.0) else "PINHOLE"
    if name == "OPENCV_FISHEYE":
        return name
    raise CaptureError(
        f"{where}: camera_model {name!r} is not supported; use one of {', '.join(CAMERA_MODELS)} "
        "(re-export the capture as perspective images)"
    )


def image_size_on_disk(path: Path) -> tuple[int, int]:
    """(width, height) from the image header (PIL reads only the header)."""
    from PIL import Image

    try:
        with Image.open(path) as image:
            return image.size
    except OSError as err:
        raise CaptureError(f"{path}: cannot be read as an image ({err}); replace the file") from err


def check_image(path: Path, width: int, height: int, where: str, check_size: bool) -> None:
    """Raise if the image is missing or (when `check_size`) its size differs from (width, height)."""
    if not path.is_file():
        raise CaptureFileNotFoundError(f"{where}: image {path} not found; fix the path in the capture file or restore the image")
    if check_size:
        size = image_size_on_disk(path)
        if size != (width, height):
            raise CaptureError(
                f"{where}: image {path.name} is {size[0]}x{size[1]} on disk but the capture says {width}x{height}; "
                "fix w/h (and scale fl_x, fl_y, cx, cy) or use the full-resolution images"
            )


def check_unique_stems(frames: list[Frame], where: str) -> None:
    seen: dict[str, Path] = {}
    for frame in frames:
        if frame.stem in seen:
            raise CaptureError(
                f"{where}: images {seen[frame.stem]} and {frame.image_path} share the stem '{frame.stem}', "
                "which keys every per-frame output; rename one of them"
            )
        seen[frame.stem] = frame.image_path


def _number(value: Any, where: str, key: str) -> float:
    """A JSON number (not a string, bool or list), else CaptureError naming the key."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CaptureError(f"{where}: {key!r} is {value!r}, not a number; write it as a JSON number")
    return float(value)


def _numbers(value: Any, where: str, key: str) -> np.ndarray:
    """A (nested) list of JSON numbers as float64, else CaptureError naming the key."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CaptureError(f"{where}: {key!r} must be a list of numbers, got {str(value)[:60]}") from None
    if array.dtype == object:
        raise CaptureError(f"{where}: {key!r} must be a list of numbers, got {str(value)[:60]}")
    return array


def _optional_path(root: Path, source: dict[str, Any], key: str, where: str) -> Path | None:
    value = source.get(key)
    if not value:
        return None
    if not isinstance(value, str):
        raise CaptureError(f"{where}: {key!r} must be a path string, got {value!r}")
    return root / value


def _as_4x4(matrix: Any, where: str) -> np.ndarray:
    array = _numbers(matrix, where, "matrix")
    if array.shape == (3, 4):
        array = np.concatenate([array, [[0.0, 0.0, 0.0, 1.0]]], axis=0)
    if array.shape != (4, 4):
        raise CaptureError(f"{where}: expected a 4x4 or 3x4 matrix, got shape {array.shape}; fix the matrix")
    return array


def read_nerfstudio(path: Path, check_images: bool = True) -> Capture:
    """Read a nerfstudio capture: a directory holding transforms.json, or the json file itself."""
    path = Path(path)
    json_path = path if path.suffix == ".json" else path / "transforms.json"
    if not json_path.is_file():
        raise CaptureFileNotFoundError(f"{json_path} not found; pass a directory with transforms.json or the json file")
    root = json_path.parent
    try:
        meta = json.loads(json_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CaptureError(f"{json_path}: not valid JSON ({err}); fix the file") from None
    except OSError as err:
        raise CaptureError(f"{json_path}: cannot be read ({err.strerror or err}); check its permissions") from None
    if not isinstance(meta, dict):
        raise CaptureError(f"{json_path}: the top level is a JSON {type(meta).__name__}, expected an object "
                           f"with 'frames' and the camera keys (as ns-process-data writes it)")
    raw_frames = meta.get("frames") or []
    if not isinstance(raw_frames, list):
        raise CaptureError(f"{json_path}: 'frames' must be a list of frame objects, got {type(raw_frames).__name__}")
    if not raw_frames:
        raise CaptureError(f"{json_path}: has no frames; add a 'frames' list (ns-process-data writes one)")

    distortion_shared = any(key in meta for key in (*_DISTORTION_KEYS, "distortion_params"))
    frames = []
    seen_paths: dict[str, int] = {}
    for index, raw in enumerate(raw_frames):
        if not isinstance(raw, dict):
            raise CaptureError(f"{json_path} frame {index}: expected an object with file_path and "
                               f"transform_matrix, got {type(raw).__name__}")
        file_path = raw.get("file_path")
        where = f"{json_path} frame {index}" + (f" ({file_path})" if file_path else "")
        if not file_path or not isinstance(file_path, str):
            raise CaptureError(f"{where}: no file_path string; add the image path relative to {root}")
        if file_path in seen_paths:
            raise CaptureError(f"{where}: the same file_path as frame {seen_paths[file_path]}; remove the duplicate")
        seen_paths[file_path] = index
        values = {}
        for key in _INTRINSIC_KEYS:
            value = raw.get(key, meta.get(key))
            if value is None:
                raise CaptureError(f"{where}: no {key!r} (neither in the frame nor at the top level); add fl_x, fl_y, cx, cy, w, h")
            values[key] = _number(value, where, key)
        if not np.isfinite(list(values.values())).all() or values["fl_x"] <= 0 or values["fl_y"] <= 0:
            raise CaptureError(f"{where}: intrinsics {values} are not finite positive focal lengths; fix them")
        if values["w"] != int(values["w"]) or values["h"] != int(values["h"]) or values["w"] < 1 or values["h"] < 1:
            raise CaptureError(f"{where}: w, h = {values['w']}, {values['h']} must be positive whole pixel counts")
        distortion = _distortion(meta if distortion_shared else raw, where)
        camera_model = _camera_model({**meta, **({"camera_model": raw["camera_model"]} if "camera_model" in raw else {})},
                                     distortion, where)
        if "transform_matrix" not in raw:
            raise CaptureError(f"{where}: no transform_matrix; add the OpenGL camera-to-world pose")
        c2w_gl = _as_4x4(raw["transform_matrix"], where)
        world_T_cam = check_pose(flip_opencv_opengl(c2w_gl), where)
        width, height = int(values["w"]), int(values["h"])
        image_path = root / file_path
        check_image(image_path, width, height, where, check_images)
        frames.append(
            Frame(
                image_path=image_path,
                K=intrinsics_matrix(values["fl_x"], values["fl_y"], values["cx"], values["cy"]),
                width=width,
                height=height,
                world_T_cam=world_T_cam,
                camera_model=camera_model,
                distortion=distortion if camera_model != "PINHOLE" else np.zeros(6),
                mask_path=_optional_path(root, raw, "mask_path", where),
                depth_path=_optional_path(root, raw, "depth_file_path", where),
                colmap_image_id=raw.get("colmap_im_id"),
            )
        )
    frames.sort(key=lambda frame: str(frame.image_path))
    check_unique_stems(frames, str(json_path))

    applied_transform, assumed = None, False
    if "applied_transform" in meta:
        applied_transform = _as_4x4(meta["applied_transform"], f"{json_path} applied_transform")
    elif (path / "colmap" / "sparse" / "0").exists():
        # what nerfstudio's dataparser assumes for such a capture (the transform ns-process-data
        # applied before it wrote the field); the same path test, so that we agree with it
        applied_transform, assumed = _as_4x4(NERFSTUDIO_COLMAP_APPLIED_TRANSFORM, "nerfstudio's COLMAP default"), True
    ground_truth = read_ground_truth(root)
    return Capture(
        frames=frames,
        root=root,
        source="nerfstudio",
        applied_transform=applied_transform,
        applied_scale=_number(meta["applied_scale"], str(json_path), "applied_scale") if "applied_scale" in meta else None,
        metres_per_unit=None if ground_truth is None else ground_truth.info.get("metres_per_unit"),
        ply_path=_optional_path(root, meta, "ply_file_path", str(json_path)),
        ground_truth=ground_truth,
        metadata={"transforms_path": str(json_path), "applied_transform_assumed": assumed},
    )


def _intrinsics_dict(frame: Frame) -> dict[str, Any]:
    out: dict[str, Any] = {
        "fl_x": float(frame.K[0, 0]),
        "fl_y": float(frame.K[1, 1]),
        "cx": float(frame.K[0, 2]),
        "cy": float(frame.K[1, 2]),
        "w": int(frame.width),
        "h": int(frame.height),
    }
    k1, k2, k3, k4, p1, p2 = (float(v) for v in frame.distortion)
    if frame.camera_model == "OPENCV":
        out.update(k1=k1, k2=k2, k3=k3, p1=p1, p2=p2)
    elif frame.camera_model == "OPENCV_FISHEYE":
        out.update(k1=k1, k2=k2, k3=k3, k4=k4)
    return out


def write_nerfstudio_capture(
    capture: Capture,
    path: Path | None = None,
    ply_file_path: str | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write `capture` as a nerfstudio transforms.json (OpenGL c2w; intrinsics shared when all frames agree).

    Image/mask/depth paths are written relative to the json's directory (default capture.root).
    `applied_transform` / `applied_scale` are written only if the capture has them.
    """
    json_path = Path(path) if path is not None else capture.root / "transforms.json"
    root = json_path.parent
    if not capture.frames:
        raise CaptureError(f"cannot write {json_path}: the capture has no frames")
    models = {frame.camera_model for frame in capture.frames}
    if len(models) != 1:
        raise CaptureError(f"cannot write {json_path}: nerfstudio needs one camera_model, the frames have {sorted(models)}")
    intrinsics = [_intrinsics_dict(frame) for frame in capture.frames]
    shared = all(item == intrinsics[0] for item in intrinsics)
    meta: dict[str, Any] = {"camera_model": models.pop()}
    if shared:
        meta.update(intrinsics[0])

    def rel(file: Path) -> str:
        try:
            return Path(file).relative_to(root).as_posix()
        except ValueError as err:
            raise CaptureError(f"cannot write {json_path}: {file} is not inside {root}; copy it there first") from err

    frames = []
    for frame, intr in zip(capture.frames, intrinsics):
        entry: dict[str, Any] = {"file_path": rel(frame.image_path), "transform_matrix": flip_opencv_opengl(frame.world_T_cam).tolist()}
        if not shared:
            entry.update(intr)
        if frame.mask_path is not None:
            entry["mask_path"] = rel(frame.mask_path)
        if frame.depth_path is not None:
            entry["depth_file_path"] = rel(frame.depth_path)
        if frame.colmap_image_id is not None:
            entry["colmap_im_id"] = int(frame.colmap_image_id)
        frames.append(entry)
    meta["frames"] = frames
    if capture.applied_transform is not None:
        meta["applied_transform"] = np.asarray(capture.applied_transform)[:3].tolist()
    if capture.applied_scale is not None:
        meta["applied_scale"] = float(capture.applied_scale)
    if ply_file_path is None and capture.ply_path is not None:
        ply_file_path = rel(capture.ply_path)
    if ply_file_path is not None:
        meta["ply_file_path"] = ply_file_path
    meta.update(extra or {})
    atomic_write_text(json_path, json.dumps(meta, indent=2))
    return json_path


__all__ = ["read_nerfstudio", "write_nerfstudio_capture"]
