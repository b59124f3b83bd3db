"""Keep only real surface before fusion: a multi-view depth-consistency filter (COLMAP's fusion rule),
the prior's depth where it agrees with the splat, and fusion defaults measured on what survives.

Views are `mvsa_splat.meshing.fusion.DepthView`s (capture units, OpenCV camera, K at the depth's
resolution with +0.5 pixel centres); views may have different resolutions. The filter needs every
view at once, so all of them are held in memory: one H x W float32 depth per view (plus its image
and, for precomputed maps, its confidence).

Consistency: a pixel of view i is kept when at least ``min_views`` of its neighbour views agree
with it in the forward-backward check of :func:`mvsa.geometry.geometric_consistency` (lift with
i's depth, read the neighbour's depth at the nearest pixel, lift that and project back: back
within ``pixel_tolerance`` px, depth within ``relative_tolerance``). A splat floater in front of a
camera is seen by the neighbours, if at all, at other pixels in front of other surface, so it finds
no support; a true surface is confirmed by every neighbour that sees it. The neighbours of a view
are MVSAnywhere's own source views (:func:`mvsa.frames.select_all_sources`, scale-free): they favour
useful baselines over near-duplicates, which would confirm a floater from almost the same viewpoint.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch

from mvsa.frames import select_all_sources
from mvsa.geometry import geometric_consistency
from mvsa_splat.meshing.fusion import DepthView, FusionParams, clean_depth, fusion_params

CONFIDENT = 0.5
"""Precomputed maps: pixels at or above this confidence count as the surface for the defaults."""


class ConsistencyError(ValueError):
    """The consistency filter cannot run with these views and settings (the message says what to change)."""


@dataclass(frozen=True)
class ConsistencySettings:
    """How many neighbours must agree, and how closely."""

    min_views: int = 2
    """A pixel is kept when at least this many neighbour views agree (0 = filter off)."""
    neighbours: int = 8
    """How many neighbour views each view is checked against."""
    relative_tolerance: float = 0.01
    """Depths agree when they differ by less than this fraction of the view's depth."""
    pixel_tolerance: float = 1.0
    """The round trip must come back within this many pixels."""

    def check(self) -> None:
        if self.min_views < 0:
            raise ConsistencyError(f"--consistency-views {self.min_views}: must be >= 0 (0 turns the filter off)")
        if self.min_views > 0 and self.neighbours < self.min_views:
            raise ConsistencyError(
                f"--consistency-neighbours {self.neighbours} < --consistency-views {self.min_views}: "
                "no pixel could be kept; check against at least as many neighbours as must agree"
            )
        if self.relative_tolerance <= 0 or self.pixel_tolerance <= 0:
            raise ConsistencyError(
                f"--consistency-tol {self.relative_tolerance} and --consistency-px {self.pixel_tolerance} must be > 0"
            )


def neighbour_views(world_T_cams: np.ndarray, neighbours: int) -> list[list[int]]:
    """The neighbour views of every view: [N, 4, 4] camera-to-world poses -> N lists of indices."""
    count = min(int(neighbours), len(world_T_cams) - 1)
    return select_all_sources(np.asarray(world_T_cams, dtype=np.float64), num_sources=count, mode="scale_free")


def _tensors(view: DepthView) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    depth = torch.from_numpy(clean_depth(view.depth))[None]  # [1, H, W]
    K = torch.as_tensor(np.asarray(view.K, dtype=np.float32))  # [3, 3]
    pose = torch.as_tensor(np.asarray(view.world_T_cam, dtype=np.float64))  # [4, 4]
    return depth, K, pose


def support_counts(
    views: Sequence[DepthView], settings: ConsistencySettings, references: Sequence[DepthView] | None = None
) -> list[np.ndarray]:
    """How many neighbour views agree with each pixel: one [H, W] int array per view (0 where invalid).
    With ``references`` (one per view, same cameras), each pixel is checked against the neighbours'
    reference depths instead of their own (the prior's maps judging a rendered depth).

    :func:`mvsa.geometry.geometric_consistency` takes views at different resolutions, but its round
    trip goes through the neighbour's nearest pixel, which in a coarser neighbour is up to 0.7 of
    *its* pixels away: the pixel tolerance is therefore scaled by how much coarser the neighbour
    is (ratio of the focal lengths in pixels, at least 1), i.e. it is in pixels of the coarser view.
    """
    if len(views) < 2:
        raise ConsistencyError(f"the consistency filter needs at least 2 views, got {len(views)}; pass --consistency-views 0")
    neighbours_of = neighbour_views(np.stack([np.asarray(v.world_T_cam) for v in views]), settings.neighbours)
    if references is not None and len(references) != len(views):
        raise ConsistencyError(f"{len(references)} reference depth maps for {len(views)} views")
    tensors = [_tensors(v) for v in views]
    judges = tensors if references is None else [_tensors(v) for v in references]
    counts = []
    with torch.no_grad():
        for i, (depth, K, pose) in enumerate(tensors):
            count = torch.zeros(depth.shape[1:], dtype=torch.int32)  # [H, W]
            for j in neighbours_of[i]:
                depth_j, K_j, pose_j = judges[j]
                coarser = max(1.0, float(K[0, 0] / K_j[0, 0]), float(K[1, 1] / K_j[1, 1]))
                agree, _, _ = geometric_consistency(
                    depth, K, pose, depth_j, K_j, pose_j, settings.relative_tolerance, settings.pixel_tolerance * coarser
                )
                count += agree[0].to(torch.int32)
            counts.append(count.numpy())
    return counts


