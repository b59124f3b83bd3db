"""Surface depth (planar = PGSR's unbiased depth, expected), the opacity-entropy term and the seed
shapes of mvsa-splatfacto, on CPU through the model's own render path."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
import torch

from mvsa.camera import camera_rays, flip_opencv_opengl
from mvsa_splat.splat import losses, surface
from mvsa_splat.splat.seeding import SeedShapes

torch.set_num_threads(2)

WIDTH, HEIGHT, F = 48, 36, 40.0
K = torch.tensor([[F, 0.0, WIDTH / 2], [0.0, F, HEIGHT / 2], [0.0, 0.0, 1.0]])
OPENCV_AXES = flip_opencv_opengl(torch.eye(4))[:3, :3]  # the identity pose's OpenCV axes (columns)


def _unit(*v: float) -> torch.Tensor:
    t = torch.tensor(v, dtype=torch.float32)
    return t / t.norm()


NORMAL_GL = _unit(0.4, 0.25, 1.0)  # world = OpenGL camera frame; tilted ~26 deg, facing the camera
CENTRE = torch.tensor([0.0, 0.0, -3.0])


def _plane_grid(half_size: float, count: int) -> torch.Tensor:
    """Centres [count^2, 3] of a square grid in the plane through CENTRE with normal NORMAL_GL."""
    e1 = torch.linalg.cross(NORMAL_GL, torch.tensor([0.0, 1.0, 0.0]))
    e1 = e1 / e1.norm()
    e2 = torch.linalg.cross(NORMAL_GL, e1)
    s = torch.linspace(-half_size, half_size, count)
    a, b = torch.meshgrid(s, s, indexing="ij")
    return CENTRE + a.reshape(-1, 1) * e1 + b.reshape(-1, 1) * e2


def _plane_model(surface_depth: str):
    """A model whose Gaussians are a 25 x 25 grid of flat, opaque discs on the tilted plane (its
    edges inside the image), local z along the plane normal; evaluation mode."""
    from nerfstudio.data.scene_box import SceneBox

    from mvsa_splat.splat.model import MVSASplatfactoModelConfig

    means = _plane_grid(1.2, 25)  # spacing 0.1, a pixel is ~0.075 wide at depth 3
    model = MVSASplatfactoModelConfig(sh_degree=0, surface_depth=surface_depth).setup(
        scene_box=SceneBox(aabb=torch.tensor([[-4.0] * 3, [4.0] * 3])),
        num_train_data=1,
        seed_points=(means, torch.full((means.shape[0], 3), 128.0)),
    )
    from mvsa_splat.splat.seeding import quats_from_normals

    quat = quats_from_normals(NORMAL_GL[None].float())[0]  # its third axis, the thin one, is the normal
    with torch.no_grad():
        model.gauss_params["quats"].copy_(quat.expand_as(model.quats))
        model.gauss_params["scales"].copy_(torch.log(torch.tensor([0.07, 0.07, 0.002])).expand_as(model.scales))
        model.gauss_params["opacities"].fill_(4.0)
    model.eval()
    return model


def _camera():
    from nerfstudio.cameras.cameras import Cameras

    return Cameras(camera_to_worlds=torch.eye(4)[:3][None], fx=F, fy=F, cx=WIDTH / 2, cy=HEIGHT / 2, width=WIDTH, height=HEIGHT)


def _true_depth() -> torch.Tensor:
    """z-depth [H, W] of the plane in the OpenCV camera (+0.5 pixel centres)."""
    n_cv, p_cv = OPENCV_AXES.T @ NORMAL_GL, OPENCV_AXES.T @ CENTRE
    return (n_cv @ p_cv) / (camera_rays(K, HEIGHT, WIDTH) @ n_cv)


@pytest.fixture(scope="module")
def plane_renders() -> dict:
    out = {}
    for kind in surface.SURFACE_DEPTH_KINDS:
        with torch.no_grad():
            out[kind] = _plane_model(kind).get_outputs(_camera())
    return out


# ----------------------------------------------------------------------------- surface depth


def test_planar_depth_is_the_planes_depth_and_expected_depth_is_biased(plane_renders):
    """Planar: the plane's analytic depth within 0.5 % over the opaque pixels and at the plane's
    edges. Expected (centre depths, front Gaussians weigh more on a tilted plane) is off by about
    a percent inside and more at the edges, where only the Gaussians on one side reach a ray."""
    truth = _true_depth()
    planar, expected = plane_renders["planar"], plane_renders["expected"]
    alpha = planar["accumulation"][..., 0]
    torch.testing.assert_close(alpha, expected["accumulation"][..., 0])  # the same Gaussians, the same render
    opaque, edge = alpha > 0.9, (alpha > 0.05) & (alpha < 0.5)
    assert 0.3 < opaque.float().mean() < 0.9 and edge.sum() > 40  # the plane and its edges are in view
    assert (alpha < 1e-3).sum() > 40  # and so is empty space around it
    errors = {}
    for kind, out in plane_renders.items():
        depth = out["surface_depth"][..., 0]
        assert out["surface_depth"].shape == (HEIGHT, WIDTH, 1)
        assert (depth[alpha < surface.SURFACE_MIN_ALPHA] == 0).all()  # no surface: 0
        assert (depth[alpha > 0.05] > 0).all()
        rel = (depth - truth).abs() / truth
        errors[kind] = (rel[opaque].median(), rel[opaque].max(), rel[edge].median())
    planar_opaque_median, planar_opaque_max, planar_edge_median = errors["planar"]
    assert planar_opaque_max < 0.005 and planar_edge_median < 0.005
    expected_opaque_median, _, expected_edge_median = errors["expected"]
    assert expected_opaque_median > 0.005 and expected_opaque_median > 20 * planar_opaque_median
    assert expected_edge_median > 0.01 and expected_edge_median > expected_opaque_median
    # outputs["depth"] stays the expected depth in both modes (nerfstudio's tools read it)
    torch.testing.assert_close(planar["depth"], expected["depth"])
    torch.testing.assert_close(expected["surface_depth"][..., 0][alpha > 0.05], expected["depth"][..., 0][alpha > 0.05])


def test_planar_depth_reaches_the_centres_and_rotations():
    """The depth terms move the surface through the plane channels: the surface depth has a
    gradient in the Gaussians' means and quats (through their normals and plane distances)."""
    model = _plane_model("planar")
    out = model.get_outputs(_camera())
    out["surface_depth"].sum().backward()
    assert model.means.grad.abs().sum() > 0 and model.quats.grad.abs().sum() > 0


