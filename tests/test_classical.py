"""mvsa.classical: planar completion of textureless faces from confident edge depths.

The scenes are rendered with the synthetic renderer in ``--texture none`` (uniform albedo per
material, Lambert shading only): the faces between edges carry no photometric information at all,
so every depth there comes from the planar prior and its multi-view selection.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mvsa.classical import Classical, ClassicalConfig, CompletionInputs, complete_depth, near_edge, oriented_bases
from mvsa.classical_ground import ground_normal
from mvsa.classical_planes import fit_planes
from mvsa.geometry import look_at
from mvsa.planesweep import PlaneSweepConfig, PlaneSweepInputError
from mvsa_splat.captures.synthetic.scenes import SceneBuilder
from mvsa_splat.captures.synthetic.synth import Renderer, pinhole_K

W, H = 96, 72


def _box_scene():
    b = SceneBuilder()
    b.quad([-3, 3, 0], [3, 3, 0], [3, 3, 3], [-3, 3, 3], b.material("plaster_blue", 1.0))  # back wall, facing -y
    b.quad([-3, -3, 0], [3, -3, 0], [3, 3, 0], [-3, 3, 0], b.material("wood", 1.0))  # floor
    b.box([0.2, 0.8, 0.5], [1.0, 1.0, 1.0], b.material("brick", 1.0), yaw=0.5)
    return b.build("box")


def _room_scene():
    b = SceneBuilder()
    b.box([0, 0, 1.3], [6, 5, 2.6], b.material("plaster_warm", 1.0), inward=True)
    b.quad([3, 2.5, 0.01], [3, -2.5, 0.01], [-3, -2.5, 0.01], [-3, 2.5, 0.01], b.material("wood", 1.0))
    b.quad([2.99, 1.5, 0.3], [2.99, 0.5, 0.3], [2.99, 0.5, 2.0], [2.99, 1.5, 2.0], b.material("plaster_green", 1.0))
    b.quad([-1.5, 2.49, 0.3], [0.5, 2.49, 0.3], [0.5, 2.49, 1.8], [-1.5, 2.49, 1.8], b.material("checker", 1.0))
    return b.build("room")


def _views(mesh, eyes, target, scale=1.0):
    renderer = Renderer(mesh, texture="none", nthreads=1)
    K = pinhole_K(W, H, 70.0)
    out = []
    for eye in eyes:
        pose = look_at(np.asarray(eye, float), np.asarray(target, float))
        r = renderer.render(K, pose, W, H)
        pose = pose.copy()
        pose[:3, 3] *= scale
        out.append((r["image"], r["depth"] * scale, pose))
    return K, out


def _inputs(K, views, sweep_depth, sweep_score, oriented=False):
    images = torch.from_numpy(np.stack([v[0] for v in views])).permute(0, 3, 1, 2).float() / 255.0
    poses = torch.from_numpy(np.stack([v[2] for v in views]))
    Kt = torch.from_numpy(K)
    depth = torch.from_numpy(views[0][1])
    # oriented planes: the down direction the upright cameras give, in the reference camera (as Classical.predict)
    down = poses[0, :3, :3].T @ ground_normal(poses) if oriented else None
    return CompletionInputs(images[0], images[1:], Kt, Kt.expand(len(views) - 1, 3, 3), poses[0], poses[1:],
                            sweep_depth, sweep_score, (0.3 * float(depth[depth > 0].min()), 3 * float(depth.max())),
                            down=down)


def _edge_sweep(image, truth, config, wrong_fraction=0.0, seed=0, layers=None):
    """What a plane sweep gives on a textureless view: the truth (1 % noise) near image edges, confident;
    a random depth and no confidence elsewhere. ``wrong_fraction`` of the confident pixels are planted wrong.
    ``layers`` (mvsa.classical.segment_layers): the flat-segment cuts are edges too, as in prepare_completion."""
    g = torch.Generator().manual_seed(seed)
    band = near_edge(image, config, layers=layers)
    noisy = truth * (1 + 0.01 * torch.randn(truth.shape, generator=g, dtype=truth.dtype))
    junk = truth[truth > 0].median() * (0.5 + torch.rand(truth.shape, generator=g, dtype=truth.dtype))
    depth = torch.where(band & (truth > 0), noisy, junk)
    planted = band & (torch.rand(truth.shape, generator=g) < wrong_fraction)
    depth = torch.where(planted, depth * 1.3, depth)
    return depth.float(), band.float() * 0.9, planted


def _tau(pred, truth, mask):
    ratio = torch.maximum(pred / truth.clamp_min(1e-9), truth / pred.clamp_min(1e-9))
    return float((ratio[mask] < 1.03).float().mean())


def test_ransac_planes_ignore_outliers_and_are_scale_free():
    g = torch.Generator().manual_seed(1)
    n = 400
    x, y = torch.rand(n, generator=g, dtype=torch.float64) - 0.5, torch.rand(n, generator=g, dtype=torch.float64) - 0.5
    theta = torch.tensor([0.1, -0.2, 0.4], dtype=torch.float64)
    rho = theta[0] * x + theta[1] * y + theta[2]
    rho[:120] *= 1.5  # 30 % outliers
    fit = fit_planes(torch.zeros(n, dtype=torch.long), x, y, rho, 1, generator=torch.Generator().manual_seed(0))
    np.testing.assert_allclose(fit.theta[0].numpy(), theta.numpy(), rtol=1e-6, atol=1e-9)
    assert not fit.inlier[:120].any() and fit.inlier[120:].all()
    scaled = fit_planes(torch.zeros(n, dtype=torch.long), x, y, rho / 37.0, 1, generator=torch.Generator().manual_seed(0))
    np.testing.assert_allclose(scaled.theta[0].numpy(), theta.numpy() / 37.0, rtol=1e-6, atol=1e-12)


def test_ransac_free_space_prefers_the_plane_nothing_is_behind():
    """A face's border can carry foreground depths (occluders, the sweep's window spreading them) but no
    depth behind the face: with ``behind_weight`` the farther plane wins even with fewer inliers."""
    g = torch.Generator().manual_seed(2)
    n = 300
    x, y = torch.rand(n, generator=g, dtype=torch.float64) - 0.5, torch.rand(n, generator=g, dtype=torch.float64) - 0.5
    back = torch.tensor([0.05, 0.0, 0.25], dtype=torch.float64)  # the face: 1 / z = 0.05 x + 0.25
    front = torch.tensor([0.0, 0.1, 0.5], dtype=torch.float64)  # an occluder twice as near
    rho = torch.where(torch.arange(n) < 180, front[0] * x + front[1] * y + front[2], back[0] * x + back[1] * y + back[2])
    group = torch.zeros(n, dtype=torch.long)
    plain = fit_planes(group, x, y, rho, 1, generator=torch.Generator().manual_seed(0))
    np.testing.assert_allclose(plain.theta[0].numpy(), front.numpy(), atol=1e-9)  # the majority
    free = fit_planes(group, x, y, rho, 1, generator=torch.Generator().manual_seed(0), behind_weight=1.0)
    np.testing.assert_allclose(free.theta[0].numpy(), back.numpy(), atol=1e-9)
    assert int(free.support[0]) == 120 and not free.inlier[:180].any()


@pytest.mark.parametrize("basis", [None, "horizontal"])
def test_ransac_votes_of_the_numba_kernel_are_the_pytorch_ones(monkeypatch, basis):
    """fit_planes counts its hypotheses' votes in mvsa.classical_planes_fused on CPU tensors: the same residuals in
    the same order, so the same planes, supports and inliers as the PyTorch path (many groups, noise, outliers,
    the free-space votes, more points than are scored)."""
    pytest.importorskip("numba")
    import mvsa.classical_planes as planes_module

    g = torch.Generator().manual_seed(5)
    n, groups = 30000, 40
    group = torch.randint(0, groups, (n,), generator=g)
    x, y = torch.rand(n, generator=g, dtype=torch.float64) - 0.5, torch.rand(n, generator=g, dtype=torch.float64) - 0.5
    down = torch.tensor([[0.0], [0.8], [0.6]], dtype=torch.float64) if basis else None
    theta = torch.rand(groups, 3, generator=g, dtype=torch.float64) * torch.tensor([0.2, 0.2, 0.5]) + torch.tensor(
        [-0.1, -0.1, 0.3])
    if basis:  # horizontal planes: theta = t down
        theta = (0.3 + 0.5 * torch.rand(groups, 1, generator=g, dtype=torch.float64)) * down.T
    rho = (theta[group] * torch.stack((x, y, torch.ones_like(x)), 1)).sum(1)
    rho = rho * (1 + 0.004 * torch.randn(n, generator=g, dtype=torch.float64))
    rho[::4] *= 1.0 + torch.rand(len(rho[::4]), generator=g, dtype=torch.float64)  # 25 % outliers, in front
    assert planes_module._support_kernel() is not None
    fits = []
    for kernel in ("numba", "torch"):
        if kernel == "torch":
            monkeypatch.setattr(planes_module, "_support_kernel", lambda: None)
        fits.append(fit_planes(group, x, y, rho, groups, generator=torch.Generator().manual_seed(0), behind_weight=0.25,
                               basis=down))
    numba_fit, torch_fit = fits
    assert int(numba_fit.support.sum()) > 0.3 * n
    assert torch.equal(numba_fit.support, torch_fit.support) and torch.equal(numba_fit.inlier, torch_fit.inlier)
    assert torch.equal(numba_fit.theta, torch_fit.theta)


def _line_on_plane(pose, normal_world, offset, start, direction, n, g):
    """Camera-frame (x, y, rho) of ``n`` points along a 3-D line on the plane ``normal . X = offset`` (world),
    with 1 % depth noise: what an edge-bound face's seeds are when a single edge of it is conditioned."""
    t = torch.rand(n, generator=g, dtype=torch.float64) * 2.0
    world = torch.tensor(start, dtype=torch.float64) + t[:, None] * torch.tensor(direction, dtype=torch.float64)
    assert torch.allclose(world @ torch.tensor(normal_world, dtype=torch.float64), torch.full((n,), offset, dtype=torch.float64))
    cam_T_world = torch.linalg.inv(torch.from_numpy(pose))
    X = world @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
    z = X[:, 2] * (1 + 0.01 * torch.randn(n, generator=g, dtype=torch.float64))
    return X[:, 0] / X[:, 2], X[:, 1] / X[:, 2], 1.0 / z