def filter_consistent(views: Sequence[DepthView], settings: ConsistencySettings) -> tuple[list[DepthView], dict]:
    """The views with the depth of unsupported pixels set to 0, and what was removed.

    Returns ``(views, stats)``; ``stats`` = ``{"valid_pixels", "removed_pixels", "removed_per_view"}``
    (pixel counts over all views). ``min_views == 0`` returns the views unchanged.
    """
    settings.check()
    valid = [int((clean_depth(v.depth) > 0).sum()) for v in views]
    if settings.min_views == 0:
        return list(views), {"valid_pixels": sum(valid), "removed_pixels": 0, "removed_per_view": [0] * len(views)}
    if len(views) < settings.min_views + 1:
        raise ConsistencyError(
            f"--consistency-views {settings.min_views} needs at least {settings.min_views + 1} views, got {len(views)}; "
            "use more views (--views) or lower --consistency-views (0 = off)"
        )
    kept_views, removed = [], []
    for view, count, before in zip(views, support_counts(views, settings), valid):
        depth = clean_depth(view.depth)
        kept = np.where(count >= settings.min_views, depth, np.float32(0.0))
        removed.append(before - int((kept > 0).sum()))
        kept_views.append(replace(view, depth=kept))
    return kept_views, {"valid_pixels": sum(valid), "removed_pixels": sum(removed), "removed_per_view": removed}


def keep_consistent_spread(
    views: Sequence[DepthView],
    spread_depths: Sequence[np.ndarray],  # [H, W] per view: the depth the spread filter removed, 0 elsewhere
    settings: ConsistencySettings,
) -> tuple[list[DepthView], list[np.ndarray], int]:
    """Give back the spread-filtered pixels that ``settings.min_views`` neighbour renders confirm.

    The spread filter drops a pixel whose render blends Gaussians at several depths; at an object's
    silhouette that blend is a depth no view agrees with, but on a thick, far surface (an outdoor
    background) the blend is still where every view puts the surface. The check runs on the views
    with their spread pixels restored, so a restored pixel may be confirmed by a neighbour's restored
    pixel. Returns ``(views, kept_masks, kept)``: the views with the confirmed pixels' depth back, one
    [H, W] bool mask per view of those pixels, and how many there were. ``min_views == 0`` keeps none.
    """
    settings.check()
    if settings.min_views == 0 or len(views) < settings.min_views + 1:
        return list(views), [np.zeros(np.shape(s), bool) for s in spread_depths], 0
    spreads = [clean_depth(s) for s in spread_depths]
    restored = [replace(v, depth=np.where(s > 0, s, clean_depth(v.depth)).astype(np.float32)) for v, s in zip(views, spreads)]
    out, masks, kept = [], [], 0
    for view, spread, count in zip(views, spreads, support_counts(restored, settings)):
        keep = (spread > 0) & (count >= settings.min_views)
        kept += int(keep.sum())
        masks.append(keep)
        out.append(replace(view, depth=np.where(keep, spread, clean_depth(view.depth)).astype(np.float32)))
    return out, masks, kept


def prior_where_agreeing(
    depth: np.ndarray,  # [H, W] the splat's surface depth, capture units, 0 = invalid
    prior: np.ndarray,  # [H, W] the prior's depth at the same pixels, capture units, 0 = invalid
    relative_tolerance: float,
    prefer_prior: np.ndarray | None = None,  # [H, W] bool: pixels where the prior wins even if they disagree
) -> tuple[np.ndarray, int]:
    """The prior's depth where both are valid and agree within ``relative_tolerance`` of the splat's
    depth, or where ``prefer_prior`` says so; the splat's elsewhere (never revives a pixel the splat
    has no depth at); and how many pixels took the prior's."""
    depth, prior = clean_depth(depth), clean_depth(prior)
    if depth.shape != prior.shape:
        raise ValueError(f"prior depth {prior.shape} and rendered depth {depth.shape} differ in size; resize the prior first")
    both = (depth > 0) & (prior > 0)
    take = both & (np.abs(prior - depth) <= relative_tolerance * depth)
    if prefer_prior is not None:
        if prefer_prior.shape != prior.shape:
            raise ValueError(f"prefer_prior {prefer_prior.shape} and prior depth {prior.shape} differ in size")
        take |= both & prefer_prior
    return np.where(take, prior, depth).astype(np.float32), int(take.sum())


