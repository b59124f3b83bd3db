"""Weights-free dense depth that also covers weakly textured surfaces, with the ``MVSA.predict`` interface.

``Classical.predict`` takes exactly what ``MVSA.predict`` and ``PlaneSweep.predict`` take and returns
an :class:`~mvsa.prediction.MVSAPrediction`. A plane sweep alone only finds depth where there is
texture (edges of painted walls, CAD-like objects); this estimator fills the faces between the
edges with planar priors, in the spirit of ACMP's planar priors from confident points:

1. **sweep**: :class:`mvsa.planesweep.PlaneSweep` (pose-heuristic range, cascade, mean NCC of the
   best 2 sources) and a sweep of planes parallel to the ground (:mod:`mvsa.classical_ground`), each
   pixel keeping the better match; its aggregated NCC says where its depth is *confident* (``confident_score``);
   Over a capture (``predict(src_sweep_depths=...)``, what ``mvsa_splat precompute`` passes), a confident
   depth is a seed only where a source's *own* sweep measured the same point (cross-view consistency,
   :mod:`mvsa.classical_consistency`): beside occluders many edge depths are the occluder's;
2. **segments**: the reference image is cut into 4-connected regions of near-constant colour
   (:mod:`mvsa.classical_segments`): on a weakly textured face, the face; a region of uniform facets a few
   8-bit levels apart is cut into its facets (``flat_edge_threshold``), and those cuts seed like edges;
3. **planar prior**: per segment, RANSAC + least-squares planes of the confident depths in inverse
   depth (:mod:`mvsa.classical_planes`; up to ``planes_per_segment`` planes, each pixel taking the
   plane of the geodesically nearest inlier of its segment), and the segment's best horizontal and best
   vertical plane (``oriented_planes``: "down" from the upright cameras, as the ground sweep), and the horizontal
   plane through its longest contact line with a neighbour's plane (``contact_planes``, :mod:`mvsa.classical_contacts`:
   a floor through a wall's bottom line, which a sideways camera cannot measure itself), and the plane of the
   sweep's depths far inside the face (``interior_seed_distance``: a faint road whose edges run along the
   epipolar lines). A planted wrong confident point is an outlier of its face's plane and does not spread;
4. **re-scoring** (:mod:`mvsa.classical_select`): each pixel chooses among its segment's planes,
   its neighbours' planes (all of them, each neighbour's first plane first) and the sweep's depth by a multi-view
   photometric cost aggregated over the segment's edge band (per source, then the best half of the sources)
   and over a window; ties (uniform faces) go to the planes, clearly better matches
   (textured, non-planar detail) to the sweep;
5. **second stage** over a capture (``predict(src_completed_depths=...)``, :func:`second_stage`): the sources'
   own completions vote on every candidate (a source that saw a surface *behind* it votes against it: free
   space), give each segment one more candidate, the plane of those completions moved into this view
   (:mod:`mvsa.classical_transfer`), and hide the colours of a source that sees an occluder in front of a
   candidate point (a floor's band along a table's edge is scored only by the sources that see the floor there).

Confidence is not decided here: ``mvsa_splat precompute`` computes it from the multi-view geometric
consistency of the maps of all views (``mvsa_splat.precompute.confidence``), so a completed pixel is
confident only where the other views' own (independently completed) depths agree with it.

Conventions as ``mvsa/``: OpenCV cameras, ``world_T_cam``, K at the image's resolution with pixel
centres at +0.5, z-depth in the units of the poses. Everything after the sweep runs on the device
of the inputs in plain PyTorch; on CPU tensors the segments, the label growth and the per-source colour costs
use the numba kernels of :mod:`mvsa.classical_fused` where numba is installed (the same labels, the same costs
to float32 rounding).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F

from mvsa.camera import camera_rays, resize_intrinsics
from mvsa.classical_config import ClassicalConfig
from mvsa.classical_consistency import seed_agreement, visibility_votes
from mvsa.classical_contacts import contact_planes
from mvsa.classical_ground import ground_normal, ground_sweep
from mvsa.classical_planes import (fit_planes, oriented_bases, plane_inverse_depth, segment_planes,
                                   segment_points)
from mvsa.classical_select import (candidate_table, colour_cost, depth_warp, segment_costs, select_depth,
                                   visible_source_costs)
from mvsa.classical_segments import (connected_components, neighbour_links, propagate_labels, relabel_small,
                                     split_flat_segments)
from mvsa.classical_transfer import transferred_planes
from mvsa.inputs import images_channels_first
from mvsa.planesweep import PlaneSweep, PlaneSweepInputError, _as_float_images
from mvsa.prediction import MVSAPrediction

__all__ = ["ClassicalConfig", "Classical", "complete_depth", "CompletionInputs", "CompletionState", "oriented_bases",
           "prepare_completion"]


@dataclass
class CompletionInputs:
    """One reference view on the completion grid (what ``complete_depth`` needs)."""

    image: torch.Tensor  # [3, h, w] float in [0, 1]
    src_images: torch.Tensor  # [M, 3, h, w]
    K: torch.Tensor  # [3, 3] at (h, w), +0.5 pixel centres
    src_K: torch.Tensor  # [M, 3, 3]
    world_T_cam: torch.Tensor  # [4, 4]
    src_world_T_cam: torch.Tensor  # [M, 4, 4]
    sweep_depth: torch.Tensor  # [h, w] > 0
    sweep_score: torch.Tensor  # [h, w] aggregated NCC in [-1, 1]
    depth_range: tuple[float, float]
    fill_depth: torch.Tensor | None = None  # [h, w] the sweep candidate's depth (None: sweep_depth)
    neighbour_depths: torch.Tensor | None = None  # [M, hs, ws] the sources' own sweep depths (None: no seed check)
    neighbour_K: torch.Tensor | None = None  # [M, 3, 3] at (hs, ws)
    neighbour_completed: torch.Tensor | None = None  # [M, hc, wc] the sources' own completed depths (None: no vote)
    neighbour_completed_K: torch.Tensor | None = None  # [M, 3, 3] at (hc, wc)
    down: torch.Tensor | None = None  # [3] the capture's down direction in this camera's frame (None: no oriented planes)


def _working_size(height: int, width: int, max_pixels: int) -> tuple[int, int]:
    if height * width <= max_pixels:
        return height, width
    factor = math.sqrt(max_pixels / (height * width))
    return max(8, int(round(height * factor))), max(8, int(round(width * factor)))


def _resize(x: torch.Tensor, size: tuple[int, int], mode: str = "bilinear") -> torch.Tensor:
    """[N, C, H, W] -> [N, C, h, w] (antialiased bilinear when shrinking, or nearest)."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    if mode == "nearest":
        return F.interpolate(x, size=size, mode="nearest")
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)


