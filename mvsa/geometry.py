"""Camera geometry for ``mvsa``: the one place where the conventions are written down.

Conventions (used by every module of ``mvsa``)
----------------------------------------------
- **Camera frame: OpenCV.** x right, y down, z forward (into the scene).
- **Poses.** ``world_T_cam`` is the 4x4 camera-to-world transform (a camera-frame point ``p`` is at
  ``world_T_cam @ p`` in the world); ``cam_T_world`` is its inverse (the extrinsics). A relative
  pose ``a_T_b = a_T_world @ world_T_b`` maps points of camera ``b`` into camera ``a``.
- **Intrinsics.** ``K`` is given at the resolution of the image it describes, with the
  **+0.5 pixel-centre convention** of COLMAP and nerfstudio: the image covers ``[0, W] x [0, H]``
  and the centre of pixel ``(i, j)`` (column ``i``, row ``j``) is ``(i + 0.5, j + 0.5)``. A
  camera whose principal point is the image centre has ``cx = W / 2``.
  OpenCV's calibration (``cv2.calibrateCamera``, ``cv2.projectPoints``) puts pixel centres on
  integers, so the same camera has ``cx_opencv = cx - 0.5`` and ``cy_opencv = cy - 0.5``
  (:func:`intrinsics_opencv_to_half` / :func:`intrinsics_half_to_opencv`).
- **Depth** is z along the optical axis (not the distance along the ray), in the units of the poses.
  ``0`` (or a non-finite value) marks an invalid depth.
- **Normals** are unit vectors in the OpenCV camera frame that face the camera:
  ``n . p <= 0`` for the surface point ``p`` (a wall straight ahead has ``n = (0, 0, -1)``).
  An invalid normal is the zero vector.
- **nerfstudio boundary** (only ``mvsa_splat`` crosses it): nerfstudio cameras use the OpenGL frame
  (x right, y up, z backward). ``world_T_cam_opengl = world_T_cam_opencv @ diag(1, -1, -1, 1)``;
  the world frame itself is unchanged. Camera-frame vectors (normals, rays) flip y and z.

Resizing intrinsics
-------------------
With the +0.5 convention a resize by ``(sx, sy)`` maps a continuous pixel coordinate ``u`` to
``sx * u`` (the image edges 0 and W go to 0 and sx W, which is what ``F.interpolate(...,
align_corners=False)`` and PIL do), so ``fx, cx`` scale by ``sx`` and ``fy, cy`` by ``sy`` with no
shift. That is also the rule the official MVSAnywhere code uses for its matching grid (``K`` rows
0 and 1 multiplied by 0.25): for +0.5 intrinsics the official rule *is* the exact one. For
integer-centre (OpenCV) intrinsics the exact rule has a half-pixel shift,
``cx' = (cx + 0.5) sx - 0.5``; applying the plain row scaling to such a ``K`` is off by
``0.5 (1 - sx)`` pixels. :func:`scale_intrinsics` does both (``pixel_centre="half"|"integer"``).

All functions take torch tensors (NumPy arrays are accepted where noted) and keep dtype and device.
Batch conventions: depth ``[B, H, W]`` or ``[H, W]``; ``K`` ``[B, 3, 3]`` or ``[3, 3]``; poses
``[B, 4, 4]`` or ``[4, 4]``; point clouds ``[B, ..., 3]`` with batched transforms, ``[..., 3]``
with a single one.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

ArrayLike = torch.Tensor | np.ndarray

# diag(1, -1, -1): flips y and z; it is its own inverse, so it converts both ways.
_CV_GL_FLIP = (1.0, -1.0, -1.0)


def _as_tensor(x: ArrayLike, dtype: torch.dtype | None = None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x if dtype is None else x.to(dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype)


# ----------------------------------------------------------------------------- rigid transforms


def invert_rigid(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid 4x4 transforms ``[..., 4, 4]`` via ``[R^T, -R^T t]`` (exact, no solve)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def is_rigid(T: ArrayLike, atol: float = 1e-4) -> bool:
    """True if every ``[..., 4, 4]`` matrix is a rigid transform (rotation with det +1, last row 0001).

    Scaled rotations (a similarity transform) are *not* rigid; NaN/inf entries are not either.
    """
    T = _as_tensor(T, torch.float64)
    if T.shape[-2:] != (4, 4) or not torch.isfinite(T).all():
        return False
    R = T[..., :3, :3]
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    last = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=T.dtype, device=T.device)
    orthonormal = torch.allclose(R @ R.transpose(-1, -2), eye.expand_as(R), atol=atol)
    det_ok = torch.allclose(torch.linalg.det(R), torch.ones((), dtype=T.dtype), atol=atol)
    last_ok = torch.allclose(T[..., 3, :], last.expand_as(T[..., 3, :]), atol=atol)
    return bool(orthonormal and det_ok and last_ok)


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply 4x4 transforms to 3-D points.

    ``T`` [4, 4] with ``points`` [..., 3], or ``T`` [B, 4, 4] with ``points`` [B, ..., 3].
    Returns points of the same shape as ``points``.
    """
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    if T.dim() == 2:
        return points @ R.transpose(0, 1) + t
    batch = T.shape[0]
    flat = points.reshape(batch, -1, 3)  # [B, N, 3]
    out = torch.einsum("bij,bnj->bni", R, flat) + t[:, None, :]
    return out.reshape(points.shape)