def prior_wins_vote(
    views: Sequence[DepthView],  # the splat's filtered surface depth per view
    priors: Sequence[np.ndarray | None],  # [H, W] the prior's depth per view at the same pixels, None = no map
    settings: ConsistencySettings,
) -> list[np.ndarray]:
    """Where the splat's depth and the prior's disagree, which one the neighbours' maps back: one
    [H, W] bool mask per view, True where the prior's depth agrees with more neighbour priors than the
    splat's does (ties keep the splat).

    The neighbours' maps are an independent judge for both: every render of a splat agrees with every
    other, and a map with per-pixel noise agrees with its neighbours less often than a smooth surface
    near the truth does, while a map whose confident surface the other views confirm beats a splat
    that settled a few per cent away from it."""
    settings.check()
    shapes = [np.shape(clean_depth(v.depth)) for v in views]
    prior_views = [replace(v, depth=clean_depth(p) if p is not None else np.zeros(shape, np.float32))
                   for v, p, shape in zip(views, priors, shapes)]
    if len(views) < 2:
        return [np.zeros(shape, bool) for shape in shapes]
    for_splat = support_counts(views, settings, references=prior_views)
    for_prior = support_counts(prior_views, settings)
    return [(p > s) & (clean_depth(v.depth) > 0) for v, s, p in zip(views, for_splat, for_prior)]


def prior_where_dropped(
    depth: np.ndarray,  # [H, W] the splat's surface depth after the filters, capture units, 0 = invalid
    dropped: np.ndarray,  # [H, W] bool: pixels the alpha / spread filters took the splat's depth from
    prior: np.ndarray,  # [H, W] the prior's depth at the same pixels, capture units, 0 = invalid (or unconfident)
    fallback: np.ndarray | None = None,  # [H, W] depth to keep where the prior has none, 0 = none
) -> tuple[np.ndarray, int]:
    """The prior's depth at the pixels where the splat's render is no single surface (``dropped``),
    the splat's elsewhere, and ``fallback`` at dropped pixels the prior cannot fill (the splat's own
    depth there, when a filter took it only because a better one might be found); and how many
    pixels took the prior's."""
    depth, prior = clean_depth(depth), clean_depth(prior)
    if depth.shape != prior.shape or dropped.shape != depth.shape:
        raise ValueError(f"prior depth {prior.shape}, mask {dropped.shape} and rendered depth {depth.shape} differ in size")
    fill = dropped & (prior > 0)
    filled = np.where(fill, prior, depth)
    if fallback is not None:
        fallback = clean_depth(fallback)
        if fallback.shape != depth.shape:
            raise ValueError(f"fallback depth {fallback.shape} and rendered depth {depth.shape} differ in size")
        filled = np.where(dropped & ~fill & (fallback > 0), fallback, filled)
    return filled.astype(np.float32), int(fill.sum())


def surface_depths(views: Sequence[DepthView]) -> np.ndarray:
    """The depths that describe the confident surface, over all views (1-D): the valid (already
    filtered) depths, and where a view carries a confidence map only those at >= CONFIDENT."""
    parts = []
    for view in views:
        depth = clean_depth(view.depth)  # [H, W]
        keep = depth > 0
        if view.confidence is not None:
            keep &= np.asarray(view.confidence) >= CONFIDENT
        parts.append(depth[keep])
    return np.concatenate(parts) if parts else np.zeros(0, np.float32)


def surface_fusion_params(
    views: Sequence[DepthView],
    voxel_size: float | None,
    sdf_trunc: float | None,
    max_depth: float | None,
    metres_per_unit: float | None,
) -> tuple[FusionParams, dict]:
    """Fusion parameters whose defaults come from the confident surface (:func:`surface_depths`).

    With a known ``metres_per_unit`` the paper's metric values stay. Otherwise voxel = median surface
    depth / 50 (the paper's ratio, 4 cm at ScanNet's 2 m) and max depth = a margin over the 98 %
    quantile of the surface depths. The median-depth rule is kept for the voxel rather than the
    extent of the points: a depth map resolves detail in proportion to its depth (the pixel
    footprint), not to the size of the scene, so a large scene seen from close stays fine. Both
    statistics are taken after the filters, so a background or floaters seen by one view, which
    the filters remove, cannot move them. Returns ``(params, {"surface_pixels", "median", "far"})``.
    """
    depths = surface_depths(views)
    stats: dict = {"surface_pixels": int(depths.size)}
    median = far = None
    if depths.size:
        median, far = (float(q) for q in np.quantile(depths, [0.5, 0.98]))
        stats.update(median=median, far=far)
    return fusion_params(voxel_size, sdf_trunc, max_depth, metres_per_unit, median, far_depth=far), stats