def _resize_depth(depth: torch.Tensor, size: tuple[int, int], mode: str = "bilinear") -> torch.Tensor:
    """[B, H, W] depth -> [B, h, w], resampled in log depth (a blend of two depths stays between them
    multiplicatively, as the sweep's planes are spaced)."""
    return torch.exp(_resize(torch.log(depth).unsqueeze(1), size, mode))[:, 0]


def segment_layers(image: torch.Tensor, config: ClassicalConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """[3, h, w] -> (segments before the flat-segment cut, segments), each [h, w] long with -1 for segments
    below the size limit."""
    right, down = neighbour_links(image, config.edge_threshold, config.edge_blur, config.edge_span_threshold)
    components = connected_components(right, down)
    min_pixels = max(4, int(config.min_segment_fraction * image.shape[-1] * image.shape[-2]))
    coarse, _ = relabel_small(components, min_pixels)
    if config.flat_edge_threshold <= 0:
        return coarse, coarse
    fine_right, fine_down = neighbour_links(image, config.flat_edge_threshold, 0.0, 2 * config.flat_edge_threshold)
    return coarse, split_flat_segments(coarse, fine_right, fine_down, min_pixels, config.flat_split_cover)


def segment_image(image: torch.Tensor, config: ClassicalConfig) -> torch.Tensor:
    """[3, h, w] -> segment id per pixel [h, w] long, -1 for segments below the size limit."""
    return segment_layers(image, config)[1]


def near_edge(image: torch.Tensor, config: ClassicalConfig, band: int | None = None,
              layers: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """[h, w] bool: within ``band`` (default ``seed_band``) pixels of a colour step of at least ``edge_threshold``
    or (with ``layers``, :func:`segment_layers`' pair) of a flat-segment cut."""
    return _dilate(_edge_pixels(image, config, layers), config.seed_band if band is None else band)


def _edge_pixels(image: torch.Tensor, config: ClassicalConfig,
                 layers: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """[h, w] bool: the pixels on either side of a colour step or a flat-segment cut (:func:`near_edge` with no band)."""
    right, down = neighbour_links(image, config.edge_threshold, 0.0)
    if layers is not None:
        coarse, segments = layers
        right = right & ~((coarse[:, 1:] == coarse[:, :-1]) & (segments[:, 1:] != segments[:, :-1]))
        down = down & ~((coarse[1:] == coarse[:-1]) & (segments[1:] != segments[:-1]))
    h, w = image.shape[-2:]
    edge = torch.zeros(h, w, dtype=torch.bool, device=image.device)
    edge[:, 1:] |= ~right
    edge[:, :-1] |= ~right
    edge[1:] |= ~down
    edge[:-1] |= ~down
    return edge


def _dilate(mask: torch.Tensor, band: int) -> torch.Tensor:
    """[h, w] bool: within ``band`` pixels (Chebyshev) of a True pixel of ``mask``."""
    return F.max_pool2d(mask[None, None].float(), 2 * band + 1, stride=1, padding=band)[0, 0] > 0


def planar_prior(rays: torch.Tensor, segments: torch.Tensor, depth: torch.Tensor, confident: torch.Tensor,
                 config: ClassicalConfig, down: torch.Tensor | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Planes of the confident depths per segment: theta [P, 3] float64 and support [P] (P = rounds x segments,
    id = round * S + segment) and the plane id of every pixel from its geodesically nearest inlier ([h, w], -1 = none).

    ``rays`` [h, w, 3] (z = 1), ``segments`` [h, w] (-1 = none), ``depth`` [h, w], ``confident`` [h, w].
    ``down`` [3]: the camera-frame down direction; with it, ``config.oriented_planes`` adds one round per kind
    (after the ``planes_per_segment`` free rounds): each segment's best plane of that orientation, fitted on all its
    points, a candidate of the selection that no pixel takes by propagation; ``config.contact_planes`` then one round
    per kind of the planes through each segment's contact lines with its neighbours' propagated planes
    (mvsa.classical_contacts), candidates too.
    """
    device = depth.device
    num_segments = int(segments.max()) + 1 if segments.numel() and int(segments.max()) >= 0 else 0
    seeds = torch.full(segments.shape, -1, dtype=torch.long, device=device)
    if num_segments == 0:
        return torch.zeros(0, 3, dtype=torch.float64, device=device), torch.zeros(0, dtype=torch.long, device=device), seeds
    index, group, x, y, rho = segment_points(rays, segments, depth, confident)  # index: [N] pixel of each point
    per_segment = torch.bincount(group, minlength=num_segments)
    generator = torch.Generator().manual_seed(config.seed)
    thetas, supports, remaining = [], [], torch.ones_like(group, dtype=torch.bool)
    for round_index in range(config.planes_per_segment):
        if not bool(remaining.any()):
            break
        sub = remaining.nonzero().squeeze(1)
        fit = fit_planes(group[sub], x[sub], y[sub], rho[sub], num_segments, config.plane_threshold,
                         config.hypotheses, config.min_plane_points, generator=generator,
                         behind_weight=config.behind_weight)
        support = fit.support
        if round_index > 0:  # later planes must explain a real share of their segment
            support = torch.where(support >= config.min_plane_fraction * per_segment, support,
                                  torch.zeros_like(support))
        accepted = fit.inlier & (support[group[sub]] > 0)
        plane_id = round_index * num_segments + group[sub]
        seeds.view(-1)[index[sub[accepted]]] = plane_id[accepted]
        remaining[sub[accepted]] = False
        thetas.append(fit.theta)
        supports.append(support)
    for _ in range(len(thetas), config.planes_per_segment):  # every round has its S slots (no seed: none)
        thetas.append(torch.zeros(num_segments, 3, dtype=torch.float64, device=device))
        supports.append(torch.zeros(num_segments, dtype=torch.long, device=device))
    # one plane: the whole segment takes it; several: each pixel the plane of its geodesically nearest inlier
    rounds = torch.stack(supports) > 0  # [R, S]
    for basis in oriented_bases(down, config.oriented_planes):  # candidates only: no pixel is assigned to them
        # one or two points make a hypothesis: a third of the free planes' hypotheses find an all-inlier sample
        # as surely (1 - 0.5^2 per pair of a half-inlier segment, 32 tries: miss 1e-4)
        fit = fit_planes(group, x, y, rho, num_segments, config.plane_threshold, max(1, config.hypotheses // 3),
                         config.min_plane_points, generator=generator, behind_weight=config.behind_weight, basis=basis)
        enough = fit.support >= config.oriented_support_ratio * supports[0]
        thetas.append(fit.theta)
        supports.append(torch.where(enough, fit.support, torch.zeros_like(fit.support)))
    several = rounds.sum(0) > 1
    single = (segments >= 0) & ~several[segments.clamp_min(0)] & rounds[0][segments.clamp_min(0)]
    region = torch.where(several[segments.clamp_min(0)] & (segments >= 0), segments, torch.full_like(segments, -1))
    planes = propagate_labels(torch.where(region >= 0, seeds, torch.full_like(seeds, -1)), region)
    planes = torch.where(single, segments, torch.where(region >= 0, planes, torch.full_like(planes, -1)))
    planes = torch.where(segments >= 0, planes, torch.full_like(planes, -1))
    contact_bases = oriented_bases(down, config.contact_planes, "contact_planes")
    if contact_bases:  # candidates only, after the oriented rounds (mvsa.classical_contacts)
        free = torch.cat(thetas[:config.planes_per_segment])
        for theta, support in contact_planes(rays, segments, planes, free, contact_bases, config.contact_threshold,
                                             config.min_contact_points, max(1, config.hypotheses // 3), generator,
                                             config.contact_parallel_angle):
            thetas.append(theta)
            supports.append(support)
    return torch.cat(thetas), torch.cat(supports), planes


def _plane_depth(theta: torch.Tensor, planes: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
    """Depth of each pixel on its plane ([h, w] float64, 0 where no plane or behind the camera)."""
    safe = planes.clamp_min(0)
    rho = plane_inverse_depth(theta[safe], rays[..., 0].double(), rays[..., 1].double())
    valid = (planes >= 0) & (rho > 0)
    return torch.where(valid, 1.0 / torch.where(valid, rho, torch.ones_like(rho)), torch.zeros_like(rho))


def geometric_segment_cost(depths: torch.Tensor, segments: torch.Tensor, inputs: CompletionInputs,
                           rel_tol: float, votes: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """[K, S] per candidate and segment: the share of the sources' votes that see through its depths
    (mvsa.classical_consistency.visibility_votes against the sources' own completions), over the segment's
    pixels that got a vote; 0.5 where none did. ``votes``: those ``(agree, against)`` if already counted."""
    agree, against = votes if votes is not None else visibility_votes(
        depths.float(), inputs.K, inputs.world_T_cam, inputs.neighbour_completed, inputs.neighbour_completed_K,
        inputs.src_world_T_cam, rel_tol)
    num_slots = depths.shape[0]
    num_segments = int(segments.max()) + 1 if int(segments.max()) >= 0 else 0
    if num_segments == 0:
        return torch.zeros(num_slots, 0, dtype=torch.float32, device=depths.device)
    votes = (agree + against).float()
    share = against.float() / votes.clamp_min(1.0)  # [K, h, w]
    inseg = (segments >= 0).flatten()
    seg = segments.flatten()[inseg]
    voted = (votes > 0).flatten(1)[:, inseg].float()  # [K, n]
    sums = torch.zeros(num_slots, num_segments, device=depths.device).index_add_(1, seg, share.flatten(1)[:, inseg] * voted)
    counts = torch.zeros_like(sums).index_add_(1, seg, voted)
    return torch.where(counts > 0, sums / counts.clamp_min(1.0), torch.full_like(sums, 0.5))


@dataclass
class CompletionState:
    """Everything ``complete_depth`` computes before the selection (what the sources' votes do not change), so a
    second completion of the same view with its sources' completions (``mvsa_splat precompute``'s two-stage flow)
    only re-selects."""

    segments: torch.Tensor  # [h, w] long, -1 = none
    seeds: torch.Tensor  # [h, w] bool
    theta: torch.Tensor  # [P, 3] float64
    slots: torch.Tensor  # [K - 1, h, w] plane id per candidate slot (-1 = none)
    depths: torch.Tensor  # [K, h, w] float64 candidate depths, the sweep's last (0 = none)
    costs: torch.Tensor  # [K, h, w] per-pixel photometric cost
    segment_cost: torch.Tensor | None  # [K, S] photometric segment term
    extra: torch.Tensor  # [K, h, w] the neighbour penalty
    cost_band: torch.Tensor  # [h, w] bool


def _own_plane_ids(segments: torch.Tensor, support: torch.Tensor, offset: int) -> torch.Tensor:
    """[h, w] plane ids of a slot that gives each segment its own plane of one per-segment fit (``support`` [S],
    its planes' ids ``offset + segment``): -1 where the segment has none (support 0) and outside the segments."""
    if not support.numel():
        return torch.full_like(segments, -1)
    safe = segments.clamp_min(0)
    planned = (segments >= 0) & (support[safe] > 0)
    return torch.where(planned, offset + safe, torch.full_like(segments, -1))


def _view_warp(inputs: CompletionInputs, sweep: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, float]:
    """The view's ``depth_warp`` to its sources, in units of the sweep's median depth (``sweep`` [h, w], the
    candidates' last slot), so that both stages score candidates with the same float32 warp."""
    h, w = sweep.shape
    unit = float(sweep[sweep > 0].median()) if bool((sweep > 0).any()) else 1.0
    return depth_warp(inputs.K, inputs.src_K, inputs.world_T_cam, inputs.src_world_T_cam, h, w, unit)


def prepare_completion(inputs: CompletionInputs, config: ClassicalConfig) -> CompletionState:
    """Steps 2-4 of the module docstring up to the selection: segments, seeds, planes, candidates and their
    photometric costs."""
    h, w = inputs.sweep_depth.shape
    rays = camera_rays(inputs.K.double(), h, w)  # [h, w, 3], z = 1
    layers = segment_layers(inputs.image, config)
    segments = layers[1]
    edges = _edge_pixels(inputs.image, config, layers)  # one edge map for the seed, interior and cost bands
    band = _dilate(edges, config.seed_band)
    confident = (inputs.sweep_score >= config.confident_score) & band
    interior = torch.zeros_like(confident)
    if config.interior_seed_distance > 0:
        interior = ~_dilate(edges, config.interior_seed_distance) & (inputs.sweep_score >= config.interior_seed_score)
    if inputs.neighbour_depths is not None and config.seed_min_agree > 0:
        # a seed the other views' own sweeps do not confirm is dropped (occluder depths beside edges)
        agree = seed_agreement(inputs.sweep_depth, inputs.K, inputs.world_T_cam, inputs.neighbour_depths,
                               inputs.neighbour_K, inputs.src_world_T_cam, config.seed_rel_tol, mask=confident | interior)
        confident &= agree >= config.seed_min_agree
        interior &= agree >= config.seed_min_agree
    theta, support, propagated = planar_prior(rays, segments, inputs.sweep_depth, confident, config, inputs.down)
    lo, hi = inputs.depth_range

    def plane_depth(planes: torch.Tensor) -> torch.Tensor:
        depth = _plane_depth(theta, planes, rays)
        return torch.where((depth > 0.5 * lo) & (depth < 2.0 * hi), depth, torch.zeros_like(depth))

    num_segments = max(int(segments.max()) + 1, 1)
    slots = [propagated]  # plane id maps [h, w]; the sweep comes last
    if theta.shape[0]:
        rounds = theta.shape[0] // num_segments
        # a neighbour's contact planes pass through the lines where *it* meets its own neighbours: not offered
        contacts = len(config.contact_planes) if inputs.down is not None else 0  # planar_prior's last rounds
        table = candidate_table(support > 0, segments, rounds, config.neighbour_planes, shared_rounds=rounds - contacts)
        per_pixel = table[segments.clamp_min(0)]  # [h, w, C]
        per_pixel = torch.where((segments >= 0)[..., None], per_pixel, torch.full_like(per_pixel, -1))
        slots += list(per_pixel.permute(2, 0, 1))
    if config.interior_seed_distance > 0 and bool(interior.any()):
        # one more slot: each segment's plane of its interior seeds (ids after the view's own planes)
        fit = segment_planes(rays, segments, inputs.sweep_depth, interior, config.plane_threshold, config.hypotheses,
                             config.min_plane_points, config.behind_weight, torch.Generator().manual_seed(config.seed + 1))
        slots.append(_own_plane_ids(segments, fit.support, theta.shape[0]))
        theta = torch.cat((theta, fit.theta))
    sweep = (inputs.sweep_depth if inputs.fill_depth is None else inputs.fill_depth).double()
    warp = _view_warp(inputs, sweep)
    depths = [plane_depth(planes) for planes in slots] + [sweep]
    per_source = visible_source_costs(inputs.image, inputs.src_images, warp, torch.stack(depths),
                                      config.cost_truncation)[0]  # [K, M, h, w]
    costs = torch.stack([colour_cost(cost, config.cost_truncation, config.cost_top_k) for cost in per_source])  # [K, h, w]
    foreign = torch.stack([(planes >= 0) & (planes % num_segments != segments) for planes in slots]
                          + [torch.zeros_like(segments, dtype=torch.bool)])
    cost_band = band if config.cost_band == config.seed_band else _dilate(edges, config.cost_band)
    segment_cost = None
    if config.segment_sources < 1.0:
        segment_cost = segment_costs(per_source, segments, cost_band, config.cost_truncation, config.segment_sources)
    extra = config.neighbour_penalty * foreign.to(costs.dtype)
    return CompletionState(segments, confident, theta, torch.stack(slots), torch.stack(depths), costs,
                           segment_cost, extra, cost_band)


def complete_depth(inputs: CompletionInputs, config: ClassicalConfig,
                   state: CompletionState | None = None) -> dict[str, torch.Tensor]:
    """Planar completion + hypothesis selection of one view on the completion grid (steps 2-4 of the module
    docstring).

    Returns ``depth`` [h, w] (float32), ``from_prior`` [h, w] bool, ``cost`` [h, w] (photometric cost of
    the chosen depth), ``segments`` [h, w], ``planes`` [h, w] (plane id, -1 = the sweep's depth),
    ``theta`` [P, 3], ``seeds`` [h, w] bool (the pixels that seeded the planes) and ``state`` (the
    :class:`CompletionState`; passed back with the same ``inputs``, only the selection is redone).
    """
    state = prepare_completion(inputs, config) if state is None else state
    work, votes = state, None
    if inputs.neighbour_completed is not None and state.segment_cost is not None:
        work, votes = second_stage(state, inputs, config)
    segment_cost = work.segment_cost
    if inputs.neighbour_completed is not None and config.geometric_weight > 0 and segment_cost is not None:
        segment_cost = segment_cost + config.geometric_weight * geometric_segment_cost(
            work.depths, work.segments, inputs, config.geometric_rel_tol, votes)
    num_slots = work.depths.shape[0]
    choice = select_depth(work.costs + work.extra, work.segments, work.cost_band, config.cost_window,
                          num_slots - 1, config.sweep_penalty, config.cost_truncation, segment_cost, work.extra)
    depth = work.depths.gather(0, choice[None])[0]
    none = torch.full_like(work.segments, -1)[None]
    planes = torch.cat((work.slots, none)).gather(0, choice[None])[0]
    cost = work.costs.gather(0, choice[None])[0]
    return {
        "depth": depth.float(), "from_prior": planes >= 0, "cost": cost.float().nan_to_num(config.cost_truncation),
        "segments": work.segments, "planes": planes, "theta": work.theta, "seeds": work.seeds, "state": state,
    }


def second_stage(state: CompletionState, inputs: CompletionInputs, config: ClassicalConfig
                 ) -> tuple[CompletionState, tuple[torch.Tensor, torch.Tensor] | None]:
    """What the sources' own completions (``inputs.neighbour_completed``) add to ``state`` before the selection:

    - ``transferred_planes``: one more plane slot before the sweep's, each segment's plane of those completions
      moved into this view (mvsa.classical_transfer);
    - ``occlusion_costs``: every slot's photometric costs again, leaving out the sources whose completion sees an
      occluder in front of the point (mvsa.classical_select.visible_source_costs), with the sources' votes on
      each point from the same projections (``(agree, against)`` [K, h, w], for ``geometric_segment_cost``).

    Returns the new state and the votes (None without ``occlusion_costs``). ``state`` itself is unchanged, so that
    a later completion with other sources' completions starts from the same candidates."""
    segments = state.segments
    h, w = segments.shape
    work = state
    new_depth = None
    if config.transferred_planes:
        fit = transferred_planes(segments, inputs.K, inputs.world_T_cam, inputs.neighbour_completed,
                                 inputs.neighbour_completed_K, inputs.src_world_T_cam, config.plane_threshold,
                                 # the sources' completions are planes already: most samples are all-inlier
                                 max(1, config.hypotheses // 3), config.min_plane_points, config.transfer_min_fraction,
                                 torch.Generator().manual_seed(config.seed))
        offset = state.theta.shape[0]  # the new planes' ids follow the view's own: round * S + segment
        theta = torch.cat((state.theta, fit.theta))
        ids = _own_plane_ids(segments, fit.support, offset)
        new_depth = _plane_depth(theta, ids, camera_rays(inputs.K.double(), h, w))
        lo, hi = inputs.depth_range
        new_depth = torch.where((new_depth > 0.5 * lo) & (new_depth < 2.0 * hi), new_depth, torch.zeros_like(new_depth))

        def before_sweep(stack: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
            return torch.cat((stack[:-1], new[None].to(stack.dtype), stack[-1:]))

        work = replace(state, theta=theta, slots=torch.cat((state.slots, ids[None])),
                       depths=before_sweep(state.depths, new_depth), costs=before_sweep(state.costs, state.costs[-1]),
                       segment_cost=before_sweep(state.segment_cost, state.segment_cost[-1]),
                       extra=before_sweep(state.extra, torch.zeros_like(state.extra[0])))
    if new_depth is None and not config.occlusion_costs:
        return work, None
    warp = _view_warp(inputs, state.depths[-1])
    if config.occlusion_costs:  # every slot again
        per_source, agree, against, hidden_all = visible_source_costs(
            inputs.image, inputs.src_images, warp, work.depths, config.cost_truncation, inputs.neighbour_completed,
            config.geometric_rel_tol, config.hidden_far_ratio)
    else:  # only the new slot, without the occlusion test
        per_source, agree, against, hidden_all = visible_source_costs(
            inputs.image, inputs.src_images, warp, new_depth[None], config.cost_truncation)
    costs = torch.stack([colour_cost(cost, config.cost_truncation, config.cost_top_k) for cost in per_source])
    if hidden_all is not None:
        # far behind a surface in every view that has it in view: more likely too far (a plane far behind the
        # scene) than hidden everywhere; with no colour left it would match for free, so it costs the truncation
        costs = torch.where(hidden_all, torch.full_like(costs, config.cost_truncation), costs)
    segment_cost = segment_costs(per_source, segments, state.cost_band, config.cost_truncation, config.segment_sources)
    if config.occlusion_costs:
        return replace(work, costs=costs.to(work.costs.dtype), segment_cost=segment_cost), (agree, against)
    slot = work.depths.shape[0] - 2  # the new slot, before the sweep's
    work.costs[slot] = costs[0].to(work.costs.dtype)
    work.segment_cost[slot] = segment_cost[0]
    return work, None


def _source_maps(maps, name: str, batch: int, num_src: int, src_K: torch.Tensor, size_hw: tuple[int, int], device):
    """Per-source depth maps given to ``predict`` ([B, M, h, w], or [M, h, w] unbatched) as float32 on ``device``
    with their K at (h, w); ([None] * B, [None] * B) when not given."""
    if maps is None:
        return [None] * batch, [None] * batch
    maps = torch.as_tensor(maps).to(device=device, dtype=torch.float32)
    maps = maps[None] if maps.dim() == 3 else maps
    if maps.dim() != 4 or tuple(maps.shape[:2]) != (batch, num_src):
        raise PlaneSweepInputError(f"{name} must be [B, M, h, w] = [{batch}, {num_src}, h, w], got {list(maps.shape)}")
    return maps, resize_intrinsics(src_K, size_hw, tuple(maps.shape[-2:]))


def _batched(x, shape: tuple[int, ...], name: str, device) -> torch.Tensor:
    x = torch.as_tensor(x)
    if not torch.is_floating_point(x):
        x = x.double()
    while x.dim() < len(shape):
        x = x.unsqueeze(0)
    if x.shape[-2:] == (4, 4) and shape[-1] == 3:
        x = x[..., :3, :3]
    try:
        x = x.expand(*shape)
    except RuntimeError:
        raise PlaneSweepInputError(f"{name} must broadcast to {list(shape)}, got {list(x.shape)}") from None
    return x.to(device=device, dtype=torch.float64)


class Classical:
    """Plane sweep + planar completion of weak texture, with the ``MVSA.predict`` signature (no weights)."""

    def __init__(self, config: ClassicalConfig | None = None):
        self.config = config or ClassicalConfig()
        if self.config.cost_window % 2 != 1:
            raise PlaneSweepInputError(f"cost_window must be odd, got {self.config.cost_window}")
        self.sweep = PlaneSweep(self.config.sweep)
        self.fill_sweep = None if self.config.fill_sweep is None else PlaneSweep(self.config.fill_sweep)

    @torch.no_grad()
    def sweep_views(self, ref_image, src_images, K, ref_world_T_cam, src_world_T_cam, depth_range=None,
                    num_refinements: int = 1, src_K=None) -> MVSAPrediction:
        """The seeding sweep alone (arguments as ``predict``): stage 1 of the two-stage capture flow; its
        ``outputs[-1]["depth_bhw"]`` is what other views pass as ``src_sweep_depths``. With ``ground_sweep``
        that last entry holds, per pixel, the better-scoring of the fronto and the ground sweep (and
        ``ground_bhw``: the ground sweep won)."""
        swept = self.sweep.predict(ref_image, src_images, K, ref_world_T_cam, src_world_T_cam,
                                   depth_range=depth_range, num_refinements=num_refinements, src_K=src_K)
        if not self.config.ground_sweep:
            return swept
        refs, srcs, K_b, src_K_b, ref_pose, src_pose, _, _ = PlaneSweep._batch_inputs(
            ref_image, src_images, K, ref_world_T_cam, src_world_T_cam, src_K)
        refs, srcs = _as_float_images(refs.cpu(), "ref_image"), _as_float_images(srcs.cpu(), "src_images")
        K_b, src_K_b, ref_pose, src_pose = (t.cpu() for t in (K_b, src_K_b, ref_pose, src_pose))
        # the capture's down direction from these views' own cameras (reference and sources)
        down = ground_normal(torch.cat([ref_pose[:, None], src_pose], 1).flatten(0, 1))
        depth, score = ground_sweep(self.sweep, refs, srcs, K_b, src_K_b, ref_pose, src_pose, down,
                                    swept.depth_ranges[0], num_refinements)
        last = dict(swept.outputs[-1])
        wins = score > last["score_bhw"] + self.config.ground_margin
        last["depth_bhw"] = torch.where(wins, depth, last["depth_bhw"])
        last["score_bhw"] = torch.where(wins, score, last["score_bhw"])
        last["ground_bhw"] = wins
        return MVSAPrediction(depth=swept.depth, sky=None, depth_ranges=swept.depth_ranges,
                              outputs=list(swept.outputs[:-1]) + [last])

    @torch.no_grad()
    def predict(
        self,
        ref_image: torch.Tensor,
        src_images: torch.Tensor,
        K: torch.Tensor,
        ref_world_T_cam: torch.Tensor,
        src_world_T_cam: torch.Tensor,
        depth_range: tuple | None = None,
        num_refinements: int = 1,
        src_K: torch.Tensor | None = None,
        src_sweep_depths: torch.Tensor | None = None,
        sweep: MVSAPrediction | None = None,
        src_completed_depths: torch.Tensor | None = None,
        fill: MVSAPrediction | None = None,
        states: list | None = None,
    ) -> MVSAPrediction:
        """Depth of each reference image from its source views (arguments as ``PlaneSweep.predict``).

        Returns an MVSAPrediction with ``depth`` [B, H, W] on the input's device ([H, W] for
        unbatched inputs), ``sky = None``, the sweep's ``depth_ranges`` and ``outputs``: the sweep's
        passes followed by one entry with ``depth_bhw``, ``cost_bhw`` (photometric cost of the chosen
        depth), ``from_prior_bhw`` (the depth comes from a plane), ``segments_bhw`` and ``seeds_bhw`` (the
        pixels whose sweep depth seeded the planes) on the completion grid.

        Two-stage use over a capture (``mvsa_splat precompute --model classical``): ``src_sweep_depths``
        [B, M, hs, ws] (or [M, hs, ws] unbatched) are the sources' own seeding sweeps (``sweep_views``
        of each source with its own sources; 0 = none, K = ``src_K`` resized to (hs, ws)): a seed must then
        agree with ``seed_min_agree`` of them. ``sweep``: this call's own ``sweep_views`` result, if already
        computed (it is not recomputed). Without them: one frame on its own, no seed check.
        ``src_completed_depths`` [B, M, hc, wc]: the sources' own completions (``outputs[-1]["depth_bhw"]`` of
        their ``predict``), whose votes join the selection (``geometric_weight``). A second call for the same
        references with the same arguments can skip the work the votes do not change: ``fill`` (the previous
        call's ``outputs[-1]["fill"]``) and ``states`` (its ``outputs[-1]["states"]``, one per reference).
        """
        cfg = self.config
        swept = sweep if sweep is not None else self.sweep_views(
            ref_image, src_images, K, ref_world_T_cam, src_world_T_cam, depth_range, num_refinements, src_K)
        refs, srcs, unbatched = images_channels_first(ref_image, src_images, PlaneSweepInputError)
        device = refs.device
        batch, num_src, _, H, W = srcs.shape
        to_float = (lambda t: t.float() / 255.0) if refs.dtype == torch.uint8 else (lambda t: t.float())
        refs, srcs = to_float(refs), to_float(srcs)
        K = _batched(K, (batch, 3, 3), "K", device)
        src_K = K[:, None].expand(batch, num_src, 3, 3) if src_K is None else _batched(
            src_K, (batch, num_src, 3, 3), "src_K", device)
        ref_pose = _batched(ref_world_T_cam, (batch, 4, 4), "ref_world_T_cam", device)
        src_pose = _batched(src_world_T_cam, (batch, num_src, 4, 4), "src_world_T_cam", device)

        h, w = _working_size(H, W, cfg.max_completion_pixels)
        last = swept.outputs[-1]
        mode = cfg.seed_upsample
        sweep_depth = _resize_depth(last["depth_bhw"].to(device), (h, w), mode)
        sweep_score = _resize(last["score_bhw"].unsqueeze(1).float().to(device), (h, w), mode)[:, 0]
        refs_c = _resize(refs, (h, w))
        srcs_c = _resize(srcs.flatten(0, 1), (h, w)).view(batch, num_src, 3, h, w)
        K_c, src_K_c = resize_intrinsics(K, (H, W), (h, w)), resize_intrinsics(src_K, (H, W), (h, w))
        fill_depth = [None] * batch
        filled = None
        if self.fill_sweep is not None:
            filled = fill if fill is not None else self.fill_sweep.predict(
                ref_image, src_images, K, ref_world_T_cam, src_world_T_cam, depth_range=depth_range,
                num_refinements=num_refinements, src_K=src_K)
            fill_depth = _resize_depth(filled.outputs[-1]["depth_bhw"].to(device), (h, w))
            swept_depth = filled.depth
        else:
            swept_depth = swept.depth
        full_sweep = swept_depth.to(device)
        full_sweep = full_sweep[None] if unbatched else full_sweep
        rays_full = camera_rays(K, H, W)  # [B, H, W, 3]

        neighbours, neighbour_K = _source_maps(src_sweep_depths, "src_sweep_depths", batch, num_src, src_K, (H, W), device)
        completed, completed_K = _source_maps(src_completed_depths, "src_completed_depths", batch, num_src, src_K,
                                              (H, W), device)

        # the capture's down direction in each reference camera (upright cameras; mvsa.classical_ground)
        downs = [None] * batch
        if cfg.oriented_planes:
            down = ground_normal(torch.cat([ref_pose[:, None], src_pose], 1).flatten(0, 1))
            downs = list(torch.einsum("bij,i->bj", ref_pose[:, :3, :3], down))
        kept_states = []
        depth_out, grids = [], {"depth_bhw": [], "cost_bhw": [], "from_prior_bhw": [], "segments_bhw": [], "seeds_bhw": []}
        for b in range(batch):
            lo, hi = (float(v.reshape(-1)[b if v.numel() > 1 else 0]) for v in swept.depth_ranges[0])
            inputs = CompletionInputs(refs_c[b], srcs_c[b], K_c[b], src_K_c[b], ref_pose[b], src_pose[b],
                                      sweep_depth[b], sweep_score[b], (lo, hi), fill_depth[b],
                                      neighbours[b], neighbour_K[b], completed[b], completed_K[b], downs[b])
            done = complete_depth(inputs, cfg, None if states is None else states[b])
            kept_states.append(done["state"])
            for key, name in (("depth", "depth_bhw"), ("cost", "cost_bhw"), ("from_prior", "from_prior_bhw"),
                              ("segments", "segments_bhw"), ("seeds", "seeds_bhw")):
                grids[name].append(done[key])
            if (h, w) == (H, W):
                depth_out.append(done["depth"])
                continue
            # the planes are exact at any resolution: evaluate them at the input's pixels
            planes = _resize(done["planes"][None, None].float(), (H, W), "nearest")[0, 0].long()
            prior = _plane_depth(done["theta"], planes, rays_full[b])
            depth_out.append(torch.where(prior > 0, prior, full_sweep[b].double()).float())
        depth = torch.stack(depth_out)
        last = {name: torch.stack(v) for name, v in grids.items()}
        last["states"], last["fill"] = kept_states, filled  # for a second call (see the docstring)
        outputs = list(swept.outputs) + [last]
        return MVSAPrediction(depth=depth[0] if unbatched else depth, sky=None,
                              depth_ranges=swept.depth_ranges, outputs=outputs)
