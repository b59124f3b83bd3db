"""Surface samples and the metrics between them: accuracy, completion, chamfer, precision, recall,
F-score, normal consistency (definitions in ``mvsa_splat.meshing.compare``), and visibility culling.

Shared by ``compare`` (the numbers) and ``report`` (the F-score curves and the seen/unseen shading).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from mvsa_splat.meshing.render import PinholeView

METRIC_NAMES = ("accuracy", "completion", "chamfer", "precision", "recall", "fscore", "normal_consistency")


class MeshFileError(ValueError):
    """A mesh file that cannot be used (missing, unreadable, empty, NaN)."""


class CullingError(ValueError):
    """Visibility culling left nothing to compare."""


@dataclass
class SurfaceSamples:
    points: np.ndarray  # [N, 3] float64
    normals: np.ndarray  # [N, 3] unit


@dataclass
class MeshMetrics:
    accuracy: float
    completion: float
    chamfer: float
    precision: float
    recall: float
    fscore: float
    normal_consistency: float


def triangle_areas(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    tri = vertices[triangles]  # [F, 3, 3]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def sample_surface(vertices: np.ndarray, triangles: np.ndarray, count: int, seed: int = 0) -> SurfaceSamples:
    """``count`` points uniform by area over the mesh, each with its triangle's unit normal."""
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64)
    areas = triangle_areas(vertices, triangles)
    if areas.sum() <= 0:
        raise MeshFileError("cannot sample a mesh with zero area")
    rng = np.random.default_rng(seed)
    faces = rng.choice(len(triangles), size=count, p=areas / areas.sum())  # [N]
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    weights = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)  # [N, 3] uniform on the triangle
    tri = vertices[triangles[faces]]  # [N, 3, 3]
    points = np.einsum("nk,nkc->nc", weights, tri)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    return SurfaceSamples(points, normals)


def sample_mesh(mesh: o3d.geometry.TriangleMesh, count: int, seed: int = 0) -> SurfaceSamples:
    return sample_surface(np.asarray(mesh.vertices), np.asarray(mesh.triangles), count, seed)


def raycasting_scene(mesh: o3d.geometry.TriangleMesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


def kd_tree(points: np.ndarray) -> cKDTree:
    # sliding-midpoint splits: ~10x faster than the balanced default for queries far from the
    # data (reference regions a prediction misses entirely)
    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def compute_metrics(
    pred: SurfaceSamples, ref: SurfaceSamples, threshold: float, ref_tree: cKDTree | None = None
) -> tuple[MeshMetrics, np.ndarray, np.ndarray]:
    """Metrics of ``pred`` against ``ref`` (definitions in the module docstring).

    Returns (metrics, d_pred [Np], d_ref [Nr])."""
    if len(pred.points) == 0 or len(ref.points) == 0:
        raise CullingError("nothing to compare: a sample set is empty")
    ref_tree = kd_tree(ref.points) if ref_tree is None else ref_tree
    d_pred, nn_in_ref = ref_tree.query(pred.points, k=1)
    d_ref, nn_in_pred = kd_tree(pred.points).query(ref.points, k=1)
    precision = float(np.mean(d_pred < threshold))
    recall = float(np.mean(d_ref < threshold))
    cos_pred = np.abs(np.einsum("ij,ij->i", pred.normals, ref.normals[nn_in_ref]))
    cos_ref = np.abs(np.einsum("ij,ij->i", ref.normals, pred.normals[nn_in_pred]))
    accuracy, completion = float(d_pred.mean()), float(d_ref.mean())
    metrics = MeshMetrics(
        accuracy=accuracy,
        completion=completion,
        chamfer=0.5 * (accuracy + completion),
        precision=precision,
        recall=recall,
        fscore=fscore(precision, recall),
        normal_consistency=float(0.5 * (cos_pred.mean() + cos_ref.mean())),
    )
    return metrics, d_pred.astype(np.float32), d_ref.astype(np.float32)


def fscore(precision: float | np.ndarray, recall: float | np.ndarray) -> float | np.ndarray:
    p, r = np.asarray(precision, float), np.asarray(recall, float)
    f = np.where(p + r > 0, 2.0 * p * r / np.maximum(p + r, 1e-30), 0.0)
    return float(f) if f.ndim == 0 else f


def fscore_curve(d_pred: np.ndarray, d_ref: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """F-score at each threshold [T] from the two distance arrays."""
    precision = np.searchsorted(np.sort(d_pred), thresholds, side="left") / len(d_pred)
    recall = np.searchsorted(np.sort(d_ref), thresholds, side="left") / len(d_ref)
    return fscore(precision, recall)



def visible_mask(
    points: np.ndarray,
    views: Sequence[PinholeView],
    occluder: o3d.t.geometry.RaycastingScene,
    margin: float,
    max_depth: float | None = None,
) -> np.ndarray:
    """bool [N]: seen by at least one view (in front, within ``max_depth`` z-depth when given, inside
    the image, not hidden by ``occluder`` by more than ``margin`` in front of the point)."""
    seen = np.zeros(len(points), dtype=bool)
    for view in views:
        todo = np.flatnonzero(~seen)
        if len(todo) == 0:
            break
        cam_T_world = np.linalg.inv(view.world_T_cam)
        cam = points[todo] @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]  # [n, 3] OpenCV frame
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            pix = cam @ view.K.T
            u, v = pix[:, 0] / z, pix[:, 1] / z
        inside = (z > 0) & (u >= 0) & (u < view.width) & (v >= 0) & (v < view.height)
        if max_depth is not None:
            inside &= z <= max_depth
        candidates = todo[inside]
        if len(candidates) == 0:
            continue
        centre = view.world_T_cam[:3, 3]
        dirs = points[candidates] - centre  # t = 1 at the point
        rays = np.concatenate([np.broadcast_to(centre, dirs.shape), dirs], axis=1).astype(np.float32)
        t_hit = occluder.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        length = np.linalg.norm(dirs, axis=1)
        unoccluded = t_hit >= 1.0 - margin / np.maximum(length, 1e-30)
        seen[candidates[unoccluded]] = True
    return seen
