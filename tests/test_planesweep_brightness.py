"""The plane sweep's window-mean term: NCC cannot tell equal brightness steps apart, a patch's brightness can, and an
exposure change between views is taken out before it is compared."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mvsa.metrics import inlier_ratio
from mvsa.planesweep import PlaneSweep, PlaneSweepConfig, pass_grids
from mvsa.sweep_brightness import brightness_gains

FOCAL, WIDTH, HEIGHT = 100.0, 96, 64
WALL_DEPTH = 2.0
STRIPE = 0.16  # 8 px at the wall
BASELINE = 0.24  # 12 px = 1.5 stripes: planes at 3x the wall's depth line up an edge with another in every source


TEXTURED_ROWS = 20


def _stripe_image(camera_x: float, gain: float = 1.0, textured_band: bool = False, supersample: int = 4
                  ) -> torch.Tensor:
    """[3, H, W] view of a fronto-parallel wall of vertical stripes, each one level brighter than the last (every
    edge the same step, so NCC matches any edge with any other), from a camera at (camera_x, 0, 0) looking down +z;
    ``textured_band``: the top rows of the wall carry an aperiodic texture instead, which matches at one depth."""
    offsets = (np.arange(supersample) + 0.5) / supersample
    u = (np.arange(WIDTH)[:, None] + offsets[None, :]).ravel()  # sub-pixel positions, +0.5 centres = offsets
    x_world = (u - WIDTH / 2) / FOCAL * WALL_DEPTH + camera_x
    level = 0.3 + 0.012 * np.floor(x_world / STRIPE)
    row = level.reshape(WIDTH, supersample).mean(1)  # [W] box-filtered
    image = np.array(np.broadcast_to(row, (HEIGHT, WIDTH)))
    if textured_band:  # random grey cells of 3 cm (1.5 px), the same on the wall in every view
        cells = np.random.default_rng(7).uniform(0.25, 0.65, size=(TEXTURED_ROWS, 400))
        column = np.floor(x_world / 0.03).astype(int) + 200
        for v in range(TEXTURED_ROWS):
            image[v] = cells[v, column].reshape(WIDTH, supersample).mean(1)
    image = (image * gain).astype(np.float32)
    return torch.from_numpy(np.clip(image, 0, 1)).expand(3, HEIGHT, WIDTH).contiguous()


def _pose(x: float) -> torch.Tensor:
    pose = torch.eye(4, dtype=torch.float64)
    pose[0, 3] = x
    return pose


@pytest.fixture(scope="module")
def stripes():
    xs = [-2 * BASELINE, -BASELINE, BASELINE, 2 * BASELINE]
    K = torch.tensor([[FOCAL, 0, WIDTH / 2], [0, FOCAL, HEIGHT / 2], [0, 0, 1]], dtype=torch.float64)
    return {"ref": _stripe_image(0.0), "src": torch.stack([_stripe_image(x) for x in xs]), "K": K,
            "ref_pose": _pose(0.0), "src_pose": torch.stack([_pose(x) for x in xs]), "xs": xs}


def _config(mean_weight: float) -> PlaneSweepConfig:
    return PlaneSweepConfig(num_planes=96, top_k=2, variance_eps=1e-5, max_working_pixels=WIDTH * HEIGHT,
                            mean_weight=mean_weight)


def _interior(depth: torch.Tensor) -> torch.Tensor:
    return depth[8:-8, 16:-16]  # away from the border windows and the sources' image edges


def _wall_tau(depth: torch.Tensor) -> float:
    interior = _interior(depth)
    return float(inlier_ratio(interior, torch.full_like(interior, WALL_DEPTH)))


def test_equal_steps_tie_for_ncc_and_the_mean_term_picks_the_wall(stripes):
    torch.set_num_threads(min(2, torch.get_num_threads()))
    depth_range = (0.8, 10.0)
    scored = {}
    for weight in (0.0, 0.6):
        sweep = PlaneSweep(_config(weight))
        grid = pass_grids(stripes["ref"][None], stripes["src"][None], stripes["K"][None],
                          stripes["K"].expand(4, 3, 3)[None], stripes["ref_pose"][None], stripes["src_pose"][None],
                          sweep.config, 0)[0]
        planes = torch.exp(torch.linspace(np.log(depth_range[0]), np.log(depth_range[1]), 96,
                                          dtype=torch.float64))[None]
        ranking, _ = sweep._scores(*grid, planes)
        scored[weight] = ranking[0]  # [D, h, w]
    wall = int((planes[0] - WALL_DEPTH).abs().argmin())
    alias = int((planes[0] - 3 * WALL_DEPTH).abs().argmin())  # 0.5 stripes of parallax per baseline: edges align
    at = lambda s, d: float(_interior(s[d]).mean())  # noqa: E731
    # plain NCC: the alias scores about as well as the wall (the ambiguity is real) ...
    assert at(scored[0.0], alias) > at(scored[0.0], wall) - 0.05
    # ... with the mean term the wall wins by a clear margin
    assert at(scored[0.6], wall) > at(scored[0.6], alias) + 0.2
    prediction = PlaneSweep(_config(0.6)).predict(stripes["ref"], stripes["src"], stripes["K"], stripes["ref_pose"],
                                                 stripes["src_pose"], depth_range=depth_range, num_refinements=0)
    assert _wall_tau(prediction.depth) > 0.9


def test_exposure_change_is_measured_and_taken_out(stripes, monkeypatch):
    import mvsa.planesweep as planesweep

    torch.set_num_threads(min(2, torch.get_num_threads()))
    gains = [0.7, 0.8, 1.25, 1.3]  # no source as bright as the reference
    src = torch.stack([_stripe_image(x, g, textured_band=True) for x, g in zip(stripes["xs"], gains)])
    ref = _stripe_image(0.0, textured_band=True)
    config = _config(0.6)
    # the gains of a pass at the true depth
    grid = pass_grids(ref[None], src[None], stripes["K"][None], stripes["K"].expand(4, 3, 3)[None],
                      stripes["ref_pose"][None], stripes["src_pose"][None], config, 0)[0]
    depth = torch.full((1, HEIGHT, WIDTH), WALL_DEPTH)
    measured = brightness_gains(grid, depth, torch.ones(1, HEIGHT, WIDTH, dtype=torch.bool))
    np.testing.assert_allclose(measured[0].numpy(), gains, rtol=0.02)
    # nothing matched: no evidence, gain 1
    assert torch.equal(brightness_gains(grid, depth, torch.zeros(1, HEIGHT, WIDTH, dtype=torch.bool)), torch.ones(1, 4))

    # end to end: the first pass matches the textured band, which gives the gains; the second pass compares the
    # stripes' brightness without them. Uncompensated, every source's term saturates and NCC alone picks the alias.
    def stripes_tau(prediction) -> float:
        return _wall_tau(prediction.depth[TEXTURED_ROWS - 8:])

    def run():
        return PlaneSweep(config).predict(ref, src, stripes["K"], stripes["ref_pose"], stripes["src_pose"],
                                          depth_range=(0.8, 10.0), num_refinements=1)

    compensated = stripes_tau(run())
    monkeypatch.setattr(planesweep, "with_gains", lambda grid, gains: grid)
    uncompensated = stripes_tau(run())
    assert compensated > 0.75 and uncompensated < 0.25, (compensated, uncompensated)


@pytest.mark.parametrize("min_seen", [0, 1])
def test_mean_term_backends_agree(stripes, min_seen):
    from mvsa.planesweep import _fused_kernel

    if _fused_kernel() is None:
        pytest.skip("numba is not installed here (the PyTorch path is the fallback)")
    planes = torch.exp(torch.linspace(np.log(0.8), np.log(10.0), 24, dtype=torch.float64))[None]
    out = {}
    for backend in ("torch", "numba"):
        # the default variance floor: float32 cancellation in flat windows, over a floor of 1e-5, is 1e-3 of NCC
        sweep = PlaneSweep(PlaneSweepConfig(num_planes=24, top_k=2, max_working_pixels=WIDTH * HEIGHT,
                                            mean_weight=0.6, backend=backend, min_seen=min_seen))
        grid = pass_grids(stripes["ref"][None], stripes["src"][None], stripes["K"][None],
                          stripes["K"].expand(4, 3, 3)[None], stripes["ref_pose"][None], stripes["src_pose"][None],
                          sweep.config, 0)[0]
        out[backend] = sweep._scores(*grid, planes)
    for a, b in zip(out["torch"], out["numba"]):
        np.testing.assert_allclose(a.numpy(), b.numpy(), atol=2e-4)
    ranking, plain = out["numba"]
    assert (plain >= ranking - 1e-6).all()  # the plain scores are the ranking's plus the terms
    assert (ranking > -1.0).all()  # a seen source's term never takes it to -1, the mark of an unseen one
    assert (plain - ranking).amax() > 0.1  # and the scene has terms to add
    # the winner by the ranking, reported with its plain NCC
    _, score = PlaneSweep._winner_take_all((ranking, plain), planes)
    best = ranking.argmax(1, keepdim=True)
    assert torch.equal(score, plain.gather(1, best).squeeze(1))


@pytest.mark.parametrize("field, value", [("mean_weight", -0.1), ("mean_tolerance", 0.0), ("mean_contrast", 0.0),
                                          ("mean_weight", float("nan"))])
def test_bad_mean_term_settings_get_clear_errors(field, value):
    from mvsa.planesweep import PlaneSweepInputError

    with pytest.raises(PlaneSweepInputError, match=field):
        PlaneSweep(PlaneSweepConfig(**{field: value}))
