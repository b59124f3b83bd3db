"""Gaussians seeded from the prior (mvsa_splat.splat.seeding and the datamanager's seed modes), on CPU:
tiny synthetic captures with oracle maps (true depth and normals, no noise)."""

from __future__ import annotations

import copy
import math
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

torch.set_num_threads(2)

VIEWS, WIDTH, HEIGHT = 6, 64, 48


def _synth(root: Path, scene: str) -> Path:
    from mvsa_splat.captures.synthetic.synth import synthesize_capture

    synthesize_capture(root, scene=scene, views=VIEWS, width=WIDTH, height=HEIGHT, points=400, seed=3, colmap=False)
    return root


@pytest.fixture(scope="module")
def captures(tmp_path_factory) -> dict:
    """The room and the objects scene with oracle maps, and a room without maps."""
    from mvsa_splat.splat.datamanager import write_maps_from_ground_truth

    base = tmp_path_factory.mktemp("seeding")
    out = {"room": _synth(base / "room", "room"), "objects": _synth(base / "objects", "objects"),
           "bare": _synth(base / "bare", "room")}
    for key in ("room", "objects"):
        write_maps_from_ground_truth(out[key], relative_noise=0.0)
    return out


def _config(data: Path, **datamanager):
    from mvsa_splat.splat.method_configs import mvsa_splatfacto

    config = copy.deepcopy(mvsa_splatfacto.config)
    config.pipeline.datamanager.data = data
    config.pipeline.datamanager.cache_images = "cpu"
    config.pipeline.datamanager.dataparser.train_split_fraction = 0.8  # 5 training views
    for key, value in datamanager.items():
        setattr(config.pipeline.datamanager, key, value)
    return config


def _datamanager(data: Path, **datamanager):
    return _config(data, **datamanager).pipeline.datamanager.setup(device="cpu", test_mode="val")


def _to_capture_frame(dm, data: Path, xyz: torch.Tensor, normals: torch.Tensor):
    """Seed points/normals (nerfstudio frame) -> the capture's frame and units, and the capture."""
    from mvsa_splat.captures import load_capture
    from mvsa_splat.captures.dataparser import dataparser_map

    capture = load_capture(data)
    transform, scale = dataparser_map(capture, dm.train_dataparser_outputs)  # p_ns = s (R p + t)
    R, t = transform[:, :3], transform[:, 3]
    points = (xyz.double().numpy() / scale - t) @ R  # R^T (p / s - t), row vectors
    return points, normals.double().numpy() @ R, capture


# ----------------------------------------------------------------------------- on the surface


@pytest.mark.parametrize("scene, resolution", [("room", 1.0), ("objects", 1.0), ("room", 0.5)])
def test_seed_points_lie_on_the_true_surface_with_its_normals(captures, scene, resolution):
    """Also at half the image size (--pipeline.datamanager.camera-res-scale-factor 0.5: nerfstudio's
    scaled cameras and the maps resized with them)."""
    import trimesh

    from mvsa_splat.splat.seeding import SEED_SHAPES_KEY

    dm = _datamanager(captures[scene], seed="prior", camera_res_scale_factor=resolution, seed_voxel_pixels=1.0)
    assert dm.cached_train[0]["image"].shape[:2] == (int(HEIGHT * resolution), int(WIDTH * resolution))
    shapes = dm.train_dataset.metadata[SEED_SHAPES_KEY]
    xyz = dm.train_dataparser_outputs.metadata["points3D_xyz"]
    assert xyz.dtype == torch.float32 and xyz.shape == (len(shapes), 3) and len(shapes) > 1000
    normals = dm_seed_normals(shapes)
    points, normals_capture, capture = _to_capture_frame(dm, captures[scene], xyz, normals)
    mesh = trimesh.load(capture.ground_truth.mesh_path, force="mesh")
    _, distance, triangle = trimesh.proximity.closest_point(mesh, points)
    depths = np.concatenate([d[d > 0] for d in (np.load(p) for p in (captures[scene] / "ground_truth" / "depth").glob("*.npy"))])
    assert np.median(distance) <= 0.01 * np.median(depths)
    assert np.percentile(distance, 90) <= 0.02 * np.median(depths)
    directed = np.linalg.norm(normals_capture, axis=-1) > 0.5  # the rest: voxels across an edge, no normal
    cos = np.abs((mesh.face_normals[triangle] * normals_capture).sum(-1))[directed]
    assert directed.mean() > 0.95
    # measured 0.99 at full size; at 32 x 24 the maps' 2 x 2 averages blend the two walls of every
    # edge (one block column in 32 per edge), measured 0.895
    within = 0.95 if resolution == 1.0 else 0.85
    assert np.median(cos) > math.cos(math.radians(2.0)) and np.mean(cos > math.cos(math.radians(15.0))) > within
    # normals face a camera that saw them (MVSA normals face the camera)
    centres = np.stack([f.world_T_cam[:3, 3] for f in capture.frames])  # [V, 3]
    towards = ((centres[None] - points[:, None]) * normals_capture[:, None]).sum(-1)  # [n, V]
    assert np.mean(towards.max(axis=1) > 0) > 0.99


