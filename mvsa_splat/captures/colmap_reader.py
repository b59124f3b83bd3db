"""Read and write COLMAP sparse models (cameras/images/points3D in .bin or .txt).

Parsing and writing go through nerfstudio's copies of COLMAP's own scripts
(`nerfstudio.data.utils.colmap_parsing_utils`) and camera parameters through
`nerfstudio.process_data.colmap_utils.parse_colmap_camera_params`, so a model reads exactly as
`ns-process-data` would read it. COLMAP's world frame is kept as it is (no applied_transform);
COLMAP already uses the OpenCV camera frame and +0.5 pixel centres.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mvsa.atomic_io import atomic_path

from .capture import Capture, CaptureError, CaptureFileNotFoundError, Frame, check_pose, intrinsics_matrix
from .ground_truth import read_ground_truth
from .nerfstudio_reader import check_image, check_unique_stems

MODEL_DIRS = ("sparse/0", "sparse", "colmap/sparse/0")


def _has_model(directory: Path) -> bool:
    return any((directory / f"cameras{ext}").is_file() and (directory / f"images{ext}").is_file() for ext in (".bin", ".txt"))


def find_colmap_model(path: Path) -> tuple[Path, Path] | None:
    """(model_dir, capture_root) for a capture directory or a model directory; None if there is no model.

    The capture root is the directory holding `images/` (COLMAP image names are relative to it).
    """
    path = Path(path)
    candidates = [(path / sub, path) for sub in MODEL_DIRS] + [(path, None)]
    for model_dir, root in candidates:
        if not _has_model(model_dir):
            continue
        if root is None:  # a model directory given directly: find images/ above it
            root = next((p for p in (model_dir.parent, model_dir.parent.parent, model_dir.parent.parent.parent)
                         if (p / "images").is_dir()), model_dir.parent)
        return model_dir, root
    return None


def _read_model(model_dir: Path) -> tuple[dict, dict, Path | None]:
    from nerfstudio.data.utils import colmap_parsing_utils as cpu

    ext = ".bin" if (model_dir / "cameras.bin").is_file() and (model_dir / "images.bin").is_file() else ".txt"
    try:
        if ext == ".bin":
            cameras = cpu.read_cameras_binary(model_dir / "cameras.bin")
            images = cpu.read_images_binary(model_dir / "images.bin")
        else:
            cameras = cpu.read_cameras_text(model_dir / "cameras.txt")
            images = cpu.read_images_text(model_dir / "images.txt")
    except Exception as err:  # noqa: BLE001 - struct.error, ValueError, IndexError from truncated/garbled files
        raise CaptureError(f"{model_dir}/cameras{ext}, images{ext}: cannot be parsed ({err}); re-export the model") from err
    points = model_dir / f"points3D{ext}"
    return cameras, images, points if points.is_file() else None


def _camera_params(camera: Any, where: str) -> tuple[np.ndarray, str, np.ndarray]:
    """(K, our camera model, distortion [k1,k2,k3,k4,p1,p2]) via nerfstudio's parse_colmap_camera_params."""
    from nerfstudio.process_data.colmap_utils import parse_colmap_camera_params

    try:
        params = parse_colmap_camera_params(camera)
    except (NotImplementedError, IndexError, KeyError, TypeError, ValueError) as err:
        raise CaptureError(
            f"{where}: COLMAP camera {camera.id} has model {camera.model!r}, which is not supported ({err}); "
            "use PINHOLE, SIMPLE_PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV or OPENCV_FISHEYE (or run colmap image_undistorter)"
        ) from err
    distortion = np.array([float(params.get(key, 0.0)) for key in ("k1", "k2", "k3", "k4", "p1", "p2")])
    model = params["camera_model"]
    if model == "OPENCV" and not np.any(distortion != 0.0):
        model = "PINHOLE"
    K = intrinsics_matrix(params["fl_x"], params["fl_y"], params["cx"], params["cy"])
    if not (np.isfinite(K).all() and np.isfinite(distortion).all()) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CaptureError(f"{where}: COLMAP camera {camera.id} has non-finite or non-positive parameters "
                           f"{np.asarray(camera.params).tolist()}; fix the camera in the model")
    if int(camera.width) < 1 or int(camera.height) < 1:
        raise CaptureError(f"{where}: COLMAP camera {camera.id} is {camera.width}x{camera.height} pixels; fix its size")
    return K, model, distortion


