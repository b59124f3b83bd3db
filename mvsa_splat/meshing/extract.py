"""`mvsa_splat mesh`: a mesh from a trained Splatfacto-family model, or from precomputed MVSA depths.

From a model (``--load-config outputs/.../config.yml``): every selected training view is rendered
(colour + the model's ``surface_depth``, the planar / unbiased depth of the surface, or with
``--depth expected`` the alpha-blended expectation; masked where the accumulated alpha is low), the
cameras and depths are taken back from nerfstudio's dataparser frame (OpenGL camera, transformed and
scaled poses) to the capture's own frame and units (OpenCV camera, world_T_cam).

From depths (``--from-depths CAPTURE/mvsa``): the precomputed MVSA depth maps (optionally cut at
``--min-confidence``), fused by TSDF as in the paper (``--defaults paper``: its 4 cm voxels and
3.5 m max depth at metric scale).

Both then keep only real surface before fusing (`mvsa_splat.meshing.consistency`): a pixel survives
when ``--consistency-views`` of its neighbour views agree with its depth (COLMAP's fusion rule);
pixels whose rendered depth spreads along the ray (``--max-spread``: skins between a foreground and
a background, thick clouds) carry no depth, and with ``--prior fill`` take the run's MVSA depth
instead; ``--prior agree`` fuses the MVSA depth where it agrees with the rendered surface, and
``--prior fill-agree`` (the default for runs trained on maps) does both; the default voxel size and max depth are measured on the surviving (and, for maps, confident) surface; after
fusion, connected pieces below ``--min-component`` of the triangles are dropped. The filter needs
every view at once, so all selected views are held in memory (per view an H x W float32 depth and
its H x W x 3 uint8 image; plus an H x W float32 confidence for maps). The mesh is in the capture's
original units and frame; the sidecar ``<mesh>.json`` records the settings, what was undone and how
many pixels each filter removed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from mvsa.camera import flip_opencv_opengl
from mvsa_splat.captures.dataparser import dataparser_map
from mvsa_splat.captures.selection import parse_every
from mvsa_splat.meshing.consistency import (
    ConsistencySettings,
    filter_consistent,
    keep_consistent_spread,
    prior_where_agreeing,
    prior_wins_vote,
    prior_where_dropped,
    surface_fusion_params,
)
from mvsa_splat.meshing.fusion import (
    DepthView,
    clean_depth,
    fuse_depths_tsdf,
    params_dict,
    poisson_from_depths,
    remove_small_clusters,
    write_mesh,
)
from mvsa_splat.precompute.maps_folder import MapsFolder


RENDERED_CONSISTENCY_VIEWS = 0
MAPS_CONSISTENCY_VIEWS = 0
"""Off by default, by measurement (benchmarks/bench_geometry.py, room, 24 views 128 x 96, 600
iterations; F@1 % of the seen extent, precision, recall). Renders of mvsa-splatfacto with oracle
maps: off 0.950 / 0.955 / 0.946, 1 view 0.904 / 0.954 / 0.859, 2 views 0.835 / 0.952 / 0.743; with
plane-sweep maps: off 0.793 / 0.880 / 0.721, 2 views 0.764 / 0.943 / 0.642 — the filter buys
precision with more recall than it is worth once training keeps the Gaussians on the prior's
surface. The maps themselves: at the 1 % tolerance it removed 76 % of the oracle maps' pixels and
cut F@2 % from 0.53 to 0.17 at precision 0.999. Turn it on (2) for renders with floaters."""


DEFAULT_MAX_SPREAD = 0.04
"""--max-spread default (with --prior fill). Measured with benchmarks/bench_geometry.py (24 views 128x96,
600 iterations; F@1 % / F@2 %, mvsa-splatfacto meshes of the same trained models):
- objects, plane-sweep maps: no filter 0.870 / 0.948; 0.02 + fill 0.921 / 0.971; 0.04 + fill 0.916 / 0.972
  (fusion of the maps 0.913 / 0.970); 0.02 alone 0.872 / 0.932 (precision 0.98, recall lost where the
  splat is thick, so the filter is off without fill).
- outdoor, oracle: none 0.507 / 0.616; 0.02 0.498 / 0.628; 0.04 0.526 / 0.632 (fusion 0.468 / 0.617).
- outdoor, plane sweep: none 0.430 / 0.626; 0.02 0.306 / 0.438; 0.04 0.324 / 0.457 (fusion 0.306 / 0.473):
  the far, thick background is dropped and the unconfident sweep fills it badly.
