"""Plain-data description of a capture: frames, intrinsics, poses, units, optional ground truth.

Camera conventions are those of ``mvsa.camera`` (written and converted there, once):

- ``world_T_cam``: camera-to-world 4x4, **OpenCV** camera frame (x right, y down, z forward);
  ``mvsa.camera.flip_opencv_opengl`` converts to and from nerfstudio's OpenGL poses.
- ``K``: 3x3 intrinsics at the frame's own resolution with pixel centres at **+0.5**
  (COLMAP / nerfstudio convention: the centre of the top-left pixel is (0.5, 0.5), so the image
  spans [0, W] x [0, H] and a centred principal point is (W/2, H/2)). OpenCV uses integer pixel
  centres; `undistort_frame` converts K around every OpenCV call.
- depth = z along the optical axis in capture units; normals are unit vectors in the OpenCV camera
  frame facing the camera (n . view_dir <= 0).
- World frame: the frame the poses are stored in. For a nerfstudio ``transforms.json`` that is the
  file's frame, *after* the ``applied_transform`` that ``ns-process-data`` already applied to the
  original (e.g. COLMAP) poses; we keep it and expose ``applied_transform`` so callers can go back.
- ``distortion``: nerfstudio order ``[k1, k2, k3, k4, p1, p2]`` (as
  ``nerfstudio.cameras.camera_utils.get_distortion_params``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

CAMERA_MODELS = ("PINHOLE", "OPENCV", "OPENCV_FISHEYE")


class CaptureError(ValueError):
    """A capture on disk cannot be read; the message names the file/frame and the fix."""


class CaptureFileNotFoundError(CaptureError, FileNotFoundError):
    """A file a capture refers to (image, model, transforms.json) does not exist."""


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """K [3, 3] from focal lengths and principal point (+0.5 pixel-centre convention)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def rigid_error(world_T_cam: np.ndarray) -> float:
    """How far a 4x4 is from a rigid transform: max |R^T R - I|, |det R - 1| and |bottom row - [0,0,0,1]|."""
    rotation = world_T_cam[:3, :3]
    orth = np.abs(rotation.T @ rotation - np.eye(3)).max()
    det = abs(np.linalg.det(rotation) - 1.0)
    bottom = np.abs(world_T_cam[3] - np.array([0.0, 0.0, 0.0, 1.0])).max()
    return float(max(orth, det, bottom))


def check_pose(world_T_cam: np.ndarray, where: str, tol: float = 1e-3) -> np.ndarray:
    """Validate a camera-to-world pose; raise CaptureError naming `where` if it is not a finite rigid 4x4."""
    pose = np.asarray(world_T_cam, dtype=np.float64)
    if pose.shape != (4, 4):
        raise CaptureError(f"{where}: pose has shape {pose.shape}, expected 4x4 (or 3x4); fix the pose matrix")
    if not np.isfinite(pose).all():
        raise CaptureError(f"{where}: pose contains NaN or inf; fix or remove this frame")
    err = rigid_error(pose)
    if err > tol:
        raise CaptureError(
            f"{where}: pose is not rigid (rotation not orthonormal with det +1, error {err:.3g} > {tol:g}); "
            "store an unscaled rotation + translation (put scale in applied_scale) or remove this frame"
        )
    return pose