@pytest.mark.parametrize("kind", ["horizontal", "vertical"])
def test_oriented_fit_recovers_a_face_seen_only_along_one_edge(kind):
    """Seeds along one 3-D line leave a free plane's tilt about that line undetermined; the horizontal (floor)
    or vertical (wall) plane through the line is unique."""
    pose = look_at([0.3, -2.0, 1.5], [0.0, 1.0, 0.4])
    g = torch.Generator().manual_seed(4)
    if kind == "horizontal":  # the floor z = 0, seen along its edge with a wall
        normal, offset, start, direction = [0.0, 0.0, 1.0], 0.0, [-1.0, 1.0, 0.0], [1.0, 0.0, 0.0]
    else:  # the wall y = 1, seen along its edge with the floor
        normal, offset, start, direction = [0.0, 1.0, 0.0], 1.0, [-1.0, 1.0, 0.0], [1.0, 0.0, 0.0]
    x, y, rho = _line_on_plane(pose, normal, offset, start, direction, 200, g)
    group = torch.zeros(len(x), dtype=torch.long)
    down = torch.from_numpy(pose[:3, :3].T @ np.array([0.0, 0.0, -1.0]))  # world down in the camera frame
    basis = oriented_bases(down, (kind,))[0]
    fit = fit_planes(group, x, y, rho, 1, threshold=0.03, generator=torch.Generator().manual_seed(0), basis=basis)
    free = fit_planes(group, x, y, rho, 1, threshold=0.03, generator=torch.Generator().manual_seed(0))
    # the face's true inverse depth over a patch away from the seeded line
    R, t = pose[:3, :3], pose[:3, 3]
    n_cam = torch.from_numpy(R.T @ np.array(normal))
    c_cam = offset - float(np.array(normal) @ t)
    truth = n_cam / c_cam  # theta of the plane in the camera frame
    gx, gy = torch.meshgrid(torch.linspace(-0.4, 0.4, 21, dtype=torch.float64),
                            torch.linspace(-0.3, 0.3, 21, dtype=torch.float64), indexing="xy")
    true_rho = truth[0] * gx + truth[1] * gy + truth[2]
    on = true_rho > 0
    def tau(theta):
        r = theta[0] * gx + theta[1] * gy + theta[2]
        ratio = torch.maximum(r / true_rho, true_rho / r.clamp_min(1e-12))
        return float(((ratio < 1.03) & (r > 0))[on].float().mean())
    assert int(fit.support[0]) > 150
    assert abs(float(fit.theta[0] @ down) / float(fit.theta[0].norm()) - (1.0 if kind == "horizontal" else 0.0)) < 1e-9
    assert tau(fit.theta[0]) > 0.95
    assert tau(free.theta[0]) < 0.7  # the free plane through the same noisy line is tilted
    # scale-free: x37 depths give theta / 37
    scaled = fit_planes(group, x, y, rho / 37.0, 1, threshold=0.03, generator=torch.Generator().manual_seed(0), basis=basis)
    np.testing.assert_allclose(scaled.theta[0].numpy(), fit.theta[0].numpy() / 37.0, rtol=1e-9)


