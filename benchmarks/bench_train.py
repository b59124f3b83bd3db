"""Quality and speed of mvsa-splatfacto against plain Splatfacto, on CPU, on a synthetic room.

    .venv/bin/python benchmarks/bench_train.py [--iterations 600] [--views 24] [--width 128 --height 96]

Trains, in lock-step on the same machine (so that the load of other processes hits every run
alike), for the same number of iterations:
- ``splatfacto``: plain Splatfacto — ``mvsa-splatfacto --pipeline.model.regularise False
  --pipeline.datamanager.seed sparse`` (same
  CPU rasteriser, same schedule, no MVSA term);
- ``mvsa (true+noise)``: mvsa-splatfacto with oracle maps: true depth x (1 + ~3 % relative noise),
  true normals + a few degrees of noise;
- ``mvsa (planesweep)``: mvsa-splatfacto with maps from ``mvsa_splat precompute --model planesweep``
  (when --planesweep, the default).
Then renders every view at full resolution and prints the rendered depth's error against the true
depth (abs-rel, inliers within 5 %), PSNR on the held-out and training views, and the per-iteration
time of each run relative to plain Splatfacto: wall time (median of paired steps) and this process's
CPU time (total over the run; robust to the load of other processes on a shared machine).
Writes OUT/bench_train.json.

    .venv/bin/python benchmarks/bench_train.py --compare-rasterizers --views 40 --width 640 --height 480 \
        [--iterations 60] [--full-resolution]

instead times mvsa-splatfacto (oracle maps, seeded from them) with today's pure-PyTorch CPU
rasteriser (``--pipeline.model.rasterizer torch``) and the compiled one (``auto``, what a CPU run
gets) in lock-step: same capture, same seed, ns-train's own schedule (1/4 resolution for the first
3000 steps, densification from step 500) unless --full-resolution; prints the per-iteration wall
and CPU medians, their paired ratio, the load average, and both runs' first-step losses (they
must agree: same maths). Writes OUT/bench_train_rasterizers.json.
"""

from __future__ import annotations

import copy
import json
import math
import random
import statistics
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
import tyro


@dataclass
class BenchConfig:
    out: Path = Path("outputs/bench_train")
    """Work folder (captures, maps, results)."""
    scene: str = "room"
    """Synthetic scene of `mvsa_splat synth`."""
    views: int = 24
    """Views of the synthetic capture (nerfstudio holds out 10 % for evaluation)."""
    width: int = 128
    """Image width."""
    height: int = 96
    """Image height."""
    points: int = 3000
    """SfM-like seed points."""
    iterations: int = 600
    """Training iterations of every run."""
    resolution_schedule: int = 200
    """Splatfacto doubles the training resolution every this many steps (1/4 -> full)."""
    refine_start: int = 300
    """First densification step (Splatfacto's warmup_length)."""
    noise: float = 0.03
    """Relative depth noise of the oracle maps."""
    normal_noise_deg: float = 5.0
    """Normal noise of the oracle maps (degrees)."""
    planesweep: bool = True
    """Also train with maps precomputed by the weights-free plane sweep."""
    threads: int = 2
    """torch CPU threads."""
    seed: int = 0
    """Seed of the capture, the noise and the training."""
    compare_rasterizers: bool = False
    """Time iterations with the PyTorch and the compiled CPU rasteriser in lock-step (no quality runs)."""
    full_resolution: bool = False
    """With --compare-rasterizers: render at full resolution from the first step (num_downscales 0)."""


def _synthesize(cfg: BenchConfig) -> Path:
    from mvsa_splat.captures.synthetic.synth import synthesize_capture

    root = cfg.out / f"{cfg.scene}_{cfg.views}v_{cfg.width}x{cfg.height}_s{cfg.seed}"
    if not (root / "transforms.json").is_file():
        synthesize_capture(root, scene=cfg.scene, views=cfg.views, width=cfg.width, height=cfg.height,
                           points=cfg.points, seed=cfg.seed, colmap=False)
    return root


def _planesweep_maps(root: Path, width: int, height: int) -> Optional[Path]:
    from mvsa_splat.precompute.maps_folder import MapsFolder

    output = root / "mvsa_planesweep"
    if MapsFolder(output).read_index() is not None and MapsFolder(output).stems():
        return output
    try:
        from mvsa_splat.precompute.run import PrecomputeConfig, run_precompute
    except ImportError as error:  # precompute not available: skip this run
        print(f"planesweep maps skipped: {error}")
        return None
    tick = time.perf_counter()
    # the capture's own size (sides rounded up to the network's multiple of 32), not 640x480
    size = f"{-(-width // 32) * 32}x{-(-height // 32) * 32}"
    run_precompute(PrecomputeConfig(data=root, model="planesweep", output=output, resolution=size, progress=False))
    print(f"planesweep precompute: {time.perf_counter() - tick:.1f} s")
    return output