def test_planar_depth_is_zero_where_rays_graze_or_normals_cancel():
    """Undefined (0, no NaN, no gradient) below the alpha and facing thresholds."""
    rays = camera_rays(K, 2, 2).permute(2, 0, 1)  # [3, 2, 2]
    n = torch.tensor([0.0, 0.0, -1.0])[:, None, None].expand(3, 2, 2).clone()
    n[:, 0, 1] = 0.0  # two opposite normals blended: nothing left
    grazing = torch.tensor([1.0, 0.0, -rays[0, 1, 0].item()])  # n . r = 0: the ray runs in the plane
    n[:, 1, 0] = grazing / grazing.norm()
    normal_sum = (n * 0.8).requires_grad_(True)
    distance = torch.full((2, 2), 2.4, requires_grad=True)  # 0.8 x 3
    alpha = torch.tensor([[0.8, 0.8], [0.8, 0.005]])
    depth = surface.planar_depth(normal_sum, distance, alpha, K)
    assert depth[0, 0].item() == pytest.approx(3.0, rel=1e-6)
    assert depth[0, 1] == 0 and depth[1, 0] == 0 and depth[1, 1] == 0
    depth.sum().backward()
    assert torch.isfinite(normal_sum.grad).all() and (distance.grad[1] == 0).all() and distance.grad[0, 1] == 0
    with pytest.raises(ValueError, match=r"planar_depth: shapes differ"):
        surface.planar_depth(normal_sum.permute(1, 2, 0), distance, alpha, K)


# ----------------------------------------------------------------------------- opacity