def test_oriented_bases_name_the_kinds():
    down = torch.tensor([0.1, 0.9, -0.2], dtype=torch.float64)
    horizontal, vertical = oriented_bases(down, ("horizontal", "vertical"))
    unit = down / down.norm()
    np.testing.assert_allclose(horizontal[:, 0].numpy(), unit.numpy(), atol=1e-12)
    np.testing.assert_allclose((vertical.T @ vertical).numpy(), np.eye(2), atol=1e-12)
    np.testing.assert_allclose((vertical.T @ unit).numpy(), 0.0, atol=1e-12)
    assert oriented_bases(None, ("horizontal",)) == []
    with pytest.raises(PlaneSweepInputError, match="oriented_planes.*slanted"):
        oriented_bases(down, ("slanted",))
    # the contact planes' kinds come from their own setting, which the error names
    with pytest.raises(PlaneSweepInputError, match="contact_planes.*slanted"):
        complete_depth(_inputs(*_views(_box_scene(), [[-1.2, -2.5, 1.6], [0.4, -2.5, 1.5]], [0.2, 1.0, 0.6]),
                               torch.ones(H, W), torch.ones(H, W), oriented=True),
                       ClassicalConfig(contact_planes=("slanted",)))


@pytest.mark.parametrize("oriented", [False, True])
@pytest.mark.parametrize("name", ["box", "room"])
def test_textureless_faces_get_their_planes(name, oriented):
    if name == "box":
        K, views = _views(_box_scene(), [[-1.2, -2.5, 1.6], [-0.5, -2.6, 1.7], [0.4, -2.5, 1.5], [1.1, -2.4, 1.7]],
                          [0.2, 1.0, 0.6])
    else:
        K, views = _views(_room_scene(), [[-1.0, -1.0, 1.4], [-0.4, -1.2, 1.5], [0.3, -1.0, 1.3], [0.8, -1.3, 1.5]],
                          [1.5, 2.0, 1.0])
    config = ClassicalConfig()
    truth = torch.from_numpy(views[0][1]).double()
    image = torch.from_numpy(views[0][0]).permute(2, 0, 1).float() / 255.0
    depth, score, _ = _edge_sweep(image, truth, config)
    out = complete_depth(_inputs(K, views, depth, score, oriented), config)
    valid = truth > 0
    interior = valid & (score == 0)  # the faces between the edges: no usable sweep depth there
    assert interior.float().mean() > 0.5
    assert _tau(depth.double(), truth, interior) < 0.2  # the sweep's guess there is junk ...
    assert _tau(out["depth"].double(), truth, interior) > 0.9  # ... the planes fill the faces
    assert float(out["from_prior"][interior].float().mean()) > 0.9