def _trainer(cfg: BenchConfig, data: Path, maps: Optional[Path], regularise: bool, name: str,
             rasterizer: str = "auto", bench_schedule: bool = True):
    from mvsa_splat.splat.method_configs import mvsa_splatfacto

    config = copy.deepcopy(mvsa_splatfacto.config)
    config.experiment_name = name
    config.output_dir = cfg.out / "runs"
    config.timestamp = "bench"
    config.vis = "tensorboard"
    config.max_num_iterations = cfg.iterations
    config.machine.device_type = "cpu"
    config.steps_per_save = 10**9
    config.pipeline.datamanager.data = data
    config.pipeline.datamanager.mvsa_dir = maps
    config.pipeline.datamanager.cache_images = "cpu"
    if not regularise:  # plain Splatfacto starts from the sparse points, as Splatfacto does
        config.pipeline.datamanager.seed = "sparse"
    model = config.pipeline.model
    model.regularise = regularise
    model.rasterizer = rasterizer
    if bench_schedule:
        model.resolution_schedule = cfg.resolution_schedule
        model.warmup_length = cfg.refine_start
    if cfg.full_resolution:
        model.num_downscales = 0
    config.set_timestamp()
    torch.manual_seed(cfg.seed)
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    return trainer


def _step(trainer, step: int) -> Tuple[float, float]:
    """One iteration exactly as nerfstudio's Trainer.train runs it, minus logging:
    (wall seconds, CPU seconds of this process; the latter is robust to other processes' load)."""
    return _timed_step(trainer, step)[:2]


