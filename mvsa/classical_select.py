"""Choosing each pixel's depth among plane hypotheses and the sweep, for :mod:`mvsa.classical`.

Every pixel has a few *candidate* depths (``K`` slots): the plane its segment's nearest inlier
gave it, each plane fitted in its own segment, the planes of each adjacent segment (a wall
that continues behind an object, a face whose own fit failed) and the sweep's depth. Each slot is a
depth map; each is scored with the same multi-view photometric cost (truncated colour difference to
the sources, mean of the best ``top_k`` sources that see the point, so occluded sources do not count),
aggregated two ways (segment-based stereo, after Klaus et al. 2006):

- over the segment's **boundary band** (pixels near an image edge): a wrong plane moves the face's
  outline off the face in the other views, so its colours stop matching there, while inside a
  uniform face every depth matches (the interior would only add noise). This part is taken per source
  first (``segment_costs``: the band mean in each source, then the mean of the best half of the sources):
  per pixel, almost any plane finds two sources where a uniform face stays on itself, while a wrong plane
  moves the outline in most sources at once;
- over a **window** around the pixel, which separates hypotheses near edges and in texture.

The pixel takes the plane slot with the lowest sum, unless the sweep's own pixel cost beats that plane's
by more than ``sweep_penalty`` (the sweep's own segment term is meaningless: on the band its depths
are the seeds), so ties on uniform faces go to the planes and textured non-planar detail to the sweep.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mvsa.camera import camera_rays
from mvsa.geometry import sample_image
from mvsa.numba_kernels import compiled_or_none

__all__ = ["candidate_table", "colour_cost", "depth_warp", "segment_costs", "select_depth", "source_costs",
           "visible_source_costs"]


def candidate_table(plane_ok: torch.Tensor, segments: torch.Tensor, rounds: int, max_neighbours: int,
                    offsets: tuple[int, ...] = (2, 5), shared_rounds: int | None = None) -> torch.Tensor:
    """[S, C] plane ids (round * S + segment; -1 = none): the segment's own planes, then its neighbours' planes.

    ``plane_ok`` [rounds * S] bool; ``segments`` [h, w] (-1 = none). Neighbours are segments met at
    ``offsets`` pixels to the right or below, ordered by how often (the length of the shared edge) times
    (shared rounds - round): a neighbour's first plane before its later ones. Only the first ``shared_rounds``
    rounds (None: all) are offered to the neighbours.
    """
    device = segments.device
    num_segments = plane_ok.numel() // rounds
    seg = torch.arange(num_segments, device=device)
    own_seg = seg.repeat(rounds)
    own_plane = torch.arange(rounds * num_segments, device=device)
    keep = plane_ok
    entries_seg, entries_plane = [own_seg[keep]], [own_plane[keep]]
    entries_prio = [torch.full_like(own_seg[keep], 1 << 40) - own_plane[keep] // max(num_segments, 1)]
    pairs = []
    for off in offsets:
        for a, b in ((segments[:, :-off], segments[:, off:]), (segments[:-off], segments[off:])):
            differ = (a != b) & (a >= 0) & (b >= 0)
            pairs += [torch.stack((a[differ], b[differ]), 1), torch.stack((b[differ], a[differ]), 1)]
    if pairs:
        pairs = torch.cat(pairs)
        keys, counts = torch.unique(pairs[:, 0] * num_segments + pairs[:, 1], return_counts=True)
        a, b = keys // num_segments, keys % num_segments
        shared = rounds if shared_rounds is None else shared_rounds
        for r in range(shared):  # the neighbour's planes, its first plane first
            ok = plane_ok[r * num_segments + b]
            entries_seg.append(a[ok])
            entries_plane.append(r * num_segments + b[ok])
            entries_prio.append(counts[ok] * (shared - r))
    seg_e, plane_e, prio_e = torch.cat(entries_seg), torch.cat(entries_plane), torch.cat(entries_prio)
    order = torch.argsort(prio_e, descending=True, stable=True)
    order = order[torch.argsort(seg_e[order], stable=True)]
    seg_e, plane_e = seg_e[order], plane_e[order]
    count = torch.bincount(seg_e, minlength=num_segments)
    start = torch.cumsum(count, 0) - count
    rank = torch.arange(len(seg_e), device=device) - start[seg_e]
    width = rounds + max_neighbours
    table = torch.full((num_segments, width), -1, dtype=torch.long, device=device)
    fits = rank < width
    table[seg_e[fits], rank[fits]] = plane_e[fits]
    return table


def depth_warp(K: torch.Tensor, src_K: torch.Tensor, world_T_cam: torch.Tensor, src_world_T_cam: torch.Tensor,
               height: int, width: int, unit: float, dtype: torch.dtype = torch.float32
               ) -> tuple[torch.Tensor, torch.Tensor, float]:
    """The depth-independent parts of reference-to-source warping, computed once per view:
    ``p_src ~ (depth / unit) * A + b / unit`` (homogeneous +0.5 source pixels; A [M, h, w, 3], b / unit [M, 3],
    computed in float64 and returned in ``dtype``). Dividing by a scene ``unit`` (e.g. the median depth) keeps
    float32 warps identical for a scene x37, so ties break the same way at any scale."""
    f64 = torch.float64
    src_T_ref = torch.linalg.inv(src_world_T_cam.to(f64)) @ world_T_cam.to(f64)[None]  # [M, 4, 4]
    rays = camera_rays(K.to(f64), height, width)  # [h, w, 3], z = 1
    KR = src_K.to(f64) @ src_T_ref[:, :3, :3]  # [M, 3, 3]
    A = torch.einsum("mij,hwj->mhwi", KR, rays)
    b = (src_K.to(f64) @ src_T_ref[:, :3, 3:])[..., 0] / unit
    return A.to(dtype), b.to(dtype), unit


def source_costs(image: torch.Tensor, src_images: torch.Tensor, warp: tuple[torch.Tensor, torch.Tensor, float],
                 depth: torch.Tensor, truncation: float, src_depths: torch.Tensor | None = None,
                 rel_tol: float = 0.03) -> torch.Tensor:
    """[M, h, w] photometric cost of a depth map per source: the max-channel |colour difference| truncated at
    ``truncation``; NaN where that source does not see the point, inf where the depth is invalid. ``warp`` from
    :func:`depth_warp`.

    ``src_depths`` [M, hs, ws] (the sources' own depths on their images' grid, 0 = none): a source whose depth at
    the point is nearer than the point by more than ``rel_tol`` (relative) sees an occluder there, and its colour
    says nothing about the point either (NaN); :func:`visible_source_costs` also returns the sources' votes and
    the points hidden far behind in every source."""
    return visible_source_costs(image, src_images, warp, depth[None], truncation, src_depths, rel_tol)[0][0]


def visible_source_costs(image: torch.Tensor, src_images: torch.Tensor, warp: tuple[torch.Tensor, torch.Tensor, float],
                         depths: torch.Tensor, truncation: float, src_depths: torch.Tensor | None = None,
                         rel_tol: float = 0.03, far_ratio: float = 0.3, backend: str = "auto"
                         ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]:
    """:func:`source_costs` of every candidate depth map ``depths`` [K, h, w] -> ``[K, M, h, w]``, and with
    ``src_depths`` the sources' votes on each point as :func:`mvsa.classical_consistency.visibility_votes` counts
    them (``agree``, ``against``: [K, h, w] int32) and ``hidden_all`` [K, h, w] bool, the points that no source
    sees and at least one sees a surface in front of, nearer than ``far_ratio`` x their depth (None, None, None
    without): one projection per candidate and source serves the colours, the occlusion test and the votes.
    ``backend``: "auto" (the numba kernel of mvsa.classical_fused on CPU tensors where it is installed, else
    PyTorch), "numba" or "torch"; they agree to float32 rounding."""
    if backend not in ("auto", "numba", "torch"):
        raise ValueError(f"backend must be 'auto', 'numba' or 'torch', not {backend!r}")
    A, b, unit = warp
    fused = _fused_costs() if backend != "torch" and image.device.type == "cpu" else None
    if backend == "numba" and fused is None:
        raise RuntimeError("backend='numba' but numba is not installed or its kernel does not compile here")
    if fused is not None:
        return _visible_costs_numba(fused, image, src_images, warp, depths, truncation, src_depths, rel_tol, far_ratio)
    clean = None
    if src_depths is not None:
        scale = torch.tensor([src_depths.shape[-1] / src_images.shape[-1], src_depths.shape[-2] / src_images.shape[-2]],
                             dtype=A.dtype, device=A.device)
        clean = torch.where(torch.isfinite(src_depths) & (src_depths > 0), src_depths, 0.0).to(A.dtype) / unit
        agree = torch.zeros(depths.shape, dtype=torch.int32, device=depths.device)
        against = torch.zeros_like(agree)
        hidden_all = torch.zeros(depths.shape, dtype=torch.bool, device=depths.device)
    costs = []
    for k, depth in enumerate(depths):
        valid = depth > 0
        safe = (torch.where(valid, depth, torch.full_like(depth, unit)).double() / unit).float()
        p = safe[None, ..., None] * A + b[:, None, None, :]  # [M, h, w, 3]
        z = p[..., 2]
        uv = p[..., :2] / torch.where(z > 1e-9, z, torch.ones_like(z))[..., None]
        warped, inside = sample_image(src_images, uv)  # [M, 3, h, w], [M, h, w]
        diff = (warped - image[None]).abs().amax(1).clamp_max(truncation)  # [M, h, w]
        seen = inside & (z > 0)
        if clean is not None:
            measured, _ = sample_image(clean, uv * scale, mode="nearest")  # [M, h, w], in units of the warp
            usable = seen & valid[None] & (measured > 0)
            hidden = usable & (measured < (1.0 - rel_tol) * z)
            hidden_far = usable & (measured < far_ratio * z)
            seen = seen & ~hidden
            agree[k] = (usable & ((measured - z).abs() < rel_tol * z)).sum(0, dtype=torch.int32)
            against[k] = (usable & (measured > (1.0 + rel_tol) * z)).sum(0, dtype=torch.int32)
            hidden_all[k] = ~seen.any(0) & hidden_far.any(0)
        diff = torch.where(seen, diff, torch.full_like(diff, float("nan")))
        costs.append(torch.where(valid[None], diff, torch.full_like(diff, float("inf"))))
    if clean is None:
        return torch.stack(costs), None, None, None
    return torch.stack(costs), agree, against, hidden_all


@compiled_or_none
def _fused_costs():
    """mvsa.classical_fused.visible_costs when numba imports and compiles here, else None."""
    import numpy as np

    from mvsa.classical_fused import visible_costs

    f32 = np.float32
    visible_costs(np.zeros((3, 1, 1), f32), np.zeros((1, 3, 1, 1), f32), np.ones((1, 1, 1, 3), f32),
                  np.zeros((1, 3), f32), np.ones((1, 1, 1), f32), np.zeros((1, 1, 1), f32), True, 0.08, 0.03, 0.5,
                  np.empty((1, 1, 1, 1), f32), np.empty((1, 1, 1), np.int32), np.empty((1, 1, 1), np.int32),
                  np.empty((1, 1, 1), np.bool_))
    return visible_costs


def _visible_costs_numba(kernel, image, src_images, warp, depths, truncation, src_depths, rel_tol, far_ratio):
    A, b, unit = warp
    num, h, w = depths.shape
    num_src = src_images.shape[0]
    scaled = torch.where(depths > 0, depths.double() / unit, torch.zeros_like(depths, dtype=torch.float64)).float()
    votes = src_depths is not None
    if votes:
        clean = (torch.where(torch.isfinite(src_depths) & (src_depths > 0), src_depths, 0.0).double() / unit).float()
    else:
        clean = torch.zeros(num_src, 1, 1)
    out = torch.empty(num, num_src, h, w, dtype=torch.float32)
    agree = torch.empty(num, h, w, dtype=torch.int32)
    against = torch.empty_like(agree)
    hidden_all = torch.empty(num, h, w, dtype=torch.bool)
    kernel(image.float().contiguous().numpy(), src_images.float().contiguous().numpy(), A.float().contiguous().numpy(),
           b.float().contiguous().numpy(), scaled.contiguous().numpy(), clean.contiguous().numpy(), votes,
           float(truncation), float(rel_tol), float(far_ratio), out.numpy(), agree.numpy(), against.numpy(),
           hidden_all.numpy())
    if not votes:
        return out, None, None, None
    return out, agree, against, hidden_all


def colour_cost(per_source: torch.Tensor, truncation: float, top_k: int) -> torch.Tensor:
    """[h, w] photometric cost of a depth map from its :func:`source_costs` ``per_source`` [M, h, w]: the mean of
    the ``top_k`` lowest among the sources that see the point (occluded sources are left out); NaN where none
    sees it, inf where the depth is invalid."""
    diff = per_source
    valid = ~torch.isinf(diff[0])
    # a source that does not see the point says nothing about it: leave it out of the best top_k
    diff = torch.where(torch.isfinite(diff), diff, torch.full_like(diff, 2.0 * truncation))
    best = diff.topk(min(top_k, diff.shape[0]), dim=0, largest=False).values  # [k, h, w]
    usable = best <= truncation
    count = usable.sum(0)
    cost = torch.where(usable, best, torch.zeros_like(best)).sum(0) / count.clamp_min(1)
    # no source sees it: no evidence either way (NaN), which the means below leave out
    cost = torch.where(count > 0, cost, torch.full_like(cost, float("nan")))
    return torch.where(valid, cost, torch.full_like(cost, float("inf")))


def segment_costs(per_source: torch.Tensor, segments: torch.Tensor, band: torch.Tensor, invalid_cost: float,
                  keep_fraction: float = 0.5, min_seen: float = 0.5) -> torch.Tensor:
    """[K, S] cost of each slot's depths over each segment's edge band, aggregated per source first.

    ``per_source`` [K, M, h, w] from :func:`source_costs`. Per slot, segment and source: the mean cost over the
    band pixels that source sees (a pixel without a depth in the slot counts as ``invalid_cost``); a source
    counts only if it sees at least ``min_seen`` of them; the segment's cost is the mean of the best
    ``keep_fraction`` of the sources that count (at least one; none: ``invalid_cost``). A per-pixel minimum over
    sources (``colour_cost``) finds, for almost any plane, two sources where a uniform face stays on itself; a
    wrong plane moves the outline in most sources at once, which only a per-source mean sees."""
    num_slots, num_src = per_source.shape[:2]
    num_segments = int(segments.max()) + 1 if segments.numel() and int(segments.max()) >= 0 else 0
    if num_segments == 0:
        return torch.zeros(num_slots, 0, dtype=per_source.dtype, device=per_source.device)
    counted = ((segments >= 0) & band).flatten()
    seg = segments.flatten()[counted]  # [n]
    cost = per_source.flatten(2)[..., counted]  # [K, M, n]
    invalid = torch.isinf(cost)
    seen = ~torch.isnan(cost)  # invalid depth: seen and counted at invalid_cost
    bounded = torch.where(invalid, torch.full_like(cost, invalid_cost), torch.nan_to_num(cost, nan=0.0))
    band_size = torch.bincount(seg, minlength=num_segments).to(cost.dtype)  # [S]
    sums = torch.zeros(num_slots, num_src, num_segments, dtype=cost.dtype, device=cost.device)
    sums.index_add_(2, seg, bounded * seen)
    seen_count = torch.zeros_like(sums).index_add_(2, seg, seen.to(cost.dtype))
    mean = sums / seen_count.clamp_min(1.0)  # [K, M, S]
    counts = seen_count >= min_seen * band_size.clamp_min(1.0)
    ranked = torch.where(counts, mean, torch.full_like(mean, float("inf"))).sort(1).values  # [K, M, S]
    usable = counts.sum(1)  # [K, S]
    keep = torch.ceil(keep_fraction * usable.to(cost.dtype)).clamp_min(1.0)  # [K, S]
    rank = torch.arange(num_src, device=cost.device, dtype=cost.dtype).view(1, -1, 1)
    take = rank < keep[:, None]
    total = torch.where(take & torch.isfinite(ranked), ranked, torch.zeros_like(ranked)).sum(1)
    return torch.where(usable > 0, total / keep, torch.full_like(total, invalid_cost))


def select_depth(costs: torch.Tensor, segments: torch.Tensor, band: torch.Tensor, window: int, sweep_slot: int,
                 sweep_penalty: float, invalid_cost: float, segment_cost: torch.Tensor | None = None,
                 segment_extra: torch.Tensor | None = None) -> torch.Tensor:
    """Slot index per pixel [h, w] minimising segment-mean + window-mean cost; ``costs`` [K, h, w] (inf = no
    candidate there, counted as ``invalid_cost`` in the means so that a plane valid on part of a face gains nothing).

    ``segment_cost`` [K, S] (:func:`segment_costs`) replaces the band mean of ``costs`` as the segment term, plus
    ``segment_extra`` [K, h, w] per pixel (e.g. a penalty for a neighbour's plane)."""
    num_slots, h, w = costs.shape
    finite = ~torch.isinf(costs)  # the slot has a depth here
    known = torch.isfinite(costs)  # ... and some source sees it
    bounded = torch.where(known, costs, torch.full_like(costs, invalid_cost))
    weight_map = torch.where(finite, known.to(costs.dtype), torch.ones_like(costs))  # invalid counts as invalid_cost
    # segment means per slot ([S, K]); pixels without a segment use their own cost only
    num_segments = int(segments.max()) + 1 if int(segments.max()) >= 0 else 0
    seg_part = torch.zeros_like(bounded)
    if num_segments and segment_cost is not None:
        seg = segments.flatten()
        seg_part = torch.where(seg >= 0, segment_cost.to(costs.dtype)[:, seg.clamp_min(0)],
                               torch.zeros_like(bounded.flatten(1))).view(num_slots, h, w)
        if segment_extra is not None:
            seg_part = seg_part + torch.where(segments >= 0, segment_extra, torch.zeros_like(segment_extra))
    elif num_segments:
        seg = segments.flatten()
        inseg = seg >= 0
        counted = inseg & band.flatten()
        wflat = weight_map.flatten(1).T[counted]  # [n, K]
        sums = torch.zeros(num_segments, num_slots, dtype=costs.dtype, device=costs.device)
        sums.index_add_(0, seg[counted], bounded.flatten(1).T[counted] * wflat)
        sizes = torch.zeros_like(sums).index_add_(0, seg[counted], wflat).clamp_min(1e-6)
        seg_mean = (sums / sizes).T  # [K, S]
        seg_part = torch.where(inseg, seg_mean[:, seg.clamp_min(0)], torch.zeros_like(bounded.flatten(1))).view(num_slots, h, w)
    pad = window // 2
    # window mean over the pixels where the slot has a depth (a plane slot is empty outside its segments)
    weight = (finite & known).to(costs.dtype)[:, None]
    win = (F.avg_pool2d(bounded[:, None] * weight, window, stride=1, padding=pad)
           / F.avg_pool2d(weight, window, stride=1, padding=pad).clamp_min(1e-6))[:, 0]
    total = torch.where(finite, seg_part + win, torch.full_like(win, float("inf")))
    # the sweep's depths *are* the seeds on the band, so its segment mean says nothing, and a window mean of a
    # per-pixel depth map would score the neighbours' depths: it competes with the best plane on its own
    # pixel's cost (plus the penalty), carrying that plane's segment term
    planes_only = total.clone()
    planes_only[sweep_slot] = float("inf")
    best_plane = planes_only.argmin(0)
    best_seg = seg_part.gather(0, best_plane[None])[0]
    best_total = planes_only.gather(0, best_plane[None])[0]
    own = torch.where(known[sweep_slot], bounded[sweep_slot], win[sweep_slot])
    sweep_total = best_seg + own + sweep_penalty
    sweep_total = torch.where(finite[sweep_slot], sweep_total, torch.full_like(sweep_total, float("inf")))
    return torch.where(sweep_total < best_total, torch.full_like(best_plane, sweep_slot), best_plane)