@pytest.mark.parametrize("oriented", [False, True])
def test_planted_wrong_confident_points_do_not_spread(oriented):
    K, views = _views(_box_scene(), [[-1.2, -2.5, 1.6], [-0.5, -2.6, 1.7], [0.4, -2.5, 1.5], [1.1, -2.4, 1.7]],
                      [0.2, 1.0, 0.6])
    config = ClassicalConfig()
    truth = torch.from_numpy(views[0][1]).double()
    image = torch.from_numpy(views[0][0]).permute(2, 0, 1).float() / 255.0
    depth, score, planted = _edge_sweep(image, truth, config, wrong_fraction=0.25, seed=3)
    assert planted.sum() > 50
    out = complete_depth(_inputs(K, views, depth, score, oriented), config)
    valid = truth > 0
    assert _tau(out["depth"].double(), truth, valid & (score == 0)) > 0.9
    # most planted pixels themselves get the face's plane back instead of their wrong depth
    assert _tau(depth.double(), truth, valid & planted) == 0.0
    assert _tau(out["depth"].double(), truth, valid & planted) > 0.5


def test_completion_scales_with_the_scene():
    """The same views x37 (poses, sweep depths): every completed depth x37 (thresholds are relative)."""
    eyes = [[-1.0, -1.0, 1.4], [-0.4, -1.2, 1.5], [0.3, -1.0, 1.3], [0.8, -1.3, 1.5]]
    K, views = _views(_room_scene(), eyes, [1.5, 2.0, 1.0])
    _, views37 = _views(_room_scene(), eyes, [1.5, 2.0, 1.0], scale=37.0)
    config = ClassicalConfig()
    image = torch.from_numpy(views[0][0]).permute(2, 0, 1).float() / 255.0
    depth, score, _ = _edge_sweep(image, torch.from_numpy(views[0][1]).double(), config, wrong_fraction=0.1)
    out = complete_depth(_inputs(K, views, depth, score, oriented=True), config)
    out37 = complete_depth(_inputs(K, views37, depth * 37.0, score, oriented=True), config)
    ratio = out37["depth"].double() / out["depth"].double()
    assert float(((ratio - 37.0).abs() < 37.0 * 1e-4).float().mean()) > 0.99
    assert torch.equal(out37["from_prior"], out["from_prior"])


def test_predict_interface_end_to_end():
    eyes = [[-1.2, -2.5, 1.6], [-0.5, -2.6, 1.7], [0.4, -2.5, 1.5], [1.1, -2.4, 1.7], [-0.9, -2.2, 1.5]]
    K, views = _views(_box_scene(), eyes, [0.2, 1.0, 0.6])
    _, views37 = _views(_box_scene(), eyes, [0.2, 1.0, 0.6], scale=37.0)
    model = Classical(ClassicalConfig(sweep=PlaneSweepConfig(num_planes=48, max_working_pixels=W * H)))

    def run(vs, batched, model=model):
        ref, srcs = vs[0][0], np.stack([v[0] for v in vs[1:]])  # channels-last uint8, as imageio gives
        poses = np.stack([v[2] for v in vs])
        if batched:
            return model.predict(ref[None], srcs[None], K[None], poses[:1], poses[None, 1:])
        return model.predict(ref, srcs, K, poses[0], poses[1:])

    pred = run(views, batched=False)
    assert pred.depth.shape == (H, W) and pred.sky is None and pred.num_passes == 2
    batched = run(views, batched=True)
    assert batched.depth.shape == (1, H, W)
    torch.testing.assert_close(batched.depth[0], pred.depth)
    assert set(pred.outputs[-1]) >= {"depth_bhw", "cost_bhw", "from_prior_bhw", "segments_bhw"}
    truth = torch.from_numpy(views[0][1]).double()
    tau = _tau(pred.depth.double(), truth, truth > 0)
    sweep_tau = _tau(pred.outputs[-2]["depth_bhw"][0].double(), truth, truth > 0)
    assert tau > sweep_tau + 0.01  # more of the faces the sweep cannot match are right (a real sweep at 96x72
    # gives few good seeds: the controlled-seed tests above check the completion itself)
    # x37: the sweep's ties on uniform faces may break differently, the result is as good and x37. Checked with
    # the fronto sweep alone: with the ground sweep (the default) this 96x72 box's completion is chaotic across
    # scales (tau 0.20 at x1, 0.19-0.24 at x0.1 / 2 / 5, 0.38 at x37; without it 0.09 at x1 and x37: ties on its
    # uniform faces break differently and the planes follow); the ground sweep's own x37 is in
    # tests/test_classical_ground.py
    fronto = Classical(ClassicalConfig(sweep=model.config.sweep, ground_sweep=False))
    pred = run(views, batched=False, model=fronto)
    tau = _tau(pred.depth.double(), truth, truth > 0)
    pred37 = run(views37, batched=False, model=fronto)
    tau37 = _tau(pred37.depth.double(), 37.0 * truth, truth > 0)
    assert abs(tau37 - tau) < 0.1
    ratio = (pred37.depth.double() / pred.depth.double())[truth > 0]
    assert abs(float(ratio.median()) / 37.0 - 1.0) < 0.02