def dm_seed_normals(shapes) -> torch.Tensor:
    """World normals of seed shapes: the rotations' third column (independently of gaussian_normals)."""
    from scipy.spatial.transform import Rotation

    return torch.from_numpy(Rotation.from_quat(shapes.quats[:, [1, 2, 3, 0]].double().numpy()).as_matrix()[:, :, 2])


def test_gaussian_normals_of_the_seed_shapes_are_the_seed_normals(captures):
    from mvsa.camera import flip_opencv_opengl
    from mvsa.geometry import invert_rigid
    from mvsa_splat.splat.losses import gaussian_normals
    from mvsa_splat.splat.seeding import seed_from_views

    dm = _datamanager(captures["room"], seed="sparse")
    seed = seed_from_views([dm.seed_view(i) for i in range(len(dm.train_dataset))], max_points=4000)
    directed = seed.normals.norm(dim=-1) > 0.5
    assert directed.float().mean() > 0.95 and len(seed.xyz) <= 4000
    c2w = torch.eye(4)
    c2w[:3] = flip_opencv_opengl(dm.train_dataset.cameras[0].camera_to_worlds.reshape(3, 4))
    viewmat = invert_rigid(c2w)  # world -> OpenCV camera, as gsplat's
    rendered = gaussian_normals(seed.xyz, seed.shapes.quats, seed.shapes.log_scales, viewmat)  # [n, 3] camera
    expected = seed.normals @ viewmat[:3, :3].T
    expected = expected * torch.where(((seed.xyz @ viewmat[:3, :3].T + viewmat[:3, 3]) * expected).sum(-1) > 0, -1.0, 1.0)[:, None]
    torch.testing.assert_close(rendered[directed], expected[directed], atol=1e-5, rtol=0)
    # flat: normal scale = NORMAL_FRACTION x tangent; round without a direction
    scales = seed.shapes.log_scales.exp()
    torch.testing.assert_close(scales[directed, 2] / scales[directed, 0], torch.full_like(scales[directed, 0], 0.1))
    torch.testing.assert_close(scales[:, 0], scales[:, 1])


def test_quats_from_normals_put_the_normal_in_the_third_column_everywhere_on_the_sphere():
    from mvsa_splat.splat.seeding import quats_from_normals

    generator = torch.Generator().manual_seed(4)
    normals = torch.nn.functional.normalize(torch.randn(500, 3, generator=generator), dim=-1)
    poles = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1e-7, 0.0, -1.0], [0.0, 1.0, 0.0], [0.0, 0.6, -0.8]])
    normals = torch.cat([normals, torch.nn.functional.normalize(poles, dim=-1)])
    quats = quats_from_normals(normals)
    assert quats.dtype == torch.float32 and torch.allclose(quats.norm(dim=-1), torch.ones(len(quats)))
    torch.testing.assert_close(dm_seed_normals(SimpleNamespace(quats=quats)).float(), normals, atol=1e-5, rtol=0)