# ----------------------------------------------------------------------------- pixels and rays


def pixel_grid(
    height: int,
    width: int,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Pixel-centre coordinates ``[H, W, 2]`` as ``(u, v)`` = (column + 0.5, row + 0.5)."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device) + 0.5,
        torch.arange(width, dtype=dtype, device=device) + 0.5,
        indexing="ij",
    )
    return torch.stack((u, v), dim=-1)


def backproject(depth: torch.Tensor, invK: torch.Tensor) -> torch.Tensor:
    """Camera-frame points of every pixel centre at its z-depth.

    ``depth`` [B, H, W] with ``invK`` [B, 3, 3] (or [3, 3]), or ``depth`` [H, W] with ``invK``
    [3, 3]. Returns ``[B, H, W, 3]`` (or ``[H, W, 3]``): ``depth * invK @ (u, v, 1)``.
    """
    unbatched = depth.dim() == 2
    if unbatched:
        depth = depth.unsqueeze(0)
    batch, height, width = depth.shape
    if invK.dim() == 2:
        invK = invK.unsqueeze(0).expand(batch, 3, 3)
    grid = pixel_grid(height, width, dtype=depth.dtype, device=depth.device)  # [H, W, 2]
    homog = torch.cat((grid, torch.ones_like(grid[..., :1])), dim=-1)  # [H, W, 3]
    rays = torch.einsum("bij,hwj->bhwi", invK.to(depth.dtype), homog)  # [B, H, W, 3], z = 1
    points = rays * depth.unsqueeze(-1)
    return points[0] if unbatched else points


