"""Camera conventions of ``mvsa``, each written once: the code that runs calls these functions.

Conventions (used by every module of ``mvsa`` and ``mvsa_splat``)
------------------------------------------------------------------
- **Camera frame: OpenCV.** x right, y down, z forward (into the scene).
- **Poses.** ``world_T_cam`` is the 4x4 camera-to-world transform (a camera-frame point ``p`` is at
  ``world_T_cam @ p`` in the world); ``cam_T_world`` is its inverse (the extrinsics). A relative
  pose ``a_T_b = a_T_world @ world_T_b`` maps points of camera ``b`` into camera ``a``.
- **Intrinsics.** ``K`` is given at the resolution of the image it describes, with the
  **+0.5 pixel-centre convention** of COLMAP, nerfstudio and gsplat: the image covers
  ``[0, W] x [0, H]`` and the centre of pixel ``(i, j)`` (column ``i``, row ``j``) is
  ``(i + 0.5, j + 0.5)`` (:func:`pixel_centre`). A camera whose principal point is the image
  centre has ``cx = W / 2``. OpenCV (``cv2.projectPoints``, ``cv2.undistort``...) and Open3D put
  pixel centres on integers, so the same camera has ``cx_opencv = cx - 0.5`` and
  ``cy_opencv = cy - 0.5`` (:func:`intrinsics_half_to_opencv` / :func:`intrinsics_opencv_to_half`).
- **Resizing.** With the +0.5 convention a resize from ``(H, W)`` to ``(H', W')`` maps a continuous
  pixel coordinate ``u`` to ``u W' / W`` (the image edges 0 and W go to 0 and W', which is what
  ``F.interpolate(..., align_corners=False)``, PIL and ``cv2.resize`` do), so rows 0 and 1 of ``K``
  scale by ``W' / W`` and ``H' / H`` with no shift (:func:`resize_intrinsics`, one ``(H, W)`` order).
  That is also the official MVSAnywhere rule for its matching grid (rows 0 and 1 times 0.25). An
  integer-centre ``K`` is converted to +0.5 first; scaling it directly is off by ``0.5 (1 - s)`` px.
- **Depth** is z along the optical axis (not the distance along the ray), in the units of the poses.
  ``0`` (or a non-finite value) marks an invalid depth. Rays (:func:`camera_rays`) have z = 1, so a
  ray times the depth is the camera-frame point (:func:`backproject`).
- **Normals** are unit vectors in the OpenCV camera frame that face the camera:
  ``n . p <= 0`` for the surface point ``p`` (a wall straight ahead has ``n = (0, 0, -1)``).
  An invalid normal is the zero vector.
- **nerfstudio boundary** (only ``mvsa_splat`` crosses it): nerfstudio cameras use the OpenGL frame
  (x right, y up, z backward). ``world_T_cam_opengl = world_T_cam_opencv @ diag(1, -1, -1, 1)``
  (:func:`flip_opencv_opengl`, its own inverse); the world frame itself is unchanged.

Every function takes NumPy arrays or torch tensors and gives back the same kind, keeping dtype and
device (differentiable for tensors). Importing this module does not import torch: a tensor can only
exist once torch is imported, so the torch branch finds it in ``sys.modules``; the capture readers,
which need no torch, use these functions too.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

Array = Any
"""An ``np.ndarray`` or a ``torch.Tensor`` (typed loosely so that this module needs no torch)."""

# diag(1, -1, -1, 1) as column signs: right-multiplying a pose by it negates the camera's y and z
# axes (columns 1 and 2); applied twice it is the identity, so one function converts both ways.
_OPENCV_OPENGL_COLUMN_SIGNS = (1.0, -1.0, -1.0, 1.0)


def _torch_of(*values: Any) -> Any:
    """The torch module if one of ``values`` is a tensor or a torch dtype, else None."""
    torch = sys.modules.get("torch")
    if torch is None:
        return None
    return torch if any(isinstance(v, (torch.Tensor, torch.dtype)) for v in values) else None


def _float_copy(x: Array) -> Array:
    """A copy of ``x`` as floats (its own float dtype kept; integers become float64)."""
    torch = _torch_of(x)
    if torch is not None:
        return x.clone() if x.is_floating_point() else x.to(torch.float64)
    x = np.asarray(x)
    return x.astype(x.dtype if np.issubdtype(x.dtype, np.floating) else np.float64)  # astype copies


def _stack_last(parts: list[Array]) -> Array:
    torch = _torch_of(*parts)
    return torch.stack(parts, dim=-1) if torch is not None else np.stack(parts, axis=-1)


# ----------------------------------------------------------------------------- OpenCV <-> OpenGL


def flip_opencv_opengl(camera_to_world: Array) -> Array:
    """Camera-to-world poses ``[..., 4, 4]`` (or ``[..., 3, 4]``) between the OpenCV camera frame
    and nerfstudio's OpenGL one, in either direction.

    Right-multiplies by ``diag(1, -1, -1, 1)``: the world and the camera centre stay put, the
    camera's y and z axes flip. The flip is its own inverse, so the same call converts OpenCV ->
    OpenGL and OpenGL -> OpenCV. A 3x4 pose (nerfstudio's ``camera_to_worlds``) stays 3x4.
    """
    shape = tuple(camera_to_world.shape) if hasattr(camera_to_world, "shape") else np.shape(camera_to_world)
    if len(shape) < 2 or shape[-1] != 4 or shape[-2] not in (3, 4):
        raise ValueError(f"camera_to_world must be [..., 4, 4] or [..., 3, 4], got shape {shape}")
    torch = _torch_of(camera_to_world)
    if torch is not None:
        return camera_to_world * camera_to_world.new_tensor(_OPENCV_OPENGL_COLUMN_SIGNS)
    pose = _float_copy(camera_to_world)
    return pose * np.asarray(_OPENCV_OPENGL_COLUMN_SIGNS, dtype=pose.dtype)


# ----------------------------------------------------------------------------- intrinsics


def resize_intrinsics(K: Array, from_hw: tuple[float, float], to_hw: tuple[float, float]) -> Array:
    """``K`` ``[..., 3, 3]`` (or 4x4) of an image of ``from_hw = (H, W)`` -> ``K`` of that image
    resized to ``to_hw = (H', W')``: row 0 times ``W' / W``, row 1 times ``H' / H`` (exact for
    +0.5 intrinsics, see the module docstring). Returns a new array."""
    if min(*from_hw, *to_hw) <= 0:
        raise ValueError(f"resize_intrinsics: sizes must be positive (H, W), got from {from_hw} to {to_hw}")
    K = _float_copy(K)
    K[..., 0, :] *= to_hw[1] / from_hw[1]
    K[..., 1, :] *= to_hw[0] / from_hw[0]
    return K


def _shift_principal_point(K: Array, offset: float) -> Array:
    K = _float_copy(K)
    K[..., 0, 2] += offset
    K[..., 1, 2] += offset
    return K


def intrinsics_half_to_opencv(K: Array) -> Array:
    """+0.5 intrinsics -> integer-centre intrinsics (OpenCV, Open3D): ``cx - 0.5, cy - 0.5``."""
    return _shift_principal_point(K, -0.5)


def intrinsics_opencv_to_half(K: Array) -> Array:
    """Integer-centre intrinsics (OpenCV, Open3D) -> +0.5 intrinsics: ``cx + 0.5, cy + 0.5``."""
    return _shift_principal_point(K, 0.5)


# ----------------------------------------------------------------------------- pixels and rays


def pixel_centre(col: Array, row: Array) -> Array:
    """+0.5 coordinates ``(u, v)`` ``[..., 2]`` of the centres of pixels at integer ``col``, ``row``
    (arrays of one shape): ``(col + 0.5, row + 0.5)``."""
    return _stack_last([col + 0.5, row + 0.5])


def pixel_grid(height: int, width: int, *, dtype: Any = None, device: Any = None) -> Array:
    """``(u, v)`` of every pixel centre, ``[H, W, 2]`` (``[j, i] = (i + 0.5, j + 0.5)``).

    NumPy (float64 unless ``dtype`` is given); a tensor on ``device`` when ``dtype`` is a torch dtype.
    """
    torch = _torch_of(dtype)
    if torch is None:
        rows, cols = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
        return pixel_centre(cols, rows).astype(dtype or np.float64)
    rows, cols = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return pixel_centre(cols, rows)


def rays_through(uv: Array, K: Array) -> Array:
    """Camera-frame rays ``[..., 3]`` with z = 1 through +0.5 pixel coordinates ``uv`` ``[..., 2]``.

    ``K`` is ``[3, 3]``, or ``[B, 3, 3]`` with ``uv`` ``[B, ..., 2]`` (or broadcastable to it).
    ``K^-1 (u, v, 1)`` for an upper-triangular ``K`` (last row 0 0 1) is written out,
    ``y = (v - cy) / fy``, ``x = (u - cx - skew y) / fx``, so no matrix is inverted.
    """
    batch_dims = K.ndim - 2
    pixel_dims = uv.ndim - 1 - batch_dims
    if pixel_dims < 0:
        raise ValueError(f"rays_through: uv {tuple(uv.shape)} has fewer batch axes than K {tuple(K.shape)}")

    def entry(i: int, j: int) -> Array:  # K[..., i, j] shaped to broadcast over the pixel axes
        value = K[..., i, j]
        return value.reshape(tuple(value.shape) + (1,) * pixel_dims)

    y = (uv[..., 1] - entry(1, 2)) / entry(1, 1)
    x = (uv[..., 0] - entry(0, 2) - entry(0, 1) * y) / entry(0, 0)
    torch = _torch_of(x)
    ones = torch.ones_like(x) if torch is not None else np.ones_like(x)
    return _stack_last([x, y, ones])


def camera_rays(K: Array, height: int, width: int) -> Array:
    """Rays with z = 1 through every pixel centre: ``[H, W, 3]`` for ``K`` ``[3, 3]``, ``[B, H, W, 3]``
    for ``K`` ``[B, 3, 3]``; same kind, dtype and device as ``K`` (``K`` at this resolution)."""
    torch = _torch_of(K)
    if torch is not None:
        grid = pixel_grid(height, width, dtype=K.dtype if K.is_floating_point() else torch.float64, device=K.device)
    else:
        K = _float_copy(K)
        grid = pixel_grid(height, width, dtype=K.dtype)
    return rays_through(grid.reshape((1,) * (K.ndim - 2) + tuple(grid.shape)), K)


def backproject(depth: Array, K: Array) -> Array:
    """Camera-frame points of every pixel centre at its z-depth: ``depth`` ``[..., H, W]`` with
    ``K`` ``[3, 3]`` (shared) or ``[B, 3, 3]`` (with ``depth`` ``[B, H, W]``) -> ``[..., H, W, 3]``.

    Computed in the depth's dtype (and on its device); invalid depths give meaningless points.
    """
    torch = _torch_of(depth)
    if torch is not None:
        K = torch.as_tensor(K).to(dtype=depth.dtype, device=depth.device)
    else:
        K = np.asarray(K, dtype=depth.dtype)
    height, width = depth.shape[-2:]
    return camera_rays(K, height, width) * depth[..., None]


__all__ = [
    "backproject",
    "camera_rays",
    "flip_opencv_opengl",
    "intrinsics_half_to_opencv",
    "intrinsics_opencv_to_half",
    "pixel_centre",
    "pixel_grid",
    "rays_through",
    "resize_intrinsics",
]
