"""Depth fusion on a small ray-cast box room whose true mesh and depths are known exactly."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest

from mvsa_splat.meshing import compare, metrics
from mvsa_splat.meshing import fusion
from mvsa_splat.meshing.fusion import DepthView, FusionError
from mvsa_splat.meshing.render import PinholeView, look_at, view_rays

SAMPLES = 20_000
VOXEL = 0.05


def room_mesh(scale: float = 1.0) -> o3d.geometry.TriangleMesh:
    """A 4 x 3 x 2.5 room (walls facing inwards) with a table-like box and a ball."""
    room = o3d.geometry.TriangleMesh.create_box(4.0, 3.0, 2.5)
    room.triangles = o3d.utility.Vector3iVector(np.asarray(room.triangles)[:, ::-1])
    table = o3d.geometry.TriangleMesh.create_box(1.0, 0.8, 0.7).translate((2.4, 0.4, 0.0))
    ball = o3d.geometry.TriangleMesh.create_sphere(0.35, resolution=16).translate((1.0, 2.2, 0.35))
    return (room.subdivide_midpoint(3) + table.subdivide_midpoint(2) + ball).scale(scale, center=(0.0, 0.0, 0.0))


def room_views(scale: float = 1.0, count: int = 8, width: int = 80, height: int = 60) -> list[PinholeView]:
    K = np.array([[55.0, 0.0, width / 2], [0.0, 55.0, height / 2], [0.0, 0.0, 1.0]])
    views = []
    for i in range(count):
        a = 2 * np.pi * i / count
        eye = np.array([2.0 + 0.5 * np.cos(a), 1.5 + 0.4 * np.sin(a), 1.4])
        target = np.array([2.0 + 2.0 * np.cos(a + 0.3), 1.5 + 1.5 * np.sin(a + 0.3), 0.5])
        views.append(PinholeView(K, look_at(eye * scale, target * scale), width, height))
    return views


def true_depth(scene: o3d.t.geometry.RaycastingScene, view: PinholeView) -> np.ndarray:
    origins, dirs = view_rays(view)  # dirs have camera z = 1, so the hit distance is the z-depth
    rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return np.where(np.isfinite(t), t, 0.0).reshape(view.height, view.width).astype(np.float32)


def depth_views(scale: float = 1.0, K_shift: float = 0.0):
    mesh, views = room_mesh(scale), room_views(scale)
    scene = metrics.raycasting_scene(mesh)
    shift = np.array([[0, 0, K_shift], [0, 0, K_shift], [0, 0, 0]])
    return mesh, views, scene, [DepthView(true_depth(scene, v), v.K + shift, v.world_T_cam) for v in views]


def seen_metrics(fused, mesh, views, scene, threshold):
    """Metrics restricted to what the cameras saw (the room's hidden parts are not fused)."""
    ref, pred = metrics.sample_mesh(mesh, SAMPLES), metrics.sample_mesh(fused, SAMPLES)
    keep_ref = metrics.visible_mask(ref.points, views, scene, threshold)
    keep_pred = metrics.visible_mask(pred.points, views, scene, threshold)
    return metrics.compute_metrics(
        metrics.SurfaceSamples(pred.points[keep_pred], pred.normals[keep_pred]),
        metrics.SurfaceSamples(ref.points[keep_ref], ref.normals[keep_ref]),
        threshold,
    )[0]


def mean_distance_to_truth(fused, scene) -> float:
    points = o3d.core.Tensor(np.asarray(fused.vertices, dtype=np.float32))
    return float(scene.compute_distance(points).numpy().mean())


def test_tsdf_of_true_depths_recovers_the_room():
    mesh, views, scene, dviews = depth_views()
    fused = fusion.fuse_depths_tsdf(dviews, voxel_size=VOXEL, max_depth=10.0, log=None)
    m = seen_metrics(fused, mesh, views, scene, 2 * VOXEL)
    assert m.fscore > 0.9 and m.precision > 0.9 and m.recall > 0.9
    # exact geometry: the fused vertices lie on the true surface to a fraction of a voxel; a
    # half-pixel error in the principal point (the Open3D integer-pixel convention) doubles it
    error = mean_distance_to_truth(fused, scene)
    assert error < 0.3 * VOXEL
    shifted = fusion.fuse_depths_tsdf(depth_views(K_shift=0.5)[3], voxel_size=VOXEL, max_depth=10.0, log=None)
    assert mean_distance_to_truth(shifted, scene) > 1.3 * error


def test_tsdf_defaults_scale_with_the_scene(capsys):
    fused = {}
    for scale in (1.0, 37.0):
        mesh, views, scene, dviews = depth_views(scale)
        fused[scale] = (fusion.fuse_depths_tsdf(dviews), mesh, views, scene)
    printed = capsys.readouterr().out
    assert "median depth" in printed and "voxel" in printed
    m1 = seen_metrics(*fused[1.0], 0.1)
    m37 = seen_metrics(*fused[37.0], 0.1 * 37)
    assert m1.fscore > 0.9
    for name in ("accuracy", "completion", "chamfer"):
        assert getattr(m37, name) == pytest.approx(37 * getattr(m1, name), rel=0.02)
    for name in ("precision", "recall", "fscore"):
        assert getattr(m37, name) == pytest.approx(getattr(m1, name), abs=0.02)
    area1, area37 = fused[1.0][0].get_surface_area(), fused[37.0][0].get_surface_area()
    assert area37 == pytest.approx(37**2 * area1, rel=0.02)


def test_tuple_views_fuse_colours_and_max_depth():
    mesh, views, scene, dviews = depth_views()
    red = np.zeros((30, 40, 3), np.uint8)  # half resolution: resized to the depth's size
    red[..., 0] = 255
    tuples = [(red, v.depth, v.K, v.world_T_cam) for v in dviews]
    fused = fusion.fuse_depths_tsdf(tuples, voxel_size=VOXEL, max_depth=2.0, log=None)
    colours = np.asarray(fused.vertex_colors)
    assert np.allclose(colours.mean(axis=0), [1.0, 0.0, 0.0], atol=0.02)
    # nothing beyond max_depth from every camera was fused
    centres = np.stack([v.world_T_cam[:3, 3] for v in views])
    vertices = np.asarray(fused.vertices)
    nearest_camera = np.linalg.norm(vertices[:, None] - centres[None], axis=2).min(axis=1)
    assert nearest_camera.max() < 2.0 * np.sqrt(1 + (40 / 55) ** 2 + (30 / 55) ** 2) + 3 * VOXEL


def test_poisson_from_true_depths():
    mesh, views, scene, dviews = depth_views()
    fused = fusion.poisson_from_depths(dviews, voxel_size=VOXEL, max_depth=10.0, max_points_per_view=2000, log=None)
    m = seen_metrics(fused, mesh, views, scene, 2 * VOXEL)
    assert m.fscore > 0.9


def test_fusion_params_rules():
    metric = fusion.fusion_params(metres_per_unit=1.0)
    assert (metric.voxel_size, metric.sdf_trunc, metric.max_depth) == pytest.approx((0.04, 0.12, 3.5))
    centimetres = fusion.fusion_params(metres_per_unit=0.01)
    assert (centimetres.voxel_size, centimetres.max_depth) == pytest.approx((4.0, 350.0))
    derived = fusion.fusion_params(median_depth=2.0)
    assert (derived.voxel_size, derived.max_depth) == pytest.approx((0.04, 3.5))  # the paper's values at ScanNet depth
    given = fusion.fusion_params(voxel_size=0.1, max_depth=5.0, sdf_trunc=0.2, metres_per_unit=1.0)
    assert (given.voxel_size, given.sdf_trunc, given.max_depth) == (0.1, 0.2, 5.0)
    with pytest.raises(FusionError):
        fusion.fusion_params(median_depth=float("nan"))


def test_open3d_intrinsic_shifts_to_integer_pixel_centres():
    K = np.array([[50.0, 0, 40.0], [0, 60.0, 30.0], [0, 0, 1]])
    intrinsic = fusion.o3d_intrinsic(K, 80, 60)
    assert np.allclose(intrinsic.intrinsic_matrix, [[50, 0, 39.5], [0, 60, 29.5], [0, 0, 1]])


def test_remove_small_clusters():
    big = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=30)
    speck = o3d.geometry.TriangleMesh.create_sphere(0.05, resolution=3).translate((3.0, 0.0, 0.0))
    mesh = fusion.remove_small_clusters(big + speck, min_fraction=0.01)
    assert len(mesh.triangles) == len(big.triangles)
    assert np.asarray(mesh.vertices)[:, 0].max() < 1.01


