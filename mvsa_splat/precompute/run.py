"""`mvsa_splat precompute`: MVSA depth, normals and confidence for every training view of a capture.

Two phases, both resumable:

1. per frame: select sources (scale-free), run the model (heuristic range + one refinement),
   upsample to the capture's image size, compute normals -> ``depth/`` and ``normal/``;
2. per frame, once every depth exists: multi-view consistency against the sources' own depths
   -> ``confidence/`` and ``preview/``.

The index (``mvsa_index.json``) records the settings (and their hash), conventions, the sources
and depth ranges of each frame, timings, and each frame's status. Under torchrun each rank does
a contiguous block of frames and keeps its own shard index; rank 0 merges them at the end.

Model resolution (``--keep-aspect``, the default): the budget is ``--max-pixels`` or the area of
``--resolution``; the height is a multiple of 32 (8 for the weights-free models, whose sweep and planes
need no network stride), the width is the multiple nearest to height x (capture aspect), and the
largest such size within the budget is used (640x480 budget: 4:3 -> 640x480, 16:9 -> 736x416, 3:2 ->
672x448). ``--no-keep-aspect`` uses ``--resolution`` as is (the official code squashes every image to
640x480).
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import torch
import tyro

from mvsa_splat import __version__
from mvsa_splat.captures.selection import parse_every
from mvsa_splat.captures.validate import capture_fingerprint  # noqa: F401 - also this module's API
from mvsa_splat.precompute import distributed as dist_utils
from mvsa_splat.precompute import maps_folder as pio
from mvsa_splat.precompute.confidence import ConsistencyThresholds
from mvsa_splat.precompute.feature_cache import FeatureCache
from mvsa_splat.precompute.estimator import MissingCheckpointError, frame_stem, sweep_working_pixels
from mvsa_splat.precompute.phases import PhaseTimes, phase_confidence, phase_depth, phase_table
from mvsa_splat.precompute.preflight import (PrecomputeInputError, check_device, check_option_ranges,
                                             check_output_writable, writer_lock)

PIPELINE_VERSION = "mvsa-precompute/1"
SIZE_MULTIPLE = 32
WEIGHTS_FREE_MULTIPLE = 8
"""The model sides' multiple for planesweep and classical (no network stride). With 32 a 320x240 capture ran at 288x224
(resampled, 3.6 % off its aspect); at its own 320x240 classical's tau (16 views, all frames, no oriented planes) rose
on room / objects / outdoor none 72.9 / 49.9 / 14.1 -> 77.0 / 54.8 / 16.8 % and low 73.1 / 58.1 / 21.7 -> 74.2 /
59.5 / 22.2 %. A 640x480 capture still runs at a 320x240 budget (now exactly 320x240; room none at 40 views, with
oriented planes and a 0.003 free-plane penalty: 78.3 % at 288x224, 77.6 % at 320x240, 75.7 % at 640x480 with
--resolution 640x480)."""
DEFAULT_RESOLUTION = {"mvsa": "640x480", "planesweep": "320x240", "classical": "320x240"}
ASPECT_RULE = ("H a multiple of {m}, W the multiple of {m} nearest to H x capture aspect, the largest such "
               "size within the pixel budget")


def size_multiple(model: str) -> int:
    """The multiple of the model sides: the network's stride for mvsa, 8 for the weights-free models."""
    return WEIGHTS_FREE_MULTIPLE if model in ("planesweep", "classical") else SIZE_MULTIPLE


class SettingsChangedError(PrecomputeInputError):
    """The output folder holds results made with other settings."""


class SelectionError(PrecomputeInputError):
    """A ``--frames``, ``--resolution`` or ``--output`` value that cannot be used."""