@dataclass(frozen=True, eq=False)
class Frame:
    """One image of a capture with its camera (see the module docstring for conventions)."""

    image_path: Path
    """Absolute path of the image file."""
    K: np.ndarray
    """Intrinsics [3, 3] at (width, height), pixel centres at +0.5 (COLMAP/nerfstudio convention)."""
    width: int
    """Image width in pixels (as stored in the capture file and checked against the image)."""
    height: int
    """Image height in pixels."""
    world_T_cam: np.ndarray
    """Camera-to-world [4, 4], OpenCV camera frame (x right, y down, z forward), capture units."""
    camera_model: str = "PINHOLE"
    """PINHOLE, OPENCV (radial-tangential) or OPENCV_FISHEYE (equidistant)."""
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(6))
    """Distortion [k1, k2, k3, k4, p1, p2] (nerfstudio order); zeros for PINHOLE."""
    mask_path: Path | None = None
    """Optional mask image (nerfstudio: 0 = ignore)."""
    depth_path: Path | None = None
    """Optional sensor depth referenced by the capture file (nerfstudio `depth_file_path`; its unit is
    the capture's business, nerfstudio assumes millimetres for 16-bit PNG). True synthetic depth is
    NOT here: see `Capture.ground_truth`."""
    colmap_image_id: int | None = None
    """Image id in the COLMAP model the frame came from, when known."""

    @property
    def stem(self) -> str:
        """File name without extension; the key of every per-frame output (mvsa/depth/<stem>.npy, ...)."""
        return self.image_path.stem

    @property
    def cam_T_world(self) -> np.ndarray:
        """World-to-camera [4, 4] (OpenCV)."""
        return np.linalg.inv(self.world_T_cam)

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height)."""
        return (self.width, self.height)

    @property
    def is_distorted(self) -> bool:
        """True when the frame needs `undistort_frame` before a pinhole model (MVSA) can use it."""
        return self.camera_model != "PINHOLE" and bool(np.any(np.asarray(self.distortion) != 0.0))

    def replace(self, **changes: Any) -> Frame:
        """A copy with some fields changed (e.g. `frame.replace(K=K_new, camera_model="PINHOLE")`)."""
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """True geometry of a synthetic (or otherwise measured) capture, described by ground_truth.json."""

    depth_dir: Path | None = None
    """Directory of <stem>.npy float32 [H, W] z-depths in capture units, 0 = invalid (sky/no data)."""
    normals_dir: Path | None = None
    """Directory of <stem>.npy [H, W, 3] unit normals, OpenCV camera frame, facing the camera, 0 = invalid."""
    mesh_path: Path | None = None
    """Surface mesh in capture units (world frame of the poses)."""
    world_T_cams: dict[str, np.ndarray] = field(default_factory=dict)
    """True camera-to-world poses (OpenCV) per stem, before any pose noise; empty if unknown."""
    info: dict[str, Any] = field(default_factory=dict)
    """The parsed ground_truth.json."""

    def depth_path(self, stem: str) -> Path | None:
        """Path of the true depth of `stem`, or None if there is none."""
        path = None if self.depth_dir is None else self.depth_dir / f"{stem}.npy"
        return path if path is not None and path.is_file() else None

    def normal_path(self, stem: str) -> Path | None:
        """Path of the true normals of `stem`, or None if there are none."""
        path = None if self.normals_dir is None else self.normals_dir / f"{stem}.npy"
        return path if path is not None and path.is_file() else None

    def load_depth(self, stem: str) -> np.ndarray:
        """True depth [H, W] float32 (capture units, 0 = invalid)."""
        path = self.depth_path(stem)
        if path is None:
            raise CaptureFileNotFoundError(f"no true depth for frame '{stem}' in {self.depth_dir}; this frame has no ground truth")
        return np.load(path).astype(np.float32)

    def load_normals(self, stem: str) -> np.ndarray:
        """True normals [H, W, 3] float32 (OpenCV camera frame, facing the camera, 0 = invalid)."""
        path = self.normal_path(stem)
        if path is None:
            raise CaptureFileNotFoundError(f"no true normals for frame '{stem}' in {self.normals_dir}; this frame has no ground truth")
        return np.load(path).astype(np.float32)


@dataclass
class Capture:
    """Frames of a capture plus what is known about its units; knows nothing of nerfstudio's dataparser.

    Frames are sorted by image file name, the order nerfstudio's dataparser uses.
    """

    frames: list[Frame]
    """The images with their cameras."""
    root: Path
    """Capture directory (relative paths in the capture files are relative to it)."""
    source: str = "unknown"
    """Where the frames came from: "nerfstudio", "colmap", "synthetic", "middlebury"."""
    applied_transform: np.ndarray | None = None
    """[4, 4] transform ns-process-data applied to the original poses (original world -> this world);
    the poses here are already in the transformed frame. None if the file does not say; for a nerfstudio
    capture with ``colmap/sparse/0`` and no such field, the one nerfstudio's dataparser assumes
    (``metadata["applied_transform_assumed"]``)."""
    applied_scale: float | None = None
    """Scale ns-process-data applied to the original poses (already applied here); None if not given.
    Note: nerfstudio's dataparser multiplies its reported `dataparser_scale` by it."""
    metres_per_unit: float | None = None
    """Metres per capture unit when known (synthetic and Middlebury captures); None otherwise."""
    ply_path: Path | None = None
    """Initial point cloud (transforms.json `ply_file_path`, or points3D of a COLMAP model)."""
    ground_truth: GroundTruth | None = None
    """True depth / normals / mesh, from ground_truth.json when present."""
    metadata: dict[str, Any] = field(default_factory=dict)
    """Anything else worth keeping (file paths read, scene name, ...)."""

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def stems(self) -> list[str]:
        """Image file names without extension, in frame order."""
        return [frame.stem for frame in self.frames]

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) shared by all frames; CaptureError if the frames differ."""
        sizes = {frame.image_size for frame in self.frames}
        if len(sizes) != 1:
            raise CaptureError(f"capture {self.root} has frames of several sizes {sorted(sizes)}; use frame.image_size per frame")
        return sizes.pop()

    @property
    def is_distorted(self) -> bool:
        """True if any frame needs undistortion before a pinhole model can use it."""
        return any(frame.is_distorted for frame in self.frames)

    def frame(self, stem: str) -> Frame:
        """The frame whose image stem is `stem`."""
        for frame in self.frames:
            if frame.stem == stem:
                return frame
        raise KeyError(f"no frame '{stem}' in capture {self.root}")

    def world_T_cams(self) -> np.ndarray:
        """All camera-to-world poses [N, 4, 4] (OpenCV)."""
        return np.stack([frame.world_T_cam for frame in self.frames])

    def Ks(self) -> np.ndarray:
        """All intrinsics [N, 3, 3] (+0.5 pixel centres)."""
        return np.stack([frame.K for frame in self.frames])

