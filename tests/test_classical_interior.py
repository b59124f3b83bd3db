"""The interior plane of mvsa.classical: confident depths far from every edge fit one more plane per segment.

A floor seen with a faint texture (``--texture low``) whose edge seeds all lie on a parallel plane 12 % too near
(what a road's curb edges give when they run through the focus of expansion, or a sweep that copies a raised
kerb's depth): the edge seeds alone give the floor the wrong height; the interior's own depths give it back.
"""

from __future__ import annotations

import numpy as np
import torch

from mvsa.camera import camera_rays
from mvsa.classical import ClassicalConfig, complete_depth, near_edge, segment_layers
from mvsa.geometry import look_at
from mvsa_splat.captures.synthetic.scenes import SceneBuilder
from mvsa_splat.captures.synthetic.synth import Renderer, pinhole_K
from test_classical import H, W, _inputs, _tau

EYES = [[-1.2, -2.5, 1.6], [-0.5, -2.6, 1.7], [0.4, -2.5, 1.5], [1.1, -2.4, 1.7]]
TARGET = [0.2, 1.0, 0.6]


def _faint_box_views():
    b = SceneBuilder()
    b.quad([-3, 3, 0], [3, 3, 0], [3, 3, 3], [-3, 3, 3], b.material("plaster_blue", 1.0))
    b.quad([-3, -3, 0], [3, -3, 0], [3, 3, 0], [-3, 3, 0], b.material("gravel", 1.0))  # random, not periodic
    b.box([0.2, 0.8, 0.5], [1.0, 1.0, 1.0], b.material("brick", 1.0), yaw=0.5)
    renderer = Renderer(b.build("faint box"), texture="low", nthreads=1)
    K = pinhole_K(W, H, 70.0)
    views = []
    for eye in EYES:
        pose = look_at(np.asarray(eye, float), np.asarray(TARGET, float))
        r = renderer.render(K, pose, W, H)
        views.append((r["image"], r["depth"], pose))
    return K, views


def _floor_mask(K, pose, truth):
    rays = camera_rays(torch.from_numpy(K).double(), H, W)
    points = rays * truth[..., None]  # [H, W, 3] camera frame
    world_z = points @ torch.from_numpy(pose[:3, :3]).T[:, 2] + float(pose[2, 3])
    return (truth > 0) & (world_z.abs() < 1e-3)


def _sweep(image, truth, floor, config):
    """A sweep as on a faint street: right (1 % noise, score 0.6) inside the floor, away from its edges; its edge
    band confident (0.9) but 12 % too near on the floor (a parallel plane), right elsewhere; junk otherwise."""
    g = torch.Generator().manual_seed(5)
    layers = segment_layers(image, config)
    band = near_edge(image, config, layers=layers)
    noisy = truth * (1 + 0.01 * torch.randn(truth.shape, generator=g, dtype=truth.dtype))
    junk = truth[truth > 0].median() * (0.5 + torch.rand(truth.shape, generator=g, dtype=truth.dtype))
    inside = floor & ~near_edge(image, config, config.interior_seed_distance, layers)
    depth = torch.where(band & (truth > 0), noisy, junk)
    depth = torch.where(band & floor, 0.88 * noisy, depth)
    depth = torch.where(inside, noisy, depth)
    score = torch.where(band, torch.full_like(truth, 0.9), torch.where(inside, torch.full_like(truth, 0.6),
                                                                         torch.zeros_like(truth)))
    return depth.float(), score.float(), inside


def test_interior_depths_give_a_floor_its_plane_when_its_edges_mislead():
    K, views = _faint_box_views()
    truth = torch.from_numpy(views[0][1]).double()
    image = torch.from_numpy(views[0][0]).permute(2, 0, 1).float() / 255.0
    floor = _floor_mask(K, views[0][2], truth)
    with_interior = ClassicalConfig()
    assert with_interior.interior_seed_distance > 0
    depth, score, inside = _sweep(image, truth, floor, with_interior)
    assert float(floor.float().mean()) > 0.2 and int(inside.sum()) > 200
    without = complete_depth(_inputs(K, views, depth, score), ClassicalConfig(interior_seed_distance=0))
    out = complete_depth(_inputs(K, views, depth, score), with_interior)
    assert _tau(without["depth"].double(), truth, floor) < 0.5  # the edges' plane: the wrong height
    assert _tau(out["depth"].double(), truth, floor) > 0.7  # measured 0.80 (0.14 without)
    assert float(out["from_prior"][floor].float().mean()) > 0.8  # a plane, not the sweep's noisy depths
    # the box and the wall keep what the edge seeds give them
    others = (truth > 0) & ~floor
    assert _tau(out["depth"].double(), truth, others) >= _tau(without["depth"].double(), truth, others) - 0.02


def test_no_interior_seed_no_interior_plane():
    """Uniform faces (score 0 inside): the interior plane adds nothing, the result is the edge seeds' alone."""
    K, views = _faint_box_views()
    truth = torch.from_numpy(views[0][1]).double()
    image = torch.from_numpy(views[0][0]).permute(2, 0, 1).float() / 255.0
    depth, score, inside = _sweep(image, truth, _floor_mask(K, views[0][2], truth), ClassicalConfig())
    score = torch.where(inside, torch.zeros_like(score), score)
    out = complete_depth(_inputs(K, views, depth, score), ClassicalConfig())
    without = complete_depth(_inputs(K, views, depth, score), ClassicalConfig(interior_seed_distance=0))
    assert out["state"].depths.shape[0] == without["state"].depths.shape[0]
    assert torch.equal(out["depth"], without["depth"])


def test_segment_planes_recovers_each_segments_plane_among_outliers():
    """Two segments on two known planes, a third of their depths junk, one segment without points."""
    from mvsa.classical_planes import segment_planes

    K = torch.tensor(pinhole_K(W, H, 60.0))
    rays = camera_rays(K.double(), H, W)  # [H, W, 3]
    segments = torch.zeros(H, W, dtype=torch.long)
    segments[:, W // 2:] = 1
    segments[: H // 4] = 2
    theta_true = torch.tensor([[0.02, -0.05, 0.25], [-0.04, 0.08, 0.4], [0.0, 0.0, 0.1]], dtype=torch.float64)
    depth = 1.0 / (theta_true[segments] * rays).sum(-1)  # [H, W]
    g = torch.Generator().manual_seed(3)
    junk = torch.rand(H, W, generator=g, dtype=torch.float64) < 0.33
    depth = torch.where(junk, depth * (0.5 + torch.rand(H, W, generator=g, dtype=torch.float64)), depth)
    points = segments < 2
    fit = segment_planes(rays, segments, depth, points, threshold=0.01, hypotheses=64,
                         generator=torch.Generator().manual_seed(0))
    assert fit.theta.shape == (3, 3) and fit.support.shape == (3,)
    assert torch.allclose(fit.theta[:2], theta_true[:2], rtol=0, atol=2e-4)  # junk within 1 % joins the inliers
    assert int(fit.support[2]) == 0 and bool((fit.support[:2] > 0).all())