@dataclass
class PrecomputeConfig:
    """Compute MVSA depth, normals and multi-view confidence for every view of a capture."""

    data: Path
    """Capture folder (nerfstudio transforms.json or COLMAP sparse model) or a transforms.json."""
    checkpoint: Optional[Path] = None
    """MVSAnywhere checkpoint (official mvsanywhere_hero.ckpt / mvsanywhere_dot.ckpt); default: $MVSA_CHECKPOINT."""
    model: Literal["mvsa", "planesweep", "classical"] = "mvsa"
    """mvsa: the network from --checkpoint; planesweep: the weights-free classical plane sweep; classical: the
    plane sweep completed with planar priors over weakly textured faces (mvsa.classical, weights-free)."""
    output: Optional[Path] = None
    """Output folder; default CAPTURE/mvsa."""
    resolution: Optional[str] = None
    """Model input size WxH; with --keep-aspect only its pixel count is used (the budget). Default: 640x480 (the
    official MVSA size) for mvsa; for planesweep 320x240 or the capture's size if smaller (its cost grows with
    the pixels, its accuracy little)."""
    max_pixels: Optional[int] = None
    """Pixel budget of the model input (overrides the area of --resolution)."""
    keep_aspect: bool = True
    """Keep the capture's aspect within the budget instead of squashing: H a multiple of 32 (planesweep, classical:
    8), W the multiple nearest H x aspect, the largest such size within the budget (640x480 budget: 16:9 -> 736x416)."""
    num_sources: int = 7
    """Source views per reference frame."""
    device: str = "cpu"
    """cpu, cuda or cuda:N (under torchrun cuda means cuda:LOCAL_RANK)."""
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    """Network precision (bf16 = autocast): auto = bf16 on GPUs and on CPUs with native bf16 (AVX512-BF16 / AMX),
    fp32 elsewhere (emulated bf16 is many times slower); the run prints which it picked and records it."""
    batch_size: int = 1
    """Reference frames per forward pass."""
    frames: str = "all"
    """Frames to process: all, A:B[:S] (slice of the capture's frame order), every:K, or a comma list of indices/stems."""
    overwrite: bool = False
    """Recompute the selected frames even where maps exist, replacing each frame's files as its new ones are
    written (nothing is deleted first); needed when a setting the maps depend on changed (model, checkpoint,
    resolution, sources, precision, thresholds; not --frames/--device/--batch-size)."""
    confidence_rel_depth: float = 0.03
    """A source view agrees when the round-trip depth differs by at most this fraction."""
    confidence_reproj_px: float = 1.5
    """... and the round trip lands within this many pixels (of the model resolution)."""
    sky_threshold: float = 0.5
    """Pixels with sky probability above this are invalid (depth 0); 1 keeps everything."""
    normal_smoothing: float = 3.0
    """Spatial sigma (model pixels) of the edge-preserving filter applied to depth before normals; 0 = none."""
    normal_dtype: Literal["float16", "float32"] = "float16"
    """Storage type of normal/<stem>.npy."""
    cache_mb: int = 2048
    """Memory bound of the per-frame cache (images, matching features, depths); 0 disables it."""
    loader_threads: int = 1
    """Background threads that read and resize images ahead of the network."""
    num_threads: Optional[int] = None
    """torch CPU threads (default: torch's own choice)."""
    preview_width: int = 256
    """Width of each of the four preview panels."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        check_option_ranges(self)


@dataclass
class PrecomputeSummary:
    output: Path
    index_path: Path
    frames: int
    depth_computed: int = 0
    depth_skipped: int = 0
    confidence_computed: int = 0
    confidence_skipped: int = 0
    seconds: dict = field(default_factory=dict)
    cache: dict = field(default_factory=dict)
    phases: dict = field(default_factory=dict)
    """Per phase (load images, predict, upsample, normals, write maps, index, read maps, confidence,
    preview): wall and CPU seconds summed over this rank's frames, and wall seconds per frame."""


# ---------------------------------------------------------------------------------------------
# options