def test_precompute_model_classical_writes_maps(tmp_path):
    from mvsa_splat.captures.synthetic.synth import synthesize_capture
    from mvsa_splat.precompute.maps_folder import MapsFolder
    from mvsa_splat.precompute.run import PrecomputeConfig, run_precompute

    root = tmp_path / "cap"
    synthesize_capture(root, scene="room", views=4, width=64, height=48, points=50, colmap=False, texture="none")
    summary = run_precompute(PrecomputeConfig(data=root, model="classical", num_sources=3, num_threads=1,
                                              progress=False))
    folder = MapsFolder.of_capture(root)
    assert summary.depth_computed == 4 and summary.confidence_computed == 4
    index = folder.read_index()
    assert index["model"]["kind"] == "classical" and index["model"]["checkpoint"] is None
    # maps made without the ground sweep or the seed check differ: their settings keep them from being reused
    assert index["settings"]["classical_ground_sweep"] == [True, 0.0] and "classical_seed_check" in index["settings"]
    # weights-free: the capture's own 64x48 (sides multiples of 8), not a 32-multiple that resamples it
    assert index["settings"]["model_resolution_hw"] == [48, 64]
    assert index["settings"]["classical_oriented"] == [["horizontal", "vertical"], 0.8]
    assert index["settings"]["classical_contacts"] == [["horizontal"], 0.03, 8, 10.0]
    assert index["settings"]["classical_facets"] == [0.003, 0.9, 1e-5]
    assert index["settings"]["classical_second_stage"] == [True, 0.5, True, 0.3]
    assert index["settings"]["classical_sweep_pixels"] == [320 * 240, 160 * 120, 160 * 120, None]
    assert index["settings"]["classical_sweep_mean"] == [[0.6, 0.02, 3e-3], [0.6, 0.02, 3e-3]]
    depth = folder.load_depth("frame_00001")
    assert depth.shape == (48, 64) and (depth > 0).mean() > 0.9
    confidence = folder.load_confidence("frame_00001", depth.shape)
    assert 0.0 < confidence.mean() < 1.0  # earned per pixel from the other views, not 1 by construction


def test_precompute_classical_on_some_frames_sweeps_the_sources_sources(tmp_path):
    """--frames 0: a source's own completion (the geometric check) sweeps that source's sources, which the run
    did not select; they are looked up on demand (was a KeyError from deep inside the two-stage wrapper)."""
    from mvsa_splat.captures.synthetic.synth import synthesize_capture
    from mvsa_splat.precompute.maps_folder import MapsFolder
    from mvsa_splat.precompute.run import PrecomputeConfig, run_precompute, source_selector

    root = tmp_path / "cap"
    synthesize_capture(root, scene="room", views=8, width=64, height=48, points=50, colmap=False, texture="low")
    config = PrecomputeConfig(data=root, model="classical", num_sources=2, num_threads=1, frames="0", progress=False)
    summary = run_precompute(config)
    assert summary.depth_computed == 1
    from mvsa_splat.captures import load_capture

    capture = load_capture(root, check_images=False)
    poses = np.stack([f.world_T_cam for f in capture.frames])
    select = source_selector(poses, 2)
    ring = set(select(0))
    assert set().union(*(select(s) for s in ring)) - ring - {0}  # the case this test is about
    folder = MapsFolder.of_capture(root)
    assert folder.has("depth", capture.frames[0].stem) and not folder.has("depth", capture.frames[1].stem)


def test_sweep_seeds_points_that_only_two_sources_see():
    """Classical's sweep averages the best 2 sources: a face that only 2 of 4 sources see (the other two look
    away) still gets confident, right depths; the mean of the best 3 always carries an unseen source (-1)."""
    from mvsa.planesweep import PlaneSweep

    mesh = _box_scene()
    renderer = Renderer(mesh, texture="full", nthreads=1)
    K = pinhole_K(W, H, 70.0)
    target = np.array([0.2, 1.0, 0.6])
    eyes = [[-0.5, -2.6, 1.7], [-1.2, -2.5, 1.6], [0.4, -2.5, 1.5], [-0.9, -2.2, 1.5], [0.1, -2.3, 1.6]]
    away = np.array([0.0, -9.0, 1.0])  # the last two sources look back, out of the room
    poses = [look_at(np.asarray(e, float), target if i < 3 else away) for i, e in enumerate(eyes)]
    renders = [renderer.render(K, p, W, H) for p in poses]
    images = np.stack([r["image"] for r in renders])
    truth = torch.from_numpy(renders[0]["depth"]).double()
    stack = np.stack(poses)
    depth_range = (0.5 * float(truth[truth > 0].min()), 2.0 * float(truth.max()))

    def confident_right(sweep_config):
        pred = PlaneSweep(sweep_config).predict(images[0], images[1:], K, stack[0], stack[1:],
                                                depth_range=depth_range, num_refinements=0)
        score = pred.outputs[-1]["score_bhw"][0]
        depth = pred.outputs[-1]["depth_bhw"][0].double()
        ok = (torch.maximum(depth / truth.clamp_min(1e-9), truth / depth) < 1.03) & (truth > 0)
        return float(((score >= ClassicalConfig().confident_score) & ok).float().mean())

    grid = W * H
    best2 = ClassicalConfig().sweep
    assert best2.top_k == 2
    best2.max_working_pixels = grid
    assert confident_right(best2) > 0.3
    assert confident_right(PlaneSweepConfig(top_k=3, max_working_pixels=grid)) < 0.02


