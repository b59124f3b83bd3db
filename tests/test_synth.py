"""Synthetic captures: deterministic, --scale scales every length, --pose-noise touches only the poses,
depth is z-depth on the mesh, normals face the camera and match the depth, each scene spans its depth range."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mvsa_splat.captures import load_capture

WIDTH, HEIGHT = 64, 48


def _synth(root: Path, **kwargs) -> Path:
    from mvsa_splat.captures.synthetic.synth import synthesize_capture

    options = dict(scene="room", views=4, width=WIDTH, height=HEIGHT, points=300, seed=2, colmap=False)
    options.update(kwargs)
    synthesize_capture(root, **options)
    return root


@pytest.fixture(scope="module")
def pair(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("synth")
    return {
        "a": _synth(base / "a"),
        "again": _synth(base / "again"),
        "scaled": _synth(base / "scaled", scale=3.5),
        "noisy": _synth(base / "noisy", pose_noise=0.05),
        "other_seed": _synth(base / "other", seed=9),
    }


def _arrays(root: Path, stem: str = "frame_00001") -> dict[str, np.ndarray]:
    import cv2

    return {
        "image": cv2.imread(str(root / "images" / f"{stem}.png")),
        "depth": np.load(root / "ground_truth" / "depth" / f"{stem}.npy"),
        "normals": np.load(root / "ground_truth" / "normals" / f"{stem}.npy").astype(np.float32),
    }


def test_same_seed_same_capture_other_seed_other_capture(pair):
    a, again, other = _arrays(pair["a"]), _arrays(pair["again"]), _arrays(pair["other_seed"])
    for key in a:
        assert np.array_equal(a[key], again[key]), key
    assert not np.array_equal(a["image"], other["image"])
    assert (pair["a"] / "transforms.json").read_text() == (pair["again"] / "transforms.json").read_text()
    assert (pair["a"] / "sparse_pc.ply").read_text() == (pair["again"] / "sparse_pc.ply").read_text()


def test_scale_multiplies_every_length_and_nothing_else(pair):
    import open3d as o3d

    base, scaled = load_capture(pair["a"]), load_capture(pair["scaled"])
    a, s = _arrays(pair["a"]), _arrays(pair["scaled"])
    assert np.array_equal(a["image"], s["image"]) and np.array_equal(a["normals"], s["normals"])
    np.testing.assert_allclose(s["depth"], 3.5 * a["depth"], rtol=1e-6)
    np.testing.assert_allclose(scaled.world_T_cams()[:, :3, 3], 3.5 * base.world_T_cams()[:, :3, 3], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(scaled.world_T_cams()[:, :3, :3], base.world_T_cams()[:, :3, :3], atol=1e-12)
    mesh_a = np.asarray(o3d.io.read_triangle_mesh(str(base.ground_truth.mesh_path)).vertices)
    mesh_s = np.asarray(o3d.io.read_triangle_mesh(str(scaled.ground_truth.mesh_path)).vertices)
    np.testing.assert_allclose(mesh_s, 3.5 * mesh_a, rtol=1e-6, atol=1e-6)
    pts_a = np.asarray(o3d.io.read_point_cloud(str(base.ply_path)).points)
    pts_s = np.asarray(o3d.io.read_point_cloud(str(scaled.ply_path)).points)
    np.testing.assert_allclose(pts_s, 3.5 * pts_a, rtol=1e-4, atol=1e-5)
    assert scaled.metres_per_unit == pytest.approx(1 / 3.5)


def test_pose_noise_perturbs_only_the_written_poses(pair):
    clean, noisy = load_capture(pair["a"]), load_capture(pair["noisy"])
    assert np.array_equal(_arrays(pair["a"])["depth"], _arrays(pair["noisy"])["depth"])
    shift = np.linalg.norm(noisy.world_T_cams()[:, :3, 3] - clean.world_T_cams()[:, :3, 3], axis=1)
    assert 0.005 < shift.mean() < 0.25  # std 0.05 per axis
    for stem, true_pose in noisy.ground_truth.world_T_cams.items():
        np.testing.assert_allclose(true_pose, clean.frame(stem).world_T_cam, atol=1e-12)
    info = json.loads((pair["noisy"] / "ground_truth.json").read_text())
    assert info["pose_noise"]["translation_std"] == pytest.approx(0.05)


def _backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    ys, xs = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]]
    pix = np.stack([xs + 0.5, ys + 0.5, np.ones_like(xs)], axis=-1).astype(np.float64)
    return (pix @ np.linalg.inv(K).T) * depth[..., None]  # [H, W, 3] camera frame


def test_depth_is_z_depth_on_the_mesh_and_normals_match_it(pair):
    import open3d as o3d

    capture = load_capture(pair["scaled"])
    mesh = o3d.t.io.read_triangle_mesh(str(capture.ground_truth.mesh_path))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    for frame in capture.frames[:2]:
        depth = capture.ground_truth.load_depth(frame.stem)
        normals = capture.ground_truth.load_normals(frame.stem)
        valid = depth > 0
        cam = _backproject(depth, frame.K)
        world = cam[valid] @ frame.world_T_cam[:3, :3].T + frame.world_T_cam[:3, 3]
        distance = scene.compute_distance(o3d.core.Tensor(world.astype(np.float32))).numpy()
        assert np.median(distance) < 1e-4 * 3.5 and np.quantile(distance, 0.99) < 1e-3 * 3.5
        # unit normals facing the camera
        n = normals[valid]
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=2e-3)
        assert (np.einsum("ij,ij->i", n, cam[valid]) <= 1e-6).all()
        assert (normals[~valid] == 0).all()
        # normals from the depth's own finite differences agree (OpenCV frame: -(dP/dx x dP/dy))
        dx, dy = cam[1:-1, 2:] - cam[1:-1, :-2], cam[2:, 1:-1] - cam[:-2, 1:-1]
        from_depth = -np.cross(dx, dy)
        from_depth /= np.maximum(np.linalg.norm(from_depth, axis=-1, keepdims=True), 1e-12)
        inner = valid[1:-1, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1]
        cos = np.einsum("ij,ij->i", from_depth[inner], normals[1:-1, 1:-1][inner])
        assert np.median(np.degrees(np.arccos(np.clip(cos, -1, 1)))) < 1.0


def test_sparse_points_lie_near_the_surface(pair):
    import open3d as o3d

    capture = load_capture(pair["a"])
    points = np.asarray(o3d.io.read_point_cloud(str(capture.ply_path)).points, dtype=np.float32)
    assert len(points) == 300
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.io.read_triangle_mesh(str(capture.ground_truth.mesh_path)))
    distance = scene.compute_distance(o3d.core.Tensor(points)).numpy()
    assert 1e-4 < np.median(distance) < 0.05  # noisy like SfM, but on the visible surfaces


@pytest.mark.parametrize("scene,low,high", [("room", 0.5, 6.0), ("objects", 0.3, 2.3), ("outdoor", 2.0, 200.0)])
def test_each_scene_spans_its_depth_range(scene, low, high, tmp_path):
    root = _synth(tmp_path / scene, scene=scene, views=3, width=48, height=36, points=50)
    capture = load_capture(root)
    depths = np.stack([capture.ground_truth.load_depth(stem) for stem in capture.stems])
    valid = depths[depths > 0]
    assert low <= valid.min() and valid.max() <= high
    assert valid.max() / valid.min() > (3 if scene != "outdoor" else 20)
    sky = (depths == 0).mean()
    if scene == "outdoor":
        assert 0.02 < sky < 0.6  # sky above the street: depth 0 (invalid)
        image = _arrays(root, capture.stems[0])["image"][..., ::-1].astype(float)  # RGB
        sky_pixels = image[capture.ground_truth.load_depth(capture.stems[0]) == 0]
        assert (sky_pixels[:, 2] > sky_pixels[:, 0]).all()  # blue sky
    else:
        assert sky == 0  # closed scenes: every pixel sees a surface


def test_cli_writes_a_capture_and_prints_the_timing(tmp_path, capsys):
    from mvsa_splat.captures.synthetic.cli import main

    out = tmp_path / "cli"
    main([str(out), "--scene", "objects", "--views", "2", "--width", "32", "--height", "24", "--points", "20", "--no-colmap"])
    printed = capsys.readouterr().out
    assert "wrote 2 views 32x24 of 'objects'" in printed and "ms/view" in printed
    capture = load_capture(out)
    assert len(capture) == 2 and capture.image_size == (32, 24)
    assert not (out / "sparse").exists()
    with pytest.raises(SystemExit) as exit_:  # issue 16: one line naming OUT, rc 2, no traceback
        main([str(out), "--views", "2", "--width", "32", "--height", "24"])
    assert exit_.value.code == 2 and "already holds a capture" in capsys.readouterr().err


def test_texture_modes_change_the_images_only(pair, tmp_path):
    """--texture low keeps a faint texture, none a uniform albedo per material; ground truth is the same."""
    import cv2

    full = _arrays(pair["a"])
    low = _arrays(_synth(tmp_path / "low", texture="low"))
    none = _arrays(_synth(tmp_path / "none", texture="none"))
    for other in (low, none):
        assert np.array_equal(other["depth"], full["depth"]) and np.array_equal(other["normals"], full["normals"])

    def detail(image: np.ndarray) -> float:
        """Mean |Laplacian| away from depth edges: texture, not geometry."""
        grey = image.astype(np.float32).mean(axis=2)
        smooth = np.abs(cv2.Laplacian(full["depth"], cv2.CV_32F)) < 1e-3 * full["depth"].mean()
        inside = cv2.erode(smooth.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        return float(np.abs(cv2.Laplacian(grey, cv2.CV_32F))[inside].mean())

    assert detail(none["image"]) < 0.2 * detail(low["image"]) < 0.2 * detail(full["image"])
    assert not np.array_equal(low["image"], none["image"])


def test_default_texture_is_full_and_unknown_modes_are_refused(pair, tmp_path):
    import cv2

    full = _synth(tmp_path / "full", texture="full")
    for stem in ("frame_00000", "frame_00003"):
        assert np.array_equal(cv2.imread(str(full / "images" / f"{stem}.png")),
                              cv2.imread(str(pair["a"] / "images" / f"{stem}.png")))
    assert json.loads((full / "ground_truth.json").read_text())["texture"] == "full"
    with pytest.raises(ValueError, match="--texture"):
        _synth(tmp_path / "bad", texture="shiny")
