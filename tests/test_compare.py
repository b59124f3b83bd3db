"""Mesh comparison metrics, culling, report and CPU renderer on meshes with known answers."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from mvsa_splat.meshing import compare, metrics
from mvsa_splat.meshing.compare import CompareConfig, MeshFileError
from mvsa_splat.meshing.render import PinholeView, look_at, orbit_views, render_mesh

SAMPLES = 20_000


def grid_plane(n: int, x0: float = 0.0, x1: float = 1.0, y0: float = 0.0, y1: float = 1.0, z: float = 0.0):
    """An n x n quad grid on z = const, as an Open3D mesh (normals +z)."""
    xs, ys = np.linspace(x0, x1, n + 1), np.linspace(y0, y1, n + 1)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    vertices = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    triangles = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))


def samples_of(mesh, seed=0, count=SAMPLES):
    return metrics.sample_mesh(mesh, count, seed)


def metrics_of(pred, ref, threshold=0.05, count=SAMPLES):
    return metrics.compute_metrics(samples_of(pred, count=count), samples_of(ref, count=count), threshold)[0]


def test_sampling_is_uniform_by_area_and_seeded():
    # two triangles, the second with 3x the area: it must get ~3/4 of the samples
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [5, 0, 0], [2, 1, 0]], float)
    triangles = np.array([[0, 1, 2], [3, 4, 5]])
    s = metrics.sample_surface(vertices, triangles, SAMPLES, seed=3)
    assert abs(np.mean(s.points[:, 0] >= 2.0) - 0.75) < 0.015
    assert np.allclose(np.abs(s.normals[:, 2]), 1.0)
    again = metrics.sample_surface(vertices, triangles, SAMPLES, seed=3)
    assert np.array_equal(s.points, again.points)
    # uniform inside a triangle: the centroid of the samples of triangle 0 is the centroid (1/3, 1/3)
    first = s.points[s.points[:, 0] < 2.0]
    assert np.allclose(first[:, :2].mean(axis=0), [1 / 3, 1 / 3], atol=0.01)


def test_mesh_against_itself():
    sphere = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=30)
    m = metrics_of(sphere, sphere)
    assert m.fscore == 1.0 and m.precision == 1.0 and m.recall == 1.0
    assert m.accuracy == 0.0 and m.completion == 0.0 and m.chamfer == 0.0
    assert m.normal_consistency == pytest.approx(1.0)
    # the same surface triangulated differently: samples differ, distances stay at the sampling spacing
    finer = sphere.subdivide_midpoint(1)
    m = metrics_of(finer, sphere)
    spacing = np.sqrt(4 * np.pi / SAMPLES)
    assert m.fscore == 1.0
    assert m.accuracy < 0.6 * spacing and m.completion < 0.6 * spacing
    assert m.normal_consistency > 0.99


def test_plane_shifted_along_its_normal():
    # different triangulations so that the samples do not sit exactly above one another
    d = 0.05
    ref, pred = grid_plane(10), grid_plane(7, z=d)
    m = metrics_of(pred, ref, threshold=0.06)
    assert m.accuracy == pytest.approx(d, rel=0.01)
    assert m.completion == pytest.approx(d, rel=0.01)
    assert m.chamfer == pytest.approx(d, rel=0.01)
    assert m.precision == 1.0 and m.recall == 1.0 and m.fscore == 1.0
    assert m.normal_consistency == pytest.approx(1.0)
    assert metrics_of(pred, ref, threshold=0.04).fscore == 0.0


def test_sphere_scaled():
    # concentric spheres of radius 1 and 1.05: every point is 0.05 from the other surface
    ref = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=80)
    pred = o3d.geometry.TriangleMesh.create_sphere(1.05, resolution=60)
    m = metrics_of(pred, ref)
    assert m.accuracy == pytest.approx(0.05, rel=0.05)
    assert m.completion == pytest.approx(0.05, rel=0.05)
    assert m.normal_consistency > 0.995


def test_half_deleted_mesh():
    ref = grid_plane(20)
    half = grid_plane(20)
    centroids = np.asarray(half.vertices)[np.asarray(half.triangles)].mean(axis=1)
    half.remove_triangles_by_mask(centroids[:, 0] < 0.5)
    half.remove_unreferenced_vertices()
    m = metrics_of(half, ref, threshold=0.01)
    assert m.precision > 0.99
    assert m.recall == pytest.approx(0.5, abs=0.02)
    assert m.fscore == pytest.approx(2 * 0.5 / 1.5, abs=0.02)
    # the missing half is on average 0.25 from the kept edge: completion = 0.5 * 0.25
    assert m.completion == pytest.approx(0.125, rel=0.05)


def test_normal_consistency_of_a_tilted_plane():
    angle = np.radians(20.0)
    ref = grid_plane(10, -1, 1, -1, 1)
    tilted = grid_plane(9, -1, 1, -1, 1)
    rotation = o3d.geometry.get_rotation_matrix_from_axis_angle([angle, 0.0, 0.0])
    tilted.rotate(rotation, center=(0.0, 0.0, 0.0))
    m = metrics_of(tilted, ref, threshold=0.05)
    assert m.normal_consistency == pytest.approx(np.cos(angle), abs=1e-6)


def test_fscore_curve_matches_metrics():
    ref, pred = grid_plane(10), grid_plane(7, z=0.02)
    m, d_pred, d_ref = metrics.compute_metrics(samples_of(pred), samples_of(ref), 0.021)
    curve = metrics.fscore_curve(d_pred, d_ref, np.array([0.019, 0.021]))
    assert curve[0] == 0.0 and curve[1] == pytest.approx(m.fscore)


def test_metrics_scale_with_the_scene():
    ref = o3d.geometry.TriangleMesh.create_box(1.0, 0.7, 0.4)
    pred = o3d.geometry.TriangleMesh.create_sphere(0.4, resolution=20).translate((0.5, 0.35, 0.2))
    m1 = metrics_of(pred, ref, threshold=0.05)
    m37 = metrics_of(pred.scale(37.0, (0, 0, 0)), ref.scale(37.0, (0, 0, 0)), threshold=0.05 * 37)
    for name in ("accuracy", "completion", "chamfer"):
        assert getattr(m37, name) == pytest.approx(37 * getattr(m1, name), rel=1e-6)
    assert m37.fscore == pytest.approx(m1.fscore, abs=1e-6)


def write(path: Path, mesh) -> Path:
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    return path


def asymmetric_shape():
    box = o3d.geometry.TriangleMesh.create_box(1.0, 0.6, 0.3)
    bump = o3d.geometry.TriangleMesh.create_sphere(0.2, resolution=12).translate((0.8, 0.1, 0.3))
    return (box + bump).subdivide_midpoint(2)


def test_icp_alignment_recovers_a_small_motion(tmp_path):
    ref = asymmetric_shape()
    moved = o3d.geometry.TriangleMesh(ref)
    moved.rotate(o3d.geometry.get_rotation_matrix_from_xyz([0.0, 0.0, np.radians(2.0)]), center=(0.5, 0.3, 0.15))
    moved.translate((0.03, -0.02, 0.01))
    write(tmp_path / "ref.ply", ref)
    write(tmp_path / "moved.ply", moved)
    cfg = dict(reference=tmp_path / "ref.ply", meshes=(tmp_path / "moved.ply",), report=tmp_path / "r", samples=SAMPLES, threshold=0.02)
    plain, _ = compare.compare_meshes(CompareConfig(**cfg), log=lambda *_: None)
    aligned, settings = compare.compare_meshes(CompareConfig(**cfg, align="icp"), log=lambda *_: None)
    assert plain[0].metrics.fscore < 0.8
    assert aligned[0].metrics.fscore > 0.99
    pose = np.array(settings["meshes"]["moved"]["alignment"]["ref_T_mesh"])
    recovered = o3d.geometry.TriangleMesh(moved).transform(pose)
    assert np.abs(np.asarray(recovered.vertices) - np.asarray(ref.vertices)).max() < 5e-3


def test_visible_mask_frustum_and_occlusion():
    # camera at z = 1 looking down (-z), field of view covering |x|, |y| < 0.5 on the plane z = 0;
    # an occluding square |x|, |y| < 0.2 at z = 0.5 hides |x|, |y| < 0.4 on the plane.
    width = height = 100
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    pose = look_at(np.array([0.0, 0.0, 1.0]), np.zeros(3), up=np.array([0.0, 1.0, 0.0]))
    view = PinholeView(K, pose, width, height)
    occluder = grid_plane(2, -0.2, 0.2, -0.2, 0.2, z=0.5)
    scene = metrics.raycasting_scene(grid_plane(4, -1, 1, -1, 1) + occluder)
    g = np.linspace(-0.975, 0.975, 40)  # no point on a boundary (0.4, 0.5)
    gx, gy = np.meshgrid(g, g)
    points = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    seen = metrics.visible_mask(points, [view], scene, margin=0.01)
    in_frustum = (np.abs(points[:, 0]) < 0.5) & (np.abs(points[:, 1]) < 0.5)
    hidden = (np.abs(points[:, 0]) < 0.4) & (np.abs(points[:, 1]) < 0.4)
    assert np.array_equal(seen, in_frustum & ~hidden)
    # a point in front of the occluder (between it and the camera) is visible
    assert metrics.visible_mask(np.array([[0.0, 0.0, 0.7]]), [view], scene, margin=0.01).all()
    # a depth limit below the plane's distance (1) hides it, above keeps it
    assert not metrics.visible_mask(points, [view], scene, margin=0.01, max_depth=0.9).any()
    assert np.array_equal(metrics.visible_mask(points, [view], scene, margin=0.01, max_depth=1.1), seen)
    # a second camera that sees everything adds the rest of the plane
    wide = PinholeView(np.array([[10.0, 0, 50], [0, 10.0, 50], [0, 0, 1]]), look_at(np.array([0.0, 0.0, 0.3]), np.zeros(3), np.array([0.0, 1.0, 0.0])), width, height)
    assert metrics.visible_mask(points, [view, wide], scene, margin=0.01).all()


def _one_camera_capture(root: Path, K: np.ndarray, world_T_cam: np.ndarray, width: int, height: int) -> Path:
    """A nerfstudio capture (transforms.json + one PNG of the camera's size) of a single camera."""
    import cv2

    from mvsa_splat.captures import Capture, Frame, write_nerfstudio_capture

    image = root / "images" / "frame_00000.png"
    image.parent.mkdir(parents=True)
    cv2.imwrite(str(image), np.full((height, width, 3), 128, dtype=np.uint8))
    write_nerfstudio_capture(Capture(frames=[Frame(image_path=image, K=K, width=width, height=height, world_T_cam=world_T_cam)], root=root))
    return root


def test_culling_ignores_what_no_camera_saw(tmp_path):
    # the reference is a large plane; the camera sees only |x|, |y| < 0.5; the prediction is that part
    ref = grid_plane(20, -1, 1, -1, 1)
    seen_part = grid_plane(10, -0.5, 0.5, -0.5, 0.5)
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    pose = look_at(np.array([0.0, 0.0, 1.0]), np.zeros(3), np.array([0.0, 1.0, 0.0]))
    capture = _one_camera_capture(tmp_path / "capture", K, pose, 100, 100)
    (view,) = compare.views_from_capture(capture)  # the camera back through transforms.json (OpenGL there)
    assert (view.width, view.height) == (100, 100)
    assert np.allclose(view.K, K) and np.allclose(view.world_T_cam, pose, atol=1e-9)
    write(tmp_path / "ref.ply", ref)
    write(tmp_path / "part.ply", seen_part)
    cfg = dict(reference=tmp_path / "ref.ply", meshes=(tmp_path / "part.ply",), report=tmp_path / "r", samples=SAMPLES, threshold=0.02)
    uncut, _ = compare.compare_meshes(CompareConfig(**cfg), log=lambda *_: None)
    culled, settings = compare.compare_meshes(CompareConfig(**cfg, cull_to_views=capture), log=lambda *_: None)
    assert uncut[0].metrics.recall == pytest.approx(0.25, abs=0.02)
    assert culled[0].metrics.recall > 0.99 and culled[0].metrics.precision > 0.99
    assert settings["reference_samples_compared"] == pytest.approx(0.25 * SAMPLES, rel=0.05)


def test_bad_inputs_name_the_file(tmp_path):
    with pytest.raises(MeshFileError, match="missing.ply"):
        compare.load_mesh(tmp_path / "missing.ply")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(0).random((10, 3))))
    o3d.io.write_point_cloud(str(tmp_path / "cloud.ply"), cloud)
    with pytest.raises(MeshFileError, match="cloud.ply.*no triangles"):
        compare.load_mesh(tmp_path / "cloud.ply")
    (tmp_path / "junk.ply").write_bytes(b"this is not a ply file")
    with pytest.raises(MeshFileError, match="junk.ply"):
        compare.load_mesh(tmp_path / "junk.ply")
    write(tmp_path / "ref.ply", grid_plane(2))
    with pytest.raises(SystemExit, match="cloud.ply"):
        compare.main(["--reference", str(tmp_path / "ref.ply"), "--meshes", str(tmp_path / "cloud.ply"), "--report", str(tmp_path / "r")])
    with pytest.raises(SystemExit, match="labels"):
        compare.main(["--reference", str(tmp_path / "ref.ply"), "--meshes", str(tmp_path / "ref.ply"), "--labels", "a", "b", "--report", str(tmp_path / "r")])


