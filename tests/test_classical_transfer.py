"""The second stage of the classical completion: planes carried over from the sources' own completions
(mvsa.classical_transfer) and photometric costs that leave out the sources that see an occluder
(mvsa.classical_select.source_costs(src_depths=...)). Rendered scenes with known depth, textureless."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mvsa.camera import camera_rays
from mvsa.classical import ClassicalConfig, complete_depth, segment_image
from mvsa.classical_select import depth_warp, source_costs, visible_source_costs
from mvsa.classical_transfer import transferred_planes, transferred_points
from test_classical import H, W, _box_pair, _edge_sweep, _inputs, _tau


def _scaled(poses, depths, factor):
    poses = poses.clone()
    poses[:, :3, 3] *= factor
    return poses, depths * factor


def test_transferred_points_land_on_the_reference_surface():
    """The sources' true depths moved into the reference lie on the reference's own true depth (up to the pixel
    they land in at the box's silhouette), nothing behind the nearest surface survives, any scale."""
    _, _, Kt, poses, depths = _box_pair()
    truth = depths[0]
    x, y, rho, pixel = transferred_points(Kt, poses[0], depths[1:], Kt.expand(3, 3, 3), poses[1:], (H, W), stride=1)
    assert len(rho) > 0.5 * 3 * H * W
    measured = truth.flatten()[pixel]
    on_surface = (measured > 0) & ((1.0 / rho - measured).abs() < 0.03 * measured)
    assert float(on_surface.float().mean()) > 0.95
    # (x, y) is the point's own ray: inside the pixel it was assigned to
    rays = camera_rays(Kt.double(), H, W).view(-1, 3)
    pixel_size = 1.0 / float(Kt[0, 0])
    assert float((x - rays[pixel, 0]).abs().max()) <= 0.5 * pixel_size + 1e-9
    assert float((y - rays[pixel, 1]).abs().max()) <= 0.5 / float(Kt[1, 1]) + 1e-9
    # a wall far behind everything, added to one source's points, is hidden wherever the box or floor are seen
    both = torch.cat((depths[1:], depths[1:2] * 3.0))
    _, _, rho_both, pixel_both = transferred_points(Kt, poses[0], both, Kt.expand(4, 3, 3),
                                                    torch.cat((poses[1:], poses[1:2])), (H, W), stride=1)
    surface_pixels = torch.zeros(H * W, dtype=torch.bool)
    surface_pixels[pixel[on_surface]] = True  # a point of the surface the reference sees landed here
    far_left = pixel_both[1.0 / rho_both > 2.0 * truth.flatten()[pixel_both]]
    assert bool(surface_pixels.any()) and not bool(surface_pixels[far_left].any())
    assert len(pixel_both) > len(pixel)  # the wall's points are kept where nothing nearer landed
    poses37, depths37 = _scaled(poses, depths, 37.0)
    _, _, rho37, pixel37 = transferred_points(Kt, poses37[0], depths37[1:], Kt.expand(3, 3, 3), poses37[1:], (H, W),
                                              stride=1)
    assert torch.equal(pixel37, pixel) and torch.allclose(rho37 * 37.0, rho, rtol=1e-9)


def test_transferred_planes_give_each_face_its_plane_and_none_where_the_sources_disagree():
    _, views, Kt, poses, depths = _box_pair()
    truth = depths[0]
    image = torch.from_numpy(views[0][0]).permute(2, 0, 1).float() / 255.0
    segments = segment_image(image, ClassicalConfig())
    fit = transferred_planes(segments, Kt, poses[0], depths[1:].float(), Kt.expand(3, 3, 3), poses[1:],
                             0.01, 96, 12, 0.5, torch.Generator().manual_seed(0))
    size = torch.bincount(segments[segments >= 0])
    on_surface = torch.bincount(segments[(segments >= 0) & (truth > 0)], minlength=len(size))
    big = ((size > 100) & (on_surface == size)).nonzero().squeeze(1)  # faces (not the empty background)
    assert len(big) >= 3
    rays = camera_rays(Kt.double(), H, W)
    for s in big.tolist():
        assert int(fit.support[s]) > 0, s
        mask = (segments == s) & (truth > 0)
        theta = fit.theta[s]
        plane = 1.0 / (theta[0] * rays[..., 0] + theta[1] * rays[..., 1] + theta[2])
        assert _tau(plane, truth, mask) > 0.95, s
    # each source a different depth (true, 15 % too far, 13 % too near): no plane has half the points
    disagree = depths[1:].float() * torch.tensor([1.0, 1.15, 0.87]).view(3, 1, 1)
    split = transferred_planes(segments, Kt, poses[0], disagree, Kt.expand(3, 3, 3), poses[1:],
                               0.01, 96, 12, 0.5, torch.Generator().manual_seed(0))
    assert int(split.support[big].sum()) == 0
    assert int(transferred_planes(segments, Kt, poses[0], disagree, Kt.expand(3, 3, 3), poses[1:], 0.01, 96, 12,
                                  0.2, torch.Generator().manual_seed(0)).support[big].min()) > 0


def test_a_source_that_sees_an_occluder_does_not_score_the_point():
    """``source_costs(src_depths=...)``: a point behind the surface each source measured is hidden there (NaN);
    on the surface it is scored as without the depths."""
    _, views, Kt, poses, depths = _box_pair()
    truth = depths[0].float()
    images = torch.from_numpy(np.stack([v[0] for v in views])).permute(0, 3, 1, 2).float() / 255.0
    warp = depth_warp(Kt, Kt.expand(3, 3, 3), poses[0], poses[1:], H, W, float(truth[truth > 0].median()))
    valid = truth > 0
    plain = source_costs(images[0], images[1:], warp, truth, 0.08)
    seen = source_costs(images[0], images[1:], warp, truth, 0.08, depths[1:].float(), 0.03)
    kept = ~torch.isnan(seen) & valid
    assert float(kept.float().sum() / (~torch.isnan(plain) & valid).float().sum()) > 0.9
    assert torch.equal(seen[kept], plain[kept])
    behind = source_costs(images[0], images[1:], warp, truth * 1.3, 0.08, depths[1:].float(), 0.03)
    assert float(torch.isnan(behind)[:, valid].float().mean()) > 0.95
    # hidden in every source that has it in view: flagged (the second stage makes it cost the truncation)
    _, _, _, hidden_all = visible_source_costs(images[0], images[1:], warp, torch.stack((truth, truth * 1.3)), 0.08,
                                               depths[1:].float(), 0.03, far_ratio=0.97)
    assert float(hidden_all[1][valid].float().mean()) > 0.85 and float(hidden_all[0][valid].float().mean()) < 0.05
    assert visible_source_costs(images[0], images[1:], warp, truth[None], 0.08)[3] is None
    # half-resolution source depths: the same decisions up to the nearest pixel
    half = torch.nn.functional.interpolate(depths[1:, None].float(), scale_factor=0.5, mode="nearest")[:, 0]
    behind_half = source_costs(images[0], images[1:], warp, truth * 1.3, 0.08, half, 0.03)
    assert float(torch.isnan(behind_half)[:, valid].float().mean()) > 0.9


def test_a_face_whose_own_seeds_are_all_wrong_takes_the_plane_the_other_views_found():
    """Every seed of the largest face (the back wall) planted 25 % too far: the view's own planes of that face are
    wrong, and the votes alone leave it wrong; the sources' (true) completions carry its plane over. Turned off,
    the completion is the votes-only one, and the state handed back is the first stage's."""
    K, views, Kt, poses, depths = _box_pair()
    truth = depths[0]
    image = torch.from_numpy(views[0][0]).permute(2, 0, 1).float() / 255.0
    config = ClassicalConfig()
    segments = segment_image(image, config)
    depth, score, _ = _edge_sweep(image, truth, config, seed=5)
    size = torch.bincount(segments[segments >= 0])
    face = segments == int(size.argmax())
    assert bool((truth[face] > 0).all())
    inputs = _inputs(K, views, torch.where(face, depth * 1.25, depth), score)
    inputs.neighbour_completed, inputs.neighbour_completed_K = depths[1:].float(), Kt.expand(3, 3, 3)
    votes_only = ClassicalConfig(transferred_planes=False, occlusion_costs=False)
    base = complete_depth(inputs, votes_only)
    full = complete_depth(inputs, config)
    assert _tau(base["depth"].double(), truth, face) < 0.1
    assert _tau(full["depth"].double(), truth, face) > 0.85  # measured 0.88
    valid = truth > 0
    assert _tau(full["depth"].double(), truth, valid) > _tau(base["depth"].double(), truth, valid) + 0.2
    assert full["state"].depths.shape == base["state"].depths.shape
    again = complete_depth(inputs, votes_only, full["state"])
    assert torch.equal(again["depth"], base["depth"])


def test_numba_visible_costs_agree_with_pytorch():
    """The compiled per-source costs, votes and hidden flags (mvsa.classical_fused.visible_costs) are the PyTorch
    path's to float32 rounding: candidates on, in front of and behind the surface, sources' depths at half size."""
    pytest.importorskip("numba")
    _, views, Kt, poses, depths = _box_pair()
    truth = depths[0].float()
    images = torch.from_numpy(np.stack([v[0] for v in views])).permute(0, 3, 1, 2).float() / 255.0
    warp = depth_warp(Kt, Kt.expand(3, 3, 3), poses[0], poses[1:], H, W, float(truth[truth > 0].median()))
    candidates = torch.stack((truth, truth * 0.9, truth * 1.3, truth * 4.0))
    half = torch.nn.functional.interpolate(depths[1:, None].float(), scale_factor=0.5, mode="nearest")[:, 0]
    for src_depths in (depths[1:].float(), half, None):
        fast = visible_source_costs(images[0], images[1:], warp, candidates, 0.08, src_depths, backend="numba")
        slow = visible_source_costs(images[0], images[1:], warp, candidates, 0.08, src_depths, backend="torch")
        assert torch.equal(torch.isinf(fast[0]), torch.isinf(slow[0]))
        assert float((torch.isnan(fast[0]) != torch.isnan(slow[0])).float().mean()) < 1e-3  # a projection on an edge
        both = torch.isfinite(fast[0]) & torch.isfinite(slow[0])
        torch.testing.assert_close(fast[0][both], slow[0][both], rtol=0, atol=1e-4)
        if src_depths is None:
            assert fast[1] is None and slow[3] is None
            continue
        for a, b in zip(fast[1:], slow[1:]):
            assert float((a != b).float().mean()) < 1e-3
        assert bool(fast[3][3][truth > 0].float().mean() > 0.5)  # 4x too far: hidden far behind in every source
    with pytest.raises(ValueError, match="backend"):
        visible_source_costs(images[0], images[1:], warp, candidates, 0.08, backend="cuda")
