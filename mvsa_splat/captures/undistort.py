"""Undistort OPENCV / OPENCV_FISHEYE frames to a pinhole camera with OpenCV.

Our K has pixel centres at +0.5 (COLMAP/nerfstudio); OpenCV puts pixel centres at integers. Every
call into OpenCV therefore gets ``mvsa.camera.intrinsics_half_to_opencv(K)`` and the K it returns
goes back through ``intrinsics_opencv_to_half``. The undistorted image keeps the frame's size; its K
(`undistorted_K`) is what depth maps computed on it refer to.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from mvsa.camera import intrinsics_half_to_opencv, intrinsics_opencv_to_half

from .capture import CaptureError, Frame

_DUMMY = Path("undistort")  # image path of the throwaway frame the map cache builds


def opencv_distortion(frame: Frame) -> np.ndarray:
    """Distortion coefficients in OpenCV's order for the frame's model (from nerfstudio's [k1,k2,k3,k4,p1,p2])."""
    k1, k2, k3, k4, p1, p2 = (float(v) for v in np.asarray(frame.distortion, dtype=np.float64))
    if frame.camera_model == "OPENCV":
        if k4 != 0.0:
            raise CaptureError(
                f"frame {frame.image_path.name}: OPENCV camera with k4={k4:g} is not an OpenCV model; "
                "use k1, k2, k3, p1, p2 only (or undistort the images beforehand)"
            )
        return np.array([k1, k2, p1, p2, k3], dtype=np.float64)
    if frame.camera_model == "OPENCV_FISHEYE":
        return np.array([k1, k2, k3, k4], dtype=np.float64)
    return np.zeros(5, dtype=np.float64)


def _key(frame: Frame) -> tuple:
    return (frame.camera_model, frame.width, frame.height, tuple(np.round(frame.K.ravel(), 12)),
            tuple(np.asarray(frame.distortion, dtype=np.float64).ravel()))


@lru_cache(maxsize=64)
def _maps(key: tuple) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(K_new with +0.5 centres, map_x, map_y) for one camera; maps are None for pinhole cameras."""
    model, width, height, K_flat, dist6 = key
    K = np.array(K_flat, dtype=np.float64).reshape(3, 3)
    frame = Frame(image_path=_DUMMY, K=K, width=width, height=height, world_T_cam=np.eye(4),
                  camera_model=model, distortion=np.array(dist6))
    if not frame.is_distorted:
        return K, None, None
    K_cv = intrinsics_half_to_opencv(K)
    dist = opencv_distortion(frame)
    size = (int(width), int(height))
    if model == "OPENCV":
        # alpha=0: the new pinhole view contains only valid (inside-the-original) pixels
        K_new_cv, _ = cv2.getOptimalNewCameraMatrix(K_cv, dist, size, 0.0, size)
        map_x, map_y = cv2.initUndistortRectifyMap(K_cv, dist, None, K_new_cv, size, cv2.CV_32FC1)
    elif model == "OPENCV_FISHEYE":
        K_new_cv = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(K_cv, dist, size, np.eye(3), balance=0.0)
        map_x, map_y = cv2.fisheye.initUndistortRectifyMap(K_cv, dist, np.eye(3), K_new_cv, size, cv2.CV_32FC1)
    else:
        raise CaptureError(f"camera model {model!r} cannot be undistorted; use PINHOLE, OPENCV or OPENCV_FISHEYE")
    return intrinsics_opencv_to_half(K_new_cv), map_x, map_y


def undistorted_K(frame: Frame) -> np.ndarray:
    """Pinhole K [3, 3] (+0.5 pixel centres) of the frame after `undistort_frame`; the frame's K if pinhole."""
    return _maps(_key(frame))[0].copy()


def undistort_frame(frame: Frame, image: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> tuple[np.ndarray, np.ndarray]:
    """Undistort `image` [H, W(, C)] of `frame` -> (pinhole image of the same size, K_new [3, 3]).

    K_new uses the +0.5 pixel-centre convention like every K here. Pinhole frames are returned as
    they are. Use `interpolation=cv2.INTER_NEAREST` for masks.
    """
    if image.shape[0] != frame.height or image.shape[1] != frame.width:
        raise CaptureError(
            f"frame {frame.image_path.name}: image is {image.shape[1]}x{image.shape[0]} but the camera is "
            f"{frame.width}x{frame.height}; pass the full-resolution image"
        )
    K_new, map_x, map_y = _maps(_key(frame))
    if map_x is None:
        return image, K_new.copy()
    undistorted = cv2.remap(image, map_x, map_y, interpolation=interpolation, borderMode=cv2.BORDER_CONSTANT)
    return undistorted, K_new.copy()


def undistorted_frame(frame: Frame) -> Frame:
    """The pinhole Frame that `undistort_frame`'s output image has (same pose and size, K_new)."""
    return frame.replace(K=undistorted_K(frame), camera_model="PINHOLE", distortion=np.zeros(6))