def test_fill_sweep_gives_the_depth_where_no_plane_is_chosen():
    from mvsa.planesweep import PlaneSweep

    eyes = [[-1.2, -2.5, 1.6], [-0.5, -2.6, 1.7], [0.4, -2.5, 1.5], [1.1, -2.4, 1.7], [-0.9, -2.2, 1.5]]
    K, views = _views(_box_scene(), eyes, [0.2, 1.0, 0.6])
    ref, srcs = views[0][0], np.stack([v[0] for v in views[1:]])
    poses = np.stack([v[2] for v in views])
    fill = PlaneSweepConfig(num_planes=40, top_k=3, max_working_pixels=W * H)
    config = ClassicalConfig(sweep=PlaneSweepConfig(num_planes=48, top_k=2, max_working_pixels=W * H), fill_sweep=fill)
    pred = Classical(config).predict(ref, srcs, K, poses[0], poses[1:])
    own = Classical(ClassicalConfig(sweep=config.sweep, fill_sweep=None)).predict(ref, srcs, K, poses[0], poses[1:])
    filled = PlaneSweep(fill).predict(ref, srcs, K, poses[0], poses[1:]).depth
    swept = pred.outputs[-2]["depth_bhw"][0]
    rest = ~pred.outputs[-1]["from_prior_bhw"][0]  # the completion grid is the input grid here
    assert rest.float().mean() > 0.05
    torch.testing.assert_close(pred.depth[rest], filled[rest])
    assert not torch.allclose(filled[rest], swept[rest])  # ... which is not the seeding sweep's depth
    own_rest = ~own.outputs[-1]["from_prior_bhw"][0]
    torch.testing.assert_close(own.depth[own_rest], swept[own_rest])


def _box_pair():
    K, views = _views(_box_scene(), [[-1.2, -2.5, 1.6], [-0.5, -2.6, 1.7], [0.4, -2.5, 1.5], [1.1, -2.4, 1.7]],
                      [0.2, 1.0, 0.6])
    Kt = torch.from_numpy(K)
    poses = torch.from_numpy(np.stack([v[2] for v in views]))
    depths = torch.from_numpy(np.stack([v[1] for v in views])).double()
    return K, views, Kt, poses, depths


