"""The multi-view consistency filter and the surface-based fusion defaults, on analytic depth maps
of a square plane seen from five cameras (one with a planted floater, one with a far background)."""

from __future__ import annotations

import numpy as np
import pytest

from mvsa.camera import camera_rays, resize_intrinsics
from mvsa.geometry import look_at
from mvsa_splat.meshing.consistency import (
    ConsistencyError,
    ConsistencySettings,
    filter_consistent,
    keep_consistent_spread,
    prior_where_agreeing,
    prior_wins_vote,
    prior_where_dropped,
    surface_fusion_params,
)
from mvsa_splat.meshing.fusion import DepthView

WIDTH, HEIGHT = 64, 48
K = np.array([[50.0, 0.0, WIDTH / 2], [0.0, 50.0, HEIGHT / 2], [0.0, 0.0, 1.0]])
PLANE_HALF_SIZE = 1.2  # the plane z = 0, |x|, |y| <= 1.2; the cameras see past its edges


def plane_depth(world_T_cam: np.ndarray, K_view: np.ndarray, height: int, width: int) -> np.ndarray:
    """[H, W] z-depth of the square plane, 0 where a ray misses it."""
    rays = camera_rays(K_view, height, width) @ world_T_cam[:3, :3].T  # [H, W, 3], camera z = 1
    origin = world_T_cam[:3, 3]
    t = -origin[2] / rays[..., 2]  # ray parameter = z-depth, as the rays have camera z = 1
    hit = origin + t[..., None] * rays
    on_plane = (t > 0) & (np.abs(hit[..., 0]) <= PLANE_HALF_SIZE) & (np.abs(hit[..., 1]) <= PLANE_HALF_SIZE)
    return np.where(on_plane, t, 0.0).astype(np.float32)


