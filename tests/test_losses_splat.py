"""Known-answer tests of mvsa-splatfacto's regularisers (mvsa_splat/losses.py) and map resizing."""

from __future__ import annotations

import math

import pytest
import torch
import yaml

from mvsa_splat.splat import losses
from mvsa.camera import flip_opencv_opengl
from mvsa_splat.splat.datamanager import downscale_maps, masked_area_downscale, resize_maps

torch.set_num_threads(2)


def _unit(*v: float) -> torch.Tensor:
    t = torch.tensor(v, dtype=torch.float32)
    return t / t.norm()


def _rotate_about_y(n: torch.Tensor, degrees: float) -> torch.Tensor:
    a = math.radians(degrees)
    R = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    return n @ R.T


def _K(width: int, height: int, f: float) -> torch.Tensor:
    return torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])


def _plane_depth(width: int, height: int, K: torch.Tensor, normal: torch.Tensor, point: torch.Tensor) -> torch.Tensor:
    """z-depth [H, W] of the plane n . (p - point) = 0 seen by a camera at the origin (OpenCV)."""
    v, u = torch.meshgrid(torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij")
    rays = torch.stack(((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)), -1)  # z = 1
    return (normal @ point) / (rays @ normal)


# ----------------------------------------------------------------------------- defaults


@pytest.fixture
def loss_defaults_file(tmp_path, monkeypatch):
    """write(text) -> path: makes the configs/ lookup of splat_losses.yaml find ``text`` instead
    of the repository's file (and forgets the cached defaults before and after)."""
    import mvsa.config

    real_lookup = mvsa.config.config_file
    path = tmp_path / losses.LOSS_DEFAULTS_FILE

    def write(text: str):
        path.write_text(text, encoding="utf-8")
        monkeypatch.setattr(mvsa.config, "config_file", lambda name: path if name == path.name else real_lookup(name))
        losses.load_loss_defaults.cache_clear()
        return path

    yield write
    monkeypatch.undo()
    losses.load_loss_defaults.cache_clear()


def _repository_loss_defaults() -> dict:
    import mvsa.config

    return yaml.safe_load(mvsa.config.config_file(losses.LOSS_DEFAULTS_FILE).read_text(encoding="utf-8"))


def test_the_model_config_takes_its_defaults_from_the_yaml_file(loss_defaults_file):
    from mvsa_splat.splat.model import MVSASplatfactoModelConfig

    changed = _repository_loss_defaults()
    edits = {
        ("depth", "kind"): "scale_invariant", ("depth", "weight"): 0.75, ("depth", "edge_gamma"): 3.5,
        ("normal", "ramp"): 7, ("depth_normal", "temperature"): 0.05, ("flatten", "start"): 30,
        ("confidence", "threshold"): 0.4, ("confidence", "soft"): False,
    }
    for (term, key), value in edits.items():
        assert changed[term][key] != value, "the edit must differ from the repository's value to show anything"
        changed[term][key] = value
    loss_defaults_file(yaml.safe_dump(changed))

    cfg = MVSASplatfactoModelConfig()
    assert (cfg.depth.kind, cfg.depth.weight, cfg.depth.edge_gamma) == ("scale_invariant", 0.75, 3.5)
    assert cfg.normal.ramp == 7 and cfg.depth_normal.temperature == 0.05 and cfg.flatten.start == 30
    assert (cfg.confidence.threshold, cfg.confidence.soft) == (0.4, False)
    # untouched values come through as well, and each config gets its own copy
    assert cfg.normal.weight == changed["normal"]["weight"] and cfg.depth.ramp == changed["depth"]["ramp"]
    cfg.depth.weight = 9.0
    assert MVSASplatfactoModelConfig().depth.weight == 0.75


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d["normal"].pop("ramp"), r"normal: unknown keys \[\], missing keys \['ramp'\]"),
        (lambda d: d["depth"].update(kind="l2"), r"depth: kind must be one of \('l1', 'log_l1'"),
        (lambda d: d["flatten"].update(weight="0.5"), r"flatten: weight must be a number, got '0.5'"),
        (lambda d: d.update(flaten=d.pop("flatten")), r"unknown sections \['flaten'\], missing sections \['flatten'\]"),
    ],
    ids=["missing-key", "unknown-depth-kind", "quoted-number", "misspelt-section"],
)
def test_a_malformed_loss_defaults_file_is_named_with_what_is_wrong(loss_defaults_file, edit, message):
    from mvsa.config import ConfigFileError

    data = _repository_loss_defaults()
    edit(data)
    path = loss_defaults_file(yaml.safe_dump(data))
    with pytest.raises(ConfigFileError, match=message) as caught:
        losses.load_loss_defaults()
    assert str(path) in str(caught.value) and "restore the file" in str(caught.value)