def project(
    points: torch.Tensor, K: torch.Tensor, eps: float = 1e-8
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel coordinates (+0.5 convention) and z-depth of camera-frame points.

    ``points`` [..., 3] with ``K`` [3, 3], or ``points`` [B, ..., 3] with ``K`` [B, 3, 3].
    Returns ``(uv [..., 2], z [...])``. Points with ``|z| <= eps`` keep ``uv = K[:2] @ p``
    unnormalised (as OpenCV/kornia do) instead of dividing by ~0; callers mask them with ``z > 0``.
    """
    if K.dim() == 2:
        pix = points @ K.to(points.dtype).transpose(0, 1)  # [..., 3]
    else:
        batch = K.shape[0]
        flat = points.reshape(batch, -1, 3)
        pix = torch.einsum("bij,bnj->bni", K.to(points.dtype), flat).reshape(points.shape)
    z = pix[..., 2]
    safe = torch.where(z.abs() > eps, z, torch.ones_like(z))
    uv = pix[..., :2] / safe.unsqueeze(-1)
    return uv, points[..., 2]


# ----------------------------------------------------------------------------- intrinsics


def scale_intrinsics(
    K: ArrayLike,
    sx: float,
    sy: float,
    *,
    pixel_centre: Literal["half", "integer"] = "half",
) -> torch.Tensor:
    """Intrinsics ``[..., 3, 3]`` (or 4x4) of the image resized by ``(sx, sy)``.

    ``pixel_centre="half"`` (our convention, and the official matching-grid rule): multiply row 0
    by ``sx`` and row 1 by ``sy`` - exact for +0.5 intrinsics. ``pixel_centre="integer"``: the
    exact rule for OpenCV integer-centre intrinsics, ``c' = (c + 0.5) s - 0.5``.
    """
    K = _as_tensor(K).clone()
    if pixel_centre not in ("half", "integer"):
        raise ValueError(f"pixel_centre must be 'half' or 'integer', got {pixel_centre!r}")
    if pixel_centre == "integer":
        K[..., 0, 2] += 0.5
        K[..., 1, 2] += 0.5
    K[..., 0, :3] *= sx
    K[..., 1, :3] *= sy
    if pixel_centre == "integer":
        K[..., 0, 2] -= 0.5
        K[..., 1, 2] -= 0.5
    return K


def resize_intrinsics(
    K: ArrayLike,
    from_hw: tuple[int, int],
    to_hw: tuple[int, int],
    *,
    pixel_centre: Literal["half", "integer"] = "half",
) -> torch.Tensor:
    """:func:`scale_intrinsics` for a resize from ``(H, W)`` to ``(H', W')``."""
    return scale_intrinsics(
        K, to_hw[1] / from_hw[1], to_hw[0] / from_hw[0], pixel_centre=pixel_centre
    )


def intrinsics_opencv_to_half(K: ArrayLike) -> torch.Tensor:
    """Integer-centre (OpenCV) intrinsics -> +0.5 intrinsics: ``cx + 0.5, cy + 0.5``."""
    K = _as_tensor(K).clone()
    K[..., 0, 2] += 0.5
    K[..., 1, 2] += 0.5
    return K


def intrinsics_half_to_opencv(K: ArrayLike) -> torch.Tensor:
    """+0.5 intrinsics -> integer-centre (OpenCV) intrinsics: ``cx - 0.5, cy - 0.5``."""
    K = _as_tensor(K).clone()
    K[..., 0, 2] -= 0.5
    K[..., 1, 2] -= 0.5
    return K


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV ``world_T_cam`` [4, 4] (float64) at ``eye`` looking at ``target``.

    The camera's z points at the target, its y (image down) is as close to ``-up`` as the view
    allows, x = y cross z. When the view is (nearly) parallel to ``up``, another axis stands in
    for it, so a camera looking straight down still gets a valid pose.
    """
    eye = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye
    forward /= np.linalg.norm(forward)
    up = np.asarray(up, dtype=np.float64)
    if abs(np.dot(forward, up)) > 0.999 * np.linalg.norm(up):
        up = np.array([0.0, 1.0, 0.0]) if abs(forward[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, eye
    return pose


# ----------------------------------------------------------------------------- OpenCV <-> OpenGL


def _flip_camera_axes_pose(world_T_cam: ArrayLike) -> ArrayLike:
    flip = np.diag([*_CV_GL_FLIP, 1.0])
    if isinstance(world_T_cam, np.ndarray):
        return world_T_cam @ flip.astype(world_T_cam.dtype)
    return world_T_cam @ torch.as_tensor(flip, dtype=world_T_cam.dtype, device=world_T_cam.device)


def opencv_to_opengl_pose(world_T_cam: ArrayLike) -> ArrayLike:
    """``world_T_cam`` [..., 4, 4] of an OpenCV camera -> the same camera in the OpenGL frame.

    Right-multiplies by ``diag(1, -1, -1, 1)``: the camera centre and the world stay put, the
    camera's y and z axes flip. NumPy in, NumPy out; torch in, torch out.
    """
    return _flip_camera_axes_pose(world_T_cam)


def opengl_to_opencv_pose(world_T_cam: ArrayLike) -> ArrayLike:
    """``world_T_cam`` [..., 4, 4] of an OpenGL (nerfstudio) camera -> OpenCV frame."""
    return _flip_camera_axes_pose(world_T_cam)


def _flip_camera_axes_vectors(vectors: ArrayLike, channel_dim: int) -> ArrayLike:
    shape = [1] * vectors.ndim
    shape[channel_dim] = 3
    if isinstance(vectors, np.ndarray):
        return vectors * np.asarray(_CV_GL_FLIP, dtype=vectors.dtype).reshape(shape)
    flip = torch.tensor(_CV_GL_FLIP, dtype=vectors.dtype, device=vectors.device)
    return vectors * flip.reshape(shape)


def opencv_to_opengl_vectors(vectors: ArrayLike, channel_dim: int = -1) -> ArrayLike:
    """Camera-frame vectors (normals, rays) OpenCV -> OpenGL: ``(x, y, z) -> (x, -y, -z)``.

    ``channel_dim`` is the axis of size 3 (``-1`` for ``[..., 3]``, ``-3`` for ``[..., 3, H, W]``).
    """
    return _flip_camera_axes_vectors(vectors, channel_dim)


def opengl_to_opencv_vectors(vectors: ArrayLike, channel_dim: int = -1) -> ArrayLike:
    """Camera-frame vectors OpenGL -> OpenCV: ``(x, y, z) -> (x, -y, -z)``."""
    return _flip_camera_axes_vectors(vectors, channel_dim)


# ----------------------------------------------------------------------------- normals


def normals_from_depth(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Unit camera-frame normals of a depth map, facing the camera.

    ``depth`` [B, H, W] with ``K`` [B, 3, 3] or [3, 3], or ``depth`` [H, W] with ``K`` [3, 3]
    (at the depth map's resolution, +0.5 convention). Returns ``[B, 3, H, W]`` (or ``[3, H, W]``)
    in the OpenCV camera frame, oriented so that ``n . p <= 0`` (towards the camera): a
    fronto-parallel wall gives ``(0, 0, -1)``, a floor seen by a level camera ``(0, -1, 0)``.

    The tangents are finite differences of the back-projected points. On each axis the one-sided
    difference with the smaller depth change is used, so a pixel next to a depth edge takes its
    tangent from its own surface instead of spanning the jump; a side whose neighbour has invalid
    depth (0, negative or non-finite) is not used. Pixels with invalid depth, or with no valid
    neighbour on an axis, get the zero vector.
    """
    unbatched = depth.dim() == 2
    if unbatched:
        depth = depth.unsqueeze(0)
    if K.dim() == 2:
        K = K.unsqueeze(0).expand(depth.shape[0], 3, 3)
    valid = torch.isfinite(depth) & (depth > 0)  # [B, H, W]
    clean = torch.where(valid, depth, torch.ones_like(depth))
    points = backproject(clean, torch.linalg.inv(K.to(torch.float64)).to(depth.dtype))

    def tangent(axis: int) -> tuple[torch.Tensor, torch.Tensor]:
        # axis 2 = columns (u), axis 1 = rows (v); points is [B, H, W, 3]
        n = points.shape[axis]
        fwd = torch.zeros_like(points)
        bwd = torch.zeros_like(points)
        ok_f = torch.zeros_like(valid)
        ok_b = torch.zeros_like(valid)
        diff = points.narrow(axis, 1, n - 1) - points.narrow(axis, 0, n - 1)
        pair_ok = valid.narrow(axis, 1, n - 1) & valid.narrow(axis, 0, n - 1)
        fwd.narrow(axis, 0, n - 1).copy_(diff)
        ok_f.narrow(axis, 0, n - 1).copy_(pair_ok)
        bwd.narrow(axis, 1, n - 1).copy_(diff)
        ok_b.narrow(axis, 1, n - 1).copy_(pair_ok)
        inf = torch.full_like(depth, float("inf"))
        jump_f = torch.where(ok_f, fwd[..., 2].abs(), inf)
        jump_b = torch.where(ok_b, bwd[..., 2].abs(), inf)
        use_fwd = jump_f <= jump_b
        chosen = torch.where(use_fwd.unsqueeze(-1), fwd, bwd)
        return chosen, ok_f | ok_b

    du, ok_u = tangent(2)
    dv, ok_v = tangent(1)
    normals = torch.linalg.cross(du, dv, dim=-1)  # [B, H, W, 3]
    facing_away = (normals * points).sum(-1, keepdim=True) > 0
    normals = torch.where(facing_away, -normals, normals)
    normals = F.normalize(normals, dim=-1, eps=1e-12)
    good = valid & ok_u & ok_v
    normals = torch.where(good.unsqueeze(-1), normals, torch.zeros_like(normals))
    normals = normals.permute(0, 3, 1, 2).contiguous()  # [B, 3, H, W]
    return normals[0] if unbatched else normals


# ----------------------------------------------------------------------------- pose distances


def relative_pose_distance(a_T_b: ArrayLike) -> tuple[ArrayLike, ArrayLike, ArrayLike]:
    """DVMVS pose distance of relative poses ``[..., 4, 4]``: ``(combined, rotation, translation)``.

    ``rotation = sqrt(2 (1 - min(3, trace R) / 3))`` (about ``0.816 * angle`` for small angles),
    ``translation = |t|`` (in pose units) and ``combined = sqrt(translation^2 + rotation^2)``.
    NumPy in, NumPy out; torch in, torch out.
    """
    if isinstance(a_T_b, np.ndarray):
        trace = np.trace(a_T_b[..., :3, :3], axis1=-2, axis2=-1)
        rotation = np.sqrt(2.0 * (1.0 - np.minimum(trace, 3.0) / 3.0))
        translation = np.linalg.norm(a_T_b[..., :3, 3], axis=-1)
        return np.sqrt(translation**2 + rotation**2), rotation, translation
    trace = a_T_b[..., :3, :3].diagonal(dim1=-2, dim2=-1).sum(-1)
    rotation = torch.sqrt(2.0 * (1.0 - torch.clamp(trace, max=3.0) / 3.0))
    translation = torch.linalg.norm(a_T_b[..., :3, 3], dim=-1)
    return torch.sqrt(translation**2 + rotation**2), rotation, translation


def pose_distance(
    world_T_cam_a: ArrayLike, world_T_cam_b: ArrayLike
) -> tuple[ArrayLike, ArrayLike, ArrayLike]:
    """DVMVS distance between camera-to-world poses (broadcast over ``[..., 4, 4]``).

    As the official keyframe buffer: ``rel = inv(a) @ b`` then :func:`relative_pose_distance`.
    Returns ``(combined, rotation, translation)``; symmetric in ``a`` and ``b`` for rigid poses.
    """
    if isinstance(world_T_cam_a, np.ndarray) and isinstance(world_T_cam_b, np.ndarray):
        return relative_pose_distance(np.linalg.inv(world_T_cam_a) @ world_T_cam_b)
    a = _as_tensor(world_T_cam_a)
    b = _as_tensor(world_T_cam_b, a.dtype).to(a.device)
    return relative_pose_distance(torch.linalg.inv(a) @ b)


def dvmvs_penalty(
    translation: ArrayLike,
    rotation: ArrayLike,
    optimal_translation: float = 0.15,
    optimal_rotation: float = 0.0,
) -> ArrayLike:
    """DVMVS source-frame penalty: ``(R - R*)^2 + (t - t*)^2``, the t-term x5 when ``t < t*``.

    Too-short baselines are penalised five times harder than too-long ones.
    """
    dt = translation - optimal_translation
    r_pen = (rotation - optimal_rotation) ** 2
    if isinstance(dt, np.ndarray) or np.isscalar(dt):
        t_pen = np.where(dt < 0.0, 5.0 * dt**2, dt**2)
    else:
        t_pen = torch.where(dt < 0.0, 5.0 * dt**2, dt**2)
    return r_pen + t_pen


# ----------------------------------------------------------------------------- multi-view


def reproject_depth(
    depth_ref: torch.Tensor,
    K_ref: torch.Tensor,
    ref_world_T_cam: torch.Tensor,
    K_src: torch.Tensor,
    src_world_T_cam: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each reference pixel lands in a source view, and at which source depth.

    ``depth_ref`` [B, H, W]; ``K_ref``, ``K_src`` [B, 3, 3] (or [3, 3]); poses [B, 4, 4] (or
    [4, 4]). Returns ``(uv_src [B, H, W, 2], z_src [B, H, W])``: +0.5 pixel coordinates in the
    source image and the z-depth of the reference point in the source camera. Invalid reference
    depths give meaningless values; mask them with ``depth_ref > 0``.
    """
    batch = depth_ref.shape[0]

    def batched(x: torch.Tensor, n: int) -> torch.Tensor:
        return x.unsqueeze(0).expand(batch, n, n) if x.dim() == 2 else x

    K_ref, K_src = batched(K_ref, 3), batched(K_src, 3)
    ref_world_T_cam, src_world_T_cam = batched(ref_world_T_cam, 4), batched(src_world_T_cam, 4)
    invK_ref = torch.linalg.inv(K_ref.to(torch.float64)).to(depth_ref.dtype)
    points_ref = backproject(depth_ref, invK_ref)  # [B, H, W, 3]
    src_T_ref = torch.linalg.inv(src_world_T_cam.to(torch.float64)) @ ref_world_T_cam.to(
        torch.float64
    )
    points_src = transform_points(src_T_ref.to(depth_ref.dtype), points_ref)
    return project(points_src, K_src.to(depth_ref.dtype))


def sample_image(
    image: torch.Tensor, uv: torch.Tensor, mode: Literal["bilinear", "nearest"] = "bilinear"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample ``image`` [B, C, H, W] (or a map [B, H, W]) at +0.5 pixel coordinates ``uv`` [B, h, w, 2].

    Returns ``(values [B, C, h, w] (or [B, h, w]), inside [B, h, w])`` where ``inside`` marks
    coordinates within the image (``0 <= u <= W``, ``0 <= v <= H``); outside values are 0.
    """
    squeeze = image.dim() == 3
    if squeeze:
        image = image.unsqueeze(1)
    height, width = image.shape[-2:]
    scale = torch.tensor([2.0 / width, 2.0 / height], dtype=uv.dtype, device=uv.device)
    grid = uv * scale - 1.0  # align_corners=False maps pixel edges to -1 / +1
    values = F.grid_sample(
        image, grid.to(image.dtype), mode=mode, padding_mode="zeros", align_corners=False
    )
    inside = (
        (uv[..., 0] >= 0) & (uv[..., 0] <= width) & (uv[..., 1] >= 0) & (uv[..., 1] <= height)
    )
    inside = inside & torch.isfinite(uv).all(-1)
    return (values[:, 0] if squeeze else values), inside


def geometric_consistency(
    depth_ref: torch.Tensor,
    K_ref: torch.Tensor,
    ref_world_T_cam: torch.Tensor,
    depth_src: torch.Tensor,
    K_src: torch.Tensor,
    src_world_T_cam: torch.Tensor,
    relative_depth_threshold: float = 0.01,
    pixel_threshold: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Forward-backward check of a reference depth against a source view's own depth.

    Each reference pixel is lifted with ``depth_ref``, projected into the source, the source depth
    is read there (nearest pixel), lifted again and projected back into the reference. A pixel is
    consistent when it comes back within ``pixel_threshold`` pixels and its depth agrees within
    ``relative_depth_threshold`` (relative to ``depth_ref``).

    Shapes: depths [B, H, W] / [B, Hs, Ws]; K [B, 3, 3]; poses [B, 4, 4] (unbatched [3, 3]/[4, 4]
    broadcast). Returns ``(consistent [B, H, W] bool, relative_depth_error [B, H, W],
    reprojection_error_px [B, H, W])``; errors are ``inf`` where the check is impossible (invalid
    depth, behind the source camera, outside the source image, invalid source depth).
    """
    batch = depth_ref.shape[0]

    def batched(x: torch.Tensor, n: int) -> torch.Tensor:
        return x.unsqueeze(0).expand(batch, n, n) if x.dim() == 2 else x

    K_ref, K_src = batched(K_ref, 3), batched(K_src, 3)
    ref_world_T_cam, src_world_T_cam = batched(ref_world_T_cam, 4), batched(src_world_T_cam, 4)
    uv_src, z_src = reproject_depth(depth_ref, K_ref, ref_world_T_cam, K_src, src_world_T_cam)
    valid_ref = torch.isfinite(depth_ref) & (depth_ref > 0) & (z_src > 0)

    src_clean = torch.where(torch.isfinite(depth_src) & (depth_src > 0), depth_src, 0.0)
    sampled, inside = sample_image(src_clean, uv_src, mode="nearest")  # [B, H, W]
    valid = valid_ref & inside & (sampled > 0)

    # lift the source depth at the nearest source pixel centre and bring it back
    pix_centre = torch.floor(uv_src) + 0.5
    invK_src = torch.linalg.inv(K_src.to(torch.float64)).to(depth_ref.dtype)
    rays = torch.cat((pix_centre, torch.ones_like(pix_centre[..., :1])), dim=-1)
    rays = torch.einsum("bij,bhwj->bhwi", invK_src, rays)
    points_src = rays * sampled.unsqueeze(-1)
    ref_T_src = torch.linalg.inv(ref_world_T_cam.to(torch.float64)) @ src_world_T_cam.to(
        torch.float64
    )
    points_back = transform_points(ref_T_src.to(depth_ref.dtype), points_src)
    uv_back, z_back = project(points_back, K_ref.to(depth_ref.dtype))

    height, width = depth_ref.shape[-2:]
    grid = pixel_grid(height, width, dtype=depth_ref.dtype, device=depth_ref.device)
    reproj_err = torch.linalg.norm(uv_back - grid, dim=-1)
    safe_ref = torch.where(valid, depth_ref, torch.ones_like(depth_ref))
    rel_err = (z_back - depth_ref).abs() / safe_ref
    inf = torch.full_like(rel_err, float("inf"))
    rel_err = torch.where(valid, rel_err, inf)
    reproj_err = torch.where(valid, reproj_err, inf)
    consistent = valid & (rel_err < relative_depth_threshold) & (reproj_err < pixel_threshold)
    return consistent, rel_err, reproj_err