- room: equal within 0.01 (oracle 0.96 / 0.995; plane sweep 0.79 / 0.88).
With --prior fill-agree (plane-sweep maps; 0.04 / 0.08 / 0.15): objects 0.917 / 0.973, 0.897 / 0.965, 0.874 /
0.950 (fusion 0.913 / 0.970); outdoor 0.336 / 0.462, 0.389 / 0.541, 0.412 / 0.585 (fusion 0.306 / 0.473);
oracle maps within 0.01. No value has both above the fusion; 0.04 keeps objects there."""


DEFAULT_PRIOR = "fill-agree"
"""What --prior auto means for a run trained on maps. Measured with benchmarks/bench_geometry.py (24 views
128x96, 600 iterations, --max-spread 0.04; F@1 % / F@2 % of the same trained models, fusion of the maps
in brackets): fill / fill-agree
- room, oracle: 0.965 / 0.995, 0.973 / 0.995 (0.967 / 0.989); plane sweep 0.786 / 0.879, 0.789 / 0.879 (0.776 / 0.873)
- objects, oracle: 0.983 / 1.000, 0.993 / 1.000 (0.988 / 1.000); plane sweep 0.916 / 0.972, 0.917 / 0.973 (0.913 / 0.970)
- outdoor, oracle: 0.526 / 0.632, 0.499 / 0.655 (0.468 / 0.617); plane sweep 0.324 / 0.457, 0.336 / 0.462 (0.306 / 0.473)
The agreeing MVSA depths are noisier than the splat's surface: normal consistency falls (room oracle
0.949 -> 0.917, objects oracle 0.934 -> 0.861, plane sweep -0.01 to -0.02)."""

DEFAULT_PRIOR_MIN_CONFIDENCE = 0.0
"""--prior-min-confidence default. Measured as DEFAULT_PRIOR (--prior fill; F@1 % / F@2 %): the far,
unconfident plane-sweep background of outdoor fills badly (0: 0.324 / 0.457; 0.15: 0.448 / 0.637 with
the spread-dropped pixels keeping the splat's depth, 0.366 / 0.525 with them left empty; 0.3: 0.439 /
0.621), but objects' plane-sweep edges need even unconfident MVSA depths (0: 0.916 / 0.972; 0.15:
0.887 / 0.960; 0.3: 0.876 / 0.951) and outdoor with oracle maps too (0: 0.526 / 0.632; 0.15: 0.507 /
0.620). Raise it for captures with a far, weakly matched background."""


DEFAULT_PRIOR_VOTE = True
"""--prior-vote default. Where a kept splat pixel and the MVSA depth disagree (beyond --prior-tol), the splat
is not always the better of the two: on the demo (classical maps) those pixels are 21 % of the fused ones and
the splat's depth there is a median 3.0 % off the truth, the MVSA depth 3.4 % — but 1.0 % where its
confidence is >= 0.4. Confidence alone does not decide it (taking MVSA depths of confidence >= 0.2: demo F@1 %
0.718 -> 0.742, objects with oracle maps 0.868 -> 0.989, but outdoor with oracle maps 0.566 -> 0.452, where the
maps carry per-pixel noise at confidence 1 and the splat has averaged it away); the neighbour maps' vote does.
Measured (F@1 %, benchmarks/bench_geometry.py models trained with the normal terms from step 200, and the
demo's model at c53b44f; off -> on): demo 0.718 -> 0.735 (the maps' fusion 0.732); objects 0.909 -> 0.913
(plane sweep), 0.868 -> 0.960 (oracle); room 0.791 -> 0.791, 0.969 -> 0.971; outdoor 0.389 -> 0.379,
0.566 -> 0.568. Voting at 2 % instead of --consistency-tol's 1 %: demo 0.733, objects 0.915 / 0.967, outdoor
0.373 / 0.579."""


DEFAULT_SPREAD_KEEP_VIEWS = 2
"""--spread-keep-views default: a pixel the spread filter dropped keeps the splat's depth when this many
neighbour renders agree with it (the --consistency-tol / -px / -neighbours check). Measured with
benchmarks/bench_geometry.py (24 views 128x96, 600 iterations, fill-agree, --max-spread 0.04; F@1 % / F@2 % of
the same trained models, fusion of the maps in brackets); 0 / 1 / 2 / 3:
- outdoor, plane sweep: 0.336 / 0.462, 0.425 / 0.607, 0.402 / 0.590, 0.392 / 0.566 (0.306 / 0.473); chamfer
  10.73, 5.49, 5.66, 7.02 (plain Splatfacto 8.51): the thick far background is a surface every view agrees on;
- objects, plane sweep: 0.917 / 0.973, 0.908 / 0.970, 0.915 / 0.972, 0.915 / 0.972 (0.913 / 0.970): the
  silhouettes' blends find no support, so they still take the prior;