def read_colmap(path: Path, check_images: bool = True) -> Capture:
    """Read a COLMAP capture: a directory with sparse/0 (or sparse/, colmap/sparse/0) and images/, or the model dir."""
    from nerfstudio.data.utils.colmap_parsing_utils import qvec2rotmat

    found = find_colmap_model(Path(path))
    if found is None:
        raise CaptureFileNotFoundError(
            f"no COLMAP model under {path}: expected cameras.bin/images.bin (or .txt) in one of {', '.join(MODEL_DIRS)}"
        )
    model_dir, root = found
    image_dir = root / "images"
    cameras, images, points_path = _read_model(model_dir)
    if not images:
        raise CaptureError(f"{model_dir}: the model has no registered images; re-run the reconstruction")
    frames = []
    for image_id, image in images.items():
        where = f"{model_dir} image {image_id} ({image.name})"
        if image.camera_id not in cameras:
            raise CaptureError(f"{where}: refers to camera {image.camera_id}, which is not in cameras of {model_dir}; re-export the model")
        camera = cameras[image.camera_id]
        K, model, distortion = _camera_params(camera, where)
        qvec = np.asarray(image.qvec, dtype=np.float64)
        if not np.isfinite(qvec).all() or not np.isfinite(image.tvec).all() or np.linalg.norm(qvec) == 0:
            raise CaptureError(f"{where}: pose contains NaN/inf or a zero quaternion; fix or remove this image")
        if abs(np.linalg.norm(qvec) - 1.0) > 1e-3:
            raise CaptureError(f"{where}: quaternion norm {np.linalg.norm(qvec):.4g} != 1, not a rotation; fix the model")
        cam_T_world = np.eye(4)
        cam_T_world[:3, :3] = qvec2rotmat(qvec)
        cam_T_world[:3, 3] = np.asarray(image.tvec, dtype=np.float64)
        world_T_cam = check_pose(np.linalg.inv(cam_T_world), where)
        image_path = image_dir / image.name
        check_image(image_path, int(camera.width), int(camera.height), where, check_images)
        frames.append(
            Frame(
                image_path=image_path,
                K=K,
                width=int(camera.width),
                height=int(camera.height),
                world_T_cam=world_T_cam,
                camera_model=model,
                distortion=distortion if model != "PINHOLE" else np.zeros(6),
                colmap_image_id=int(image_id),
            )
        )
    frames.sort(key=lambda frame: str(frame.image_path))
    check_unique_stems(frames, str(model_dir))
    ground_truth = read_ground_truth(root)
    return Capture(
        frames=frames,
        root=root,
        source="colmap",
        metres_per_unit=None if ground_truth is None else ground_truth.info.get("metres_per_unit"),
        ground_truth=ground_truth,
        metadata={"colmap_model_dir": str(model_dir), "points3D_path": None if points_path is None else str(points_path)},
    )