def test_cli_writes_the_report(tmp_path, capsys):
    ref = write(tmp_path / "gt.ply", o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=20))
    near = write(tmp_path / "near.ply", o3d.geometry.TriangleMesh.create_sphere(1.02, resolution=16))
    far = write(tmp_path / "far.ply", o3d.geometry.TriangleMesh.create_sphere(1.2, resolution=16))
    out = tmp_path / "report"
    compare.main(["--reference", str(ref), "--meshes", str(near), str(far), "--labels", "near", "far one",
                  "--samples", "5000", "--threshold", "0.1", "--render-size", "64", "48", "--report", str(out)])
    written = json.loads((out / "metrics.json").read_text())
    assert list(written) == ["near", "far one"]
    for values in written.values():
        # the names README documents, written out (METRIC_NAMES is what writes them)
        assert set(values) == {"accuracy", "completion", "chamfer", "precision", "recall", "fscore", "normal_consistency"}
        assert all(isinstance(v, float) for v in values.values())
    assert written["near"]["fscore"] > 0.95 and written["far one"]["fscore"] == 0.0
    assert written["far one"]["accuracy"] == pytest.approx(0.2, rel=0.05)
    settings = json.loads((out / "settings.json").read_text())
    assert settings["threshold"] == 0.1 and settings["samples"] == 5000
    md, page = (out / "report.md").read_text(), (out / "report.html").read_text()
    assert "| far one |" in md and "far one" in page
    images = re.findall(r"src='([^']+)'", page)
    assert "fscore_vs_threshold.png" in images and len(images) == 4  # plot, colour bar, two meshes
    for image in images:
        assert (out / image).is_file() and (out / image).read_bytes()[:4] == b"\x89PNG"
    assert set(re.findall(r"\]\(([^)]+\.png)\)", md)) == set(images)
    assert "near" in capsys.readouterr().out