def test_opacity_entropy_is_zero_at_0_and_1_maximal_at_one_half():
    logits = torch.tensor([-30.0, 30.0, -100.0, 100.0])
    assert 0.0 <= losses.opacity_entropy_loss(logits).item() < 1e-10
    assert losses.opacity_entropy_loss(torch.zeros(5, 1)).item() == pytest.approx(math.log(2.0), rel=1e-6)
    p = torch.tensor([0.1, 0.3, 0.7])
    expected = -(p * p.log() + (1 - p) * (1 - p).log())
    for value, want in zip(p, expected):
        assert losses.opacity_entropy_loss(torch.logit(value)[None]).item() == pytest.approx(want.item(), rel=1e-5)
    grid = losses.opacity_entropy_loss  # maximal at 0.5 over a grid of opacities
    values = torch.stack([grid(torch.logit(q)[None]) for q in torch.linspace(0.01, 0.99, 99)])
    assert values.argmax().item() == 49
    assert losses.opacity_entropy_loss(torch.zeros(0, 1)).item() == 0.0


def test_opacity_entropy_gradient_pushes_opacities_away_from_one_half():
    logits = torch.tensor([-2.0, -0.3, 0.3, 2.0], requires_grad=True)
    losses.opacity_entropy_loss(logits).backward()
    step = -logits.grad  # gradient descent
    assert (step.sign() == logits.detach().sign()).all()  # below 0.5 goes down, above goes up


def test_opacity_is_a_term_of_its_own_with_flags():
    import tyro

    from mvsa_splat.splat.model import REGULARISER_TERMS, MVSASplatfactoModelConfig

    assert "opacity" in REGULARISER_TERMS
    cfg = tyro.cli(tyro.conf.FlagConversionOff[MVSASplatfactoModelConfig],
                   args=["--opacity.weight", "0.2", "--opacity.ramp", "7", "--surface-depth", "expected"])
    assert (cfg.opacity.weight, cfg.opacity.ramp, cfg.surface_depth) == (0.2, 7, "expected")
    assert MVSASplatfactoModelConfig().opacity == losses.load_loss_defaults()["opacity"]


# ----------------------------------------------------------------------------- seed shapes


@dataclass
class _SeedShapes:
    """Any object with the two fields the model reads (seeding.SeedShapes refuses bad shapes itself)."""

    quats: torch.Tensor  # [n, 4] wxyz
    log_scales: torch.Tensor  # [n, 3]


def _seeded_model(shapes, random_init: bool = False, points: int = 30):
    from nerfstudio.data.scene_box import SceneBox

    from mvsa_splat.splat.model import MVSASplatfactoModelConfig
    from mvsa_splat.splat.seeding import SEED_SHAPES_KEY

    generator = torch.Generator().manual_seed(2)
    means = torch.rand(points, 3, generator=generator) * 2 - 1
    colours = torch.randint(0, 256, (points, 3), generator=generator).float()
    torch.manual_seed(0)
    return MVSASplatfactoModelConfig(sh_degree=0, random_init=random_init, num_random=40).setup(
        scene_box=SceneBox(aabb=torch.tensor([[-2.0] * 3, [2.0] * 3])), num_train_data=1,
        seed_points=(means, colours), metadata={SEED_SHAPES_KEY: shapes},
    )


def test_seed_shapes_replace_the_first_rows_of_quats_and_scales():
    n = 12
    generator = torch.Generator().manual_seed(7)
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=generator), dim=-1)
    log_scales = torch.log(torch.rand(n, 3, generator=generator) * 0.1 + 0.001)
    model = _seeded_model(SeedShapes(quats, log_scales))
    plain = _seeded_model(None)  # Splatfacto's own start, same seed
    torch.testing.assert_close(model.quats[:n].detach(), quats)
    torch.testing.assert_close(model.scales[:n].detach(), log_scales)
    torch.testing.assert_close(model.quats[n:].detach(), plain.quats[n:].detach())
    torch.testing.assert_close(model.scales[n:].detach(), plain.scales[n:].detach())
    assert not torch.allclose(plain.scales[:n], log_scales)  # knn spheres differ from the shapes
    torch.testing.assert_close(model.means.detach(), plain.means.detach())
    # random_init ignores the seed points and so their shapes
    random = _seeded_model(SeedShapes(quats, log_scales), random_init=True)
    assert random.means.shape[0] == 40 and not torch.allclose(random.scales[:n], log_scales)