- outdoor, oracle: 0.499 / 0.655, 0.502 / 0.654, 0.494 / 0.656, 0.487 / 0.650 (0.468 / 0.617);
- room and objects, oracle: within 0.002. A 2 % tolerance with 1 view: outdoor plane sweep 0.432 / 0.622,
  objects plane sweep 0.898 / 0.966 (below the fusion)."""


FILL_MODES = ("fill", "fill-agree")
"""The --prior modes that fill the pixels the alpha / spread filters dropped."""


class MeshError(ValueError):
    """The inputs of `mvsa_splat mesh` are unusable (named file, and what to do)."""


@dataclass
class MeshConfig:
    """Extract a mesh from a trained Splatfacto-family model or from precomputed MVSA depths."""

    load_config: Path | None = None
    """config.yml of a trained run (outputs/<exp>/<method>/<timestamp>/config.yml)."""
    from_depths: Path | None = None
    """A `mvsa_splat precompute` output folder (CAPTURE/mvsa): fuse its depths directly instead."""
    method: Literal["tsdf", "poisson"] = "tsdf"
    """TSDF fusion (Open3D ScalableTSDFVolume) or screened Poisson on back-projected depth points."""
    depth: Literal["surface", "expected"] = "surface"
    """Rendered depth to fuse: the model's surface_depth (planar / unbiased), or the expected depth."""
    voxel_size: float | None = None
    """Voxel size in capture units (default: 4 cm at metric scale, else median surface depth / 50)."""
    sdf_trunc: float | None = None
    """TSDF truncation in capture units (default: 3 voxels)."""
    max_depth: float | None = None
    """Depths beyond this (capture units) are ignored (default: 3.5 m at metric scale, else 1.2 x the
    98 % quantile of the surface depths that survive the filters)."""
    views: str = "every:1"
    """Which training views to use: ``every:K`` (every K-th view) or ``all``."""
    eval_views: bool = True
    """Also render the capture's held-out (evaluation) cameras, with the same --views stride: their poses
    see what the training views may not, and the maps fusion (--from-depths) fuses every view too. With a
    prior, their MVSA maps fill as the training views' do. Measured (F@1 %, without --prior-vote): the demo
    0.716 -> 0.718; benchmarks/bench_geometry.py outdoor 0.382 -> 0.389 (plane sweep) and 0.549 -> 0.566
    (oracle), room and objects within 0.003."""
    min_alpha: float = 0.5
    """Rendered pixels whose accumulated opacity is below this carry no depth."""
    max_spread: float | None = None
    """Rendered pixels whose depth spread along the ray (the model's depth_spread: std / mean of the
    Gaussians' depths it blends) is above this are no single surface and carry no depth (0 = off;
    models that do not render depth_spread are not filtered). Default: DEFAULT_MAX_SPREAD with
    --prior fill / fill-agree, off without (alone it costs more recall than it gains precision: see DEFAULT_MAX_SPREAD)."""
    min_confidence: float = 0.0
    """With --from-depths: drop pixels whose MVSA confidence is below this."""
    consistency_views: int | None = None
    """Keep a pixel only when at least this many neighbour views agree with its depth (0 = off;
    default 0: measured on the synthetic benchmark it cost more recall than it gained precision, see
    RENDERED_CONSISTENCY_VIEWS; 2 as COLMAP's fusion removes floaters that few views agree with)."""
    consistency_neighbours: int = 8
    """How many neighbour views (MVSAnywhere's source selection) each view is checked against."""
    consistency_tol: float = 0.01
    """Relative depth tolerance of the consistency check."""
    consistency_px: float = 1.0
    """Reprojection tolerance of the consistency check, in pixels (of the coarser of two views)."""
    prior: Literal["auto", "off", "fill", "agree", "fill-agree"] = "auto"
    """The run's MVSA depths in the mesh. ``fill``: where the alpha / spread filters removed the
    render's depth, fuse the MVSA depth (the splat where it is one sharp surface, the prior where it is
    not); ``agree``: where the MVSA depth agrees with the rendered surface, fuse the MVSA depth;
    ``fill-agree``: both; ``auto``: fill-agree for runs trained on maps (mvsa-splatfacto), off for runs
    without (plain Splatfacto). Measured: see DEFAULT_PRIOR."""
    prior_tol: float = 0.02
    """Relative tolerance within which the MVSA depth counts as agreeing (--prior agree, fill-agree)."""
    prior_min_confidence: float | None = None
    """--prior fill takes the MVSA depth only where its confidence is at least this; a pixel dropped
    for its spread where the MVSA depth is less confident keeps the splat's depth. Default:
    DEFAULT_PRIOR_MIN_CONFIDENCE."""
    prior_vote: bool = DEFAULT_PRIOR_VOTE
    """--prior agree / fill-agree: where the splat's surface and the MVSA depth disagree, the MVSA depth
    wins when more neighbour views' MVSA maps agree with it than with the splat (the --consistency-tol /
    -px / -neighbours check). Measured: see DEFAULT_PRIOR_VOTE."""
    spread_keep_views: int | None = None
    """A pixel the --max-spread filter dropped keeps the splat's depth when at least this many neighbour
    renders agree with it (the --consistency-tol / -px / -neighbours check; 0 = off): a thick but
    consistent surface stays, a silhouette's blend of two depths goes. Default: DEFAULT_SPREAD_KEEP_VIEWS."""
    prior_maps: Path | None = None
    """Maps folder for --prior fill / agree / fill-agree (default: the run's --pipeline.datamanager.mvsa-dir, else DATA/mvsa)."""
    min_component: float = 0.002
    """Drop connected pieces of the mesh with fewer than this fraction of its triangles."""
    min_component_triangles: int = 0
    """Also drop connected pieces with fewer than this many triangles."""
    defaults: Literal["surface", "paper"] = "surface"
    """Where the default voxel size / max depth come from: the filtered surface (median depth / 50,
    1.2 x its 98 % depth; on ScanNet-like 2 m scenes that is the paper's 4 cm), or the paper's 4 cm
    and 3.5 m when the metres per unit are known (measured on synthetic metric captures: a room with a
    3.7 m median depth lost its far half at 3.5 m, maps fusion F@2% 0.58 vs 0.99 with the surface)."""
    metres_per_unit: float | None = None
    """Metres per capture unit, for --defaults paper (default: what the capture says, if anything)."""
    output: Path | None = None
    """Where to write the mesh (.ply). Default: beside the config (mesh_<method>.ply) or in the depths folder."""


