"""mvsa.classical_ground: the plane sweep parallel to the ground (walking cameras over a textured road)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mvsa.classical import Classical, ClassicalConfig
from mvsa.classical_ground import ground_normal, ground_sweep
from mvsa.geometry import look_at
from mvsa.planesweep import PlaneSweep, PlaneSweepConfig, _plane_warps
from mvsa_splat.captures.synthetic.scenes import SceneBuilder
from mvsa_splat.captures.synthetic.synth import Renderer, pinhole_K

W, H = 128, 96


def _walk(yaws, pitch=0.05, step=1.0, height=1.6):
    """Upright cameras walking along +x (world z up), turning by ``yaws``, looking up by ``pitch``."""
    poses = []
    for k, yaw in enumerate(yaws):
        eye = np.array([step * k, 0.0, height])
        poses.append(look_at(eye, eye + np.array([math.cos(yaw), math.sin(yaw), pitch])))
    return np.stack(poses)


def test_ground_normal_is_orthogonal_to_upright_cameras_x_axes():
    poses = torch.from_numpy(_walk([0.0, 0.2, -0.25, 0.1, 0.3], pitch=0.05))
    down = ground_normal(poses)
    assert torch.allclose(down, torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64), atol=1e-6)
    # the mean y axis is tilted by the pitch (what a camera that never turns falls back to)
    straight = ground_normal(torch.from_numpy(_walk([0.0] * 5, pitch=0.05)))
    assert abs(float(straight[2]) + 1.0) < 0.01 and abs(float(straight[0])) > 0.03
    # any world frame: rotate everything, down rotates with it
    R = torch.from_numpy(look_at(np.zeros(3), np.array([0.3, -0.8, 0.5]))[:3, :3])
    turned = poses.clone()
    turned[:, :3, :3] = R @ poses[:, :3, :3]
    turned[:, :3, 3] = poses[:, :3, 3] @ R.T
    assert torch.allclose(ground_normal(turned), R @ down, atol=1e-6)


def test_plane_warps_with_a_normal_project_the_planes_points():
    torch.manual_seed(0)
    K = torch.tensor([[60.0, 0, 40], [0, 60.0, 30], [0, 0, 1]], dtype=torch.float64)
    poses = torch.from_numpy(_walk([0.0, 0.2, -0.1]))
    src_T_ref = torch.linalg.inv(poses[1:]) @ poses[0]
    KR, Kt = K @ src_T_ref[:, :3, :3], (K @ src_T_ref[:, :3, 3:])[..., 0]
    normal = poses[0, :3, :3].T @ torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)  # down, camera frame
    heights = torch.tensor([0.8, 1.6], dtype=torch.float64)
    cols, rows, _, _ = _plane_warps(K, KR, Kt, heights, 60, 80, grid_units=False, normal=normal)
    for y, x in ((50, 10), (45, 70), (59, 40)):
        ray = torch.linalg.inv(K) @ torch.tensor([x + 0.5, y + 0.5, 1.0], dtype=torch.float64)
        for d, c in enumerate(heights):
            point = c / (normal @ ray) * ray
            seen = (K @ (src_T_ref[:, :3, :3] @ point + src_T_ref[:, :3, 3])[..., None])[..., 0]  # [M, 3]
            p = cols[d, :, :, x] + rows[d, :, :, y]
            assert torch.allclose(p[:, :2] / p[:, 2:], seen[:, :2] / seen[:, 2:], atol=1e-6)
    # the optical axis as the normal: the fronto-parallel planes, same warps
    fronto = _plane_warps(K, KR, Kt, heights, 60, 80)
    axis = _plane_warps(K, KR, Kt, heights, 60, 80, normal=torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    for a, b in zip(fronto[:2], axis[:2]):
        assert torch.allclose(a, b, atol=1e-5)


@pytest.fixture(scope="module")
def road():
    b = SceneBuilder()
    # coarse asphalt (12 m tiles): the renderer's mip levels of a fine texture differ between views (no match)
    b.quad([-20, -20, 0], [60, -20, 0], [60, 20, 0], [-20, 20, 0], b.material("asphalt", 12.0))
    b.box([30, 0, 5], [2, 30, 10], b.material("brick", 1.0))  # a wall closing the street
    renderer = Renderer(b.build("road"), texture="full", nthreads=1)
    K = pinhole_K(W, H, 70.0)
    poses = _walk([0.0, 0.15, -0.1, 0.2, -0.2], step=1.5)[::-1].copy()  # the reference last: the sources see its road
    renders = [renderer.render(K, p, W, H) for p in poses]
    images = np.stack([r["image"] for r in renders])
    depth = renders[0]["depth"]
    ground = torch.from_numpy(renders[0]["normals"][..., 1].astype(np.float32) < -0.9)  # camera y: up-facing
    return K, poses, images, torch.from_numpy(depth).double(), ground & torch.from_numpy((depth > 0) & (depth < 12))


def _tau(depth, truth, mask):
    ratio = torch.maximum(depth / truth.clamp_min(1e-9), truth / depth.clamp_min(1e-9))
    return float((ratio[mask] < 1.03).float().mean())


def test_ground_sweep_finds_the_road_the_fronto_sweep_misses(road):
    K, poses, images, truth, ground = road
    assert ground.float().mean() > 0.25
    config = PlaneSweepConfig(top_k=2, max_working_pixels=W * H)
    sweep = PlaneSweep(config)
    batch = PlaneSweep._batch_inputs(images[0], images[1:], K, poses[0], poses[1:], None)
    refs, srcs = batch[0].float() / 255.0, batch[1].float() / 255.0
    down = ground_normal(torch.from_numpy(poses))
    depth_range = (torch.tensor([1.0]), torch.tensor([200.0]))
    depth, score = ground_sweep(sweep, refs, srcs, batch[2], batch[3], batch[4], batch[5], down, depth_range)
    fronto = sweep.predict(images[0], images[1:], K, poses[0], poses[1:], depth_range=(1.0, 200.0)).outputs[-1]
    on_ground = _tau(depth[0].double(), truth, ground)
    assert on_ground > 0.45, on_ground
    assert on_ground > _tau(fronto["depth_bhw"][0].double(), truth, ground) + 0.15
    # above the horizon no ground plane is a hypothesis
    sky_rows = torch.arange(H)[:, None].expand(H, W) < H // 2 - 10
    assert bool((depth[0][sky_rows] == 0).all()) and bool((score[0][sky_rows] == -1).all())
    # Classical's seeding sweep keeps, per pixel, the better of the two
    model = Classical(ClassicalConfig(sweep=config))
    merged = model.sweep_views(images[0], images[1:], K, poses[0], poses[1:], depth_range=(1.0, 200.0)).outputs[-1]
    wins = merged["ground_bhw"][0]
    assert float(wins[ground].float().mean()) > 0.5
    assert torch.equal(merged["score_bhw"][0], torch.maximum(score[0], fronto["score_bhw"][0]))


def test_ground_sweep_scales_with_the_scene(road):
    K, poses, images, truth, ground = road
    sweep = PlaneSweep(PlaneSweepConfig(top_k=2, max_working_pixels=W * H))
    down = ground_normal(torch.from_numpy(poses))
    depths = []
    for scale in (1.0, 37.0):
        scaled = poses.copy()
        scaled[:, :3, 3] *= scale
        batch = PlaneSweep._batch_inputs(images[0], images[1:], K, scaled[0], scaled[1:], None)
        depth, _ = ground_sweep(sweep, batch[0].float() / 255.0, batch[1].float() / 255.0, batch[2], batch[3],
                                batch[4], batch[5], down, (torch.tensor([scale]), torch.tensor([200.0 * scale])))
        depths.append(depth[0].double())
    assert _tau(depths[1] / 37.0, depths[0].clamp_min(1e-9), ground) > 0.98


def test_ground_sweep_narrows_its_range_on_a_coarser_grid(road):
    """``range_pass_pixels``: the first pass (which only sets the second pass's heights) on a quarter of the
    pixels; the result is on the full grid and as right on the road."""
    K, poses, images, truth, ground = road
    sweep = PlaneSweep(PlaneSweepConfig(top_k=2, max_working_pixels=W * H, range_pass_pixels=W * H // 4))
    batch = PlaneSweep._batch_inputs(images[0], images[1:], K, poses[0], poses[1:], None)
    down = ground_normal(torch.from_numpy(poses))
    depth, score = ground_sweep(sweep, batch[0].float() / 255.0, batch[1].float() / 255.0, batch[2], batch[3],
                                batch[4], batch[5], down, (torch.tensor([1.0]), torch.tensor([200.0])))
    assert depth.shape == score.shape == (1, H, W)
    assert _tau(depth[0].double(), truth, ground) > 0.45


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_ground_scores_skip_the_rows_above_the_horizon(road, backend):
    """Only the rows from the horizon on (less half a window) are swept; there the scores are the full grid's."""
    from mvsa.classical_ground import _scores_below_horizon
    from mvsa.camera import camera_rays
    from mvsa.planesweep import pass_grids

    pytest.importorskip("numba") if backend == "numba" else None
    K, poses, images, truth, ground = road
    config = PlaneSweepConfig(top_k=2, max_working_pixels=W * H, backend=backend, mean_weight=0.6)
    sweep = PlaneSweep(config)
    batch = PlaneSweep._batch_inputs(images[0], images[1:], K, poses[0], poses[1:], None)
    grid = pass_grids(batch[0].float() / 255.0, batch[1].float() / 255.0, batch[2], batch[3], batch[4], batch[5],
                      config, 0)[0]
    down = ground_normal(torch.from_numpy(poses))
    normals = torch.einsum("bij,i->bj", batch[4][:, :3, :3], down)
    hits = torch.einsum("bhwc,bc->bhw", camera_rays(grid[2], H, W), normals) > 0.02
    first = int(hits.any(2).any(0).nonzero()[0])
    assert 10 < first < H - 10  # the horizon is inside the image: there is something to skip
    planes = torch.linspace(0.8, 3.0, 16, dtype=torch.float64)[None]
    ranking, plain = _scores_below_horizon(sweep, grid, planes, normals, hits)
    full_ranking, full_plain = sweep._scores(*grid, planes, normals=normals)
    assert ranking.shape == full_ranking.shape and plain.shape == full_plain.shape
    # the source windows' running sums start at another row: float rounding only
    assert torch.allclose(ranking[..., first:, :], full_ranking[..., first:, :], atol=1e-5)
    assert torch.allclose(plain[..., first:, :], full_plain[..., first:, :], atol=1e-5)
    skipped = first - config.patch_size // 2
    assert bool((ranking[..., :skipped, :] == -1).all()) and bool((plain[..., :skipped, :] == -1).all())