def test_fusion_errors():
    with pytest.raises(FusionError, match="no views"):
        fusion.fuse_depths_tsdf([], voxel_size=0.1, max_depth=1.0, log=None)
    K, pose = np.array([[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]]), np.eye(4)
    blank = [DepthView(np.zeros((30, 40), np.float32), K, pose)]
    with pytest.raises(FusionError, match="valid depth"):
        fusion.fuse_depths_tsdf(blank)
    far = [DepthView(np.full((30, 40), 50.0, np.float32), K, pose)]
    with pytest.raises(FusionError, match="max depth"):
        fusion.fuse_depths_tsdf(far, voxel_size=0.1, max_depth=5.0, log=None)
    with pytest.raises(TypeError, match="view 0"):
        fusion.fuse_depths_tsdf([np.zeros((3, 3))], voxel_size=0.1, max_depth=1.0, log=None)


def test_write_mesh_atomically_with_sidecar(tmp_path):
    mesh = o3d.geometry.TriangleMesh.create_box()
    path = fusion.write_mesh(mesh, tmp_path / "sub" / "mesh.ply", {"units": "capture", "voxel_size": 0.04})
    assert len(o3d.io.read_triangle_mesh(str(path)).triangles) == 12
    assert json.loads((tmp_path / "sub" / "mesh.ply.json").read_text())["voxel_size"] == 0.04
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == ["mesh.ply", "mesh.ply.json"]