def test_render_interpolates_vertex_colours_and_projects_exactly():
    width, height = 80, 60
    K = np.array([[100.0, 0, 40.0], [0, 100.0, 30.0], [0, 0, 1]])
    view = PinholeView(K, np.eye(4), width, height)  # camera at the origin looking along +z
    # a unit square at z = 2 facing the camera: spans |u - 40| < 25, |v - 30| < 25 -> 50 x 50 pixel centres
    square = np.array([[-0.5, -0.5, 2], [0.5, -0.5, 2], [0.5, 0.5, 2], [-0.5, 0.5, 2]], float)
    quads = np.array([[0, 2, 1], [0, 3, 2]])
    image = render_mesh(square, quads, np.zeros((4, 3)), view, background=(1, 1, 1), shading=False)
    assert (image.sum(axis=2) == 0).sum() == 50 * 50
    # one triangle red/green/blue: the pixel at the projected centroid has equal parts
    tri = np.array([[-0.6, -0.4, 2], [0.6, -0.4, 2], [0.0, 0.6, 2]])
    rgb = np.eye(3)
    image = render_mesh(tri, np.array([[0, 2, 1]]), rgb, view, shading=False)
    centroid = K @ (tri.mean(axis=0) / 2.0)
    u, v = int(centroid[0]), int(centroid[1])
    # the pixel centre is (u + 0.5, v + 0.5); its barycentric weights follow from the inverse map
    pixel_point = np.linalg.inv(K) @ np.array([u + 0.5, v + 0.5, 1.0]) * 2.0
    weights = np.linalg.solve(np.vstack([tri[:, :2].T, np.ones(3)]), np.array([pixel_point[0], pixel_point[1], 1.0]))
    assert np.allclose(image[v, u] / 255.0, weights, atol=2 / 255)


