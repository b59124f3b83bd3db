"""Choosing each pixel's depth among plane hypotheses and the sweep, for :mod:`mvsa.classical`.

Every pixel has a few *candidate* depths (``K`` slots): the plane its segment's nearest inlier
gave it, each plane fitted in its own segment, the planes of each adjacent segment (a wall
that continues behind an object, a face whose own fit failed) and the sweep's depth. Each slot is a
depth map; each is scored with the same multi-view photometric cost (truncated colour difference to
the sources, mean of the best ``top_k`` sources that see the point, so occluded sources do not count),
aggregated two ways (segment-based stereo, after Klaus et al. 2006):

- over the segment's **boundary band** (pixels near an image edge): a wrong plane moves the face's
  outline off the face in the other views, so its colours stop matching there, while inside a
  uniform face every depth matches (the interior would only add noise);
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

__all__ = ["candidate_table", "colour_cost", "depth_warp", "select_depth"]


def candidate_table(plane_ok: torch.Tensor, segments: torch.Tensor, rounds: int, max_neighbours: int,
                    offsets: tuple[int, ...] = (2, 5)) -> torch.Tensor:
    """[S, C] plane ids (round * S + segment; -1 = none): the segment's own planes, then its neighbours' planes.

    ``plane_ok`` [rounds * S] bool; ``segments`` [h, w] (-1 = none). Neighbours are segments met at
    ``offsets`` pixels to the right or below, ordered by how often (the length of the shared edge) times
    (rounds - round): a neighbour's first plane before its later ones.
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
        for r in range(rounds):  # every plane of the neighbour, its first plane first
            ok = plane_ok[r * num_segments + b]
            entries_seg.append(a[ok])
            entries_plane.append(r * num_segments + b[ok])
            entries_prio.append(counts[ok] * (rounds - r))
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
               height: int, width: int, unit: float) -> tuple[torch.Tensor, torch.Tensor, float]:
    """The depth-independent parts of reference-to-source warping, computed once per view:
    ``p_src ~ (depth / unit) * A + b / unit`` (homogeneous +0.5 source pixels; A [M, h, w, 3], b / unit [M, 3],
    float32). Dividing by a scene ``unit`` (e.g. the median depth) keeps float32 warps identical for a
    scene x37, so ties break the same way at any scale."""
    f64 = torch.float64
    src_T_ref = torch.linalg.inv(src_world_T_cam.to(f64)) @ world_T_cam.to(f64)[None]  # [M, 4, 4]
    rays = camera_rays(K.to(f64), height, width)  # [h, w, 3], z = 1
    KR = src_K.to(f64) @ src_T_ref[:, :3, :3]  # [M, 3, 3]
    A = torch.einsum("mij,hwj->mhwi", KR, rays)
    b = (src_K.to(f64) @ src_T_ref[:, :3, 3:])[..., 0] / unit
    return A.float(), b.float(), unit


def colour_cost(image: torch.Tensor, src_images: torch.Tensor, warp: tuple[torch.Tensor, torch.Tensor, float],
                depth: torch.Tensor, truncation: float, top_k: int) -> torch.Tensor:
    """[h, w] photometric cost of a depth map: per source the max-channel |colour difference| truncated at
    ``truncation``, mean of the ``top_k`` lowest among the sources that see the point; NaN where none sees
    it, inf where the depth is invalid. ``warp`` from :func:`depth_warp`."""
    num_src = src_images.shape[0]
    valid = depth > 0
    A, b, unit = warp
    safe = (torch.where(valid, depth, torch.full_like(depth, unit)).double() / unit).float()
    p = safe[None, ..., None] * A + b[:, None, None, :]  # [M, h, w, 3]
    z = p[..., 2]
    uv = p[..., :2] / torch.where(z > 1e-9, z, torch.ones_like(z))[..., None]
    warped, inside = sample_image(src_images, uv)  # [M, 3, h, w], [M, h, w]
    diff = (warped - image[None]).abs().amax(1).clamp_max(truncation)  # [M, h, w]
    # a source that does not see the point says nothing about it: leave it out of the best top_k
    seen = inside & (z > 0)
    diff = torch.where(seen, diff, torch.full_like(diff, 2.0 * truncation))
    best = diff.topk(min(top_k, num_src), dim=0, largest=False).values  # [k, h, w]
    usable = best <= truncation
    count = usable.sum(0)
    cost = torch.where(usable, best, torch.zeros_like(best)).sum(0) / count.clamp_min(1)
    # no source sees it: no evidence either way (NaN), which the means below leave out
    cost = torch.where(count > 0, cost, torch.full_like(cost, float("nan")))
    return torch.where(valid, cost, torch.full_like(cost, float("inf")))


def select_depth(costs: torch.Tensor, segments: torch.Tensor, band: torch.Tensor, window: int, sweep_slot: int,
                 sweep_penalty: float, invalid_cost: float) -> torch.Tensor:
    """Slot index per pixel [h, w] minimising segment-mean + window-mean cost; ``costs`` [K, h, w] (inf = no
    candidate there, counted as ``invalid_cost`` in the means so that a plane valid on part of a face gains nothing)."""
    num_slots, h, w = costs.shape
    finite = ~torch.isinf(costs)  # the slot has a depth here
    known = torch.isfinite(costs)  # ... and some source sees it
    bounded = torch.where(known, costs, torch.full_like(costs, invalid_cost))
    weight_map = torch.where(finite, known.to(costs.dtype), torch.ones_like(costs))  # invalid counts as invalid_cost
    # segment means per slot ([S, K]); pixels without a segment use their own cost only
    num_segments = int(segments.max()) + 1 if int(segments.max()) >= 0 else 0
    seg_part = torch.zeros_like(bounded)
    if num_segments:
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
