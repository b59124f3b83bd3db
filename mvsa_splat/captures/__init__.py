"""Captures: read nerfstudio / COLMAP captures into one plain-data `Capture`.

Synthetic captures (`mvsa_splat synth`) and the Middlebury motorcycle live in `captures.synthetic`,
which builds on this package (never the other way round).

Conventions: world_T_cam is camera-to-world in the OpenCV camera frame (x right, y down, z forward);
K is at the image resolution with pixel centres at +0.5 (COLMAP/nerfstudio); depth is z along the
optical axis in capture units; normals are OpenCV-camera-frame unit vectors facing the camera.
Heavy dependencies (nerfstudio, open3d) are imported only by the functions that need them.
"""

from __future__ import annotations

from .capture import (
    CAMERA_MODELS,
    Capture,
    CaptureError,
    CaptureFileNotFoundError,
    Frame,
    GroundTruth,
)
from .colmap_reader import read_colmap, write_colmap_capture
from .load import load_capture
from .nerfstudio_reader import read_nerfstudio, write_nerfstudio_capture
from .undistort import undistort_frame, undistorted_frame, undistorted_K

__all__ = [
    "CAMERA_MODELS",
    "Capture",
    "CaptureError",
    "CaptureFileNotFoundError",
    "Frame",
    "GroundTruth",
    "load_capture",
    "read_colmap",
    "read_nerfstudio",
    "undistort_frame",
    "undistorted_K",
    "undistorted_frame",
    "write_colmap_capture",
    "write_nerfstudio_capture",
]