def views_stride(views: str) -> int:
    """``--views``: ``every:K`` -> K, ``all`` -> 1."""
    stride = parse_every(views, "--views", MeshError)
    if stride is None:
        raise MeshError(f"--views {views!r}: expected 'all' or 'every:K' with K >= 1")
    return stride


def capture_from_ns(
    c2w_ns_opengl: np.ndarray,  # [3 or 4, 4] nerfstudio camera_to_worlds (OpenGL, dataparser frame)
    dataparser_transform: np.ndarray,  # [3, 4] or [4, 4]
    dataparser_scale: float,
) -> np.ndarray:
    """world_T_cam (OpenCV, capture frame) of a nerfstudio camera.

    nerfstudio's dataparser maps capture points as ``p_ns = s * (R p + t)`` (``transform = [R | t]``,
    ``s``: :func:`~mvsa_splat.captures.dataparser.dataparser_map`), so ``p = R^-1 (p_ns / s - t)``;
    the rotation of a camera is left-multiplied by ``R``.
    """
    transform = np.eye(4)
    transform[:3, :] = np.asarray(dataparser_transform, dtype=np.float64)[:3, :]
    c2w = np.eye(4)
    c2w[:3, :] = np.asarray(c2w_ns_opengl, dtype=np.float64)[:3, :]
    c2w[:3, 3] /= float(dataparser_scale)
    c2w_capture_opengl = np.linalg.inv(transform) @ c2w
    return flip_opencv_opengl(c2w_capture_opengl)


def _load_pipeline(config_path: Path):
    """(pipeline, checkpoint path, step) of a trained run, with errors that say what to do."""
    from nerfstudio.utils.eval_utils import eval_setup

    from mvsa_splat.splat.checkpoint_globals import register_checkpoint_globals

    if not config_path.is_file():
        raise MeshError(f"{config_path}: no such config; pass the config.yml that ns-train wrote")
    # nerfstudio checkpoints hold numpy scalars, which torch>=2.6's weights-only loading refuses
    register_checkpoint_globals()
    try:
        _, pipeline, checkpoint, step = eval_setup(config_path, test_mode="inference")
    except KeyError as err:
        raise MeshError(f"{config_path}: unknown method {err}; is the mvsa-splat plugin installed (pip install -e .)?") from err
    return pipeline, checkpoint, step


def _fused_depth(rendered: dict, wanted: str, config_path: Path, notes: set[str]):
    """The rendered depth to fuse, [H, W, 1] nerfstudio units: surface_depth, falling back to the
    expected depth (with a note) for models that do not render it."""
    if wanted == "surface":
        if rendered.get("surface_depth") is not None:
            return rendered["surface_depth"], "surface_depth"
        notes.add("the model renders no surface_depth (plain Splatfacto or an older run): fusing its expected depth")
    if rendered.get("depth") is None:
        raise MeshError(f"{config_path}: the model renders no depth; mesh extraction needs a Splatfacto-family model")
    return rendered["depth"], "depth"


