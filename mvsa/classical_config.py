"""Settings of the weights-free estimator :class:`mvsa.classical.Classical`, each with what it was measured to do.

The figures are tau<1.03 of the completed depth over all valid pixels on ``benchmarks/bench_depth.py``'s synthetic
scenes (``mvsa_splat synth --texture none|low|full``), unless a field says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from mvsa.planesweep import PlaneSweepConfig

__all__ = ["ClassicalConfig"]


@dataclass
class ClassicalConfig:
    """Settings of the weights-free estimator (sweep, segments, planar prior, re-scoring)."""

    sweep: PlaneSweepConfig = field(default_factory=lambda: PlaneSweepConfig(
        top_k=2, variance_eps=1e-5, max_working_pixels=320 * 240, range_pass_pixels=160 * 120, mean_weight=0.6,
        mean_contrast=3e-3))
    """The plane sweep that gives the confident depths: matching on the completion grid (320x240 at most; its first
    pass, which only narrows the range of the second, on 160x120), and the mean of the best 2 sources' NCC instead
    of 3. On ``--model planesweep``'s 160x120 grid the seeds along the edges came 2x upsampled onto the completion
    grid, and a fine periodic texture aliased: outdoor/low frame 10's cars (checker, 16 % of its pixels) had sweep
    tau 0.32 with 78 % of them confident. 40 views 640x480, single frames (room none 1 / 20, room/low 20, objects
    none 0 / 20, objects/low 10, outdoor low 10 / none 0), tau of the selection, 160x120 -> 240x180 -> 320x240 (both
    passes) -> 320x240 after a 160x120 first pass: 0.871 / 0.937 / 0.805 / 0.690 / 0.727 / 0.681 / 0.619 / 0.126 ->
    0.865 / 0.912 / 0.833 / 0.705 / 0.719 / 0.688 / 0.696 / 0.258 -> 0.864 / 0.961 / 0.829 / 0.710 / 0.796 / 0.702 /
    0.750 / 0.202 -> 0.962 / 0.958 / 0.837 / 0.714 / 0.741 / 0.706 / 0.744 / 0.205; both passes at 320x240 took
    4.0 s/frame to predict on room/none (the whole precompute at 1.9 s before). The edges that seed the planes are
    often seen by only 2 of the sources (16-view synthetic orbits: 29 % of frame 10's pixels are seen by 3 of its
    7 sources); with 3 the third is an unseen source (-1) and the true depth cannot reach ``confident_score``, so
    the winner is a depth where some other edge matches. Room/none 16 views 320x240, all 16 frames (tau of the
    completed depth): 50.1 % with 3, 62.0 % with 2; objects/none 43.9 vs 42.8 % (noise of the plane fits).
    Its NCC variance floor is 1e-5 (``--model planesweep``: 1e-4, which capped the NCC of a 0.012 step at 0.26):
    with ``flat_edge_threshold``, 40 views 640x480, frames 0/10/20, selection tau room/low 81.3 / 69.3 / 77.4 ->
    93.7 / 81.6 / 80.3 %, objects/none 56.5 / 48.9 / 61.7 -> 65.3 / 58.4 / 65.6 %, room/full 92.8 / 92.7 / 90.5 ->
    93.0 / 89.4 / 90.7 %; with Gaussian noise of 2 levels on the images, room/low 84.4 / 74.8 / 71.6 (old settings)
    -> 92.0 / 81.5 / 66.8 %, objects/none 54.7 / 51.8 / 54.0 -> 58.9 / 68.3 / 56.6 %.
    Each source's NCC less a window-mean term (``mean_weight`` 0.6 at a difference of 0.02, weighted by
    3e-3 / (3e-3 + the reference window's variance); the winner reports its plain NCC; exposure changes measured on
    the first pass and taken out, ``mvsa.sweep_brightness``): NCC ignores brightness, so on the objects' backdrop
    of uniform facets one step apart any facet edge matched any other and the seeds were 6x too far (objects/none
    frame 0: 92 % of its backdrop seeds had a smaller window-mean difference at the true depth). The same 8 frames
    and room / objects / outdoor full frame 10, without -> with: 0.962 / 0.958 / 0.837 / 0.714 / 0.741 / 0.706 /
    0.744 / 0.205, 0.921 / 0.859 / 0.723 -> 0.913 / 0.944 / 0.820 / 0.942 / 0.960 / 0.739 / 0.760 / 0.217, 0.917 /
    0.906 / 0.718 (one weight everywhere: full frames 0.911 / 0.855 / 0.706)."""
    ground_sweep: bool = True
    """Also sweep planes parallel to the ground (mvsa.classical_ground; down from the cameras' x axes) and let
    each pixel of the seeding sweep keep whichever of the two matched better: a road or floor seen at a grazing
    angle only matches with the plane's own slant. 16 views 320x240, tau of the completed depth, mean of RANSAC
    seeds 0/1/2 without -> with: room none 60.4 -> 63.3, low 68.1 -> 67.8, full 75.4 -> 75.3; objects none
    41.7 -> 46.4, low 58.1 -> 58.3; seed 0: objects full 75.6 -> 75.7, outdoor none / low / full 18.1 / 19.7 /
    35.7 -> 18.7 / 19.8 / 39.4 (outdoor's road within 3 %, full texture: 6-12 m 7.9 -> 23.4 %); +0.3-0.4 s/frame."""
    ground_margin: float = 0.0
    """The ground sweep's score must beat the fronto sweep's by this much (0.1: outdoor none / low / full, seed 0,
    17.4 / 19.8 / 36.2 % vs 18.3 / 20.3 / 38.9 % with 0; taking it only where the fronto score is below
    ``confident_score``: 3 seeds 16.7 / 21.4 / 37.8 vs 17.7 / 20.9 / 38.8 %)."""
    fill_sweep: PlaneSweepConfig | None = field(default_factory=lambda: PlaneSweepConfig(mean_weight=0.6,
                                                                                         mean_contrast=3e-3))
    """A second sweep (default: ``--model planesweep``'s, best 3 sources on 160x120) whose depth is the sweep's
    candidate in the selection and the fallback where no plane is chosen (None: the seeding sweep's own depth). The
    best-2 mean finds more seeds but is noisier on texture: objects/full 16 views, even frames, tau 72.3 % with the
    seeding sweep's depth, 75.6 % with this one; room/none 60.0 vs 59.6, objects/none 46.4 vs 47.8, room/low
    64.1 vs 63.8 %; one more sweep per frame (+0.2-0.4 s on 2 cores at 320x240). On the seeding sweep's grids
    (the 8 frames of ``sweep``) it was 0.001-0.013 better and 0.3-0.4 s/frame slower (objects/full 3.01 s/frame,
    over the 3 s budget). It has the seeding sweep's window-mean term too (the 8 frames of ``sweep``, one weight
    everywhere, the fill sweep without -> with it: 0.956 / 0.940 / 0.816 / 0.909 / 0.963 / 0.698 / 0.751 / 0.289 ->
    0.932 / 0.938 / 0.820 / 0.911 / 0.961 / 0.741 / 0.759 / 0.287)."""
    max_completion_pixels: int = 320 * 240
    """Segments, planes and re-scoring run on a grid of at most this many pixels (aspect kept); the
    planes are then evaluated at the input resolution."""
    confident_score: float = 0.5
    """Sweep pixels whose aggregated NCC reaches this seed the planes."""
    edge_threshold: float = 0.012
    """Neighbouring pixels whose colour (any channel, in [0, 1]) differs by this much are in different segments."""
    edge_blur: float = 1.0
    """Gaussian sigma (completion pixels) applied before comparing colours (faint texture, noise)."""
    edge_span_threshold: float = 0.04
    """... or whose unblurred colours differ by this much across the pair's span (the pixel before and the one
    after; 0 = off). The blur spreads a step between two faces of similar colour (room/none: a brown wall and a
    brown sofa 0.043 apart) over several pixels whose neighbour steps each stay below ``edge_threshold``, so the
    faces merged into one segment that no plane fits; the span sees the whole step. 16 views 320x240, all frames,
    tau of the completed depth (with ``segment_sources`` 0.5) off -> 0.03 -> 0.04: room none / low / full 64.3 /
    69.0 / 76.1 -> 68.4 / 71.0 / 76.3 -> 68.7 / 71.4 / 76.5; objects 45.7 / 58.3 / 76.3 -> 43.6 / 58.5 / 75.7 ->
    45.1 / 58.0 / 76.0; outdoor 15.6 / 19.1 / 39.4 -> 17.3 / 22.8 / 38.2 -> 15.3 / 22.6 / 39.3 %."""
    flat_edge_threshold: float = 0.003
    """Then each segment is cut again where neighbours differ by this much without blur (and by ``2 x`` this across
    the span; 0 = off), if the cut leaves large pieces (``flat_split_cover``): the facets of a uniformly painted
    faceted wall or backdrop differ by 1-4 levels of 8 bits, below ``edge_threshold``, so they merged into one segment
    that no plane fits, and their edges were not near an edge for the seeds. 40 views 640x480, frames 0/10/20,
    selection tau without -> with the cut (seeding floor 1e-4): room/none 76.7 / 61.9 / 80.1 -> 76.3 / 94.3 / 90.7 %,
    objects/none 56.1 / 47.5 / 59.7 -> 56.5 / 48.9 / 61.7 % (65.3 / 58.4 / 65.6 with the 1e-5 floor), room/low and
    objects/low unchanged (nothing is cut). Segmenting everything at 0.003 without blur instead (no test of the
    pieces): room/low 81.3 / 69.3 / 77.4 -> 47.0 / 33.0 / 32.8 %."""
    flat_split_cover: float = 0.9
    """... a segment is cut only where its pieces of at least ``min_segment_fraction`` of the image cover this share of
    it: faint texture or sensor noise at that threshold crumbles into crumbs and leaves the segment whole."""
    seed_band: int = 2
    """Only confident pixels within this many completion pixels of an image edge seed the planes: further
    inside a weak face the sweep's window only sees the edge and copies its depth (foreground fattening).
    Room/none 12 views 320x240, frames 0/4/8: pixels within 3 % with 1 px 58.6 %, with 2 px 49.0 % (best plane
    per segment 61.0 vs 59.3 %), but with 1 px a planted wrong edge depth keeps its value on 45 % of its pixels
    (29 % with 2 px; tests/test_classical.py), and 1 px is not measured on the other scenes yet."""
    interior_seed_distance: int = 8
    """Confident pixels further than this many completion pixels from every edge fit one more plane per segment,
    a candidate of the selection that no pixel takes by propagation (0 = none). There the sweep's window sees only
    the face's own faint texture, not the edge (``seed_band``), so on a faint street or floor its depths are right
    where the edge seeds are not (a road through the focus of expansion: its edges lie along the epipolar lines).
    They fit their own plane rather than joining the edge seeds' fits: a faint periodic texture (bricks) matches a
    period off in every view and would pull the face's own planes. Outdoor/low frames 10 / 20 (one frame's
    selection): 33.0 / 37.0 -> 61.9 / 67.5 %; room/low 82.6 / 80.5 -> 82.6 / 80.5 %; joining the edge seeds' fits
    instead: room/low frame 20 80.5 -> 75.4 %."""
    interior_seed_score: float = 0.3
    """The sweep score an interior pixel needs to fit that plane (the seeds' own ``confident_score`` left the
    faint road with too few points: outdoor/low frame 10 33.2 vs 61.9 %); it must also agree with
    ``seed_min_agree`` sources' own sweeps, as the edge seeds."""
    cost_band: int = 2
    """The selection's segment cost is averaged over the pixels within this many completion pixels of an
    image edge (where a wrong plane moves the face's outline off the face in the other views)."""
    min_segment_fraction: float = 0.0004
    """Segments smaller than this fraction of the completion grid get no plane (they keep the sweep)."""
    plane_threshold: float = 0.01
    """Relative inverse-depth residual of a plane inlier."""
    planes_per_segment: int = 3
    """Planes fitted per segment, one after the other on the remaining points."""
    min_plane_points: int = 12
    """A plane needs at least this many inliers ..."""
    min_plane_fraction: float = 0.15
    """... and, after the first plane of a segment, this fraction of the segment's confident points."""
    hypotheses: int = 96
    """RANSAC hypotheses per segment and plane."""
    behind_weight: float = 0.25
    """A RANSAC hypothesis loses this many votes per seed clearly behind it (free space: a face can have
    foreground depths on its border, never depths behind it; mvsa.classical_planes.fit_planes). 16 views
    320x240, tau of the completed depth, RANSAC seeds 0/1/2: room/none 62.0/-/61.3 % with 0, 63.2/66.9/62.7 %
    with 0.25; objects/none 42.8/41.2/40.8 vs 47.3/46.1/43.9 %; seed 0, even frames: room/low 60.0 vs 64.1,
    objects/low 57.2 vs 56.3, objects/full 72.6 vs 72.3 % (0.5 and 1 were no better on room/objects none)."""
    oriented_planes: tuple[str, ...] = ("horizontal", "vertical")
    """Per segment, also the best plane of each of these orientations (mvsa.classical.oriented_bases; the capture's
    down direction from its upright cameras, mvsa.classical_ground.ground_normal) joins the candidates: floors, table
    tops, roads and walls are horizontal or vertical (an Atlanta world), and a one- or two-number fit is not
    tilted by noisy seeds the way a free plane is (seeds along a single conditioned edge leave a free plane's tilt
    about it open). () = off. 16 views 320x240 (at the capture's own size), all frames, tau of the completed depth,
    off -> on: room none / low 77.0 / 74.2 -> 77.1 / 77.2, objects 54.8 / 59.5 -> 57.9 / 61.3, outdoor 16.8 / 22.2
    -> 18.6 / 24.5 %; +0.1-0.2 s/frame. At 288x224 (before the weights-free size rule), with a 0.003 penalty on the
    free planes and no support ratio: full texture room 76.5 -> 76.1, objects 75.9 -> 77.4, outdoor 38.3 -> 38.2 %;
    horizontal only: none room 73.7, objects 56.8, outdoor 13.0 % (the facades need the vertical planes). Tried and
    removed: that penalty on the free planes (ties to the oriented ones) gave room none / low 80.2 / 78.6 % on the
    rows above, but let one vertical plane beat the two free planes of a segment that merged two walls of one
    colour (tests/test_classical.py: tau 0.91 -> 0.64), also when sparing that segment's propagated slot (room
    76.3 / 77.0 %)."""
    oriented_support_ratio: float = 0.8
    """An oriented plane is a candidate only where it has at least this fraction of the first free plane's inliers
    (the face is that orientation), else confident errors spread: at 288x224, none, 0 / 0.3 / 0.5 / 0.8: room 72.4
    / 72.5 / 73.5 / 73.6, objects 55.2 / 54.3 / 55.4 / 56.3 (tau at c >= 0.5 66.5 / 81.0 / 80.8 / 80.7), outdoor
    21.4 / 21.6 / 18.6 / 18.4 %."""
    contact_planes: tuple[str, ...] = ("horizontal",)
    """Per segment and orientation, one more candidate: the plane of that orientation through the segment's longest
    consistent contact line with a neighbour's plane (mvsa.classical_contacts; () = off): a floor whose line with a
    wall runs along the epipolar lines has no seed of its own there. 40 views 640x480, tau of the completed depth,
    off -> on: room none / low 77.2 / 79.1 -> 80.5 / 81.5 (abs-rel 5.8 / 4.3 -> 4.5 / 3.6 %), objects 53.8 / 59.5
    -> 53.8 / 59.6, outdoor 15.8 / 28.1 -> 14.5 / 25.5 %; at c >= 0.5 room 90.6 / 89.9 -> 91.8 / 91.6, objects
    73.7 / 80.4 -> 68.7 / 79.3, outdoor 27.9 / 56.5 -> 20.9 / 47.9 %: outdoors the road takes a horizontal plane
    through the bottom of the cars, which float 0.2 m above it, in every view alike. ("horizontal", "vertical"), 16
    views 320x240: room none / low 81.6 / 78.1 vs 82.5 / 79.1 %, and the planted-wrong-points test's back wall
    takes a vertical plane through a wrong line (tau 0.93 -> 0.57)."""
    contact_threshold: float = 0.03
    """Relative inverse-depth residual of a contact line's points to its plane: they lie between the two faces'
    pixel centres, up to a pixel off the true line (at 96x72 and 3 m, a pixel is 2.7 % of a floor's depth)."""
    contact_parallel_angle: float = 10.0
    """No contact plane of an orientation comes from a neighbour whose plane is within this many degrees of that
    orientation itself (0 = off): a horizontal plane through the rim of a table top is the table top's plane,
    which the segment already has as a neighbour's candidate (with ``neighbour_penalty``); as the segment's own
    contact plane it had no penalty, and the objects' backdrop above the table took it (objects/none frame 0:
    40 % of the backdrop from that round, 5 % of it right; 1.4 % with the test). 40 views 640x480, off -> 10:
    tau room none / low 89.7 / 88.8 -> 90.0 / 88.8, objects 67.6 / 65.3 -> 68.2 / 65.4, outdoor 18.0 / 66.0 -> 18.1 /
    66.1 %; at c >= 0.5 objects 94.5 / 85.2 -> 95.0 / 87.6 % (coverage 58.2 / 65.1 -> 57.9 / 63.5 %); objects/none
    abs-rel 17.1 -> 19.7 %; full texture within 0.1 point."""
    min_contact_points: int = 8
    """... a contact line needs this many boundary pixels on the fitted plane (they are points of the neighbour's
    plane, not noisy seeds, so fewer than ``min_plane_points`` do)."""
    neighbour_planes: int = 6
    """Each segment also tries the first plane of up to this many adjacent segments."""
    cost_truncation: float = 0.08
    """Photometric cost: max-channel colour difference to a source, truncated here (in [0, 1] units)."""
    cost_top_k: int = 2
    """... averaged over the sources with the lowest cost (occluded sources are ignored)."""
    segment_sources: float = 0.5
    """The segment term of the selection: per source the mean cost over the segment's band, then the mean of this
    fraction of the sources (the best ones; mvsa.classical_select.segment_costs); 1 = the band mean of the per-pixel
    best-``cost_top_k`` cost instead, which almost any plane of a uniform face passes: room/none frame 8, the table
    top's right plane 0.0004 and a wrong one 0.0000 that way, 0.012 vs 0.026 per source. 16 views 320x240, all
    frames, tau of the completed depth 1 -> 0.5: room none / low / full 63.6 / 68.8 / 76.1 -> 64.3 / 69.0 / 76.1,
    objects 44.9 / 58.5 / 76.3 -> 45.7 / 58.3 / 76.3, outdoor 16.6 / 19.2 / 39.4 -> 15.6 / 19.1 / 39.4 %; on
    frames 0/4/8/12 of room/none 64.5 -> 68.6 % (0.3 and 0.7: within 1 point of 0.5 with the span test)."""
    geometric_weight: float = 0.03
    """With the sources' own completed depths (``predict(src_completed_depths=...)``, what ``mvsa_splat precompute``
    passes), the segment term of each candidate also gets this weight times the share of the sources' votes that
    see through it (mvsa.classical_consistency.visibility_votes; 0 = off; without them: no term). A wrong plane
    that matches as well photometrically (an edge-bound face tilted about its best edge) is where the other views'
    own completions found the face. 16 views 320x240, frames 1/5/9/13, tau of the completed depth with 0 / 0.01 /
    0.03 / 0.1: room/none 73.3 / 74.7 / 79.5 / 76.3 %; 0 / 0.02 / 0.03 / 0.05: objects/none 51.8 / 54.2 / 54.2 /
    54.3, room/low 78.0 / 78.3 / 78.2 / 77.9 %."""
    geometric_rel_tol: float = 0.03
    """... a source agrees with a depth within this fraction of it."""
    transferred_planes: bool = True
    """With the sources' own completed depths, each segment also tries the plane that those completions, moved into
    this view, give it (mvsa.classical_transfer): a face fixed only by one straight edge (a ceiling under its far
    wall) leaves its tilt about that edge open in this view but not in a view that sees another of its edges."""
    transfer_min_fraction: float = 0.5
    """... that plane is a candidate only where at least this fraction of the sources' points landing on the
    segment are its inliers."""
    occlusion_costs: bool = True
    """With the sources' own completed depths, a source's colour counts for a candidate point only where that
    source's completion is not nearer there (an occluder in that view: the band of a floor along a table's edge
    matches the table's depth, not the floor's, in every source that the table hides it from)."""
    hidden_far_ratio: float = 0.3
    """... a candidate point that every source with it in view sees a surface in front of, nearer than this fraction
    of the point's depth, costs the truncation instead of having no colour evidence: it is far behind what every
    view saw (a plane far behind the scene), which would otherwise match for free. Frames 25 / 26 of room/none and
    38 / 2 of outdoor/low, tau and abs-rel of the completed depth: without this rule 83.9 / 80.2 % (abs-rel 4.0 /
    4.2 %) and 30.1 / 28.9 % (abs-rel 641 / 546 %); any hiding (0.97) 76.9 / 76.4 % (7.2 / 6.2 %) and 28.5 / 29.0
    % (16 / 19 %); 0.5: 80.1 / 79.8 % (6.3 / 5.5 %) and 30.3 / 29.0 % (15 / 17 %); 0.3: 83.9 / 80.2 % (4.0 / 4.1 %)
    and 30.2 / 29.1 % (16 / 18 %)."""
    cost_window: int = 3
    """Window (completion pixels, odd) of the local part of the cost; the segment mean is the other part."""
    sweep_penalty: float = 0.004
    """Added to the sweep's cost: where planes and sweep match equally well (uniform faces) the plane wins."""
    neighbour_penalty: float = 0.01
    """Added to the cost of a neighbour's plane: a segment keeps its own plane unless another one is clearly better."""
    seed: int = 0
    """Seed of the RANSAC samples (the result is deterministic for a seed)."""
    seed_min_agree: int = 1
    """With the sources' own sweep depths (``predict(src_sweep_depths=...)``, the two-stage capture flow of
    ``mvsa_splat precompute``), a confident pixel seeds the planes only where at least this many sources'
    sweeps agree with its depth (mvsa.classical_consistency; 0 = no check). Without them: no check.
    12 views 320x240, all frames, tau / abs-rel of the completed depth: room/none RANSAC seeds 0 and 1
    53.6 / 22.5 % and 52.7 / 28.5 % without the check, 57.5 / 12.2 % and 55.5 / 12.4 % with 1 (seeds within 3 %
    of the truth 48 -> 59 %); objects/none 42.2 -> 47.4 %; with 2: room 56.3, objects 40.3 % (too few seeds)."""
    seed_rel_tol: float = 0.03
    """... agreement = the source's sweep depth within this fraction of the seed's depth in that source
    (same rows, 1 source: 0.015 gave room 55.5 / objects 43.1 %, 0.02 54.5 / 46.8 %; the sweep's own depth steps
    and 1 % noise need the slack)."""
    seed_upsample: str = "bilinear"
    """How the sweep's depth and score reach the completion grid ("bilinear" or "nearest": same rows with the
    check, room 55.9 vs 57.5 %, objects 47.9 vs 47.4 %, i.e. within the noise of the plane fits)."""