def test_inconsistent_seed_shapes_are_refused_naming_the_metadata():
    with pytest.raises(ValueError, match=r"mvsa_seed_shapes.*shapes for 31 seed points but the model was seeded with 30"):
        _seeded_model(SeedShapes(torch.zeros(31, 4), torch.zeros(31, 3)))
    with pytest.raises(ValueError, match=r"mvsa_seed_shapes.*quats must be \[n, 4\] and log_scales \[n, 3\]"):
        _seeded_model(_SeedShapes(torch.zeros(5, 4), torch.zeros(4, 3)))


# ----------------------------------------------------------------------------- depth spread


def _layers_model(depths: tuple[float, ...], opacity_logits: tuple[float, ...]):
    """Fronto-parallel layers of flat, wide, overlapping discs at the given z-depths in front of the
    identity camera (OpenGL: z = -depth), each layer with one opacity; evaluation mode."""
    from nerfstudio.data.scene_box import SceneBox

    from mvsa_splat.splat.model import MVSASplatfactoModelConfig

    s = torch.linspace(-3.0, 3.0, 21)
    a, b = torch.meshgrid(s, s, indexing="ij")
    layers = [torch.stack((a.reshape(-1), b.reshape(-1), torch.full((a.numel(),), -d)), -1) for d in depths]
    means = torch.cat(layers)  # [L * 441, 3]
    model = MVSASplatfactoModelConfig(sh_degree=0).setup(
        scene_box=SceneBox(aabb=torch.tensor([[-8.0] * 3, [8.0] * 3])), num_train_data=1,
        seed_points=(means, torch.full((means.shape[0], 3), 128.0)),
    )
    with torch.no_grad():
        model.gauss_params["quats"].copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]).expand_as(model.quats))
        model.gauss_params["scales"].copy_(torch.log(torch.tensor([0.3, 0.3, 0.001])).expand_as(model.scales))
        logits = torch.cat([torch.full((len(layer), 1), o) for layer, o in zip(layers, opacity_logits)])
        model.gauss_params["opacities"].copy_(logits)
    model.eval()
    return model


def test_depth_spread_is_small_on_one_surface_and_measures_a_skin_between_two():
    """One opaque layer: the Gaussians a ray blends share its depth, spread ~0. A half-transparent
    layer at depth 3 (its own alpha a, rendered alone) over an opaque one at 6, as at a silhouette that
    mixes a foreground and a background: weights a and 1 - a, so the spread is
    sqrt(E[z^2] - E[z]^2) / E[z] with E[z] = 3a + 6(1 - a) — the skin --max-spread removes."""
    with torch.no_grad():
        one = _layers_model((3.0,), (6.0,)).get_outputs(_camera())
        front = _layers_model((3.0,), (-1.5,)).get_outputs(_camera())
        two = _layers_model((3.0, 6.0), (-1.5, 6.0)).get_outputs(_camera())
    centre = (slice(HEIGHT // 4, 3 * HEIGHT // 4), slice(WIDTH // 4, 3 * WIDTH // 4))
    assert one["depth_spread"].shape == (HEIGHT, WIDTH, 1)
    assert one["accumulation"][centre].min() > 0.99 and one["depth_spread"][centre].max() < 1e-3
    a = front["accumulation"][centre][..., 0]  # [h, w]
    assert 0.2 < a.min() and a.max() < 0.9  # half-transparent: both layers weigh
    mean, mean_sq = 3 * a + 6 * (1 - a), 9 * a + 36 * (1 - a)
    expected = (mean_sq - mean**2).sqrt() / mean
    assert two["accumulation"][centre].min() > 0.99
    torch.testing.assert_close(two["depth_spread"][centre][..., 0], expected, atol=0.01, rtol=0)
    assert expected.min() > 0.2  # far above the 0.02 default