def _prior_depth(maps: MapsFolder, stem: str, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray | None] | None:
    """The run's MVSA depth of one view (capture units) and its confidence (None without a map) at the
    render's size (H, W), nearest map pixel; None where the view has no depth map."""
    import torch

    from mvsa_splat.splat.datamanager import nearest_resize

    if not maps.has("depth", stem):
        return None
    depth = np.nan_to_num(maps.load_depth(stem), nan=0.0, posinf=0.0, neginf=0.0)  # [Hc, Wc]
    confidence = maps.load_confidence(stem, depth.shape)  # [Hc, Wc] or None

    def resized(array: np.ndarray) -> np.ndarray:
        return nearest_resize(torch.from_numpy(np.ascontiguousarray(array))[..., None], size)[..., 0].numpy()

    return resized(depth), (resized(confidence) if confidence is not None else None)


def _rendered_views(config_path: Path, every: int, config: MeshConfig, info: dict, filters: dict):
    """Render the training views of a trained model, as views in the capture's frame and units.

    Returns ``(views, priors, dropped, spread_depths, prior_mode)``: ``priors`` [H, W] per view (None
    where a view has no map) when the prior is used, else None; with a prior, ``dropped`` [H, W] bool
    per view, the pixels the alpha and spread filters removed (an empty list without a prior), and
    ``spread_depths`` [H, W] per view, the rendered depth the spread filter removed (0 elsewhere; an
    empty list without the spread filter); ``prior_mode`` what ``--prior`` resolved to. Counts what the
    filters removed into ``filters``.
    """
    import torch
    from rich.progress import track

    from mvsa_splat.captures import load_capture
    from mvsa_splat.splat.datamanager import cameras_distorted

    pipeline, checkpoint, step = _load_pipeline(config_path)
    datamanager = pipeline.datamanager
    outputs = datamanager.train_dataparser_outputs
    capture = load_capture(Path(datamanager.config.dataparser.data), check_images=False)
    transform, scale = dataparser_map(capture, outputs)
    info.update(
        checkpoint=str(checkpoint), step=int(step), dataparser_transform=transform.tolist(), dataparser_scale=scale,
        undone="poses mapped back with the inverse dataparser transform, depths divided by the dataparser scale",
    )
    cameras, names = outputs.cameras, list(outputs.image_filenames)
    sources = [(cameras, names)]
    eval_dataset = getattr(datamanager, "eval_dataset", None) if config.eval_views else None
    if eval_dataset is not None:  # eval-mode "all" repeats the training views: those are skipped
        trained = {Path(name).stem for name in names}
        held_out = [i for i, name in enumerate(eval_dataset.image_filenames) if Path(name).stem not in trained]
        if held_out:
            sources.append((eval_dataset.cameras[torch.tensor(held_out)],
                            [eval_dataset.image_filenames[i] for i in held_out]))
    maps = None
    run_maps = getattr(datamanager, "maps", None)
    trained_on_maps = run_maps is not None and bool(getattr(pipeline.model.config, "regularise", False))
    mode = config.prior
    if mode == "auto":  # plain Splatfacto (even on our datamanager, regularise False) gets no prior
        mode = DEFAULT_PRIOR if trained_on_maps and not cameras_distorted(cameras) else "off"
    if mode != "off":
        if cameras_distorted(cameras):
            raise MeshError(f"{config_path}: --prior {mode} needs undistorted cameras "
                            "(nerfstudio crops distorted images, so the maps do not line up)")
        if config.prior_maps is not None:
            maps = MapsFolder(config.prior_maps)
        else:  # plain Splatfacto's datamanager has no maps: DATA/mvsa
            maps = run_maps or MapsFolder.of_capture(capture.root)
        if not maps.has_depth_folder():
            raise MeshError(f"{maps.root}: no depth/ folder for --prior {mode}; pass --prior-maps or run "
                            f"`mvsa_splat precompute --data {capture.root}`")
        info.update(prior_maps=str(maps.root))
    max_spread = config.max_spread if config.max_spread is not None else (DEFAULT_MAX_SPREAD if mode in FILL_MODES else 0.0)
    info.update(prior=mode, max_spread=max_spread)
    model = pipeline.model
    device = next(model.parameters()).device
    views, priors, dropped, spread_depths, notes, fused_keys = [], [], [], [], set(), set()
    selected = [(source, index, name) for source, source_names in sources
                for index, name in list(enumerate(source_names))[::every]]
    info.update(rendered_views=len(selected), held_out_views=sum(1 for s in selected if s[0] is not cameras))
    for source, index, name in track(selected, description="rendering views"):
        camera = source[index : index + 1].to(device)
        with torch.no_grad():
            rendered = model.get_outputs_for_camera(camera)
        depth_ns, key = _fused_depth(rendered, config.depth, config_path, notes)
        fused_keys.add(key)
        depth = np.nan_to_num(depth_ns[..., 0].float().cpu().numpy() / scale, nan=0.0, posinf=0.0, neginf=0.0)
        alpha = rendered["accumulation"][..., 0].float().cpu().numpy()
        low_alpha = (depth > 0) & (alpha < config.min_alpha)
        spread = rendered.get("depth_spread")
        spread = spread[..., 0].float().cpu().numpy() if spread is not None else np.zeros_like(depth)
        spread_out = (depth > 0) & ~low_alpha & (spread > max_spread) if max_spread > 0 else np.zeros_like(low_alpha)
        filters["rendered_pixels"] = filters.get("rendered_pixels", 0) + int((depth > 0).sum())
        filters["removed_by_alpha"] = filters.get("removed_by_alpha", 0) + int(low_alpha.sum())
        filters["removed_by_spread"] = filters.get("removed_by_spread", 0) + int(spread_out.sum())
        if maps is not None:  # what the prior may fill: only kept when there is one
            dropped.append(low_alpha | spread_out | ~(depth > 0))
        if max_spread > 0:  # what the spread filter took: a consistent surface gets it back, else a fallback
            spread_depths.append(np.where(spread_out, depth, 0.0).astype(np.float32))
        depth = np.where(low_alpha | spread_out, 0.0, depth).astype(np.float32)
        image = (rendered["rgb"].clamp(0, 1).cpu().numpy() * 255).round().astype(np.uint8)
        K = camera.get_intrinsics_matrices()[0].cpu().numpy().astype(np.float64)  # +0.5 pixel centres
        world_T_cam = capture_from_ns(camera.camera_to_worlds[0].cpu().numpy(), transform, scale)
        stem = Path(name).stem
        views.append(DepthView(depth, K, world_T_cam, image, stem))
        if maps is not None:
            priors.append(_prior_depth(maps, stem, depth.shape))
    if max_spread > 0 and "depth_spread" not in rendered:
        notes.add("the model renders no depth_spread (plain Splatfacto or an older run): --max-spread not applied")
    for note in sorted(notes):
        print(f"mvsa_splat mesh: note: {note}")
    info.update(depth_fused=sorted(fused_keys), notes=sorted(notes))
    return views, (priors if maps is not None else None), dropped, spread_depths, mode