def _colmap_camera(frame: Frame, camera_id: int) -> Any:
    from nerfstudio.data.utils.colmap_parsing_utils import Camera

    fx, fy, cx, cy = frame.K[0, 0], frame.K[1, 1], frame.K[0, 2], frame.K[1, 2]
    k1, k2, k3, k4, p1, p2 = (float(v) for v in frame.distortion)
    if frame.camera_model == "PINHOLE":
        model, params = "PINHOLE", [fx, fy, cx, cy]
    elif frame.camera_model == "OPENCV":
        if k3 != 0.0 or k4 != 0.0:
            raise CaptureError(f"{frame.image_path.name}: COLMAP's OPENCV model has no k3/k4; undistort the frame first")
        model, params = "OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2]
    elif frame.camera_model == "OPENCV_FISHEYE":
        model, params = "OPENCV_FISHEYE", [fx, fy, cx, cy, k1, k2, k3, k4]
    else:
        raise CaptureError(f"{frame.image_path.name}: camera model {frame.camera_model!r} has no COLMAP equivalent")
    return Camera(id=camera_id, model=model, width=int(frame.width), height=int(frame.height),
                  params=np.asarray(params, dtype=np.float64))


def write_colmap_capture(
    capture: Capture,
    model_dir: Path | None = None,
    points_xyz: np.ndarray | None = None,
    points_rgb: np.ndarray | None = None,
    binary: bool = False,
) -> Path:
    """Write `capture` as a COLMAP model (default ROOT/sparse/0) with nerfstudio's COLMAP writers.

    One COLMAP camera per distinct intrinsics; image names are relative to ROOT/images (so images must
    live there). Optional points [P, 3] (world, capture units) with colours [P, 3] uint8 become points3D
    with empty tracks. Text by default (exact float round trip), binary with `binary=True`.
    """
    from nerfstudio.data.utils import colmap_parsing_utils as cpu

    model_dir = Path(model_dir) if model_dir is not None else capture.root / "sparse" / "0"
    image_dir = capture.root / "images"
    cameras: dict[int, Any] = {}
    camera_ids: dict[tuple, int] = {}
    images: dict[int, Any] = {}
    for index, frame in enumerate(capture.frames):
        key = (frame.camera_model, frame.width, frame.height, tuple(frame.K.ravel()), tuple(np.asarray(frame.distortion).ravel()))
        if key not in camera_ids:
            camera_ids[key] = len(camera_ids) + 1
            cameras[camera_ids[key]] = _colmap_camera(frame, camera_ids[key])
        try:
            name = frame.image_path.relative_to(image_dir).as_posix()
        except ValueError as err:
            raise CaptureError(f"cannot write a COLMAP model: {frame.image_path} is not inside {image_dir}") from err
        cam_T_world = frame.cam_T_world
        image_id = int(frame.colmap_image_id) if frame.colmap_image_id is not None else index + 1
        images[image_id] = cpu.Image(
            id=image_id,
            qvec=cpu.rotmat2qvec(cam_T_world[:3, :3]),
            tvec=cam_T_world[:3, 3].copy(),
            camera_id=camera_ids[key],
            name=name,
            xys=np.zeros((0, 2)),
            point3D_ids=np.zeros((0,), dtype=np.int64),
        )
    points: dict[int, Any] = {}
    if points_xyz is not None:
        rgb = np.zeros_like(points_xyz, dtype=np.uint8) if points_rgb is None else np.asarray(points_rgb, dtype=np.uint8)
        for index, (xyz, colour) in enumerate(zip(np.asarray(points_xyz, dtype=np.float64), rgb)):
            points[index + 1] = cpu.Point3D(id=index + 1, xyz=xyz, rgb=colour, error=0.0,
                                            image_ids=np.zeros((0,), dtype=np.int64), point2D_idxs=np.zeros((0,), dtype=np.int64))
    model_dir.mkdir(parents=True, exist_ok=True)
    ext = ".bin" if binary else ".txt"
    writers = {
        "cameras": (cpu.write_cameras_binary if binary else cpu.write_cameras_text, cameras),
        "images": (cpu.write_images_binary if binary else cpu.write_images_text, images),
        "points3D": (cpu.write_points3D_binary if binary else cpu.write_points3D_text, points),
    }
    for name, (writer, content) in writers.items():
        with atomic_path(model_dir / f"{name}{ext}") as tmp:
            writer(content, str(tmp))
    return model_dir
