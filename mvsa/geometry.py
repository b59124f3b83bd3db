"""Multi-view geometry for ``mvsa``: rigid transforms, projection, normals from depth, pose
distances, reprojection and the forward-backward consistency check.

The conventions (OpenCV camera frame, camera-to-world ``world_T_cam``, +0.5 pixel centres, z-depth,
normals facing the camera, the OpenGL flip at the nerfstudio boundary) are stated and implemented
once in :mod:`mvsa.camera`; this module builds on its pixel grid, rays and back-projection.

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

from mvsa.camera import backproject, pixel_centre, pixel_grid, rays_through

ArrayLike = torch.Tensor | np.ndarray


def _as_tensor(x: ArrayLike, dtype: torch.dtype | None = None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x if dtype is None else x.to(dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype)


# ----------------------------------------------------------------------------- rigid transforms


def invert_rigid(T: torch.Tensor) -> torch.Tensor:
    """Inverse ``[..., 4, 4]`` of rigid transforms ``[..., 4, 4]`` (or ``[..., 3, 4]``, the last row
    0 0 0 1 implied) via ``[R^T, -R^T t]``: exact, no solve, differentiable."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = T.new_zeros((*T.shape[:-2], 4, 4))
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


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


# ----------------------------------------------------------------------------- projection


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
    points = backproject(clean, K)  # [B, H, W, 3]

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
    points_ref = backproject(depth_ref, K_ref)  # [B, H, W, 3]
    src_T_ref = torch.linalg.inv(src_world_T_cam.to(torch.float64)) @ ref_world_T_cam.to(
        torch.float64
    )
    points_src = transform_points(src_T_ref.to(depth_ref.dtype), points_ref)
    return project(points_src, K_src.to(depth_ref.dtype))


def sample_image(
    image: torch.Tensor,
    uv: torch.Tensor,
    mode: Literal["bilinear", "nearest"] = "bilinear",
    padding: Literal["zeros", "border"] = "zeros",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample ``image`` [B, C, H, W] (or a map [B, H, W]) at +0.5 pixel coordinates ``uv`` [B, h, w, 2].

    Returns ``(values [B, C, h, w] (or [B, h, w]), inside [B, h, w])`` where ``inside`` marks
    coordinates within the image (``0 <= u <= W``, ``0 <= v <= H``); outside values are 0, or with
    ``padding="border"`` the nearest edge pixel's (then the outer half pixel is not blended with 0 either).
    """
    squeeze = image.dim() == 3
    if squeeze:
        image = image.unsqueeze(1)
    height, width = image.shape[-2:]
    scale = torch.tensor([2.0 / width, 2.0 / height], dtype=uv.dtype, device=uv.device)
    grid = uv * scale - 1.0  # align_corners=False maps pixel edges to -1 / +1
    values = F.grid_sample(
        image, grid.to(image.dtype), mode=mode, padding_mode=padding, align_corners=False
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
    centre = pixel_centre(torch.floor(uv_src[..., 0]), torch.floor(uv_src[..., 1]))  # [B, H, W, 2]
    points_src = rays_through(centre, K_src.to(depth_ref.dtype)) * sampled.unsqueeze(-1)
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