def half_resolution(depth: np.ndarray) -> np.ndarray:
    """2x2 blocks -> the depth at the block centre (the half-resolution pixel centre): inverse depth is
    affine in the pixel coordinates on a plane, so the harmonic mean is exact; blocks across an edge -> 0."""
    h, w = depth.shape[0] // 2 * 2, depth.shape[1] // 2 * 2
    blocks = depth[:h, :w].reshape(h // 2, 2, w // 2, 2).transpose(0, 2, 1, 3).reshape(h // 2, w // 2, 4)
    flat = (blocks.min(axis=2) > 0) & (blocks.max(axis=2) < 1.1 * blocks.min(axis=2))
    harmonic = 1.0 / np.mean(1.0 / np.maximum(blocks, 1e-6), axis=2)
    return np.where(flat, harmonic, 0.0).astype(np.float32)


def test_precomputed_depths_of_a_synthetic_capture_through_compare(tmp_path):
    """Half-resolution 'precomputed' true depths of a `synth` capture -> TSDF -> `compare --cull-to-views`."""
    from mvsa_splat.captures import load_capture
    from mvsa_splat.captures.synthetic.synth import synthesize_capture

    root = tmp_path / "room"
    synthesize_capture(root, scene="room", views=10, width=96, height=72, seed=0, points=200)
    capture = load_capture(root)
    (root / "mvsa" / "depth").mkdir(parents=True)
    for frame in capture.frames:
        np.save(root / "mvsa" / "depth" / f"{frame.stem}.npy", half_resolution(capture.ground_truth.load_depth(frame.stem)))
    views = list(fusion.iter_precomputed_views(capture))
    assert len(views) == 10 and views[0].depth.shape == (36, 48) and views[0].image.shape == (72, 96, 3)
    assert views[0].K[0, 2] == pytest.approx(capture.frames[0].K[0, 2] / 2)
    voxel = 0.04 / capture.metres_per_unit  # the paper's 4 cm
    # the paper's 4 cm voxels; its 3.5 m max depth would leave this 6 x 5 m room's far walls out
    fused = fusion.fuse_depths_tsdf(views, metres_per_unit=capture.metres_per_unit, max_depth=10.0, log=None)
    assert np.asarray(fused.vertex_colors).std() > 0.02  # coloured from the images
    mesh_path = fusion.write_mesh(fused, tmp_path / "fused.ply")
    report = tmp_path / "report"
    compare.main(["--reference", str(capture.ground_truth.mesh_path), "--meshes", str(mesh_path), "--samples", str(SAMPLES),
                  "--threshold", str(2 * voxel), "--cull-to-views", str(root), "--render-size", "64", "48", "--report", str(report)])
    metrics = json.loads((report / "metrics.json").read_text())["fused"]
    assert metrics["fscore"] > 0.9
    settings = json.loads((report / "settings.json").read_text())
    assert 0 < settings["reference_samples_compared"] < SAMPLES
