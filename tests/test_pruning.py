"""Prior-aware pruning: the floater test against a plane, and a short training run that prunes."""

from __future__ import annotations

import copy
import functools
from types import SimpleNamespace

import pytest
import torch

from mvsa.camera import camera_rays
from mvsa.geometry import invert_rigid, look_at
from mvsa_splat.splat.pruning import PriorPruneConfig, evenly_spread, floaters_in_front, stack_prior_views

torch.set_num_threads(2)

WIDTH, HEIGHT, FOCAL = 64, 48, 50.0


def _plane_views(eyes) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cameras at eyes looking straight down at the plane z = 0: (viewmats [V, 4, 4], Ks [V, 3, 3],
    the plane's depth [V, H, W])."""
    K = torch.tensor([[FOCAL, 0.0, WIDTH / 2], [0.0, FOCAL, HEIGHT / 2], [0.0, 0.0, 1.0]])
    poses = torch.stack([torch.from_numpy(look_at(eye, (eye[0], eye[1], 0.0))).float() for eye in eyes])  # [V, 4, 4]
    rays = camera_rays(K, HEIGHT, WIDTH)  # [H, W, 3], z = 1
    world_dirs = torch.einsum("vij,hwj->vhwi", poses[:, :3, :3], rays)  # [V, H, W, 3]
    depth = -poses[:, 2, 3, None, None] / world_dirs[..., 2]  # z-depth where the ray meets z = 0
    return invert_rigid(poses), K.expand(len(eyes), 3, 3).clone(), depth


EYES = [(-1.0, 0.0, 5.0), (0.0, 0.0, 5.0), (1.0, 0.0, 5.0)]
GAUSSIANS = {
    "on the plane": (0.0, 0.0, 0.0),
    "on the plane, off centre": (0.3, 0.2, 0.0),
    "behind the plane": (0.0, 0.0, -1.0),
    "floater": (0.0, 0.0, 2.5),
    "seen by one view only": (1.5, 0.0, 3.0),  # 2 below the cameras: only the one at x = 1 sees it
    "a hair in front": (0.1, 0.0, 0.2),  # 4 % in front of the plane
    "behind the cameras": (0.0, 0.0, 6.0),
}


def _flags(depth: torch.Tensor, confidence: torch.Tensor | None = None, **kwargs) -> dict:
    viewmats, Ks, _ = _plane_views(EYES)
    means = torch.tensor(list(GAUSSIANS.values()))  # [N, 3]
    confidence = torch.ones_like(depth) if confidence is None else confidence
    mask = floaters_in_front(means, viewmats, Ks, depth, confidence, **kwargs)
    return dict(zip(GAUSSIANS, mask.tolist()))


def test_a_floater_in_front_of_a_plane_is_flagged_and_surface_occluded_and_rarely_seen_ones_kept():
    _, _, depth = _plane_views(EYES)
    flags = _flags(depth, margin=0.1, min_views=2)
    assert [name for name, flagged in flags.items() if flagged] == ["floater"]
    # one view is enough: the one that alone sees it says it is in front
    assert _flags(depth, margin=0.1, min_views=1)["seen by one view only"]
    # the margin is relative: 4 % in front passes 0.1, not 0.01
    assert _flags(depth, margin=0.01, min_views=2)["a hair in front"]


def test_a_gaussian_behind_the_prior_in_one_view_is_kept():
    """Behind an occluder in one view, it may be real surface seen there: kept."""
    _, _, depth = _plane_views(EYES)
    occluded = depth.clone()
    occluded[2] = 1.0  # something 1 below the third camera covers its whole image
    assert not _flags(occluded)["floater"]


def test_only_confident_valid_prior_pixels_count():
    _, _, depth = _plane_views(EYES)
    confidence = torch.ones_like(depth)
    confidence[1:] = 0.2  # two of three views unsure: one confident view < min_views 2
    assert not _flags(depth, confidence, min_confidence=0.5)["floater"]
    assert _flags(depth, confidence, min_confidence=0.1)["floater"]
    invalid = depth.clone()
    invalid[1:] = 0.0
    assert not _flags(invalid)["floater"]
    # an invalid view does not veto either: behind an invalid prior says nothing
    invalid_one = depth.clone()
    invalid_one[2] = 0.0
    assert _flags(invalid_one)["floater"]


def test_chunks_and_a_lower_resolution_prior_give_the_same_flags():
    viewmats, Ks, depth = _plane_views(EYES)
    generator = torch.Generator().manual_seed(0)
    means = torch.rand(500, 3, generator=generator) * torch.tensor([4.0, 3.0, 6.0]) - torch.tensor([2.0, 1.5, 1.0])
    whole = floaters_in_front(means, viewmats, Ks, depth, torch.ones_like(depth))
    assert 0 < int(whole.sum()) < 500
    torch.testing.assert_close(floaters_in_front(means, viewmats, Ks, depth, torch.ones_like(depth), chunk=7), whole)
    # maps at half the image size (every second pixel's depth of the half-size camera): K follows the maps
    half_depth = _plane_views(EYES)[2]  # the same plane, so its half-size map is its depth at half size
    views = [
        {"image": torch.zeros(HEIGHT, WIDTH, 3),
         "mvsa_depth": torch.nn.functional.avg_pool2d(half_depth[v][None, None], 2)[0, 0][..., None],
         "mvsa_confidence": torch.ones(HEIGHT // 2, WIDTH // 2, 1)}
        for v in range(len(EYES))
    ]
    prior = stack_prior_views(views, viewmats, Ks, max_views=8, device="cpu")
    assert prior is not None and prior.depth.shape == (3, HEIGHT // 2, WIDTH // 2)
    torch.testing.assert_close(prior.Ks[0, :2], Ks[0, :2] / 2)
    half = floaters_in_front(means, prior.viewmats, prior.Ks, prior.depth, prior.confidence)
    assert (half != whole).sum() <= 5  # only points near a view's border or the margin can change
    assert stack_prior_views([{"image": torch.zeros(4, 4, 3)}], viewmats[:1], Ks[:1], 8, "cpu") is None


def test_config_schedule_spread_and_bad_values():
    config = PriorPruneConfig(every=10, start=10, stop=30)
    assert [s for s in range(45) if config.due(s)] == [10, 20, 30]
    assert not any(PriorPruneConfig(every=0).due(s) for s in range(1000))
    assert evenly_spread(5, 32) == [0, 1, 2, 3, 4]
    spread = evenly_spread(100, 4)
    assert spread[0] == 0 and spread[-1] == 99 and len(spread) == 4
    with pytest.raises(ValueError, match="prior-prune: bad margin 1.5"):
        PriorPruneConfig(margin=1.5)


def test_prune_flags_reach_the_model_config():
    import tyro

    from mvsa_splat.splat.model import MVSASplatfactoModelConfig

    cfg = tyro.cli(
        tyro.conf.FlagConversionOff[MVSASplatfactoModelConfig],
        args=["--prior-prune.every", "10", "--prior-prune.start", "10", "--prior-prune.min-views", "3",
              "--prior-prune.min-confidence", "0.7", "--prior-prune.margin", "0.2", "--prior-prune.max-views", "4"],
    )
    assert cfg.prior_prune == PriorPruneConfig(every=10, start=10, min_views=3, min_confidence=0.7, margin=0.2, max_views=4)


# ----------------------------------------------------------------------------- in training


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    from mvsa_splat.captures.synthetic.synth import synthesize_capture
    from mvsa_splat.splat.datamanager import write_maps_from_ground_truth

    root = tmp_path_factory.mktemp("prune") / "room"
    synthesize_capture(root, scene="room", views=6, width=WIDTH, height=HEIGHT, points=400, seed=3, colmap=False)
    write_maps_from_ground_truth(root, relative_noise=0.03, normal_noise_deg=3.0, seed=11)
    return root


def _plant_floaters(model, datamanager, count: int) -> torch.Tensor:
    """count opaque Gaussians at 40 % of the prior depth along rays near the centre of the first
    training view, appended to the model's parameters; returns their means [count, 3]."""
    from mvsa.camera import rays_through

    from mvsa_splat.splat.model import viewmat_from_c2w

    view = datamanager.cached_train[0]
    cameras = datamanager.train_dataset.cameras
    K = cameras.get_intrinsics_matrices()[0]
    world_T_cam = invert_rigid(viewmat_from_c2w(cameras.camera_to_worlds[:1]))[0]  # [4, 4] OpenCV
    height, width = view["mvsa_depth"].shape[:2]
    offsets = torch.linspace(-0.2, 0.2, count)
    uv = torch.stack([width * (0.5 + offsets), height * (0.5 + offsets.flip(0))], dim=-1)  # [count, 2]
    rows, cols = uv[:, 1].long(), uv[:, 0].long()
    depth = view["mvsa_depth"][rows, cols, 0]  # [count]
    assert (depth > 0).all()
    points = rays_through(uv, K) * (0.4 * depth)[:, None]  # [count, 3] camera frame
    means = points @ world_T_cam[:3, :3].T + world_T_cam[:3, 3]
    params = model.gauss_params
    planted = {
        "means": means,
        "quats": torch.nn.functional.normalize(torch.randn(count, 4), dim=-1),
        "scales": torch.full((count, 3), -4.0),
        "opacities": torch.full((count, 1), 3.0),  # sigmoid 0.95
        "features_dc": torch.zeros(count, params["features_dc"].shape[1]),
        "features_rest": torch.zeros(count, *params["features_rest"].shape[1:]),
    }
    for name, rows_ in planted.items():
        params[name] = torch.nn.Parameter(torch.cat([params[name].detach(), rows_.to(params[name].dtype)]))
    return means


def test_training_prunes_planted_floaters_and_keeps_parameters_and_optimisers_consistent(capture):
    """As nerfstudio's Trainer runs iterations (callbacks, loss, backward, Adam), with
    --pipeline.model.prior-prune.every 10 --pipeline.model.prior-prune.start 10: the floaters go at
    step 10, the surface Gaussians stay, and training goes on with matching shapes."""
    from nerfstudio.engine.callbacks import TrainingCallbackAttributes, TrainingCallbackLocation
    from nerfstudio.engine.optimizers import Optimizers

    from mvsa_splat.splat.method_configs import mvsa_splatfacto

    config = copy.deepcopy(mvsa_splatfacto.config)
    config.pipeline.model.prior_prune = PriorPruneConfig(every=10, start=10)
    config.pipeline.datamanager.data = capture
    config.pipeline.datamanager.cache_images = "cpu"
    config.pipeline.datamanager.dataparser.train_split_fraction = 0.8
    torch.manual_seed(0)
    pipeline = config.pipeline.setup(device="cpu", test_mode="val", world_size=1, local_rank=0)
    model = pipeline.model
    seeded = model.num_points
    planted = _plant_floaters(model, pipeline.datamanager, count=12)
    optimizers = Optimizers(copy.deepcopy(config.optimizers), pipeline.get_param_groups())
    callbacks = pipeline.get_training_callbacks(TrainingCallbackAttributes(optimizers=optimizers, grad_scaler=None, pipeline=pipeline, trainer=None))
    counts = []
    for step in range(16):
        for callback in callbacks:
            callback.run_callback_at_location(step, TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
        optimizers.zero_grad_all()
        _, loss_dict, _ = pipeline.get_train_loss_dict(step=step)
        functools.reduce(torch.add, loss_dict.values()).backward()
        optimizers.optimizer_step_all()
        if step == 10:
            before_prune = model.means.detach().clone()  # [N, 3]; remove() keeps rows exactly
        for callback in callbacks:
            callback.run_callback_at_location(step, TrainingCallbackLocation.AFTER_TRAIN_ITERATION)
        if step == 10:
            kept = (before_prune[:, None, :] == model.means.detach()[None]).all(-1).any(1)  # [N]
        counts.append(model.num_points)
    assert counts[:10] == [seeded + 12] * 10  # nothing pruned before start (and no densification yet)
    assert torch.linalg.norm(before_prune[-12:] - planted, dim=-1).max() < 0.05  # still where planted
    assert not kept[-12:].any(), kept[-12:]  # every planted floater went
    # and at most a few of the surface Gaussians seeded from the sparse points
    assert int((~kept[:-12]).sum()) <= seeded // 20, (int((~kept[:-12]).sum()), seeded)
    assert counts[10] == int(kept.sum())
    n = model.num_points
    for name, param in model.gauss_params.items():
        assert param.shape[0] == n, name
        optimizer = optimizers.optimizers[name]
        assert optimizer.param_groups[0]["params"][0] is param, name
        assert optimizer.state[param]["exp_avg"].shape == param.shape, name
    for key, value in model.strategy_state.items():
        if isinstance(value, torch.Tensor) and value.dim() > 0:
            assert value.shape[0] == n, key
    assert torch.isfinite(model.means).all() and counts[-1] <= counts[10]


def test_no_prune_callback_without_regularising_or_with_every_0(capture):
    from nerfstudio.engine.callbacks import TrainingCallbackAttributes

    from mvsa_splat.splat.method_configs import mvsa_splatfacto

    config = copy.deepcopy(mvsa_splatfacto.config)
    config.pipeline.datamanager.data = capture
    config.pipeline.datamanager.cache_images = "cpu"
    config.pipeline.model.prior_prune = PriorPruneConfig(every=0)
    pipeline = config.pipeline.setup(device="cpu", test_mode="val", world_size=1, local_rank=0)
    attributes = TrainingCallbackAttributes(optimizers=SimpleNamespace(optimizers={}), grad_scaler=None, pipeline=pipeline, trainer=None)
    names = [cb.func.__name__ for cb in pipeline.get_training_callbacks(attributes)]
    assert "prune_floaters" not in names and "step_post_backward" in names
    pipeline.model.config.prior_prune = PriorPruneConfig(every=10)
    names = [cb.func.__name__ for cb in pipeline.get_training_callbacks(attributes)]
    assert names.index("prune_floaters") > names.index("step_post_backward")  # after densification