def parse_wh(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SelectionError(f"--resolution {text!r}: expected WIDTHxHEIGHT, e.g. 640x480") from None
    if width <= 0 or height <= 0:
        raise SelectionError(f"--resolution {text!r}: sides must be positive")
    return width, height


def model_resolution(image_wh: tuple[int, int], resolution: str, max_pixels: int | None,
                     keep_aspect: bool, multiple: int = SIZE_MULTIPLE) -> tuple[int, int]:
    """Model input (H, W): see the module docstring for the rule."""
    width, height = parse_wh(resolution)
    if not keep_aspect:
        if width % multiple or height % multiple:
            raise SelectionError(f"--resolution {resolution}: both sides must be multiples of {multiple}")
        return height, width
    budget = int(max_pixels) if max_pixels else width * height
    aspect = image_wh[0] / image_wh[1]
    best = None
    h = multiple
    while h * multiple <= budget:
        w = max(multiple, round(h * aspect / multiple) * multiple)
        if w * h <= budget:
            key = (w * h, -abs(np.log(w / h / aspect)))
            if best is None or key > best[0]:
                best = (key, (h, w))
        h += multiple
    if best is None:
        raise SelectionError(f"pixel budget {budget} is below one {multiple}x{multiple} block")
    return best[1]


def parse_frames(selection: str, stems: list[str]) -> list[int]:
    """Frame indices for ``--frames`` (sorted, unique)."""
    n = len(stems)
    text = selection.strip()
    try:
        stride = 1 if text == "" else parse_every(text, "--frames", SelectionError)
        if stride is not None:
            return list(range(0, n, stride))
        if ":" in text:
            parts = [int(p) if p else None for p in text.split(":")]
            return list(range(n))[slice(*parts)]
        by_stem = {stem: i for i, stem in enumerate(stems)}
        chosen = set()
        for item in text.split(","):
            item = item.strip()
            if item in by_stem:
                chosen.add(by_stem[item])
            elif item.lstrip("-").isdigit() and -n <= int(item) < n:
                chosen.add(int(item) % n)
            else:
                raise SelectionError(f"--frames: {item!r} is neither a frame index (0..{n - 1}) nor an image stem")
        return sorted(chosen)
    except (ValueError, ZeroDivisionError) as err:
        if isinstance(err, SelectionError):
            raise
        raise SelectionError(f"--frames {selection!r}: expected all, A:B[:S], every:K or a comma list") from None


def settings_hash(settings: dict) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


CONVENTIONS = {
    "camera_frame": "OpenCV (x right, y down, z forward)",
    "world_T_cam": "camera-to-world",
    "pixel_centres": "+0.5 (the top-left pixel's centre is (0.5, 0.5), as COLMAP/nerfstudio)",
    "K": "per frame at the saved map resolution (the capture's image size); for distorted cameras "
         "the undistorted K, and the maps refer to the undistorted image",
    "depth": "float32 [H, W], z along the optical axis, in capture units (the poses' units), 0 = invalid",
    "normal": "[H, W, 3] unit vectors in the OpenCV camera frame, facing the camera (n . viewdir <= 0), "
              "0 where depth is invalid; from the model-resolution depth (bilateral-filtered in log depth, "
              "settings.normal_smoothing) by mvsa.geometry.normals_from_depth, upsampled bilinearly",
    "confidence": "float32 [H, W] in [0, 1]: agreeing / considered source views (0 where invalid or unchecked)",
    "preview": "JPEG: image | depth (inverse, turbo) | normals ((1 - n) / 2 as RGB) | confidence (viridis)",
}


# ---------------------------------------------------------------------------------------------
# the run


def run_precompute(config: PrecomputeConfig, model=None, model_info: dict | None = None) -> PrecomputeSummary:
    """Run both phases (see the module docstring); ``model``/``model_info``: an already built
    estimator and the description of its weights instead of ``--checkpoint`` (benchmarks)."""
    from mvsa_splat.captures.validate import validate_capture
    from mvsa_splat.precompute.estimator import build_estimator, resolve_precision

    # everything is checked (options, device, capture, output folder, checkpoint, settings) before
    # anything is written; --overwrite then replaces each frame's files as its new ones are written
    check_option_ranges(config)
    check_device(config.device)
    if config.num_threads:
        torch.set_num_threads(config.num_threads)
    rank = dist_utils.setup(config.device)
    started = time.perf_counter()
    try:
        capture = validate_capture(config.data, decode_images=rank.is_main)
        frames = list(capture.frames)
        stems = [frame_stem(f) for f in frames]
        if len(frames) < 2:
            raise PrecomputeInputError(f"{config.data}: precompute needs at least 2 posed frames, found {len(frames)}")
        poses = np.stack([np.asarray(f.world_T_cam, dtype=np.float64) for f in frames])  # [N, 4, 4]
        selected = parse_frames(config.frames, stems)
        maps = output_folder(config)
        check_output_writable(maps, [frames[i] for i in selected], rank)
        max_pixels = budget_pixels(config, frames[0])
        resolution_hw = model_resolution((frames[0].width, frames[0].height), budget_text(config), max_pixels,
                                         config.keep_aspect, size_multiple(config.model))
        select = source_selector(poses, config.num_sources)
        sources = {i: select(i) for i in selected}
        cache = FeatureCache(config.cache_mb * 2**20)
        device = dist_utils.rank_device(config.device, rank)
        precision, why = resolve_precision(config.precision, device, config.model)
        if rank.is_main and config.precision == "auto" and config.model == "mvsa":
            print(f"mvsa_splat precompute: precision auto -> {precision} ({why})")
        estimator = build_estimator(config.model, config.checkpoint, resolution_hw, device, precision,
                                    config.sky_threshold, cache, model, model_info)
        if estimator.kind == "classical" and model is None:  # two-stage: seeds checked against the sources' sweeps
            from mvsa_splat.precompute.classical_two_stage import TwoStageClassical

            estimator.model = TwoStageClassical(estimator.model, capture, poses, sources, selected, resolution_hw,
                                                device, select)
        settings = _settings(config, estimator, resolution_hw, poses, frames, stems)
        digest = settings_hash(settings)
        with writer_lock(maps, rank):
            _check_settings(maps, settings, digest, config.overwrite, rank)
            thresholds = ConsistencyThresholds(config.confidence_rel_depth, config.confidence_reproj_px)
            ctx = RunContext(config, capture, frames, stems, poses, maps, estimator, cache, rank, digest,
                             _header(config, settings, digest, estimator, max_pixels), sources, thresholds)
            return _run_phases(ctx, selected, started)
    finally:
        dist_utils.teardown(rank)


def _run_phases(ctx: "RunContext", selected: list[int], started: float) -> PrecomputeSummary:
    """Both phases over this rank's frames, the merged index at the end (rank 0)."""
    rank, maps, cache = ctx.rank, ctx.maps, ctx.cache
    mine = dist_utils.shard(selected, rank)
    summary = PrecomputeSummary(output=maps.root, index_path=maps.index_path, frames=len(selected))
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        summary.depth_computed, summary.depth_skipped = phase_depth(ctx, mine)
        summary.seconds.update(depth=round(time.perf_counter() - t0, 3), depth_cpu=round(time.process_time() - c0, 3))
        dist_utils.barrier(rank)  # the second phase reads every rank's depths
        t0, c0 = time.perf_counter(), time.process_time()
        summary.confidence_computed, summary.confidence_skipped = phase_confidence(ctx, mine)
        summary.seconds.update(confidence=round(time.perf_counter() - t0, 3),
                               confidence_cpu=round(time.process_time() - c0, 3))
        dist_utils.barrier(rank)
    except KeyboardInterrupt:
        ctx.save_shard()
        if not rank.distributed:
            ctx.write_merged_index(summary, interrupted=True)
        print("mvsa_splat precompute: interrupted; finished frames are kept, rerun the same command to resume")
        raise
    summary.seconds["total"] = round(time.perf_counter() - started, 3)
    summary.cache = cache.stats()
    summary.phases = ctx.phase_times.summary(max(1, summary.depth_computed, summary.confidence_computed))
    if rank.is_main:
        ctx.write_merged_index(summary)
    return summary


def budget_text(config: PrecomputeConfig) -> str:
    if config.resolution:
        return config.resolution
    return DEFAULT_RESOLUTION.get(config.model, DEFAULT_RESOLUTION["mvsa"])


def budget_pixels(config: PrecomputeConfig, frame) -> int | None:
    """--max-pixels; the plane sweep's default budget is also capped at the capture's own size."""
    if config.max_pixels or config.resolution or config.model not in ("planesweep", "classical"):
        return config.max_pixels
    width, height = parse_wh(DEFAULT_RESOLUTION[config.model])
    return min(width * height, frame.width * frame.height)


def output_folder(config: PrecomputeConfig) -> pio.MapsFolder:
    """--output, or the capture's default maps folder."""
    if config.output is not None:
        if Path(config.output).suffix == ".json":
            raise SelectionError(f"--output {config.output}: expected a folder")
        return pio.MapsFolder(Path(config.output))
    data = Path(config.data)
    return pio.MapsFolder.of_capture(data.parent if data.is_file() else data)


def source_selector(poses: np.ndarray, num_sources: int):
    """``index -> its scale-free sources`` (the capture's baseline estimated once)."""
    from mvsa.frames import select_sources, translation_unit

    scale = translation_unit(poses)
    return lambda i: [int(s) for s in select_sources(poses, i, num_sources=num_sources, mode="scale_free",
                                                     translation_scale=scale)]


def _settings(config: PrecomputeConfig, estimator, resolution_hw, poses, frames, stems) -> dict:
    """Everything the maps depend on (hashed; a change needs --overwrite). Device, batch size and
    threads only change float rounding and are left out."""
    settings = {
        "pipeline": PIPELINE_VERSION,
        "model_kind": estimator.kind,
        "checkpoint_sha256": estimator.checkpoint["sha256"] if estimator.checkpoint else None,
        "model_resolution_hw": list(resolution_hw),
        "keep_aspect": config.keep_aspect,
        "num_sources": config.num_sources,
        "num_refinements": 1,
        "precision": estimator.precision,
        "sky_threshold": config.sky_threshold,
        "confidence_rel_depth": config.confidence_rel_depth,
        "confidence_reproj_px": config.confidence_reproj_px,
        "normal_dtype": config.normal_dtype,
        "normal_smoothing": config.normal_smoothing,
        "capture": capture_fingerprint(poses, [np.asarray(f.K) for f in frames], stems),
    }
    if estimator.kind == "planesweep":  # its matching grid (it matched on the model resolution before)
        settings["sweep_working_pixels"] = sweep_working_pixels(resolution_hw)
    if estimator.kind == "classical" and hasattr(estimator.model, "frame_kwargs"):  # the cross-view seed check
        settings["classical_seed_check"] = [estimator.model.config.seed_min_agree, estimator.model.config.seed_rel_tol]
    if estimator.kind == "classical" and getattr(estimator.model.config, "ground_sweep", False):  # maps before it differ
        settings["classical_ground_sweep"] = [True, estimator.model.config.ground_margin]
    if estimator.kind == "classical":  # the selection's per-source segment cost and the span edge test change the maps
        cfg = estimator.model.config
        settings["classical_selection"] = [cfg.segment_sources, cfg.edge_span_threshold]
        # the seeding and fill sweeps' matching grids (160x120 before: maps made then differ)
        fill = cfg.fill_sweep
        settings["classical_sweep_pixels"] = [cfg.sweep.max_working_pixels, cfg.sweep.range_pass_pixels,
                                              fill.max_working_pixels if fill else None,
                                              fill.range_pass_pixels if fill else None]
        # the sweeps' window-mean term (plain NCC before it: maps made then differ)
        settings["classical_sweep_mean"] = [[c.mean_weight, c.mean_tolerance, c.mean_contrast] if c else None
                                            for c in (cfg.sweep, fill)]
        # the flat-segment cut and the seeding sweep's NCC variance floor (1e-4 before it) change the seeds
        settings["classical_facets"] = [cfg.flat_edge_threshold, cfg.flat_split_cover, cfg.sweep.variance_eps]
        if cfg.interior_seed_distance > 0:  # one more plane per segment, of the depths far from its edges
            settings["classical_interior"] = [cfg.interior_seed_distance, cfg.interior_seed_score]
        if cfg.oriented_planes:  # horizontal and vertical plane candidates
            settings["classical_oriented"] = [list(cfg.oriented_planes), cfg.oriented_support_ratio]
        if cfg.contact_planes:  # planes through the lines where faces meet
            settings["classical_contacts"] = [list(cfg.contact_planes), cfg.contact_threshold, cfg.min_contact_points,
                                              cfg.contact_parallel_angle]  # maps before the parallel test differ
        if hasattr(estimator.model, "frame_kwargs") and cfg.geometric_weight > 0:  # the sources' completions vote
            settings["classical_geometric"] = [cfg.geometric_weight, cfg.geometric_rel_tol]
        if hasattr(estimator.model, "frame_kwargs") and (cfg.transferred_planes or cfg.occlusion_costs):
            # the sources' completions also give planes and hide occluded sources' colours
            settings["classical_second_stage"] = [cfg.transferred_planes, cfg.transfer_min_fraction, cfg.occlusion_costs,
                                                  cfg.hidden_far_ratio]
    return settings


def _header(config: PrecomputeConfig, settings: dict, digest: str, estimator, max_pixels: int | None) -> dict:
    return {
        "format": "mvsa_index/1",
        "tool": {"name": "mvsa_splat precompute", "version": __version__, "pipeline": PIPELINE_VERSION},
        "capture": str(Path(config.data).resolve()),
        "settings": settings,
        "settings_hash": digest,
        "model": {"kind": estimator.kind, "checkpoint": estimator.checkpoint},
        "resolution": {"model_hw": settings["model_resolution_hw"], "budget": max_pixels or budget_text(config),
                       "keep_aspect": config.keep_aspect, "rule": ASPECT_RULE.format(m=size_multiple(config.model)) if config.keep_aspect else "as given"},
        "units": "capture units (the poses' units); multiply by the dataparser scale for nerfstudio",
        "conventions": CONVENTIONS,
        "layout": {kind: f"{kind}/<stem>{ext}" for kind, ext in pio.MAP_DIRS.items()},
    }


def _check_settings(maps: pio.MapsFolder, settings: dict, digest: str, overwrite: bool, rank) -> None:
    """Refuse results made with other settings unless --overwrite. Nothing is deleted: --overwrite
    drops only the old shard indices (this run's frames replace the maps one by one)."""
    problem = None
    if not overwrite:
        for path, index in maps.read_all_indices():
            if index.get("settings_hash") != digest:
                changes = pio.changed_settings(index.get("settings", {}), settings)
                problem = (f"{path} was made with other settings ({'; '.join(changes) or 'unknown'}); "
                           f"rerun with --overwrite to recompute every frame, or choose another --output")
                break
    if not dist_utils.all_ok(rank, problem is None):
        raise SettingsChangedError(problem or "another rank found results made with other settings; see its message")
    if rank.is_main:
        if overwrite:
            maps.remove_shards()
        maps.remove_stale_temporaries()
    dist_utils.barrier(rank)


@dataclass
class RunContext:
    config: PrecomputeConfig
    capture: object
    frames: list
    stems: list[str]
    poses: np.ndarray
    maps: pio.MapsFolder
    estimator: object
    cache: FeatureCache
    rank: dist_utils.RankInfo
    settings_hash: str
    header: dict
    sources: dict[int, list[int]]
    thresholds: ConsistencyThresholds
    entries: dict[str, dict] = field(default_factory=dict)  # this rank's frame entries
    phase_times: PhaseTimes = field(default_factory=PhaseTimes)

    def known_entries(self) -> dict[str, dict]:
        """Every entry with our settings in the merged index and all shard indices (with --overwrite
        only this run's shards: every selected frame is recomputed)."""
        if self.config.overwrite:
            indices = [pio.read_json(path) or {} for path in self.maps.shard_paths()]
        else:
            indices = [content for _, content in self.maps.read_all_indices()]
        merged = pio.merge_frame_entries(indices, self.settings_hash)
        merged.update(pio.merge_frame_entries([{"frames": self.entries}], self.settings_hash))
        return merged

    def save_shard(self) -> None:
        shard = dict(self.header, rank=self.rank.rank, world_size=self.rank.world_size, frames=self.entries)
        self.maps.write_shard(self.rank.rank, shard)  # after every frame

    def write_merged_index(self, summary: PrecomputeSummary, interrupted: bool = False) -> None:
        entries = self.known_entries()
        frames = {stem: entries[stem] for stem in sorted(entries, key=lambda s: entries[s].get("index", 0))}
        done = sum(e.get("status") == "done" for e in frames.values())
        index = dict(self.header, frames=frames, run={
            "finished": not interrupted and done == len(frames),
            "world_size": self.rank.world_size,
            "device": self.config.device,
            "batch_size": self.config.batch_size,
            "frames_done": done,
            "summary": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(summary).items()},
        })
        self.maps.write_index(index)
        if not interrupted:
            self.maps.remove_shards()