def test_neighbouring_seeds_overlap_and_a_narrower_seed_leaves_holes(captures):
    """The seeds of one view's surface, rendered with our rasteriser at 4x and a low opacity (alpha ~
    their summed footprint), cover it without holes; at 0.3 of the tangent scale they do not."""
    from mvsa.camera import flip_opencv_opengl, resize_intrinsics
    from mvsa.geometry import invert_rigid
    from mvsa_splat.raster.tiles import rasterization
    from mvsa_splat.splat.seeding import TANGENT_FRACTION, SEED_SHAPES_KEY

    dm = _datamanager(captures["room"], seed="prior")
    shapes = dm.train_dataset.metadata[SEED_SHAPES_KEY]
    xyz = dm.train_dataparser_outputs.metadata["points3D_xyz"]
    camera = dm.train_dataset.cameras[1]
    c2w = torch.eye(4)
    c2w[:3] = flip_opencv_opengl(camera.camera_to_worlds.reshape(3, 4))
    K = resize_intrinsics(camera.get_intrinsics_matrices().reshape(3, 3), (HEIGHT, WIDTH), (4 * HEIGHT, 4 * WIDTH))  # gaps wider than gsplat's 0.3 px blur
    valid = dm.cached_train[1]["mvsa_depth"][..., 0] > 0  # [H, W]
    inner = -torch.nn.functional.max_pool2d(-valid.float()[None, None], 5, 1, 2)[0, 0] > 0  # away from edges
    inner = inner.repeat_interleave(4, 0).repeat_interleave(4, 1)  # [4H, 4W]

    def dips(fraction: float) -> float:
        scales = torch.exp(shapes.log_scales) * (fraction / TANGENT_FRACTION)
        _, alpha, _ = rasterization(xyz, shapes.quats, scales, torch.full((len(xyz),), 0.02), torch.ones(len(xyz), 3),
                                    invert_rigid(c2w)[None], K[None], 4 * WIDTH, 4 * HEIGHT)
        covered = alpha[0, ..., 0][inner]
        return float((covered < 0.5 * covered.median()).float().mean())

    assert inner.sum() > 0.5 * inner.numel()
    assert dips(TANGENT_FRACTION) < 0.02
    assert dips(0.3) > 0.08


# ----------------------------------------------------------------------------- voxel and count


def test_the_default_voxel_leaves_about_max_points_and_a_given_voxel_is_used(captures):
    from mvsa_splat.splat.seeding import SeedError, default_voxel, pixel_footprints, confident_pixels, seed_from_views

    dm = _datamanager(captures["objects"], seed="sparse")
    views = [dm.seed_view(i) for i in range(len(dm.train_dataset))]
    full = seed_from_views(views)  # 5 x 64 x 48 pixels, far below 200k: the voxel is the median footprint
    median = float(torch.cat([pixel_footprints(v, confident_pixels(v, 0.5)) for v in views]).median())
    assert full.voxel == pytest.approx(median, rel=1e-6) and full.samples == sum(int((v.depth > 0).sum()) for v in views)
    for max_points in (3000, 800):
        capped = seed_from_views(views, max_points=max_points)
        assert 0.6 * max_points <= len(capped.xyz) <= max_points and capped.voxel > median
    given = seed_from_views(views, voxel=4 * median)
    assert given.voxel == 4 * median and len(given.xyz) < len(full.xyz)
    sparser = seed_from_views(views, voxel_pixels=3.0)  # a surface's seed count goes as 1 / voxel^2
    assert sparser.voxel == pytest.approx(3 * median, rel=1e-6)
    assert len(full.xyz) / 16 < len(sparser.xyz) < len(full.xyz) / 4
    with pytest.raises(SeedError, match="seed_voxel_pixels must be > 0"):
        seed_from_views(views, voxel_pixels=0.0)
    assert default_voxel(0.01, 40_000, 10_000) == pytest.approx(0.02)
    assert default_voxel(0.01, 100, 10_000) == 0.01
    with pytest.raises(SeedError, match="seed-min-confidence"):
        seed_from_views(views, min_confidence=1.5)
    with pytest.raises(SeedError, match="seed_voxel must be > 0"):
        seed_from_views(views, voxel=0.0)


def test_voxel_sums_merge_exactly_view_by_view():
    from mvsa_splat.splat.seeding import voxel_keys, voxel_sums

    generator = torch.Generator().manual_seed(1)
    points = torch.rand(1000, 3, generator=generator, dtype=torch.float64)
    values = torch.cat([points, torch.rand(1000, 2, generator=generator, dtype=torch.float64)], dim=1)
    keys = voxel_keys(points, 0.25)
    whole = voxel_sums(keys, values)
    parts = [voxel_sums(keys[s], values[s]) for s in (slice(0, 300), slice(300, 1000))]
    merged = voxel_sums(torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts]), torch.cat([p[2] for p in parts]))
    for a, b in zip(whole, merged):
        torch.testing.assert_close(a, b)
    assert whole[0].shape[0] == 64 and whole[2].sum() == 1000  # 4^3 cells of [0, 1)^3
    means = whole[1][:, :3] / whole[2][:, None]
    assert torch.equal(voxel_keys(means, 0.25), whole[0])  # each mean lies in its own cell


# ----------------------------------------------------------------------------- datamanager modes


