"""CPU rendering of a vertex-coloured triangle mesh by ray casting (no display, no OpenGL).

Cameras follow the project convention: OpenCV camera frame (x right, y down, z forward),
``world_T_cam`` camera-to-world 4x4, intrinsics K at the image resolution with pixel centres at
+0.5 (the centre of the top-left pixel is (0.5, 0.5)).

Each pixel casts one ray through its centre into an Open3D ``RaycastingScene``; the colour of the
hit is the barycentric interpolation of the hit triangle's vertex colours (Open3D's hit uv
``(u, v)`` weights the vertices as ``(1 - u - v, u, v)``), optionally shaded with a headlight
(``ambient + (1 - ambient) * |cos|`` between the ray and the face normal). With
``cull_backfaces`` a hit whose face normal points away from the camera is skipped and the ray is
continued behind it, so that an indoor scene seen from outside shows its inside through the
walls' backs (TSDF meshes face the cameras that saw them); when nothing front-facing lies behind,
the first back face is shown after all (so an open surface or a flipped noisy triangle is not a hole).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import open3d as o3d

from mvsa.camera import camera_rays
from mvsa.geometry import look_at  # noqa: F401  (re-exported: views are built with it)


@dataclass(frozen=True)
class PinholeView:
    """A camera to render from (OpenCV frame, +0.5 pixel-centre K)."""

    K: np.ndarray
    """[3, 3] intrinsics at (width, height)."""
    world_T_cam: np.ndarray
    """[4, 4] camera-to-world pose."""
    width: int
    height: int


def view_rays(view: PinholeView) -> tuple[np.ndarray, np.ndarray]:
    """World-space ray origins [H*W, 3] and unnormalised directions [H*W, 3] through pixel centres.

    Directions are scaled so that their camera-frame z is 1: a hit distance ``t`` along them is the
    z-depth of the hit.
    """
    cam_dirs = camera_rays(np.asarray(view.K, dtype=np.float64), view.height, view.width).reshape(-1, 3)  # z = 1
    rotation = view.world_T_cam[:3, :3]
    dirs = cam_dirs @ rotation.T
    origins = np.broadcast_to(view.world_T_cam[:3, 3], dirs.shape)
    return np.ascontiguousarray(origins), np.ascontiguousarray(dirs)


def orbit_views(
    bbox_min: np.ndarray,
    bbox_max: np.ndarray,
    num_views: int = 3,
    width: int = 320,
    height: int = 240,
    elevation_deg: float = 40.0,
    fov_deg: float = 50.0,
    up: np.ndarray = np.array([0.0, 0.0, 1.0]),
) -> list[PinholeView]:
    """Fixed viewpoints around a bounding box: equal azimuth steps about ``up`` (the first at 45
    degrees), raised by ``elevation_deg``, far enough for the box's bounding sphere to fit the
    narrower field of view. Deterministic, so that every mesh is seen from the same places."""
    bbox_min, bbox_max = np.asarray(bbox_min, float), np.asarray(bbox_max, float)
    centre = 0.5 * (bbox_min + bbox_max)
    radius = max(0.5 * float(np.linalg.norm(bbox_max - bbox_min)), 1e-9)
    focal = 0.5 * width / np.tan(0.5 * np.radians(fov_deg))
    half_fov_narrow = np.arctan(0.5 * min(width, height) / focal)
    distance = radius / np.sin(half_fov_narrow) * 1.02
    K = np.array([[focal, 0.0, 0.5 * width], [0.0, focal, 0.5 * height], [0.0, 0.0, 1.0]])
    up = np.asarray(up, float) / np.linalg.norm(up)
    helper = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    a1 = np.cross(up, helper)
    a1 /= np.linalg.norm(a1)
    a2 = np.cross(up, a1)
    elevation = np.radians(elevation_deg)
    views = []
    for i in range(num_views):
        azimuth = np.radians(45.0 + 360.0 * i / num_views)
        offset = np.cos(elevation) * (np.cos(azimuth) * a1 + np.sin(azimuth) * a2) + np.sin(elevation) * up
        views.append(PinholeView(K, look_at(centre + distance * offset, centre, up), width, height))
    return views


def _scene_for(vertices: np.ndarray, triangles: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh(
        o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.int32)),
    )
    scene.add_triangles(mesh)
    return scene


def render_mesh(
    vertices: np.ndarray,
    triangles: np.ndarray,
    vertex_colors: np.ndarray | None,
    view: PinholeView,
    background: tuple[float, float, float] = (1.0, 1.0, 1.0),
    shading: bool = True,
    ambient: float = 0.35,
    cull_backfaces: bool = False,
    max_layers: int = 4,
    scene: o3d.t.geometry.RaycastingScene | None = None,
    hit_color_fn: Callable[[np.ndarray], np.ndarray] | None = None,
) -> np.ndarray:
    """Render a vertex-coloured mesh; returns uint8 [H, W, 3].

    vertices [V, 3], triangles [F, 3] int, vertex_colors [V, 3] floats in [0, 1]. ``scene`` may be
    passed to reuse the acceleration structure over several views. ``hit_color_fn`` maps world
    hit points [n, 3] to colours [n, 3] instead of interpolating vertex colours (for coarse meshes
    whose colour varies within a triangle, e.g. a distance to another surface).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64)
    if vertex_colors is None and hit_color_fn is None:
        raise ValueError("render_mesh: give vertex_colors or hit_color_fn")
    colors = None if vertex_colors is None else np.asarray(vertex_colors, dtype=np.float64)
    image = np.tile(np.asarray(background, dtype=np.float64), (view.height * view.width, 1))  # [H*W, 3]
    if len(triangles) == 0:
        return _to_uint8(image, view)
    if scene is None:
        scene = _scene_for(vertices, triangles)
    face_normals = _face_normals(vertices, triangles)  # [F, 3]
    origins, dirs = view_rays(view)
    pending = np.arange(len(dirs))  # rays still looking for a front-facing hit
    t_start = np.zeros(len(dirs))
    fallback = np.full(len(dirs), False)  # first back-face hit, shown when nothing lies behind it
    fallback_colour = np.zeros((len(dirs), 3))

    def colour_of(rays_idx, t_total, face, uv, cos):
        if hit_color_fn is not None:
            colour = np.asarray(hit_color_fn(origins[rays_idx] + t_total[:, None] * dirs[rays_idx]), dtype=np.float64)
        else:
            weights = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)  # [n, 3]
            colour = np.einsum("nk,nkc->nc", weights, colors[triangles[face]])
        if shading:
            colour = colour * (ambient + (1.0 - ambient) * np.abs(cos))[:, None]
        return colour

    for _ in range(max_layers if cull_backfaces else 1):
        starts = origins[pending] + t_start[pending, None] * dirs[pending]
        rays = np.concatenate([starts, dirs[pending]], axis=1).astype(np.float32)
        hits = scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = hits["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t_hit)
        face = hits["primitive_ids"].numpy().astype(np.int64)
        uv = hits["primitive_uvs"].numpy().astype(np.float64)
        normal = face_normals[np.where(hit, face, 0)]
        cos = np.einsum("ij,ij->i", normal, dirs[pending]) / np.linalg.norm(dirs[pending], axis=1)
        front = hit & (cos <= 0.0) if cull_backfaces else hit
        done = pending[front]
        image[done] = colour_of(done, t_start[done] + t_hit[front], face[front], uv[front], cos[front])
        fallback[done] = False
        behind = hit & ~front  # back faces: continue just past them
        first = behind & ~fallback[pending]
        if first.any():
            idx = pending[first]
            fallback_colour[idx] = colour_of(idx, t_start[idx] + t_hit[first], face[first], uv[first], cos[first])
            fallback[idx] = True
        nudge = 1e-4 * np.maximum(t_hit[behind] + t_start[pending[behind]], 1e-6)
        t_start[pending[behind]] += t_hit[behind] + nudge
        pending = pending[behind]
        if len(pending) == 0:
            break
    image[fallback] = fallback_colour[fallback]
    return _to_uint8(image, view)


def render_o3d_mesh(
    mesh: o3d.geometry.TriangleMesh, view: PinholeView, vertex_colors: np.ndarray | None = None, **kwargs
) -> np.ndarray:
    """``render_mesh`` for a legacy Open3D mesh; uses its vertex colours (grey if it has none)."""
    vertices = np.asarray(mesh.vertices)
    if vertex_colors is None:
        vertex_colors = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else np.full_like(vertices, 0.7)
    return render_mesh(vertices, np.asarray(mesh.triangles), vertex_colors, view, **kwargs)


def _face_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    tri = vertices[triangles]  # [F, 3, 3]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def _to_uint8(image: np.ndarray, view: PinholeView) -> np.ndarray:
    return (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8).reshape(view.height, view.width, 3)