def _cut_confidence(views: list[DepthView], min_confidence: float) -> tuple[list[DepthView], int]:
    """--from-depths: the views without pixels below ``min_confidence`` (where confidence maps exist)."""
    if min_confidence <= 0:
        return views, 0
    cut, removed = [], 0
    for view in views:
        if view.confidence is None:
            cut.append(view)
            continue
        low = (clean_depth(view.depth) > 0) & (view.confidence < min_confidence)
        removed += int(low.sum())
        cut.append(replace(view, depth=np.where(low, 0.0, clean_depth(view.depth)).astype(np.float32)))
    return cut, removed


def _with_prior(views: list[DepthView], priors: list, dropped: list[np.ndarray], spread_depths: list[np.ndarray],
                mode: str, tolerance: float, min_confidence: float = 0.0,
                prefer: list[np.ndarray] | None = None) -> tuple[list[DepthView], int]:
    """--prior fill / agree / fill-agree: each view's depth with the prior's where the splat's render
    was dropped (fill) and/or where the two agree or ``prefer`` ([H, W] bool per view, the vote) says the
    prior wins (agree); how many pixels took it. A prior below
    ``min_confidence`` fills nothing; a pixel dropped for its spread then keeps the splat's depth. Filled views carry a
    confidence (the prior's where it filled, 1 on the splat's pixels), so that the fusion defaults
    are measured on the confident surface, as for --from-depths."""
    out, used = [], 0
    prefer = prefer if prefer is not None else [None] * len(views)
    for view, prior, hole, spread_depth, wins in zip(views, priors, dropped, spread_depths, prefer):
        if prior is None:
            out.append(view)
            continue
        prior_depth, prior_confidence = prior
        if mode == "fill-agree":  # the splat's kept pixels take the prior's depth where the two agree
            agreed_depth, agreed = prior_where_agreeing(view.depth, prior_depth, tolerance, wins)
            view = replace(view, depth=agreed_depth)
            used += agreed
        if mode in FILL_MODES:
            if min_confidence > 0 and prior_confidence is not None:
                prior_depth = np.where(prior_confidence >= min_confidence, prior_depth, 0.0)
            depth, count = prior_where_dropped(view.depth, hole, prior_depth, fallback=spread_depth)
            confidence = None
            if prior_confidence is not None:
                confidence = np.where(hole & (prior_depth > 0), prior_confidence, 1.0).astype(np.float32)
            out.append(replace(view, depth=depth, confidence=confidence))
        else:
            depth, count = prior_where_agreeing(view.depth, prior_depth, tolerance, wins)
            out.append(replace(view, depth=depth))
        used += count
    return out, used