def test_each_seed_mode_puts_the_points_in_order_with_the_shapes(captures):
    from mvsa_splat.splat.seeding import SEED_SHAPES_KEY

    sparse = _datamanager(captures["room"], seed="sparse")
    sparse_xyz = sparse.train_dataparser_outputs.metadata["points3D_xyz"]
    sparse_rgb = sparse.train_dataparser_outputs.metadata["points3D_rgb"]
    assert len(sparse_xyz) == 400 and SEED_SHAPES_KEY not in sparse.train_dataset.metadata
    prior = _datamanager(captures["room"], seed="prior", seed_max_points=3000)
    shapes = prior.train_dataset.metadata[SEED_SHAPES_KEY]
    prior_xyz = prior.train_dataparser_outputs.metadata["points3D_xyz"]
    assert len(prior_xyz) == len(shapes) <= 3000 and shapes.quats.dtype == shapes.log_scales.dtype == torch.float32
    assert prior.train_dataparser_outputs.metadata["points3D_rgb"].dtype == torch.uint8
    for mode in ("prior+sparse", "auto"):
        both = _datamanager(captures["room"], seed=mode, seed_max_points=3000)
        metadata = both.train_dataparser_outputs.metadata
        n = len(both.train_dataset.metadata[SEED_SHAPES_KEY])
        assert n == len(shapes) and len(metadata["points3D_xyz"]) == n + 400
        torch.testing.assert_close(metadata["points3D_xyz"][:n], prior_xyz)
        torch.testing.assert_close(metadata["points3D_xyz"][n:], sparse_xyz)
        assert torch.equal(metadata["points3D_rgb"][n:], sparse_rgb)
        assert both.train_dataset.metadata["points3D_xyz"] is metadata["points3D_xyz"]
    fewer = _datamanager(captures["room"], seed="prior", seed_every=2)  # views 0, 2, 4 of 5
    assert "3 views" in _seed_line(captures["room"], seed="prior", seed_every=2)
    assert len(fewer.train_dataset.metadata[SEED_SHAPES_KEY]) < len(_datamanager(captures["room"], seed="prior").train_dataset.metadata[SEED_SHAPES_KEY])
    bare = _datamanager(captures["bare"])  # auto without maps: plain Splatfacto's seed
    assert len(bare.train_dataparser_outputs.metadata["points3D_xyz"]) == 400 and SEED_SHAPES_KEY not in bare.train_dataset.metadata


def _seed_line(data: Path, **datamanager) -> str:
    from nerfstudio.utils.rich_utils import CONSOLE

    with CONSOLE.capture() as captured:
        _datamanager(data, **datamanager)
    return next(line for line in captured.get().splitlines() if "seed (" in line)


def test_prior_seed_without_maps_fails_naming_the_folder_and_the_fix(captures):
    from mvsa_splat.splat.seeding import SeedError

    for mode in ("prior", "prior+sparse"):
        with pytest.raises(SeedError, match=rf"seed {re.escape(mode)} .*{captures['bare'] / 'mvsa'}.*mvsa_splat precompute.*seed sparse"):
            _datamanager(captures["bare"], seed=mode)
    with pytest.raises(SeedError, match="seed-every must be >= 1"):
        _datamanager(captures["room"], seed="prior", seed_every=0)


# ----------------------------------------------------------------------------- end to end


def test_the_pipeline_starts_from_the_seeded_gaussians(captures):
    """What `ns-train mvsa-splatfacto` builds: the model's first Gaussians are the prior's seeds with
    their shapes, followed by the sparse points; a training step runs from them."""
    from mvsa_splat.splat.seeding import SEED_SHAPES_KEY

    config = _config(captures["room"], seed_max_points=3000)
    torch.manual_seed(0)
    pipeline = config.pipeline.setup(device="cpu", test_mode="val", world_size=1, local_rank=0)
    metadata = pipeline.datamanager.train_dataparser_outputs.metadata
    shapes = pipeline.datamanager.train_dataset.metadata[SEED_SHAPES_KEY]
    n, model = len(shapes), pipeline.model
    assert model.means.shape[0] == n + 400
    torch.testing.assert_close(model.means.detach(), metadata["points3D_xyz"])
    torch.testing.assert_close(model.quats[:n].detach(), shapes.quats)
    torch.testing.assert_close(model.scales[:n].detach(), shapes.log_scales)
    model.step_cb(SimpleNamespace(optimizers={}), 0)
    loss = sum(pipeline.get_train_loss_dict(0)[1].values())
    loss.backward()
    assert torch.isfinite(loss) and model.means.grad[:n].abs().sum() > 0