def test_seed_agreement_counts_the_sources_that_measured_the_same_point():
    from mvsa.classical_consistency import seed_agreement

    _, _, Kt, poses, depths = _box_pair()
    truth = depths[0]
    g = torch.Generator().manual_seed(4)
    planted = (torch.rand(truth.shape, generator=g) < 0.2) & (truth > 0)
    ref = torch.where(planted, truth * 1.3, truth)  # 20 % of the pixels carry a depth 30 % too far
    agree = seed_agreement(ref, Kt, poses[0], depths[1:], Kt.expand(3, 3, 3), poses[1:], rel_tol=0.015)
    right = (truth > 0) & ~planted
    assert float((agree[planted] == 0).float().mean()) > 0.97  # no source measured a point there
    assert float((agree[right] >= 2).float().mean()) > 0.8  # most true points are seen by >= 2 of 3 sources
    # the sources' maps at half resolution (as the sweep grid): the same counts, up to the nearest pixel
    half = torch.nn.functional.interpolate(depths[1:, None], scale_factor=0.5, mode="nearest")[:, 0]
    from mvsa.camera import resize_intrinsics
    agree_half = seed_agreement(ref, Kt, poses[0], half, resize_intrinsics(Kt, (H, W), (H // 2, W // 2)).expand(3, 3, 3),
                                poses[1:], rel_tol=0.015)
    assert float((agree_half[planted] == 0).float().mean()) > 0.97
    assert float((agree_half[right] >= 1).float().mean()) > 0.8
    # scale-free: x37 poses and depths give the same counts
    poses37 = poses.clone()
    poses37[:, :3, 3] *= 37.0
    agree37 = seed_agreement(ref * 37.0, Kt, poses37[0], depths[1:] * 37.0, Kt.expand(3, 3, 3), poses37[1:], 0.015)
    assert float((agree37 == agree).float().mean()) > 0.999
    # only the masked pixels are checked
    mask = torch.zeros_like(planted)
    mask[: H // 2] = True
    masked = seed_agreement(ref, Kt, poses[0], depths[1:], Kt.expand(3, 3, 3), poses[1:], 0.015, mask=mask)
    assert torch.equal(masked[mask], agree[mask]) and not masked[~mask].any()


def test_seeds_the_neighbours_sweeps_contradict_are_dropped():
    """Planted wrong confident depths (30 % too far) that no source's own sweep confirms seed no plane."""
    K, views, Kt, poses, depths = _box_pair()
    config = ClassicalConfig()
    truth = depths[0]
    image = torch.from_numpy(views[0][0]).permute(2, 0, 1).float() / 255.0
    depth, score, planted = _edge_sweep(image, truth, config, wrong_fraction=0.25, seed=3)
    assert planted.sum() > 50
    plain = complete_depth(_inputs(K, views, depth, score), config)
    inputs = _inputs(K, views, depth, score)
    inputs.neighbour_depths, inputs.neighbour_K = depths[1:].float(), Kt.expand(3, 3, 3)
    checked = complete_depth(inputs, config)
    assert float(plain["seeds"][planted].float().mean()) > 0.9  # the single-frame flow keeps them
    assert float(checked["seeds"][planted].float().mean()) < 0.05  # the cross-view check drops them ...
    good = plain["seeds"] & ~planted
    assert float(checked["seeds"][good].float().mean()) > 0.6  # ... and keeps most right ones (1 % noise, edges)
    valid = truth > 0
    assert _tau(checked["depth"].double(), truth, valid & (score == 0)) > 0.9
    assert _tau(checked["depth"].double(), truth, valid & planted) > 0.5
    off = ClassicalConfig(seed_min_agree=0)  # 0 = no check, as without neighbours
    assert torch.equal(complete_depth(inputs, off)["seeds"], plain["seeds"])


def test_two_stage_predict_matches_its_parts():
    """``predict(sweep=..., src_sweep_depths=...)`` reuses the given sweep (same depth as sweeping again) and
    checks the seeds; with all-zero neighbour depths no seed survives, so no plane is chosen."""
    eyes = [[-1.2, -2.5, 1.6], [-0.5, -2.6, 1.7], [0.4, -2.5, 1.5], [1.1, -2.4, 1.7], [-0.9, -2.2, 1.5]]
    K, views = _views(_box_scene(), eyes, [0.2, 1.0, 0.6])
    model = Classical(ClassicalConfig(sweep=PlaneSweepConfig(num_planes=48, max_working_pixels=W * H), fill_sweep=None))
    ref, srcs = views[0][0], np.stack([v[0] for v in views[1:]])
    poses = np.stack([v[2] for v in views])
    swept = model.sweep_views(ref, srcs, K, poses[0], poses[1:])
    truths = torch.from_numpy(np.stack([v[1] for v in views[1:]])).float()
    again = model.predict(ref, srcs, K, poses[0], poses[1:], sweep=swept)
    torch.testing.assert_close(again.depth, model.predict(ref, srcs, K, poses[0], poses[1:]).depth)
    checked = model.predict(ref, srcs, K, poses[0], poses[1:], sweep=swept, src_sweep_depths=truths)
    seeds, own = checked.outputs[-1]["seeds_bhw"][0], again.outputs[-1]["seeds_bhw"][0]
    assert bool((seeds <= own).all()) and seeds.sum() < own.sum()
    none = model.predict(ref, srcs, K, poses[0], poses[1:], sweep=swept, src_sweep_depths=torch.zeros_like(truths))
    assert not none.outputs[-1]["seeds_bhw"].any() and not none.outputs[-1]["from_prior_bhw"].any()
    with pytest.raises(Exception, match="src_sweep_depths"):
        model.predict(ref, srcs, K, poses[0], poses[1:], src_sweep_depths=truths[:2])
    # stage 2b: the sources' completions vote; reusing stage 2a's fill sweep and states gives the same maps
    model = Classical(ClassicalConfig(sweep=PlaneSweepConfig(num_planes=48, max_working_pixels=W * H)))
    first = model.predict(ref, srcs, K, poses[0], poses[1:], sweep=swept, src_sweep_depths=truths)
    voted = model.predict(ref, srcs, K, poses[0], poses[1:], sweep=swept, src_sweep_depths=truths,
                          src_completed_depths=truths)
    reused = model.predict(ref, srcs, K, poses[0], poses[1:], sweep=swept, src_sweep_depths=truths,
                           src_completed_depths=truths, fill=first.outputs[-1]["fill"],
                           states=first.outputs[-1]["states"])
    torch.testing.assert_close(reused.depth, voted.depth, rtol=0, atol=0)
    with pytest.raises(Exception, match="src_completed_depths"):
        model.predict(ref, srcs, K, poses[0], poses[1:], src_completed_depths=truths[:2])


def test_span_test_separates_faces_whose_step_the_blur_spreads():
    """Two uniform faces 0.04 apart, their step antialiased over 3 pixels: with the blur every neighbour step is
    below the threshold and the faces merge; the span test keeps them apart, and splits nothing else."""
    from mvsa.classical_segments import connected_components, neighbour_links

    ramp = torch.tensor([0.30] * 10 + [0.29, 0.28, 0.27] + [0.26] * 10)  # a step of 0.04 over 3 pixels
    image = ramp.view(1, 1, -1).expand(3, 8, -1).contiguous()
    merged = connected_components(*neighbour_links(image, 0.012, 1.0))
    split = connected_components(*neighbour_links(image, 0.012, 1.0, span_threshold=0.03))
    assert int(merged.max()) == 0
    assert int(split[:, :9].max()) == int(split[:, :9].min()) != int(split[:, -9:].min()) == int(split[:, -9:].max())
    flat = torch.full((3, 8, 20), 0.5)
    assert int(connected_components(*neighbour_links(flat, 0.012, 1.0, span_threshold=0.03)).max()) == 0


def test_segment_cost_sees_a_plane_that_most_sources_reject():
    """Per pixel the best 2 of 7 sources can always be found for a wrong plane of a uniform face; per source over
    the band, the wrong plane is off in 5 of 7 sources and the right one in none."""
    from mvsa.classical_select import colour_cost, segment_costs

    g = torch.Generator().manual_seed(0)
    h, w, M = 6, 8, 7
    right = 0.01 * torch.rand(M, h, w, generator=g)  # small costs everywhere
    wrong = torch.cat([torch.zeros(2, h, w), 0.06 + 0.02 * torch.rand(M - 2, h, w, generator=g)])
    per_source = torch.stack([right, wrong])  # [K=2, M, h, w]
    segments = torch.zeros(h, w, dtype=torch.long)
    band = torch.ones(h, w, dtype=torch.bool)
    pixel = torch.stack([colour_cost(c, 0.08, 2) for c in per_source])
    assert float(pixel[1].mean()) < float(pixel[0].mean())  # what the per-pixel best-2 says
    seg = segment_costs(per_source, segments, band, invalid_cost=0.08, keep_fraction=0.5)  # [2, 1]
    assert float(seg[0, 0]) < 0.01 < 0.03 < float(seg[1, 0])  # best 4 of 7: two zeros and two ~0.07
    # a source that sees under half of the band does not count; one that sees nothing either
    unseen = per_source.clone()
    unseen[0, :4, :, : w // 2 + 1] = float("nan")
    unseen[0, 4:] = float("nan")
    assert float(segment_costs(unseen, segments, band, 0.08)[0, 0]) == pytest.approx(0.08)
    unseen[0, :4] = right[:4]  # four sources see all of it: the best 2 of them
    assert float(segment_costs(unseen, segments, band, 0.08)[0, 0]) == pytest.approx(float(right[:4].mean((1, 2)).sort().values[:2].mean()))
    # a pixel without a depth in the slot counts at the invalid cost, so a plane valid on part of a face gains nothing
    partial = per_source.clone()
    partial[0, :, :, : w // 2] = float("inf")
    assert float(segment_costs(partial, segments, band, 0.08)[0, 0]) > 0.03


def test_visibility_votes_confirm_the_surface_and_reject_free_space():
    """Against the sources' true depths: the true depth is confirmed, a depth in front of the surface (in the free
    space between camera and surface) is seen through, one behind it is hidden and gets no vote; any scale."""
    from mvsa.classical_consistency import visibility_votes

    _, _, Kt, poses, depths = _box_pair()
    truth = depths[0]
    valid = truth > 0
    candidates = torch.stack([truth, truth * 0.85, truth * 1.3])  # [3, h, w]
    agree, against = visibility_votes(candidates, Kt, poses[0], depths[1:], Kt.expand(3, 3, 3), poses[1:], 0.03)
    assert float((agree[0][valid] >= 2).float().mean()) > 0.8 and float((against[0][valid] == 0).float().mean()) > 0.9
    assert float((against[1][valid] >= 2).float().mean()) > 0.8 and float((agree[1][valid] == 0).float().mean()) > 0.9
    assert float(((agree[2] + against[2])[valid] == 0).float().mean()) > 0.8
    poses37 = poses.clone()
    poses37[:, :3, 3] *= 37.0
    agree37, against37 = visibility_votes(candidates * 37.0, Kt, poses37[0], depths[1:] * 37.0, Kt.expand(3, 3, 3),
                                          poses37[1:], 0.03)
    assert float((agree37 == agree).float().mean()) > 0.999 and float((against37 == against).float().mean()) > 0.999


def test_the_sources_completions_vote_down_a_wrong_plane():
    """``geometric_segment_cost``: a candidate 10 % too near on part of the view is seen through by the sources'
    own (here: true) completions in the segments it covers; the true depth is not. End to end, with planted wrong
    seeds and no seed check, the votes do not lower tau; with weight 0 nothing changes."""
    from mvsa.classical import geometric_segment_cost, segment_image

    K, views, Kt, poses, depths = _box_pair()
    truth = depths[0]
    image = torch.from_numpy(views[0][0]).permute(2, 0, 1).float() / 255.0
    config = ClassicalConfig()
    segments = segment_image(image, config)
    inputs = _inputs(K, views, truth.float(), torch.zeros_like(truth).float())
    inputs.neighbour_completed, inputs.neighbour_completed_K = depths[1:].float(), Kt.expand(3, 3, 3)
    near = truth.clone()
    near[:, : W // 2] *= 0.9
    cost = geometric_segment_cost(torch.stack([truth, near]), segments, inputs, 0.03)  # [2, S]
    covered = torch.bincount(segments[:, : W // 2][segments[:, : W // 2] >= 0], minlength=cost.shape[1])
    size = torch.bincount(segments[segments >= 0], minlength=cost.shape[1])
    big = (covered > 0.5 * size) & (size > 30)
    assert bool(big.any())
    assert bool((cost[0][big] < 0.2).all()) and bool((cost[1][big] > cost[0][big] + 0.3).all()), (cost[:, big], size[big])

    depth, score, _ = _edge_sweep(image, truth, config, wrong_fraction=0.4, seed=5)
    plain = complete_depth(_inputs(K, views, depth, score), config)
    inputs = _inputs(K, views, depth, score)
    inputs.neighbour_completed, inputs.neighbour_completed_K = depths[1:].float(), Kt.expand(3, 3, 3)
    voted = complete_depth(inputs, config)
    valid = truth > 0
    assert _tau(voted["depth"].double(), truth, valid) >= _tau(plain["depth"].double(), truth, valid)
    off = complete_depth(inputs, ClassicalConfig(geometric_weight=0.0, transferred_planes=False, occlusion_costs=False))
    assert torch.equal(off["depth"], plain["depth"])


def test_plane_fit_without_points_gives_no_plane():
    empty = torch.zeros(0, dtype=torch.float64)
    for basis in (None, oriented_bases(torch.tensor([0.0, 1.0, 0.0]), ("vertical",))[0]):
        fit = fit_planes(torch.zeros(0, dtype=torch.long), empty, empty, empty, 3, basis=basis)
        assert fit.theta.shape == (3, 3) and int(fit.support.sum()) == 0 and fit.inlier.numel() == 0