def _capture_of(mvsa_dir: Path):
    """The capture a precompute folder belongs to (recorded in its index, else the parent folder)."""
    from mvsa_splat.captures import load_capture

    index = MapsFolder(mvsa_dir).read_index() or {}
    recorded = index.get("capture")
    root = Path(recorded) if isinstance(recorded, str) and Path(recorded).exists() else mvsa_dir.parent
    return load_capture(root)


def _metres_per_unit_of_run(config_path: Path) -> float | None:
    """The capture's metres-per-unit, when the trained run's data folder says so."""
    import yaml

    try:
        config = yaml.load(config_path.read_text(), Loader=yaml.Loader)
        data = Path(config.pipeline.datamanager.data or config.data)
    except Exception:  # noqa: BLE001 - a best-effort default; the fusion falls back to depth statistics
        return None
    try:
        from mvsa_splat.captures import load_capture

        return load_capture(data).metres_per_unit
    except Exception:  # noqa: BLE001
        return None


def _consistency_views(config: MeshConfig) -> int:
    """--consistency-views, or its default for the source (see MeshConfig.consistency_views)."""
    if config.consistency_views is not None:
        return config.consistency_views
    return RENDERED_CONSISTENCY_VIEWS if config.load_config is not None else MAPS_CONSISTENCY_VIEWS


def _spread_keep_views(config: MeshConfig) -> int:
    return DEFAULT_SPREAD_KEEP_VIEWS if config.spread_keep_views is None else config.spread_keep_views


def _prior_min_confidence(config: MeshConfig) -> float:
    return DEFAULT_PRIOR_MIN_CONFIDENCE if config.prior_min_confidence is None else config.prior_min_confidence


def _settings(config: MeshConfig) -> dict:
    return {key: (str(value) if isinstance(value, Path) else value) for key, value in asdict(config).items()}