def test_render_backface_culling_sees_through_walls():
    view = PinholeView(np.array([[50.0, 0, 20], [0, 50.0, 20], [0, 0, 1]]), np.eye(4), 40, 40)
    near = np.array([[-1, -1, 2], [1, -1, 2], [1, 1, 2], [-1, 1, 2]], float)
    far = near + [0, 0, 2]
    away = np.array([[0, 1, 2], [0, 2, 3]])  # normal +z: faces away from the camera
    toward = away[:, ::-1] + 4  # normal -z
    vertices = np.concatenate([near, far])
    colours = np.concatenate([np.tile([1.0, 0, 0], (4, 1)), np.tile([0, 0, 1.0], (4, 1))])
    triangles = np.concatenate([away, toward])
    plain = render_mesh(vertices, triangles, colours, view, shading=False)
    culled = render_mesh(vertices, triangles, colours, view, shading=False, cull_backfaces=True)
    assert tuple(plain[20, 20]) == (255, 0, 0) and tuple(culled[20, 20]) == (0, 0, 255)


def test_orbit_views_see_the_whole_box():
    lo, hi = np.array([-1.0, -2.0, 0.0]), np.array([3.0, 1.0, 2.5])
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    for view in orbit_views(lo, hi, num_views=3, width=64, height=48):
        cam = (np.linalg.inv(view.world_T_cam) @ np.c_[corners, np.ones(8)].T)[:3].T
        pix = cam @ view.K.T
        u, v = pix[:, 0] / pix[:, 2], pix[:, 1] / pix[:, 2]
        assert (cam[:, 2] > 0).all() and (u > 0).all() and (u < 64).all() and (v > 0).all() and (v < 48).all()
        assert np.dot(view.world_T_cam[:3, 1], [0, 0, 1]) < 0  # image down is world down