def plane_views(count: int = 5, half_resolution: tuple[int, ...] = ()) -> list[DepthView]:
    views = []
    for i in range(count):
        angle = 2 * np.pi * i / count
        eye = np.array([0.5 * np.cos(angle), 0.5 * np.sin(angle), 3.0 + 0.1 * i])
        pose = look_at(eye, np.array([0.1 * np.cos(angle), 0.0, 0.0]), up=(0.0, 1.0, 0.0))
        height, width = (HEIGHT // 2, WIDTH // 2) if i in half_resolution else (HEIGHT, WIDTH)
        K_view = resize_intrinsics(K, (HEIGHT, WIDTH), (height, width))
        views.append(DepthView(plane_depth(pose, K_view, height, width), K_view, pose, name=f"view {i}"))
    return views


def plant_floater(view: DepthView, radius: float = 6.0) -> np.ndarray:
    """A blob at 60 % of the plane's depth around the image centre; returns its [H, W] mask."""
    rows, cols = np.mgrid[:HEIGHT, :WIDTH]
    blob = (rows - HEIGHT / 2) ** 2 + (cols - WIDTH / 2) ** 2 <= radius**2
    assert (view.depth[blob] > 0).all()
    view.depth[blob] *= 0.6
    return blob


def test_the_filter_removes_a_floater_and_keeps_the_surface():
    views = plane_views()
    floater = plant_floater(views[0])
    kept, stats = filter_consistent(views, ConsistencySettings(min_views=2))
    assert not (kept[0].depth[floater] > 0).any(), "floater pixels survived"
    surface = [(v.depth > 0) & ~(floater if i == 0 else False) for i, v in enumerate(views)]
    kept_surface = sum(int(((k.depth > 0) & s).sum()) for k, s in zip(kept, surface))
    total_surface = sum(int(s.sum()) for s in surface)
    print(f"kept {kept_surface / total_surface:.3f} of the surface; removed {stats['removed_pixels']} pixels")
    assert kept_surface >= 0.95 * total_surface
    for before, after, mask in zip(views, kept, surface):  # kept pixels keep their depth
        np.testing.assert_array_equal(after.depth[after.depth > 0], before.depth[after.depth > 0])
    assert stats["removed_pixels"] == stats["valid_pixels"] - sum(int((k.depth > 0).sum()) for k in kept)


def test_the_filter_handles_views_at_different_resolutions():
    views = plane_views(half_resolution=(1, 3))
    kept, _ = filter_consistent(views, ConsistencySettings(min_views=2))
    for before, after in zip(views, kept):
        assert (after.depth > 0).sum() >= 0.95 * (before.depth > 0).sum(), after.name


def test_zero_consistency_views_removes_nothing():
    views = plane_views()
    plant_floater(views[0])
    kept, stats = filter_consistent(views, ConsistencySettings(min_views=0))
    assert stats["removed_pixels"] == 0
    for before, after in zip(views, kept):
        np.testing.assert_array_equal(after.depth, before.depth)


def test_defaults_come_from_the_surface_not_a_far_background():
    clean = plane_views()
    with_background = plane_views()
    background = with_background[4].depth == 0
    with_background[4].depth[background] = 10.0 * float(np.median(clean[4].depth[clean[4].depth > 0]))
    settings = ConsistencySettings(min_views=2)
    params, stats = surface_fusion_params(filter_consistent(clean, settings)[0], None, None, None, None)
    params_bg, stats_bg = surface_fusion_params(filter_consistent(with_background, settings)[0], None, None, None, None)
    assert params_bg.voxel_size == pytest.approx(params.voxel_size, rel=1e-6)
    assert params_bg.max_depth == pytest.approx(params.max_depth, rel=1e-6)
    assert stats_bg["surface_pixels"] == stats["surface_pixels"]
    assert 3.0 < params.max_depth < 5.0  # the plane lies 3.0-3.4 in front of the cameras
    # unfiltered, the background moves the max depth: the filter is what protects the defaults
    unfiltered, _ = surface_fusion_params(with_background, None, None, None, None)
    assert unfiltered.max_depth > 2 * params.max_depth


def test_confident_pixels_only_set_the_defaults():
    views = plane_views()
    far = views[2].depth > 0
    views[2].depth[far] *= 10.0  # a wrong map, but the precompute said so
    views[2].confidence = np.where(far, 0.1, 1.0).astype(np.float32)
    params, _ = surface_fusion_params(views, None, None, None, None)
    assert params.max_depth < 5.0
    metric, _ = surface_fusion_params(views, None, None, None, metres_per_unit=1.0)
    assert metric.voxel_size == pytest.approx(0.04) and metric.max_depth == pytest.approx(3.5)


def test_prior_replaces_the_splat_only_where_they_agree():
    splat = np.array([[2.0, 2.0, 0.0, 3.0]], np.float32)
    prior = np.array([[2.02, 2.5, 2.0, 0.0]], np.float32)
    fused, used = prior_where_agreeing(splat, prior, relative_tolerance=0.02)
    np.testing.assert_allclose(fused, [[2.02, 2.0, 0.0, 3.0]])
    assert used == 1
    with pytest.raises(ValueError, match="resize the prior"):
        prior_where_agreeing(splat, prior[:, :3], 0.02)


def test_the_prior_wins_where_it_is_preferred():
    splat = np.array([[2.0, 2.0, 2.0, 0.0]], np.float32)
    prior = np.array([[2.5, 2.5, 2.02, 2.0]], np.float32)
    prefer = np.array([[True, False, False, True]])
    fused, used = prior_where_agreeing(splat, prior, 0.02, prefer)
    # preferred and disagreeing: the prior; not preferred: the splat unless they agree; no splat depth: stays empty
    np.testing.assert_allclose(fused, [[2.5, 2.0, 2.02, 0.0]])
    assert used == 2
    with pytest.raises(ValueError, match="prefer_prior"):
        prior_where_agreeing(splat, prior, 0.02, prefer[:, :2])


def test_the_vote_backs_whichever_depth_the_neighbour_maps_confirm():
    truth = plane_views()
    priors = [v.depth.copy() for v in truth]
    splats = plane_views()
    off = plant_floater(splats[0], radius=8.0)  # a floater stands in for any wrong splat surface
    rng = np.random.default_rng(0)
    noisy = rng.random(priors[1].shape) < 0.5
    priors[1] = np.where(noisy, priors[1] * (1 + rng.choice([-0.05, 0.05], priors[1].shape)), priors[1]).astype(np.float32)
    settings = ConsistencySettings(min_views=1, neighbours=4, relative_tolerance=0.01)
    wins = prior_wins_vote(splats, priors, settings)
    # the true map beats the splat's wrong patch; where both are right, nothing changes hands
    assert wins[0][off].mean() > 0.95 and not wins[0][~off].any()
    # a map with per-pixel noise never beats a splat on the true surface
    assert not wins[1].any()
    none = prior_wins_vote(splats, [None] * len(splats), settings)
    assert not any(m.any() for m in none)


def test_prior_fills_only_the_pixels_the_splat_filters_dropped():
    splat = np.array([[2.0, 0.0, 0.0, 3.0]], np.float32)  # pixels 1 and 2 dropped (spread / alpha), 3 kept
    dropped = np.array([[False, True, True, False]])
    prior = np.array([[2.5, 2.2, 0.0, 3.3]], np.float32)  # no prior at pixel 2
    fused, used = prior_where_dropped(splat, dropped, prior)
    np.testing.assert_allclose(fused, [[2.0, 2.2, 0.0, 3.0]])  # kept pixels stay the splat's, even where they differ
    assert used == 1
    with pytest.raises(ValueError, match="differ in size"):
        prior_where_dropped(splat, dropped[:, :3], prior)


def test_dropped_pixels_the_prior_cannot_fill_keep_the_fallback_depth():
    splat = np.array([[2.0, 0.0, 0.0, 0.0]], np.float32)
    dropped = np.array([[False, True, True, True]])
    prior = np.array([[2.5, 2.2, 0.0, 0.0]], np.float32)  # unconfident (0) at pixels 2 and 3
    fallback = np.array([[9.0, 4.0, 2.4, 0.0]], np.float32)  # the splat's own depth at pixels 1, 2 (spread)
    fused, used = prior_where_dropped(splat, dropped, prior, fallback=fallback)
    np.testing.assert_allclose(fused, [[2.0, 2.2, 2.4, 0.0]])  # kept pixel 0 and filled pixel 1 ignore the fallback
    assert used == 1
    with pytest.raises(ValueError, match="fallback"):
        prior_where_dropped(splat, dropped, prior, fallback=fallback[:, :3])


def _one_view(depth: np.ndarray) -> DepthView:
    K = np.array([[10.0, 0.0, 2.0], [0.0, 10.0, 0.5], [0.0, 0.0, 1.0]])
    return DepthView(depth.astype(np.float32), K, np.eye(4), np.zeros(depth.shape + (3,), np.uint8), "v")


def test_fill_agree_takes_the_prior_where_it_agrees_and_where_the_splat_was_dropped():
    from mvsa_splat.meshing.extract import _with_prior

    splat = np.array([[2.0, 2.0, 0.0, 0.0]], np.float32)  # pixels 2 (spread) and 3 (alpha) dropped
    dropped = np.array([[False, False, True, True]])
    spread_depth = np.array([[0.0, 0.0, 2.6, 0.0]], np.float32)
    prior = np.array([[2.03, 2.5, 2.2, 3.0]], np.float32)
    confidence = np.array([[0.9, 0.9, 0.1, 0.9]], np.float32)
    depths, counts = {}, {}
    for mode, min_confidence in (("fill", 0.0), ("agree", 0.0), ("fill-agree", 0.0), ("fill-agree", 0.5)):
        (view,), used = _with_prior([_one_view(splat)], [(prior, confidence)], [dropped], [spread_depth],
                                    mode, tolerance=0.02, min_confidence=min_confidence)
        depths[mode, min_confidence], counts[mode, min_confidence] = view.depth[0].tolist(), used
    # the pixels that took the prior's depth: filled, agreeing, both
    assert counts == {("fill", 0.0): 2, ("agree", 0.0): 1, ("fill-agree", 0.0): 3, ("fill-agree", 0.5): 2}
    np.testing.assert_allclose(depths["fill", 0.0], [2.0, 2.0, 2.2, 3.0])
    np.testing.assert_allclose(depths["agree", 0.0], [2.03, 2.0, 0.0, 0.0])
    np.testing.assert_allclose(depths["fill-agree", 0.0], [2.03, 2.0, 2.2, 3.0])
    # below the confidence the spread pixel keeps the splat's depth; the confident alpha hole is filled
    np.testing.assert_allclose(depths["fill-agree", 0.5], [2.03, 2.0, 2.6, 3.0])


def test_spread_pixels_come_back_only_where_the_neighbours_agree():
    """Two patches the spread filter dropped: one at the plane's true depth (a thick but consistent
    surface), one at a blend of the plane and a foreground (no view sees anything there)."""
    views = plane_views()
    rows, cols = np.mgrid[:HEIGHT, :WIDTH]
    true_patch = (np.abs(rows - HEIGHT / 2) <= 4) & (np.abs(cols - WIDTH / 2 + 10) <= 4)
    blend_patch = (np.abs(rows - HEIGHT / 2) <= 4) & (np.abs(cols - WIDTH / 2 - 10) <= 4)
    spread = np.zeros((HEIGHT, WIDTH), np.float32)
    spread[true_patch] = views[0].depth[true_patch]
    spread[blend_patch] = 0.8 * views[0].depth[blend_patch]
    views[0].depth[true_patch | blend_patch] = 0.0
    spread_depths = [spread] + [np.zeros_like(v.depth) for v in views[1:]]
    kept_views, masks, kept = keep_consistent_spread(views, spread_depths, ConsistencySettings(min_views=2))
    assert masks[0][true_patch].mean() > 0.9 and not masks[0][blend_patch].any()
    assert kept == int(masks[0].sum()) and not any(m.any() for m in masks[1:])
    np.testing.assert_array_equal(kept_views[0].depth[masks[0]], spread[masks[0]])
    assert (kept_views[0].depth[blend_patch] == 0).all()
    for before, after in zip(views[1:], kept_views[1:]):
        np.testing.assert_array_equal(before.depth, after.depth)
    off_views, off_masks, off = keep_consistent_spread(views, spread_depths, ConsistencySettings(min_views=0))
    assert off == 0 and (off_views[0].depth[true_patch] == 0).all()


def test_bad_settings_are_named():
    views = plane_views(count=2)
    with pytest.raises(ConsistencyError, match="needs at least 3 views"):
        filter_consistent(views, ConsistencySettings(min_views=2))
    with pytest.raises(ConsistencyError, match="--consistency-neighbours"):
        filter_consistent(plane_views(), ConsistencySettings(min_views=3, neighbours=2))
    with pytest.raises(ConsistencyError, match="--consistency-views"):
        filter_consistent(views, ConsistencySettings(min_views=-1))


def test_mesh_from_depths_filters_a_planted_floater_and_records_it(tmp_path):
    """`mvsa_splat mesh --from-depths` end to end: true depths of a synthetic room with a floater
    planted in one map; the sidecar names the settings and how many pixels each filter removed."""
    import json

    from mvsa_splat.captures import load_capture
    from mvsa_splat.captures.synthetic.synth import synthesize_capture
    from mvsa_splat.meshing.extract import MeshConfig, run

    root = tmp_path / "room"
    synthesize_capture(root, scene="room", views=12, width=64, height=48, seed=0, points=100, colmap=False)
    capture = load_capture(root)
    (root / "mvsa" / "depth").mkdir(parents=True)
    for frame in capture.frames:
        np.save(root / "mvsa" / "depth" / f"{frame.stem}.npy", capture.ground_truth.load_depth(frame.stem))

    def mesh(views: int | None, name: str) -> dict:
        out = run(MeshConfig(from_depths=root / "mvsa", consistency_views=views, max_depth=10.0, output=tmp_path / f"{name}.ply"))
        return json.loads(out.with_name(out.name + ".json").read_text())

    # 12 views around a room: many pixels are seen by one other view only, so one agreeing view is asked for
    clean = mesh(1, "clean")
    first = root / "mvsa" / "depth" / f"{capture.frames[0].stem}.npy"
    depth = np.load(first)
    floater = np.zeros(depth.shape, bool)
    floater[18:30, 26:38] = depth[18:30, 26:38] > 0
    np.save(first, np.where(floater, 0.5 * depth, depth).astype(np.float32))
    filtered, unfiltered = mesh(1, "filtered"), mesh(None, "unfiltered")  # maps default to no filter
    assert filtered["settings"]["consistency_views"] == 1 and unfiltered["settings"]["consistency_views"] == 0
    assert unfiltered["filters"]["removed_by_consistency"] == 0
    removed = filtered["filters"]["removed_by_consistency"]
    print(f"removed {removed} of {filtered['filters']['depth_pixels']} pixels; clean maps {clean['filters']['removed_by_consistency']}")
    assert removed - clean["filters"]["removed_by_consistency"] >= 0.9 * floater.sum()
    assert removed <= 0.3 * filtered["filters"]["depth_pixels"]
    assert filtered["filters"]["fused_pixels"] == filtered["filters"]["depth_pixels"] - removed
    assert filtered["triangles"] > 1000 and filtered["max_depth"] == 10.0
    assert "median depth" in filtered["how"]  # --defaults surface, although the capture is metric
    assert filtered["surface"]["surface_pixels"] == filtered["filters"]["fused_pixels"]


def test_rendered_surface_depth_is_fused_and_the_expected_depth_is_the_noted_fallback():
    import torch

    from mvsa_splat.meshing.extract import MeshError, _fused_depth

    surface, expected = torch.full((4, 5, 1), 2.0), torch.full((4, 5, 1), 3.0)
    notes: set[str] = set()
    assert _fused_depth({"surface_depth": surface, "depth": expected}, "surface", None, notes)[1] == "surface_depth"
    assert _fused_depth({"surface_depth": surface, "depth": expected}, "expected", None, notes)[1] == "depth" and not notes
    depth, key = _fused_depth({"depth": expected}, "surface", None, notes)
    assert key == "depth" and torch.equal(depth, expected) and any("surface_depth" in note for note in notes)
    with pytest.raises(MeshError, match="renders no depth"):
        _fused_depth({"rgb": surface}, "expected", None, notes)


def test_prior_depth_is_read_at_the_render_size(tmp_path):
    from mvsa_splat.meshing.extract import _prior_depth
    from mvsa_splat.precompute.maps_folder import MapsFolder

    maps = MapsFolder(tmp_path / "mvsa")
    depth = np.arange(48 * 64, dtype=np.float32).reshape(48, 64)
    maps.save_depth("frame_00000", depth)
    half, confidence = _prior_depth(maps, "frame_00000", (24, 32))
    np.testing.assert_array_equal(half, depth[1::2, 1::2])  # the map pixel under each render pixel's centre
    assert confidence is None  # no confidence map saved
    maps.save_confidence("frame_00000", depth / depth.max())
    _, confidence = _prior_depth(maps, "frame_00000", (24, 32))
    np.testing.assert_array_equal(confidence, (depth / depth.max())[1::2, 1::2])
    assert _prior_depth(maps, "frame_00001", (24, 32)) is None