def _input_errors() -> tuple[type[BaseException], ...]:
    """Errors that mean bad input (their message says what and how to fix it): no traceback."""
    from mvsa.checkpoint import CheckpointError
    from mvsa.frames import SourceSelectionError
    from mvsa.config import MVSAInputError
    from mvsa_splat.captures import CaptureError
    from mvsa.atomic_io import WriteError
    from mvsa_splat.precompute.estimator import FrameImageError

    return (PrecomputeInputError, pio.IndexFileError, pio.MapFileError, pio.MapsLockedError, CheckpointError,
            SourceSelectionError, MVSAInputError, CaptureError, FrameImageError,
            WriteError)  # MVSAInputError covers the plane sweep's


def main(argv: list[str] | None = None, prog: str = "mvsa_splat precompute") -> PrecomputeSummary | None:
    try:
        config = tyro.cli(PrecomputeConfig, args=argv, prog=prog)
        summary = run_precompute(config)
    except KeyboardInterrupt:
        raise SystemExit(130)
    except MissingCheckpointError as err:
        print(err)
        raise SystemExit(2)
    except _input_errors() as err:
        print(f"mvsa_splat precompute: {err}")
        raise SystemExit(2)
    if dist_utils.rank_from_env().is_main:
        print(
            f"mvsa_splat precompute: {summary.frames} frames -> {summary.output} "
            f"(depth: {summary.depth_computed} computed, {summary.depth_skipped} already done; "
            f"confidence: {summary.confidence_computed} computed, {summary.confidence_skipped} already done; "
            f"{summary.seconds.get('total', 0):.1f} s)"
        )
        if summary.phases:
            print("time per phase (this process):\n" + phase_table(summary.phases, summary.seconds.get("total", 0.0)))
    return summary


if __name__ == "__main__":
    main()