def test_a_loss_defaults_file_that_is_not_yaml_is_named(loss_defaults_file):
    from mvsa.config import ConfigFileError

    path = loss_defaults_file("depth: {kind: l1\nnormal: [")
    with pytest.raises(ConfigFileError, match="not valid YAML") as caught:
        losses.load_loss_defaults()
    assert str(path) in str(caught.value)


def test_every_depth_loss_kind_of_the_literal_is_implemented():
    """DEPTH_LOSS_KINDS is derived from the Literal that tyro offers as choices: each must run."""
    target = torch.full((4, 5), 2.0)
    flat_image = torch.full((4, 5, 3), 0.5)  # no edges: edge-aware weight 1
    expected = {"l1": 1.0, "log_l1": math.log(2.0), "edge_aware_log_l1": math.log(2.0), "scale_invariant": 0.0}
    assert set(losses.DEPTH_LOSS_KINDS) == set(expected)
    for kind in losses.DEPTH_LOSS_KINDS:
        value = losses.depth_loss(target * 1.5, target, torch.ones_like(target), kind, flat_image).item()
        # scale_invariant is a sqrt of a variance: float32 rounding of ~1e-8 comes out as ~1e-4
        assert value == pytest.approx(expected[kind], abs=1e-3 if kind == "scale_invariant" else 1e-6), kind


def test_each_term_is_a_flag_of_its_own_and_the_saved_config_loads_back():
    """tyro builds ``ns-train``'s flags from the config; nerfstudio saves config.yml with yaml.dump."""
    import tyro

    from mvsa_splat.splat.method_configs import mvsa_splatfacto
    from mvsa_splat.splat.model import MVSASplatfactoModelConfig

    cfg = tyro.cli(
        tyro.conf.FlagConversionOff[MVSASplatfactoModelConfig],  # as ns-train: `--flag False`
        args=["--depth.weight", "0.5", "--depth.kind", "log_l1", "--depth-normal.temperature", "0.3",
              "--confidence.soft", "False", "--flatten.ramp", "12"],
    )
    assert (cfg.depth.weight, cfg.depth.kind, cfg.depth_normal.temperature) == (0.5, "log_l1", 0.3)
    assert cfg.confidence.soft is False and cfg.flatten.ramp == 12
    assert cfg.normal == MVSASplatfactoModelConfig().normal
    saved = yaml.dump(mvsa_splatfacto.config)
    loaded = yaml.load(saved, Loader=yaml.Loader)
    assert loaded.pipeline.model.depth == mvsa_splatfacto.config.pipeline.model.depth
    assert isinstance(loaded.pipeline.model.depth, losses.DepthTermConfig)


def test_ramp_weight_warms_up_linearly():
    assert losses.ramp_weight(5, 0.5, start=10, ramp=4) == 0.0
    assert losses.ramp_weight(10, 0.5, start=10, ramp=4) == pytest.approx(0.125)
    assert losses.ramp_weight(11, 0.5, start=10, ramp=4) == pytest.approx(0.25)
    assert losses.ramp_weight(100, 0.5, start=10, ramp=4) == pytest.approx(0.5)
    assert losses.ramp_weight(0, 0.5, start=0, ramp=0) == 0.5
    assert losses.ramp_weight(100, 0.0, start=0, ramp=0) == 0.0


