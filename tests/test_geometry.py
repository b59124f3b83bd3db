"""Camera conventions (mvsa.camera) both ways, geometry, the depth-range heuristic and cascade,
and source selection."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mvsa import camera as cam
from mvsa import geometry as g
from mvsa.depth_range import depth_planes, heuristic_depth_range, refine_depth_range
from mvsa.frames import SourceSelectionError, select_all_sources, select_sources, translation_unit, typical_baseline

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
HERO_A = SHARED / "parity" / "hero_A.npz"


def _fixture() -> dict[str, np.ndarray]:
    assert HERO_A.exists(), f"parity fixture missing: {HERO_A} (the shared folder beside the repo)"
    return dict(np.load(HERO_A))


def rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world pose at ``centre`` looking at ``target`` (world y down)."""
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.cross(np.array([0.0, -1.0, 0.0]), z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return pose(np.stack([x, y, z], axis=1), centre)


K640 = torch.tensor([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


# ----------------------------------------------------------------------------- pixels, rays, back-projection


def test_pixel_grid_and_pixel_centre_numpy_and_torch():
    grid = cam.pixel_grid(2, 3)
    assert isinstance(grid, np.ndarray) and grid.dtype == np.float64 and grid.shape == (2, 3, 2)
    assert grid[0, 0].tolist() == [0.5, 0.5]
    assert grid[1, 2].tolist() == [2.5, 1.5]  # (column + 0.5, row + 0.5)
    grid_t = cam.pixel_grid(2, 3, dtype=torch.float32)
    assert isinstance(grid_t, torch.Tensor) and grid_t.dtype == torch.float32
    assert np.array_equal(grid_t.numpy(), grid)  # half-integers are exact in float32
    assert cam.pixel_centre(np.array([4, 0]), np.array([7, 2])).tolist() == [[4.5, 7.5], [0.5, 2.5]]


# skewed, off-centre and anisotropic, so that every entry of K takes part
K_SKEW = np.array([[210.0, 3.0, 41.3], [0.0, 190.0, 27.9], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_camera_rays_project_back_onto_their_pixel_centres(backend):
    K = torch.tensor(K_SKEW) if backend == "torch" else K_SKEW
    rays = cam.camera_rays(K, 48, 64)
    assert type(rays) is type(K) and tuple(rays.shape) == (48, 64, 3)
    rays = np.asarray(rays)
    assert np.all(rays[..., 2] == 1.0)  # z = 1: a ray times the z-depth is the point
    pix = rays @ K_SKEW.T  # project by hand
    rows, cols = np.mgrid[:48, :64]
    np.testing.assert_allclose(pix[..., 0] / pix[..., 2], cols + 0.5, atol=1e-9)
    np.testing.assert_allclose(pix[..., 1] / pix[..., 2], rows + 0.5, atol=1e-9)
    # the same as inverting K, written out
    homogeneous = np.concatenate([cam.pixel_grid(48, 64), np.ones((48, 64, 1))], axis=-1)
    np.testing.assert_allclose(rays, homogeneous @ np.linalg.inv(K_SKEW).T, rtol=1e-12, atol=1e-14)
    # batched K: one grid of rays per camera
    batched = cam.camera_rays(np.stack([K_SKEW, K_SKEW * [[2.0], [2.0], [1.0]]]), 48, 64)
    assert batched.shape == (2, 48, 64, 3)
    np.testing.assert_allclose(batched[0], rays, rtol=1e-12)
    np.testing.assert_allclose(batched[1], cam.camera_rays(K_SKEW * [[2.0], [2.0], [1.0]], 48, 64), rtol=1e-12)


def test_rays_through_given_pixels_match_the_grid():
    rows, cols = np.array([0, 5, 47]), np.array([63, 2, 0])
    rays = cam.rays_through(cam.pixel_centre(cols, rows), K_SKEW)  # [3, 3]
    np.testing.assert_allclose(rays, cam.camera_rays(K_SKEW, 48, 64)[rows, cols], rtol=1e-12)
    with pytest.raises(ValueError, match="batch axes"):
        cam.rays_through(np.zeros(2), np.stack([K_SKEW, K_SKEW]))


def test_backproject_project_round_trip_batched():
    torch.manual_seed(0)
    K = torch.stack([K640, K640 * torch.tensor([[0.5], [0.5], [1.0]], dtype=torch.float64)])
    depth = torch.rand(2, 48, 64, dtype=torch.float64) * 5 + 0.5
    points = cam.backproject(depth, K)
    assert points.shape == (2, 48, 64, 3)
    assert torch.allclose(points[..., 2], depth)
    uv, z = g.project(points, K)
    grid = cam.pixel_grid(48, 64, dtype=torch.float64)
    assert torch.allclose(uv, grid.expand_as(uv), atol=1e-9)
    assert torch.allclose(z, depth)
    # NumPy in, NumPy out (in the depth's dtype), the same points
    points_np = cam.backproject(depth.numpy().astype(np.float32), K.numpy())
    assert isinstance(points_np, np.ndarray) and points_np.dtype == np.float32
    np.testing.assert_allclose(points_np, points.numpy(), rtol=1e-5)
    # the principal point (W/2, H/2 in the +0.5 convention) lies on the optical axis
    centre = cam.backproject(torch.ones(480, 640, dtype=torch.float64), K640)
    assert torch.allclose(centre[239:241, 319:321, :2].mean((0, 1)), torch.zeros(2, dtype=torch.float64))


def test_rigid_transforms_round_trip():
    rng = np.random.default_rng(1)
    Rs = [rot_y(a) @ rot_y(0.0) for a in rng.uniform(-3, 3, 4)]
    T = torch.tensor(np.stack([pose(R, rng.normal(size=3)) for R in Rs]))
    inv = g.invert_rigid(T)
    assert torch.allclose(inv, torch.linalg.inv(T), atol=1e-12)
    assert torch.equal(g.invert_rigid(T[:, :3]), inv)  # 3x4 input (nerfstudio's camera_to_worlds)
    points = torch.tensor(rng.normal(size=(4, 10, 3)))
    back = g.transform_points(inv, g.transform_points(T, points))
    assert torch.allclose(back, points, atol=1e-12)
    assert torch.allclose(g.transform_points(T[0], points[0]), g.transform_points(T[:1], points[:1])[0])


def test_camera_conventions_load_without_torch():
    """The capture readers use mvsa.camera and stay torch-free (importing torch costs seconds)."""
    code = "import sys, mvsa.camera, mvsa_splat.captures; print('torch' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"


# ----------------------------------------------------------------------------- intrinsics


def _project(K: np.ndarray, points: np.ndarray) -> np.ndarray:
    pix = points @ K.T
    return pix[:, :2] / pix[:, 2:]


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_resize_intrinsics_scales_projections_and_round_trips(backend):
    rng = np.random.default_rng(2)
    points = np.column_stack([rng.uniform(-1, 1, (20, 2)), rng.uniform(1, 4, 20)])
    K = K640 if backend == "torch" else K640.numpy()
    small = cam.resize_intrinsics(K, (480, 640), (120, 200))  # rows x 1/4, columns x 5/16
    assert type(small) is type(K) and small.dtype == K.dtype
    # +0.5 convention: continuous pixel coordinates scale with the image (edges 0 and W map to 0, W')
    np.testing.assert_allclose(_project(np.asarray(small), points), _project(K640.numpy(), points) * [200 / 640, 120 / 480], rtol=1e-12)
    back = cam.resize_intrinsics(small, (120, 200), (480, 640))
    np.testing.assert_allclose(np.asarray(back), K640.numpy(), rtol=1e-12)
    assert np.asarray(K)[0, 2] == 320.0  # the input is not modified
    # 4x4 intrinsics (the model's) resize the same
    K4 = np.eye(4)
    K4[:3, :3] = K640.numpy()
    np.testing.assert_allclose(cam.resize_intrinsics(K4, (480, 640), (120, 200))[:3, :3], np.asarray(small), rtol=1e-12)
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        cam.resize_intrinsics(K, (480, 0), (120, 200))


def test_resize_intrinsics_agrees_with_how_images_are_resized():
    """An image whose pixels hold their own u (and v) coordinate, resized by OpenCV and by torch:
    each small pixel then holds the full-image coordinate it samples, which the resized K must give."""
    height, width, small_hw = 48, 64, (12, 20)  # x 1/4 and x 5/16
    grid = cam.pixel_grid(height, width).astype(np.float32)  # [H, W, 2]
    by_cv2 = cv2.resize(grid, small_hw[::-1], interpolation=cv2.INTER_LINEAR)  # [h, w, 2]
    by_torch = torch.nn.functional.interpolate(
        torch.from_numpy(grid).permute(2, 0, 1)[None], size=small_hw, mode="bilinear", align_corners=False
    )[0].permute(1, 2, 0).numpy()
    K = K_SKEW * [[0.3], [0.25], [1.0]]  # some camera of the 64x48 image
    rays = cam.camera_rays(cam.resize_intrinsics(K, (height, width), small_hw), *small_hw)  # [h, w, 3]
    sampled = _project(K, rays.reshape(-1, 3)).reshape(*small_hw, 2)  # where they land at full size
    np.testing.assert_allclose(by_cv2, sampled, atol=1e-4)
    np.testing.assert_allclose(by_torch, sampled, atol=1e-4)


def test_fixture_matching_intrinsics_follow_the_official_rule():
    data = _fixture()
    K = torch.tensor(data["K_b44"][0])
    K_matching = cam.resize_intrinsics(K, (480, 640), (120, 160))
    assert torch.allclose(K_matching, torch.tensor(data["K_matching_b44"][0]))


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_half_to_opencv_shift_is_what_opencv_means_by_pixels(backend):
    """A point on the centre of our pixel (i, j) projects, through cv2.projectPoints with the
    shifted K, onto OpenCV's pixel (i, j): cv2.remap there reads exactly that pixel."""
    K = K640 if backend == "torch" else K640.numpy()
    K_cv = cam.intrinsics_half_to_opencv(K)
    assert type(K_cv) is type(K) and float(K_cv[0, 2]) == 319.5 and float(K_cv[1, 2]) == 239.5
    np.testing.assert_array_equal(np.asarray(cam.intrinsics_opencv_to_half(K_cv)), K640.numpy())  # and back
    cols, rows = np.array([0, 17, 639, 320]), np.array([0, 401, 479, 240])
    points = cam.backproject(np.full((480, 640), 2.5), K640.numpy())[rows, cols]  # [4, 3]
    uv_cv, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), np.asarray(K_cv), None)
    np.testing.assert_allclose(uv_cv[:, 0], np.column_stack([cols, rows]), atol=1e-9)
    image = np.random.default_rng(3).uniform(0, 1, (480, 640)).astype(np.float32)
    read = cv2.remap(image, uv_cv[:, :, 0].astype(np.float32), uv_cv[:, :, 1].astype(np.float32), cv2.INTER_LINEAR)
    np.testing.assert_allclose(read[:, 0], image[rows, cols], atol=1e-6)
    # without the shift OpenCV would land half a pixel off and blend four pixels
    uv_unshifted, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K640.numpy(), None)
    assert np.abs(uv_unshifted[:, 0] - np.column_stack([cols, rows])).min() == pytest.approx(0.5)


# ----------------------------------------------------------------------------- OpenCV <-> OpenGL


def test_flip_opencv_opengl_both_ways():
    world_T_cv = look_at(np.array([1.0, -0.5, -2.0]), np.array([0.0, 0.0, 1.0]))
    world_T_gl = cam.flip_opencv_opengl(world_T_cv)
    assert isinstance(world_T_gl, np.ndarray)
    # same camera centre; OpenGL looks down its -z, which is OpenCV's +z; OpenGL y up = OpenCV -y
    np.testing.assert_allclose(world_T_gl[:3, 3], world_T_cv[:3, 3])
    np.testing.assert_allclose(-world_T_gl[:3, 2], world_T_cv[:3, 2])
    np.testing.assert_allclose(-world_T_gl[:3, 1], world_T_cv[:3, 1])
    np.testing.assert_allclose(world_T_gl[:3, 0], world_T_cv[:3, 0])
    np.testing.assert_array_equal(cam.flip_opencv_opengl(world_T_gl), world_T_cv)  # its own inverse
    # a world point in front of the camera: z > 0 for OpenCV, z < 0 for OpenGL, y and z flipped
    X = np.array([0.2, 0.1, 1.5, 1.0])
    p_cv = np.linalg.inv(world_T_cv) @ X
    p_gl = np.linalg.inv(world_T_gl) @ X
    assert p_cv[2] > 0 and p_gl[2] < 0
    np.testing.assert_allclose(p_gl[:3], p_cv[:3] * [1.0, -1.0, -1.0])


def test_flip_opencv_opengl_torch_batched_3x4_and_differentiable():
    poses = torch.tensor(np.stack([look_at(np.array([1.0, 2.0, -1.0]), np.zeros(3)), np.eye(4)]), requires_grad=True)
    flipped = cam.flip_opencv_opengl(poses)
    assert isinstance(flipped, torch.Tensor) and flipped.shape == (2, 4, 4)
    assert torch.equal(cam.flip_opencv_opengl(flipped), poses)
    assert torch.equal(cam.flip_opencv_opengl(poses[:, :3]), flipped[:, :3])  # nerfstudio's [C, 3, 4]
    flipped.sum().backward()
    assert torch.equal(poses.grad[0, 0], torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))
    with pytest.raises(ValueError, match=r"\[\.\.\., 4, 4\]"):
        cam.flip_opencv_opengl(np.eye(3))


# ----------------------------------------------------------------------------- normals


def plane_depth(normal: np.ndarray, offset: float, K: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """z-depth of the plane n . X = offset seen from the origin."""
    grid = cam.pixel_grid(h, w, dtype=torch.float64)
    rays = torch.cat((grid, torch.ones(h, w, 1, dtype=torch.float64)), -1) @ torch.linalg.inv(K).T
    n = torch.tensor(normal, dtype=torch.float64)
    return offset / (rays @ n)


def test_normals_of_a_tilted_plane_face_the_camera():
    K = K640 / torch.tensor([[8.0], [8.0], [1.0]], dtype=torch.float64)  # 80x60 image
    n = np.array([0.3, -0.4, -1.0])
    n = n / np.linalg.norm(n)
    depth = plane_depth(n, -2.0, K, 60, 80)  # the plane n . X = -2 is in front of the camera
    assert (depth > 0).all()
    normals = g.normals_from_depth(depth, K)
    assert normals.shape == (3, 60, 80)
    expected = torch.tensor(n).view(3, 1, 1)
    assert torch.allclose(normals, expected.expand_as(normals), atol=1e-6)
    points = cam.backproject(depth, K)
    assert ((normals.permute(1, 2, 0) * points).sum(-1) < 0).all()  # n . p <= 0
    # batched form, and the fronto-parallel case (0, 0, -1)
    flat = g.normals_from_depth(torch.full((2, 60, 80), 3.0), K.float().expand(2, 3, 3))
    assert flat.shape == (2, 3, 60, 80)
    assert torch.allclose(flat[:, 2], torch.full((2, 60, 80), -1.0))


def test_normals_robust_at_depth_edges_and_invalid_depth():
    K = K640 / torch.tensor([[8.0], [8.0], [1.0]], dtype=torch.float64)
    n = np.array([0.0, -0.5, -1.0]) / np.linalg.norm([0.0, -0.5, -1.0])
    near = plane_depth(n, -1.0, K, 60, 80)
    depth = torch.full((60, 80), 4.0, dtype=torch.float64)  # a far fronto-parallel wall
    depth[:, :40] = near[:, :40]  # a near slanted plane on the left: a depth edge at column 40
    depth[:5] = 0.0  # invalid rows at the top
    normals = g.normals_from_depth(depth, K)
    left = normals[:, 5:, :40]
    right = normals[:, 5:, 40:]
    assert torch.allclose(left, torch.tensor(n).view(3, 1, 1).expand_as(left), atol=1e-6)
    assert torch.allclose(right, torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).view(3, 1, 1).expand_as(right), atol=1e-6)
    assert torch.all(normals[:, :5] == 0)  # invalid depth -> zero normal
    isolated = torch.zeros(10, 10)
    isolated[5, 5] = 2.0  # no valid neighbour on either axis
    assert torch.all(g.normals_from_depth(isolated, K.float()) == 0)


# ----------------------------------------------------------------------------- pose distance


def test_pose_distance_known_values():
    angle = 0.3
    a = pose(np.eye(3), [1.0, 2.0, 3.0])
    b = pose(rot_y(angle), [1.0, 2.0, 3.5])
    combined, rotation, translation = g.pose_distance(a, b)
    expected_r = math.sqrt(2 * (1 - (1 + 2 * math.cos(angle)) / 3))
    assert rotation == pytest.approx(expected_r, rel=1e-12)
    assert translation == pytest.approx(0.5, rel=1e-12)
    assert combined == pytest.approx(math.hypot(0.5, expected_r), rel=1e-12)
    # torch, symmetric, and the relative-pose form agree
    c2, _, _ = g.pose_distance(torch.tensor(b), torch.tensor(a))
    assert float(c2) == pytest.approx(combined, rel=1e-12)
    c3, _, _ = g.relative_pose_distance(np.linalg.inv(a) @ b)
    assert c3 == pytest.approx(combined)
    # the DVMVS penalty: optimum 0.15, too-short baselines cost 5x
    assert g.dvmvs_penalty(0.15, 0.0) == pytest.approx(0.0)
    assert g.dvmvs_penalty(0.25, 0.0) == pytest.approx(0.01)
    assert g.dvmvs_penalty(0.05, 0.0) == pytest.approx(0.05)
    assert g.dvmvs_penalty(0.15, 0.2) == pytest.approx(0.04)


def test_pose_distance_reproduces_fixture_source_order():
    data = _fixture()
    ref = data["world_T_cam_b44"][0].astype(np.float64)
    src = data["src_world_T_cam_bm44"][0].astype(np.float64)
    combined, _, _ = g.pose_distance(ref[None], src)
    assert np.allclose(combined, data["src_pose_penalty_m"], rtol=1e-5)
    assert np.all(np.diff(combined) >= 0)  # the stored sources are in model order


# ----------------------------------------------------------------------------- depth range


def test_heuristic_depth_range_hand_computed():
    ref = torch.eye(4, dtype=torch.float64)[None]
    src = torch.tensor(np.stack([pose(np.eye(3), [0.1, 0.0, 0.0]), pose(rot_y(0.2), [0.0, 0.3, 0.0])]))
    lo, hi = heuristic_depth_range(ref, torch.linalg.inv(src)[None], torch.tensor([500.0]), 640)
    assert lo.shape == (1, 1, 1, 1)
    assert float(lo) == pytest.approx(0.1 * 500 / 640)  # 0.078125: one pixel of disparity
    assert float(hi) == pytest.approx(0.3 * 500 / 6.4)  # 23.4375: 1 % of the width
    # scaling the poses scales the range
    src_scaled = src.clone()
    src_scaled[:, :3, 3] *= 37
    lo2, hi2 = heuristic_depth_range(ref, torch.linalg.inv(src_scaled)[None], torch.tensor([500.0]), 640)
    assert float(lo2) == pytest.approx(37 * float(lo)) and float(hi2) == pytest.approx(37 * float(hi))


def test_heuristic_depth_range_fixture_values():
    data = _fixture()
    ref = torch.tensor(data["world_T_cam_b44"])
    src_cam_T_world = torch.tensor(data["src_cam_T_world_bm44"])
    fx = torch.tensor(data["src_K_matching_bm44"][:, 0, 0, 0]) / 0.25
    lo, hi = heuristic_depth_range(ref, src_cam_T_world, fx, 640)
    assert float(lo) == pytest.approx(0.0873464, abs=1e-7)
    assert float(hi) == pytest.approx(23.10968, abs=1e-5)
    # recorded on another CPU: last-bit tolerance, far below one plane step (see test_parity)
    assert torch.allclose(lo, torch.tensor(data["min_depth_pass1"]), rtol=1e-6, atol=0)
    planes = depth_planes(lo, hi, 64)
    assert torch.allclose(planes, torch.tensor(data["depth_planes_pass1_bd"]), rtol=1e-6)


def test_cascade_rule_quantiles_and_both_overrides():
    lo = torch.tensor(1.0).view(1, 1, 1, 1)
    hi = torch.tensor(100.0).view(1, 1, 1, 1)
    # 101 values 10..20 step 0.1: q05 = 10.5, q95 = 19.5
    depth = torch.linspace(10.0, 20.0, 101, dtype=torch.float64).view(1, 1, 1, 101)
    new_lo, new_hi = refine_depth_range(depth, lo.double(), hi.double())
    assert float(new_lo) == pytest.approx(0.75 * 10.5)
    assert float(new_hi) == pytest.approx(1.25 * 19.5)
    # the old range wins when it is tighter
    new_lo, new_hi = refine_depth_range(depth, torch.tensor(9.0).view(1, 1, 1, 1).double(), torch.tensor(21.0).view(1, 1, 1, 1).double())
    assert float(new_lo) == 9.0 and float(new_hi) == 21.0
    # more than 5 % of the pixels near the far end (> 0.95 max): widen to 2 max
    far = depth.clone()
    far[..., :10] = 99.0
    _, new_hi = refine_depth_range(far, lo.double(), hi.double())
    assert float(new_hi) == 200.0
    # exactly 5 % is not "more than 5 %"
    edge = torch.cat([torch.full((1, 1, 1, 5), 99.0), torch.linspace(10, 20, 95).view(1, 1, 1, 95)], -1).double()
    _, new_hi = refine_depth_range(edge, lo.double(), hi.double())
    assert float(new_hi) < 100.0
    # more than 5 % near the near end (< 1.05 min): widen to 0.5 min
    near = depth.clone()
    near[..., :10] = 1.01
    new_lo, _ = refine_depth_range(near, lo.double(), hi.double())
    assert float(new_lo) == 0.5


def test_cascade_rule_reproduces_fixture_pass2_range():
    data = _fixture()
    depth = torch.tensor(data["depth_pred_s0_pass1_b1hw"])
    lo, hi = refine_depth_range(depth, torch.tensor(data["min_depth_pass1"]), torch.tensor(data["max_depth_pass1"]))
    assert float(lo) == pytest.approx(float(data["min_depth_pass2"].ravel()[0]), rel=1e-6)
    assert float(hi) == pytest.approx(float(data["max_depth_pass2"].ravel()[0]), rel=1e-6)


# ----------------------------------------------------------------------------- reprojection


def test_reprojection_and_geometric_consistency():
    K = (K640 / torch.tensor([[8.0], [8.0], [1.0]], dtype=torch.float64)).float()  # 80x60
    ref_pose = torch.eye(4)
    src_pose_np = pose(rot_y(-0.05), [0.2, 0.0, 0.0])
    src_pose = torch.tensor(src_pose_np, dtype=torch.float32)
    depth_ref = torch.full((1, 60, 80), 3.0)  # a fronto-parallel wall z = 3 in the reference

    uv, z = g.reproject_depth(depth_ref, K, ref_pose, K, src_pose)
    assert uv.shape == (1, 60, 80, 2) and z.shape == (1, 60, 80)
    # pixel (row 10, column 70) by hand: centre (70.5, 10.5), lifted to z = 3, into the source
    Kn = K.double().numpy()
    X = 3.0 * np.linalg.inv(Kn) @ np.array([70.5, 10.5, 1.0])
    Xs = np.linalg.inv(src_pose_np) @ np.append(X, 1.0)
    expected = Kn @ Xs[:3]
    assert np.allclose(uv[0, 10, 70].double().numpy(), expected[:2] / expected[2], atol=1e-3)
    assert float(z[0, 10, 70]) == pytest.approx(Xs[2], rel=1e-6)

    # the wall's own depth in the source view: plane n . X = c in source coordinates
    src_cam_T_world = np.linalg.inv(src_pose_np)
    n_src = src_cam_T_world[:3, :3] @ np.array([0.0, 0.0, 1.0])
    c_src = float(n_src @ (src_cam_T_world @ np.array([0.0, 0.0, 3.0, 1.0]))[:3])
    depth_src = plane_depth(n_src, c_src, K.double(), 60, 80).float()[None]
    assert (depth_src > 0).all()
    consistent, rel_err, px_err = g.geometric_consistency(depth_ref, K, ref_pose, depth_src, K, src_pose)
    seen = torch.isfinite(rel_err)
    assert seen.float().mean() > 0.7  # most of the wall is inside the source image
    assert not seen[0, :, -1].any() or seen.float().mean() < 1.0  # the right border leaves the view
    assert consistent[seen].float().mean() > 0.99
    assert float(rel_err[seen].median()) < 1e-3 and float(px_err[seen].max()) < 1.0
    consistent_wrong, _, _ = g.geometric_consistency(depth_ref * 1.05, K, ref_pose, depth_src, K, src_pose)
    assert consistent_wrong.float().mean() < 0.01
    # invalid reference depth is never consistent
    holes = depth_ref.clone()
    holes[:, :, :10] = 0.0
    consistent_holes, rel_holes, _ = g.geometric_consistency(holes, K, ref_pose, depth_src, K, src_pose)
    assert not consistent_holes[:, :, :10].any() and torch.isinf(rel_holes[:, :, :10]).all()


# ----------------------------------------------------------------------------- source selection


def line_poses(n: int, spacing: float) -> np.ndarray:
    return np.stack([pose(np.eye(3), [spacing * i, 0.0, 0.0]) for i in range(n)])


def test_official_selection_reproduces_dvmvs_thresholds():
    poses = line_poses(40, 0.03)
    # keyframes from frame 20, alternating forward/backward, >= 0.1 from every kept keyframe:
    # 24, 16, 28, 12, 32, 8, 36, 4, 0. The official ranking is against keyframe 24 (the buffer
    # is sliced [1:]), where 28 (0.0045), 16 and 32 (0.0081), 12 and 36 (0.0441), 8 (0.1089) and
    # 24 itself (0.1125) beat 4 (0.2025) and 0 (0.3249).
    chosen = select_sources(poses, 20, 7, mode="official")
    assert sorted(chosen) == [8, 12, 16, 24, 28, 32, 36]
    distances = [abs(i - 20) for i in chosen]
    assert distances == sorted(distances)  # dataset order: ascending pose distance
    # the official thresholds are in pose units: at x100 every frame is a keyframe
    assert sorted(select_sources(line_poses(40, 3.0), 20, 7, mode="official")) != sorted(chosen)


def test_scale_free_selection_hand_computed_line():
    # the typical baseline 0.03 is mapped to 0.04: a normalised spacing of 0.04, so keyframes sit
    # every third frame (0.12 >= 0.1); penalties relative to the reference: +-3 (0.0045) <
    # +-6 (0.0081) < +-9 (0.0441) < +-12 (0.1089)
    poses = line_poses(40, 0.03)
    chosen = select_sources(poses, 20, 7, mode="scale_free", reference_baseline=0.04)
    core = {11, 14, 17, 23, 26, 29}
    assert core <= set(chosen) and len(chosen) == 7
    assert set(chosen) - core <= {8, 32}
    assert typical_baseline(poses) == pytest.approx(0.03)
    assert translation_unit(poses, 0.04) == pytest.approx(0.75)
    # the same capture in centimetres selects the same frames
    assert select_sources(line_poses(40, 3.0), 20, 7, reference_baseline=0.04) == chosen
    # what precompute passes (the unit estimated once) is what select_sources estimates itself
    assert select_sources(poses, 20, 7, reference_baseline=0.04, translation_scale=0.75) == chosen


def test_translation_unit_without_a_baseline_is_one():
    # every camera at the same place: no baseline to normalise by, pose units are kept
    assert translation_unit(np.stack([np.eye(4)] * 3)) == 1.0


def wobbly_orbit(n: int = 60, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    angles = np.cumsum(rng.uniform(0.02, 0.12, n))
    poses = []
    for a in angles:
        centre = np.array([2.5 * math.cos(a), -1.2 + 0.2 * rng.normal(), 2.5 * math.sin(a)])
        poses.append(look_at(centre, rng.normal(scale=0.1, size=3)))
    return np.stack(poses)


@pytest.mark.parametrize("factor", [100.0, 0.01, 37.0])
def test_scale_free_selection_invariant_to_pose_scale(factor):
    poses = wobbly_orbit()
    scaled = poses.copy()
    scaled[:, :3, 3] *= factor
    for ref in (0, 17, 59):
        expected = select_sources(poses, ref, 7)
        assert len(expected) == 7 and ref not in expected and len(set(expected)) == 7
        assert select_sources(scaled, ref, 7) == expected
        assert select_sources(torch.tensor(scaled), ref, 7) == expected
    assert select_all_sources(scaled)[17] == select_sources(poses, 17)


def test_selection_with_few_frames_and_bad_input():
    poses = wobbly_orbit(4)
    assert sorted(select_sources(poses, 1, 7)) == [0, 2, 3]
    assert select_sources(poses[:2], 0, 7, mode="official") == [1]
    # frames too close to be keyframes still come back (deterministic padding), no repeats
    still = line_poses(5, 1e-4)
    chosen = select_sources(still, 2, 7, mode="official")
    assert sorted(chosen) == [0, 1, 3, 4]
    with pytest.raises(SourceSelectionError, match="at least 2 frames"):
        select_sources(poses[:1], 0)
    with pytest.raises(SourceSelectionError, match="out of range"):
        select_sources(poses, 9)
    with pytest.raises(SourceSelectionError, match=r"\[N, 4, 4\]"):
        select_sources(poses[:, :3], 0)
    bad = poses.copy()
    bad[2] = np.nan
    assert 2 not in select_sources(bad, 0, 7)


@pytest.mark.parametrize(
    "eye, target, up",
    [
        ((1.0, -2.0, 0.5), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
        ((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),  # straight down along -up
        ((2.0, 1.0, -1.0), (0.5, 0.5, 0.5), (0.0, 1.0, 0.0)),
    ],
)
def test_look_at_is_an_opencv_camera_facing_its_target(eye, target, up):
    from mvsa.geometry import look_at

    pose = look_at(np.array(eye), np.array(target), np.array(up))
    R, t = pose[:3, :3], pose[:3, 3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(t, eye)
    view = np.asarray(target) - np.asarray(eye)
    np.testing.assert_allclose(R[:, 2], view / np.linalg.norm(view), atol=1e-12)  # +z towards the target
    # the target projects to the image centre: camera-frame target = (0, 0, distance)
    cam_target = R.T @ (np.asarray(target) - t)
    np.testing.assert_allclose(cam_target[:2], 0.0, atol=1e-12)
    if abs(np.dot(R[:, 2], up)) < 0.999:
        assert np.dot(R[:, 1], up) < 0  # image y (down) points against world up


def test_sample_image_reads_pixel_centres_and_pads_with_zeros_or_the_border():
    from mvsa.geometry import sample_image

    image = torch.arange(12, dtype=torch.float32).view(1, 1, 3, 4) + 1.0  # [1, 1, H=3, W=4]
    uv = torch.tensor([[[[0.5, 0.5], [3.5, 2.5], [2.0, 1.5], [0.25, 1.5], [4.0, 3.0], [4.5, 1.5]]]])  # [1, 1, 6, 2]
    zeros, inside = sample_image(image, uv)
    border, inside_b = sample_image(image, uv, padding="border")
    # centres are the pixels, +0.5 convention; halfway between two centres is their mean
    near = lambda values, expected: values[0, 0, 0].tolist() == pytest.approx(expected, abs=1e-5)  # noqa: E731
    # the outer half pixel (u = 0.25): blended with 0, or the edge pixel itself; beyond the image: 0 or the edge
    assert near(zeros, [1.0, 12.0, 6.5, 0.75 * 5.0, 0.25 * 12.0, 0.0])
    assert near(border, [1.0, 12.0, 6.5, 5.0, 12.0, 8.0])
    assert inside.tolist() == inside_b.tolist() == [[[True, True, True, True, True, False]]]