def _timed_step(trainer, step: int) -> Tuple[float, float, float]:
    """_step's (wall, CPU) seconds and the iteration's total loss."""
    from nerfstudio.engine.callbacks import TrainingCallbackLocation

    wall, cpu = time.perf_counter(), time.process_time()
    trainer.pipeline.train()
    for callback in trainer.callbacks:
        callback.run_callback_at_location(step, location=TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
    loss = trainer.train_iteration(step)[0]
    for callback in trainer.callbacks:
        callback.run_callback_at_location(step, location=TrainingCallbackLocation.AFTER_TRAIN_ITERATION)
    return time.perf_counter() - wall, time.process_time() - cpu, float(loss)


def compare_rasterizers(cfg: BenchConfig) -> dict:
    """--compare-rasterizers: today's PyTorch rasteriser vs the compiled one, iteration for iteration."""
    import os

    from mvsa_splat.raster import fast
    from mvsa_splat.splat.datamanager import write_maps_from_ground_truth

    torch.set_num_threads(cfg.threads)
    cfg.out.mkdir(parents=True, exist_ok=True)
    if not fast.available():
        raise SystemExit("bench_train: the compiled rasteriser is unavailable here (is numba installed?)")
    root = _synthesize(cfg)
    oracle = root / "mvsa_oracle"
    if not (oracle / "mvsa_index.json").is_file():
        write_maps_from_ground_truth(root, cfg.noise, cfg.normal_noise_deg, seed=cfg.seed, output=oracle)
    trainers = {name: _trainer(cfg, root, oracle, True, f"rasterizer_{name}", rasterizer=name, bench_schedule=False)
                for name in ("torch", "auto")}
    chosen = trainers["auto"].pipeline.model._rasterization()
    assert chosen is fast.rasterization, f"rasterizer auto gave {chosen.__module__} on the CPU"
    steps: Dict[str, List[Tuple[float, float, float]]] = {name: [] for name in trainers}
    loads = []
    # nerfstudio draws the training image from Python's global RNG: each run keeps its own state,
    # so that both see the same images in the same order (and their losses can be compared)
    random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    rng = {name: (random.getstate(), torch.get_rng_state()) for name in trainers}
    for step in range(cfg.iterations):
        for name, trainer in trainers.items():
            random.setstate(rng[name][0])
            torch.set_rng_state(rng[name][1])
            steps[name].append(_timed_step(trainer, step))
            rng[name] = (random.getstate(), torch.get_rng_state())
        loads.append(os.getloadavg()[0])
        if (step + 1) % 10 == 0:
            print(f"step {step + 1}/{cfg.iterations}: " + ", ".join(
                f"{name} {steps[name][-1][0]:.2f} s" for name in trainers), flush=True)
    skip = min(5, cfg.iterations // 5)  # the first steps: allocator, caches, numba's cache load
    old, new = steps["torch"][skip:], steps["auto"][skip:]
    med = lambda rows, i: statistics.median(r[i] for r in rows)  # noqa: E731
    report = {
        "config": {k: str(v) for k, v in asdict(cfg).items()},
        "gaussians": {name: int(t.pipeline.model.num_points) for name, t in trainers.items()},
        "s_per_iter_wall": {"torch": med(old, 0), "compiled": med(new, 0)},
        "s_per_iter_cpu": {"torch": med(old, 1), "compiled": med(new, 1)},
        "speedup_wall_paired_median": statistics.median(o[0] / n[0] for o, n in zip(old, new)),
        "speedup_cpu_paired_median": statistics.median(o[1] / n[1] for o, n in zip(old, new)),
        "first_loss": {"torch": steps["torch"][0][2], "compiled": steps["auto"][0][2]},
        "load_average_median": statistics.median(loads),
    }
    size = "full resolution" if cfg.full_resolution else "ns-train's schedule (1/4 resolution first)"
    print(f"\nmvsa-splatfacto, {cfg.scene} {cfg.views} views {cfg.width}x{cfg.height}, {cfg.iterations} iterations "
          f"({skip} skipped), {size}, {cfg.threads} threads, load average {report['load_average_median']:.1f}")
    for key, label in (("torch", "PyTorch rasteriser"), ("compiled", "compiled rasteriser")):
        print(f"  {label:<20} {report['s_per_iter_wall'][key]:.3f} s/iteration wall, "
              f"{report['s_per_iter_cpu'][key]:.3f} s CPU")
    print(f"  speed-up (paired steps, median): {report['speedup_wall_paired_median']:.2f}x wall, "
          f"{report['speedup_cpu_paired_median']:.2f}x CPU; Gaussians at the end {report['gaussians']}")
    print(f"  first-step loss: {report['first_loss']['torch']:.6f} (PyTorch) vs {report['first_loss']['compiled']:.6f}")
    (cfg.out / "bench_train_rasterizers.json").write_text(json.dumps(report, indent=2))
    return report


@torch.no_grad()
def _evaluate(trainer, root: Path) -> Dict[str, float]:
    """Rendered depth vs the true depth over all views; PSNR on held-out and training views."""
    pipeline = trainer.pipeline
    model, dm = pipeline.model, pipeline.datamanager
    model.eval()
    scale = dm.depth_scale  # capture units -> nerfstudio units
    rel_errors: List[np.ndarray] = []
    covered = total = 0
    psnr: Dict[str, List[float]] = {"train": [], "eval": []}
    for split, dataset in (("train", dm.train_dataset), ("eval", dm.eval_dataset)):
        for index in range(len(dataset)):
            camera = dataset.cameras[index : index + 1]
            out = model.get_outputs_for_camera(camera)
            stem = Path(dataset.image_filenames[index]).stem
            truth = np.load(root / "ground_truth" / "depth" / f"{stem}.npy") * scale
            depth = out["depth"][..., 0].numpy()
            alpha = out["accumulation"][..., 0].numpy()
            valid = truth > 0
            good = valid & (alpha > 0.5)
            covered, total = covered + int(good.sum()), total + int(valid.sum())
            rel_errors.append(np.abs(depth[good] - truth[good]) / truth[good])
            image = dataset.get_image_float32(index)[..., :3]
            mse = float(((out["rgb"] - image) ** 2).mean())
            psnr[split].append(-10.0 * math.log10(max(mse, 1e-12)))
    model.train()
    rel = np.concatenate(rel_errors)
    return {
        "depth_abs_rel_mean": float(rel.mean()),
        "depth_abs_rel_median": float(np.median(rel)),
        "depth_inliers_5pct": float((rel < 0.05).mean()),
        "coverage": covered / max(total, 1),
        "psnr_eval": float(np.mean(psnr["eval"])) if psnr["eval"] else float("nan"),
        "psnr_train": float(np.mean(psnr["train"])),
        "gaussians": int(model.num_points),
    }


def _map_error(root: Path, maps: Path) -> float:
    """Median abs-rel of a set of maps against the true depth (valid pixels of both)."""
    from mvsa_splat.precompute.maps_folder import MapsFolder

    errors = []
    folder = MapsFolder(maps)
    for stem in folder.stems():
        prior = folder.load_depth(stem)
        truth = np.load(root / "ground_truth" / "depth" / f"{stem}.npy")
        if prior.shape != truth.shape:
            continue
        ok = (prior > 0) & (truth > 0)
        errors.append(np.abs(prior[ok] - truth[ok]) / truth[ok])
    return float(np.median(np.concatenate(errors))) if errors else float("nan")


def main(cfg: BenchConfig) -> dict:
    torch.set_num_threads(cfg.threads)
    from mvsa_splat.splat.datamanager import write_maps_from_ground_truth

    cfg.out.mkdir(parents=True, exist_ok=True)
    root = _synthesize(cfg)
    oracle = write_maps_from_ground_truth(root, cfg.noise, cfg.normal_noise_deg, seed=cfg.seed, output=root / "mvsa_oracle")
    runs = {"splatfacto": (None, False), "mvsa (true+noise)": (oracle, True)}
    if cfg.planesweep:
        sweep = _planesweep_maps(root, cfg.width, cfg.height)
        if sweep is not None:
            runs["mvsa (planesweep)"] = (sweep, True)
    trainers = {name: _trainer(cfg, root, maps, reg, name.split(" ")[0] + str(i)) for i, (name, (maps, reg)) in enumerate(runs.items())}
    times: Dict[str, List[Tuple[float, float]]] = {name: [] for name in trainers}
    tick = time.perf_counter()
    for step in range(cfg.iterations):
        for name, trainer in trainers.items():
            times[name].append(_step(trainer, step))
        if (step + 1) % 100 == 0:
            print(f"step {step + 1}/{cfg.iterations}  {time.perf_counter() - tick:.0f} s")
    results = {}
    skip = min(10, cfg.iterations // 10)  # first steps: allocator and cache warm-up
    for name, trainer in trainers.items():
        steady, base = times[name][skip:], times["splatfacto"][skip:]
        wall, cpu = [t[0] for t in steady], [t[1] for t in steady]
        results[name] = {
            **_evaluate(trainer, root),
            "ms_per_iter_median": 1000 * statistics.median(wall),
            "cpu_ms_per_iter_median": 1000 * statistics.median(cpu),
            # paired steps (same step index, run back to back): the load of other processes cancels
            "time_vs_splatfacto": statistics.median([t[0] / b[0] for t, b in zip(steady, base)]),
            "cpu_time_vs_splatfacto": sum(cpu) / sum(b[1] for b in base),
        }
        maps = runs[name][0]
        results[name]["prior_abs_rel_median"] = _map_error(root, maps) if maps is not None else float("nan")
    header = (f"{'run':<20} {'depth absrel':>12} {'median':>8} {'<5%':>6} {'cover':>6} {'PSNR ev':>8} {'PSNR tr':>8} "
              f"{'#G':>6} {'ms/it':>7} {'x splat':>7} {'cpu ms':>7} {'x splat':>7} {'prior':>7}")
    print(f"\n{cfg.scene}, {cfg.views} views {cfg.width}x{cfg.height}, {cfg.iterations} iterations, CPU ({cfg.threads} threads)")
    print(header)
    for name, r in results.items():
        print(f"{name:<20} {r['depth_abs_rel_mean']:>12.4f} {r['depth_abs_rel_median']:>8.4f} {r['depth_inliers_5pct']:>6.3f} "
              f"{r['coverage']:>6.3f} {r['psnr_eval']:>8.2f} {r['psnr_train']:>8.2f} {r['gaussians']:>6d} "
              f"{r['ms_per_iter_median']:>7.1f} {r['time_vs_splatfacto']:>7.3f} {r['cpu_ms_per_iter_median']:>7.1f} "
              f"{r['cpu_time_vs_splatfacto']:>7.3f} {r['prior_abs_rel_median']:>7.4f}")
    report = {"config": {k: str(v) for k, v in asdict(cfg).items()}, "results": results}
    (cfg.out / "bench_train.json").write_text(json.dumps(report, indent=2))
    print(f"\nwrote {cfg.out / 'bench_train.json'}")
    return report


if __name__ == "__main__":
    config = tyro.cli(BenchConfig)
    compare_rasterizers(config) if config.compare_rasterizers else main(config)