# ----------------------------------------------------------------------------- depth


def test_depth_offset_gives_the_expected_l1_and_log_l1():
    target = torch.rand(12, 16) * 3 + 1.0
    target[0, :] = 0.0  # invalid (sky) pixels must not count
    conf = torch.ones_like(target)
    weight = losses.prior_weight(target, conf)
    pred = target + 0.3
    pred[0, :] = 100.0
    assert losses.depth_loss(pred, target, weight, "l1").item() == pytest.approx(0.3, rel=1e-5)
    assert losses.depth_loss(pred, target, weight, "log_l1").item() == pytest.approx(math.log(1.3), rel=1e-5)
    # on a flat image the edge-aware weight is 1 everywhere: same as log-L1
    flat = torch.full((12, 16, 3), 0.5)
    assert losses.depth_loss(pred, target, weight, "edge_aware_log_l1", flat).item() == pytest.approx(math.log(1.3), rel=1e-5)


def test_edge_aware_weight_is_small_on_image_edges():
    image = torch.zeros(8, 8, 3)
    image[:, 4:] = 1.0  # a vertical edge between columns 3 and 4
    w = losses.image_edge_weight(image, gamma=10.0)
    assert w[:, 3].max() < 1e-3 and torch.allclose(w[:, 0], torch.ones(8))
    target = torch.full((8, 8), 2.0)
    pred = target.clone()
    pred[:, 3] += 1.0  # error only on the edge: edge-aware loss ignores it, log-L1 does not
    weight = torch.ones_like(target)
    assert losses.depth_loss(pred, target, weight, "edge_aware_log_l1", image).item() < 1e-3
    assert losses.depth_loss(pred, target, weight, "log_l1").item() == pytest.approx(math.log(2.0) / 8, rel=1e-5)


def test_scale_invariant_depth_ignores_scale_not_shape():
    target = torch.rand(10, 10) + 1.0
    weight = torch.ones_like(target)
    assert losses.depth_loss(2.5 * target, target, weight, "scale_invariant").item() == pytest.approx(0.0, abs=1e-5)
    bent = target * torch.linspace(0.8, 1.2, 10)[None, :]
    g = torch.log(torch.linspace(0.8, 1.2, 10))
    expected = math.sqrt(float((g * g).mean() - g.mean() ** 2))
    assert losses.depth_loss(bent, target, weight, "scale_invariant").item() == pytest.approx(expected, rel=1e-4)


def test_confidence_masks_and_weights_the_prior():
    depth = torch.tensor([[1.0, 2.0, 0.0, 3.0]])
    conf = torch.tensor([[0.9, 0.1, 1.0, 0.5]])
    assert losses.prior_weight(depth, conf, threshold=0.0, soft=True)[0].tolist() == pytest.approx([0.9, 0.1, 0.0, 0.5])
    assert losses.prior_weight(depth, conf, threshold=0.3, soft=False).tolist() == [[1.0, 0.0, 0.0, 1.0]]
    pred = depth + torch.tensor([[1.0, 5.0, 7.0, 2.0]])
    w = losses.prior_weight(depth, conf, threshold=0.3, soft=True)
    assert losses.depth_loss(pred, depth, w, "l1").item() == pytest.approx((0.9 * 1 + 0.5 * 2) / 1.4, rel=1e-5)


def test_depth_loss_rejects_mismatched_shapes_and_kinds():
    with pytest.raises(ValueError, match="shapes differ"):
        losses.depth_loss(torch.ones(4, 4), torch.ones(4, 5), torch.ones(4, 5))
    with pytest.raises(ValueError, match="unknown kind"):
        losses.depth_loss(torch.ones(4, 4), torch.ones(4, 4), torch.ones(4, 4), "l2")  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- normals


