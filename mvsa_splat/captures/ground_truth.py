"""ground_truth.json: where a capture's true depth / normals / mesh live and what their conventions are.

Kept apart from transforms.json on purpose: a `depth_file_path` in transforms.json would make
nerfstudio's dataparser load it as sensor depth (in millimetres by default), which true synthetic
depth is not.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

# atomic_save_npy is re-exported: synth, middlebury and mvsa_splat.splat.datamanager import both from here.
from mvsa.atomic_io import atomic_save_npy, atomic_write_text  # noqa: F401

from .capture import CaptureError, GroundTruth

GROUND_TRUTH_FILE = "ground_truth.json"
FORMAT = "mvsa_splat.ground_truth/1"

CONVENTIONS = {
    "camera_frame": "OpenCV (x right, y down, z forward)",
    "pose": "world_T_cam = camera-to-world 4x4, OpenCV camera frame; transforms.json itself stores nerfstudio's OpenGL c2w",
    "intrinsics": "pixel centres at +0.5 (centre of the top-left pixel is (0.5, 0.5)), as COLMAP/nerfstudio",
    "depth": "float32 [H, W] z-depth along the optical axis (not ray length), capture units, 0 = invalid (sky / miss)",
    "normals": "float16 [H, W, 3] unit vectors in the OpenCV camera frame facing the camera (n . view_dir <= 0), 0 = invalid",
    "mesh": "triangle mesh in capture units, in the world frame of the poses",
}


def write_ground_truth_json(root: Path, info: dict[str, Any]) -> Path:
    """Write ROOT/ground_truth.json; `info` holds relative paths (depth_dir, normals_dir, mesh) and units."""
    payload = {"format": FORMAT, "conventions": CONVENTIONS, **info}
    path = Path(root) / GROUND_TRUTH_FILE
    atomic_write_text(path, json.dumps(payload, indent=2))
    return path


def read_ground_truth(root: Path) -> GroundTruth | None:
    """Parse ROOT/ground_truth.json into a GroundTruth (paths made absolute); None if the file is absent."""
    path = Path(root) / GROUND_TRUTH_FILE
    if not path.is_file():
        return None
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise CaptureError(f"{path}: not valid JSON ({err}); fix or delete the file") from err

    def resolve(key: str) -> Path | None:
        value = info.get(key)
        return None if value is None else (Path(root) / value)

    poses = {}
    for stem, pose in (info.get("true_world_T_cam") or {}).items():
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise CaptureError(f"{path}: true_world_T_cam['{stem}'] is not a finite 4x4; fix the file")
        poses[stem] = pose
    return GroundTruth(
        depth_dir=resolve("depth_dir"),
        normals_dir=resolve("normals_dir"),
        mesh_path=resolve("mesh"),
        world_T_cams=poses,
        info=info,
    )