def run(config: MeshConfig) -> Path:
    if (config.load_config is None) == (config.from_depths is None):
        raise MeshError("give exactly one of --load-config (a trained model) or --from-depths (CAPTURE/mvsa)")
    every = views_stride(config.views)
    consistency = ConsistencySettings(
        _consistency_views(config), config.consistency_neighbours, config.consistency_tol, config.consistency_px
    )
    consistency.check()
    if config.prior in ("agree", "fill", "fill-agree") and config.load_config is None:
        raise MeshError(f"--prior {config.prior} combines a trained model's rendered surface with its maps; it needs --load-config")
    if config.max_spread is not None and config.max_spread < 0:
        raise MeshError(f"--max-spread {config.max_spread}: must be >= 0 (0 = off; a relative depth spread, e.g. {DEFAULT_MAX_SPREAD})")
    if not 0 <= _spread_keep_views(config) <= config.consistency_neighbours:
        raise MeshError(f"--spread-keep-views {config.spread_keep_views}: must be in [0, --consistency-neighbours "
                        f"{config.consistency_neighbours}] (0 = off)")
    if not 0.0 <= _prior_min_confidence(config) <= 1.0:
        raise MeshError(f"--prior-min-confidence {config.prior_min_confidence}: must be in [0, 1] (an MVSA confidence)")
    for name in ("voxel_size", "sdf_trunc", "max_depth"):
        value = getattr(config, name)
        if value is not None and not value > 0:
            raise MeshError(f"--{name.replace('_', '-')} {value}: must be > 0 (capture units), or left out for the default")
    if config.prior_tol <= 0:
        raise MeshError(f"--prior-tol {config.prior_tol}: must be > 0 (a relative depth tolerance, e.g. 0.02)")
    info: dict = {"method": config.method, "units": "capture units", "frame": "capture world frame"}
    info["settings"] = _settings(config) | {"consistency_views": consistency.min_views,
                                            "prior_min_confidence": _prior_min_confidence(config),
                                            "spread_keep_views": _spread_keep_views(config)}
    filters: dict = {}
    metres_per_unit = config.metres_per_unit
    priors, spread_depths = None, []
    if config.from_depths is not None:
        from mvsa_splat.meshing.fusion import iter_precomputed_views

        mvsa_dir = config.from_depths
        if not MapsFolder(mvsa_dir).has_depth_folder():
            raise MeshError(f"{mvsa_dir}: no depth/ folder; run `mvsa_splat precompute --data CAPTURE` and pass CAPTURE/mvsa")
        capture = _capture_of(mvsa_dir)
        metres_per_unit = metres_per_unit if metres_per_unit is not None else capture.metres_per_unit
        views = list(iter_precomputed_views(capture, mvsa_dir, every=every))
        filters["depth_pixels"] = sum(int((clean_depth(v.depth) > 0).sum()) for v in views)
        views, filters["removed_by_confidence"] = _cut_confidence(views, config.min_confidence)
        info.update(source=f"precomputed depths {mvsa_dir}", capture=str(capture.root))
        output = config.output or mvsa_dir / f"mesh_{config.method}.ply"
    else:
        assert config.load_config is not None
        if metres_per_unit is None:
            metres_per_unit = _metres_per_unit_of_run(config.load_config)
        views, priors, dropped, spread_depths, prior_mode = _rendered_views(config.load_config, every, config, info, filters)
        info.update(source=f"trained model {config.load_config}", min_alpha=config.min_alpha)
        output = config.output or config.load_config.parent / f"mesh_{config.method}.ply"

    if spread_depths:  # rendered views with the spread filter on
        spread_check = replace(consistency, min_views=_spread_keep_views(config))
        views, kept_masks, filters["spread_kept_by_consistency"] = keep_consistent_spread(views, spread_depths, spread_check)
        if priors is not None:  # a kept pixel is the splat's surface again: nothing to fill there
            dropped = [hole & ~kept for hole, kept in zip(dropped, kept_masks)]
    views, consistency_stats = filter_consistent(views, consistency)
    filters["removed_by_consistency"] = consistency_stats["removed_pixels"]
    paper_scale = metres_per_unit if config.defaults == "paper" else None
    if priors is not None:
        prefer = None
        if config.prior_vote and prior_mode in ("agree", "fill-agree"):
            prefer = prior_wins_vote(views, [p[0] if p is not None else None for p in priors], replace(consistency, min_views=1))
            filters["prior_won_vote"] = int(sum(int(m.sum()) for m in prefer))
        fallbacks = spread_depths or [None] * len(views)  # without the spread filter nothing falls back
        views, filters["prior_pixels"] = _with_prior(views, priors, dropped, fallbacks, prior_mode,
                                                     config.prior_tol, _prior_min_confidence(config), prefer)
    # after the prior's pixels: the defaults describe the surface that is fused
    params, surface = surface_fusion_params(views, config.voxel_size, config.sdf_trunc, config.max_depth, paper_scale)
    filters["fused_pixels"] = sum(int((clean_depth(v.depth) > 0).sum()) for v in views)
    print(f"mesh: {len(views)} views, {filters['fused_pixels']} pixels kept ({filters}); voxel {params.voxel_size:.4g}, "
          f"sdf_trunc {params.sdf_trunc:.4g}, max depth {params.max_depth:.4g} (capture units; {params.how})")
    if config.method == "tsdf":
        mesh = fuse_depths_tsdf(views, params.voxel_size, params.sdf_trunc, params.max_depth, min_cluster_fraction=0.0, log=None)
    else:
        mesh = poisson_from_depths(views, params.voxel_size, params.max_depth, min_cluster_fraction=0.0, log=None)
    triangles = len(mesh.triangles)
    remove_small_clusters(mesh, config.min_component, config.min_component_triangles)
    if len(mesh.triangles) == 0:
        raise MeshError(f"every piece of the mesh is below --min-component {config.min_component} / "
                        f"--min-component-triangles {config.min_component_triangles}; lower them")
    filters["triangles_removed_by_min_component"] = triangles - len(mesh.triangles)
    info.update(params_dict(params), metres_per_unit=metres_per_unit, surface=surface, filters=filters,
                vertices=len(mesh.vertices), triangles=len(mesh.triangles))
    write_mesh(mesh, output, info)
    print(f"mesh: {len(mesh.triangles)} triangles -> {output} (capture units; settings in {output}.json)")
    return output


def main(argv: list[str] | None = None, prog: str = "mvsa_splat mesh") -> None:
    config = tyro.cli(MeshConfig, args=argv, prog=prog)
    try:
        run(config)
    except (MeshError, OSError, ValueError) as err:  # ConsistencyError, FusionError, MapFileError: ValueErrors
        raise SystemExit(f"mvsa_splat mesh: {err}") from None