def _map(v: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """A constant normal map [3, H, W]."""
    return v[:, None, None].expand(3, height, width)


def test_normal_loss_known_values():
    n = _map(_unit(0.2, -0.1, -1.0), 6, 5)
    weight = torch.ones(6, 5)
    assert losses.normal_loss(n, n, weight).item() == pytest.approx(0.0, abs=1e-6)
    a = _map(torch.tensor([0.0, 0.0, -1.0]), 6, 5)
    b = _map(torch.tensor([1.0, 0.0, 0.0]), 6, 5)
    # L1 = |0-1| + 0 + |-1-0| = 2, 1 - cos = 1
    assert losses.normal_loss(a, b, weight).item() == pytest.approx(3.0, rel=1e-6)


def test_vcr_weight_falls_as_the_angle_grows():
    n = _unit(0.0, 0.0, -1.0)
    angles = [0.0, 5.0, 15.0, 30.0, 60.0, 90.0]
    weights = [losses.vcr_weight(_rotate_about_y(n, a)[:, None, None], n[:, None, None], 0.2).item() for a in angles]
    assert weights[0] == pytest.approx(1.0)
    assert all(w1 > w2 for w1, w2 in zip(weights, weights[1:]))
    assert weights[-1] == pytest.approx(math.exp(-1.0 / 0.2), rel=1e-4)
    assert weights[3] == pytest.approx(math.exp((math.cos(math.radians(30)) - 1) / 0.2), rel=1e-4)


def test_depth_normal_loss_of_a_plane():
    width, height = 32, 24
    K = _K(width, height, 30.0)
    normal = _unit(0.3, -0.2, -1.0)  # OpenCV frame, facing the camera
    depth = _plane_depth(width, height, K, normal, torch.tensor([0.0, 0.0, 3.0]))
    depth_normal = losses.normals_from_rendered_depth(depth, K)  # [3, H, W]
    assert depth_normal.shape == (3, height, width)
    assert torch.allclose(depth_normal, _map(normal, height, width), atol=1e-4)
    prior = _map(normal, height, width)
    weight = torch.ones(height, width)
    assert losses.depth_normal_loss(depth_normal, prior, weight).item() == pytest.approx(0.0, abs=1e-4)
    tilted = _map(_rotate_about_y(normal, 20.0), height, width)
    plain = losses.depth_normal_loss(depth_normal, tilted, weight).item()
    expected = float(losses.normal_error(normal[:, None], tilted[:, 0, :1])[0])
    assert plain == pytest.approx(expected, rel=1e-3)
    # VCR: rendered Gaussian normals that disagree with the prior down-weight it
    weighted = losses.depth_normal_loss(depth_normal, tilted, weight, render_normal=prior, temperature=0.2).item()
    assert weighted == pytest.approx(plain, rel=1e-3)  # uniform weight cancels in the weighted mean
    half = prior.clone()
    half[:, :, : width // 2] = _rotate_about_y(normal, 60.0)[:, None, None]  # left half: large disagreement
    mixed_prior = torch.where(torch.arange(width)[None, None, :] < width // 2, tilted, prior)
    vcr = losses.depth_normal_loss(depth_normal, mixed_prior, weight, render_normal=half, temperature=0.2).item()
    unweighted = losses.depth_normal_loss(depth_normal, mixed_prior, weight).item()
    assert vcr < unweighted


def test_depth_normal_loss_has_gradients_through_depth():
    width, height = 16, 12
    K = _K(width, height, 20.0)
    depth = _plane_depth(width, height, K, _unit(0.0, 0.3, -1.0), torch.tensor([0.0, 0.0, 2.0])).requires_grad_(True)
    prior = _map(_unit(0.0, 0.0, -1.0), height, width)
    loss = losses.depth_normal_loss(losses.normals_from_rendered_depth(depth, K), prior, torch.ones(height, width))
    loss.backward()
    assert depth.grad is not None and torch.isfinite(depth.grad).all() and depth.grad.abs().sum() > 0


# ----------------------------------------------------------------------------- Gaussians


def test_flatten_loss_is_the_mean_smallest_scale():
    log_scales = torch.log(torch.tensor([[0.1, 0.02, 0.3], [0.5, 0.4, 0.05]]))
    assert losses.flatten_loss(log_scales).item() == pytest.approx((0.02 + 0.05) / 2, rel=1e-6)


def test_gaussian_normals_take_the_short_axis_and_face_the_camera():
    # quaternion rotating +z by 90 degrees about x: local z -> world -y
    half = math.radians(90) / 2
    quats = torch.tensor([[math.cos(half), math.sin(half), 0.0, 0.0]] * 2)
    log_scales = torch.log(torch.tensor([[0.2, 0.2, 0.01], [0.01, 0.2, 0.2]]))
    means = torch.tensor([[0.0, 2.0, 3.0], [0.0, 0.0, 3.0]])
    viewmat = torch.eye(4)
    n = losses.gaussian_normals(means, quats, log_scales, viewmat)
    assert torch.allclose(n[0], torch.tensor([0.0, -1.0, 0.0]), atol=1e-6)  # +-y, facing the camera at y < 2
    assert torch.allclose(n[1], torch.tensor([-1.0, 0.0, 0.0]), atol=1e-6) or torch.allclose(
        n[1], torch.tensor([1.0, 0.0, 0.0]), atol=1e-6
    )
    assert ((n * means).sum(-1) <= 1e-6).all()


def test_a_plane_of_gaussians_renders_the_planes_normal_and_depth():
    """The full render path of MVSASplatfactoModel (CPU tile rasteriser, view matrix, normal
    channels): a tilted plane of flat Gaussians renders its normal (OpenCV frame, facing the
    camera), its depth, and normals-from-depth that agree."""
    from nerfstudio.cameras.cameras import Cameras
    from nerfstudio.data.scene_box import SceneBox

    from mvsa_splat.splat.model import MVSASplatfactoModelConfig

    width, height, f = 48, 36, 40.0
    n_gl = _unit(0.3, 0.2, 1.0)  # world = OpenGL camera frame (identity pose); faces the camera at z > plane
    centre = torch.tensor([0.0, 0.0, -3.0])
    e1 = torch.linalg.cross(n_gl, torch.tensor([0.0, 1.0, 0.0]))
    e1 = e1 / e1.norm()
    e2 = torch.linalg.cross(n_gl, e1)
    s = torch.linspace(-3.0, 3.0, 41)
    a, b = torch.meshgrid(s, s, indexing="ij")
    means = centre + a.reshape(-1, 1) * e1 + b.reshape(-1, 1) * e2  # [N, 3]
    colours = torch.full((means.shape[0], 3), 128.0)
    model = MVSASplatfactoModelConfig(sh_degree=0).setup(
        scene_box=SceneBox(aabb=torch.tensor([[-4.0, -4.0, -4.0], [4.0, 4.0, 4.0]])),
        num_train_data=1,
        seed_points=(means, colours),
    )
    # orient every Gaussian so its local z is the plane normal; flat along it
    z = torch.tensor([0.0, 0.0, 1.0])
    axis = torch.linalg.cross(z, n_gl)
    angle = torch.acos(torch.dot(z, n_gl))
    quat = torch.cat((torch.cos(angle / 2)[None], torch.sin(angle / 2) * axis / axis.norm()))
    with torch.no_grad():
        model.gauss_params["quats"].copy_(quat.expand_as(model.quats))
        model.gauss_params["scales"].copy_(torch.log(torch.tensor([0.12, 0.12, 0.002])).expand_as(model.scales))
        model.gauss_params["opacities"].fill_(4.0)
    model.eval()
    camera = Cameras(
        camera_to_worlds=torch.eye(4)[:3][None], fx=f, fy=f, cx=width / 2, cy=height / 2, width=width, height=height
    )
    with torch.no_grad():
        out = model.get_outputs(camera)
    covered = out["accumulation"][..., 0] > 0.99
    assert covered.float().mean() > 0.9
    # the same vector in the OpenCV camera frame: the camera's OpenCV axes are the columns of the
    # flipped identity pose (world = OpenGL camera frame here)
    opencv_axes = flip_opencv_opengl(torch.eye(4))[:3, :3]
    n_cv = opencv_axes.T @ n_gl
    cos = (out["normal"][covered] * n_cv).sum(-1)
    assert cos.min() > math.cos(math.radians(1.0))
    K = _K(width, height, f)
    true_depth = _plane_depth(width, height, K, n_cv, opencv_axes.T @ centre)
    rel = ((out["depth"][..., 0] - true_depth).abs() / true_depth)[covered]
    # expected depth composites Gaussian *centre* depths; on a tilted plane the nearer, front-most
    # Gaussians weigh more, a bias of a few percent that shrinks with the Gaussians' size
    assert rel.median() < 0.03
    depth_normal = losses.normals_from_rendered_depth(out["depth"][..., 0], K).permute(1, 2, 0)
    inner = covered.clone()
    inner[[0, -1], :] = False
    inner[:, [0, -1]] = False
    assert (depth_normal[inner] * n_cv).sum(-1).median() > math.cos(math.radians(3.0))


# ----------------------------------------------------------------------------- maps


def test_map_downscale_uses_splatfactos_blocks_and_ignores_invalid_depth():
    from nerfstudio.models.splatfacto import resize_image

    value = torch.rand(18, 26, 3)
    full = torch.ones(18, 26, dtype=torch.bool)
    ours, frac = masked_area_downscale(value, full, 4)
    assert ours.shape == resize_image(value, 4).shape == (4, 6, 3)
    assert torch.allclose(ours, resize_image(value, 4), atol=1e-6) and torch.all(frac == 1)
    depth = torch.full((8, 8, 1), 2.0)
    depth[:2, :2] = 0.0  # a quarter of the first block is sky
    depth[4:, 4:] = 0.0  # a whole block is sky
    depth[0, 4:] = 6.0
    normal = torch.tensor([0.0, 0.0, -1.0]).expand(8, 8, 3).clone()
    conf = torch.ones(8, 8, 1)
    d, n, c = downscale_maps(depth, normal, conf, 4)
    assert d[0, 0, 0].item() == pytest.approx(2.0)  # sky zeros do not pull the depth down
    assert d[0, 1, 0].item() == pytest.approx((4 * 6.0 + 12 * 2.0) / 16)
    assert d[1, 1, 0].item() == 0.0 and c[1, 1, 0].item() == 0.0 and n[1, 1].abs().sum() == 0
    assert c[0, 0, 0].item() == pytest.approx(12 / 16)
    assert torch.allclose(n[0, 0], torch.tensor([0.0, 0.0, -1.0]))


def test_resize_maps_nearest_for_non_integer_factors():
    depth = torch.arange(12.0).reshape(3, 4, 1) + 1
    normal = torch.zeros(3, 4, 3)
    conf = torch.ones(3, 4, 1)
    d, _, _ = resize_maps(depth, normal, conf, (6, 8))
    assert d.shape == (6, 8, 1) and torch.equal(d[::2, ::2], depth) and torch.equal(d[1::2, 1::2], depth)


def test_rendered_depth_normals_match_mvsa_geometry_away_from_edges():
    """The lean normals of a rendered depth follow mvsa.geometry's convention (OpenCV, facing the
    camera, one-sided tangents at depth edges): the same normals on a two-plane scene with a step."""
    from mvsa.geometry import normals_from_depth

    width, height = 40, 30
    K = _K(width, height, 35.0)
    near = _plane_depth(width, height, K, _unit(0.2, 0.1, -1.0), torch.tensor([0.0, 0.0, 2.0]))
    far = _plane_depth(width, height, K, _unit(-0.4, 0.3, -1.0), torch.tensor([0.0, 0.0, 5.0]))
    depth = torch.where(torch.arange(width)[None, :] < 17, near, far)
    ours = losses.normals_from_rendered_depth(depth, K)  # [3, H, W]
    reference = normals_from_depth(depth, K)
    assert torch.allclose(ours, reference, atol=1e-4)
    assert torch.allclose(ours[:, 5, 16], _unit(0.2, 0.1, -1.0), atol=1e-4)  # left of the step: own plane
    assert torch.allclose(ours[:, 5, 17], _unit(-0.4, 0.3, -1.0), atol=1e-4)  # right of it: its own
