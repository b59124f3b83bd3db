"""The whole chain, controlled: meshes of plain Splatfacto, mvsa-splatfacto and map fusion against the truth.

    .venv/bin/python benchmarks/bench_geometry.py [--scenes room objects outdoor] [--sources planesweep oracle]
        [--iterations 600] [--views 24 --width 128 --height 96] [--mvsa-args "..."] [--jobs 1]

For each synthetic scene (`mvsa_splat synth`) and each map source:
- ``planesweep``: `mvsa_splat precompute --model planesweep` (weights-free), at the capture's size;
- ``oracle``: the true depth with MVSA-like errors (``write_maps_from_ground_truth``: ~3 % relative
  noise, smooth + per pixel; 5 degrees of normal noise; 3 % of the pixels in blobs at a wrong depth
  with confidence <= 0.2),
it trains, with the same commands a user types (``ns-train ... --machine.device-type cpu``) and the
same iterations and schedule for every run (full resolution for the last third, densification from
half-way, as bench_train.py):
- ``splatfacto``: plain Splatfacto (``--pipeline.model.regularise False --pipeline.datamanager.seed
  sparse``), once per scene (it does not read the maps);
- ``mvsa-splatfacto``: the defaults plus ``--mvsa-args`` (for tuning), on that source's maps;
then meshes every trained model (`mvsa_splat mesh --load-config`, plus ``--mesh-args``) and fuses the
maps themselves (``fusion``: `mvsa_splat mesh --from-depths`, plus ``--fusion-args``), compares all
with the true mesh (`mvsa_splat compare --cull-to-views CAPTURE`) at 1 % and 2 % of the scene extent,
and prints one table and a pass/fail line per acceptance criterion of issue 11.

**Scene extent** = the bounding-box diagonal of the part of the true mesh that the cameras see
(visible_mask of `mvsa_splat compare`'s culling, occlusion margin 1 % of the whole mesh's diagonal):
the whole mesh would let the outdoor street's unseen far ends set the threshold (24 views 128x96:
room 8.26, objects 3.47, outdoor 225 capture units). Chamfer, accuracy and normal consistency are
those of the 2 % comparison (its culling margin). PSNR: mean over the held-out views (every
``--eval-every``-th), rendered in this process (``eval_setup``). A mesh extraction that fails (e.g.
an empty mesh) leaves its row without metrics; the criteria reading it fail.

Resumable: each step's folder is keyed by a short hash of its arguments; a step whose outputs exist is
skipped, so changing ``--mvsa-args`` trains (and meshes, compares) only the new runs; ``--redo mesh``
redoes meshes and comparisons after a change of the code (which no key sees).
Writes OUT/bench_geometry.json.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Dict, List, Literal, Optional, Sequence, Tuple

import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_train import _map_error, _planesweep_maps  # noqa: E402  (benchmarks/ is no package)
from machine import cpu_model  # benchmarks/machine.py (scripts run from benchmarks/)

MapSource = Literal["planesweep", "oracle"]
THRESHOLDS = (0.01, 0.02)
"""F-score thresholds as fractions of the scene extent."""


@dataclass
class GeometryBenchConfig:
    out: Path = Path("outputs/bench_geometry")
    """Work folder (captures, maps, runs, meshes, comparisons, bench_geometry.json)."""
    scenes: Tuple[str, ...] = ("room", "objects", "outdoor")
    """Synthetic scenes of `mvsa_splat synth`."""
    sources: Tuple[MapSource, ...] = ("planesweep", "oracle")
    """Map sources: plane-sweep precompute, or the truth with MVSA-like errors."""
    texture: Optional[str] = None
    """Passed to `mvsa_splat synth --texture` (only when synth has that flag)."""
    views: int = 24
    """Views of each synthetic capture (nerfstudio holds out 10 % for evaluation)."""
    width: int = 128
    """Image width."""
    height: int = 96
    """Image height."""
    points: int = 3000
    """SfM-like seed points of the capture (sparse_pc.ply)."""
    iterations: int = 600
    """Training iterations of every run."""
    resolution_schedule: Optional[int] = None
    """Splatfacto doubles the training resolution every this many steps (default: iterations / 3, so
    that the last third trains at full resolution)."""
    refine_start: Optional[int] = None
    """First densification step, Splatfacto's warmup_length (default: iterations / 2)."""
    train_args: str = ""
    """Extra ns-train flags for every run, plain and mvsa (one shell-quoted string)."""
    mvsa_args: str = ""
    """Extra ns-train flags for the mvsa-splatfacto runs only, e.g. "--pipeline.model.opacity.weight 0.1"."""
    mesh_args: str = ""
    """Extra `mvsa_splat mesh --load-config` flags for the trained models, e.g. "--depth expected"."""
    fusion_args: str = ""
    """Extra `mvsa_splat mesh --from-depths` flags for the map fusion, e.g. "--min-confidence 0.5"."""
    oracle_noise: float = 0.03
    """Relative depth noise of the oracle maps."""
    oracle_normal_noise_deg: float = 5.0
    """Normal noise of the oracle maps (degrees)."""
    oracle_outliers: float = 0.03
    """Fraction of the oracle maps' pixels in wrong-depth, low-confidence blobs."""
    eval_every: int = 8
    """Every this many-th view is held out for PSNR (nerfstudio-data --eval-mode interval): nerfstudio's
    default 10 % would hold out no view of a small capture (ceil(0.9 x 8) = 8 training views)."""
    samples: int = 200_000
    """Surface samples per mesh in `mvsa_splat compare`."""
    redo: Tuple[Literal["train", "mesh", "compare"], ...] = ()
    """Redo these steps even where their outputs exist (each implies the later ones), e.g. `mesh` after
    a change of the mesh extraction."""
    jobs: int = 1
    """Trainings / mesh extractions run at once (each gets cores / jobs threads)."""
    seed: int = 0
    """Seed of the captures and the oracle noise."""


@dataclass(frozen=True)
class Run:
    """One trained model: where it lives and what made it."""

    scene: str
    source: str  # the maps it trained on; "-" for plain Splatfacto
    label: str  # splatfacto | mvsa-splatfacto
    folder: Path  # OUT/<capture>/runs/<label>-<hash>
    command: Tuple[str, ...]

    @property
    def config(self) -> Path:
        return self.folder / "mvsa-splatfacto" / "run" / "config.yml"


def short_hash(parts: Sequence[str]) -> str:
    return hashlib.sha1("\x00".join(parts).encode()).hexdigest()[:8]


def _env(jobs: int) -> Dict[str, str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_WAIT_POLICY": "PASSIVE"}
    if jobs > 1:
        env["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // jobs))
    return env


def _run(command: Sequence[str], log: Path, env: Dict[str, str]) -> float:
    """One step as a subprocess, its output in ``log``; its seconds; SystemExit with the log's tail."""
    log.parent.mkdir(parents=True, exist_ok=True)
    print(f"[bench] {' '.join(map(str, command))}", flush=True)
    start = time.perf_counter()
    with open(log, "w") as handle:
        code = subprocess.run(list(map(str, command)), stdout=handle, stderr=subprocess.STDOUT, env=env).returncode
    if code != 0:
        tail = "".join(log.read_text(errors="replace").splitlines(keepends=True)[-30:])
        raise SystemExit(f"[bench] failed (exit {code}): {' '.join(map(str, command))}\nlast lines of {log}:\n{tail}")
    return time.perf_counter() - start


def _mvsa_cli() -> List[str]:
    return [sys.executable, "-m", "mvsa_splat"]


def _synth(cfg: GeometryBenchConfig, scene: str, work: Path, env: Dict[str, str]) -> Path:
    capture = work / "capture"
    if (capture / "ground_truth.json").is_file():
        return capture
    command = _mvsa_cli() + ["synth", capture, "--scene", scene, "--views", cfg.views, "--width", cfg.width,
                             "--height", cfg.height, "--points", cfg.points, "--seed", cfg.seed, "--no-colmap"]
    if cfg.texture is not None:
        helptext = subprocess.run(_mvsa_cli() + ["synth", "--help"], capture_output=True, text=True).stdout
        if "--texture" not in helptext:
            raise SystemExit("--texture: `mvsa_splat synth` has no --texture flag; leave --texture out")
        command += ["--texture", cfg.texture]
    _run(command, work / "logs" / "synth.log", env)
    return capture


def _maps(cfg: GeometryBenchConfig, source: str, capture: Path) -> Path:
    from mvsa_splat.precompute.maps_folder import MapsFolder
    from mvsa_splat.splat.datamanager import write_maps_from_ground_truth

    if source == "planesweep":
        maps = _planesweep_maps(capture, cfg.width, cfg.height)
        if maps is None:
            raise SystemExit("planesweep maps could not be computed (see above)")
        return maps
    output = capture / f"mvsa_oracle_{short_hash([str(cfg.oracle_noise), str(cfg.oracle_normal_noise_deg), str(cfg.oracle_outliers)])}"
    if MapsFolder(output).read_index() is None:
        write_maps_from_ground_truth(capture, cfg.oracle_noise, cfg.oracle_normal_noise_deg, seed=cfg.seed, output=output,
                                     outlier_fraction=cfg.oracle_outliers)
    return output


def scene_extent(capture: Path) -> float:
    """Bounding-box diagonal of the true mesh's samples that the capture's cameras see (capture units)."""
    import numpy as np

    from mvsa_splat.captures import load_capture
    from mvsa_splat.meshing.compare import load_mesh, views_from_capture
    from mvsa_splat.meshing.metrics import raycasting_scene, sample_mesh, visible_mask

    mesh = load_mesh(load_capture(capture, check_images=False).ground_truth.mesh_path)
    samples = sample_mesh(mesh, 200_000, seed=0).points  # [N, 3]
    whole = float(np.linalg.norm(samples.max(0) - samples.min(0)))
    seen = samples[visible_mask(samples, views_from_capture(capture), raycasting_scene(mesh), 0.01 * whole)]
    if len(seen) == 0:
        raise SystemExit(f"{capture}: no part of the true mesh is seen by the cameras")
    return float(np.linalg.norm(seen.max(0) - seen.min(0)))


def _train_runs(cfg: GeometryBenchConfig, scene: str, work: Path, capture: Path, maps: Dict[str, Path]) -> List[Run]:
    schedule = cfg.resolution_schedule or max(1, cfg.iterations // 3)
    refine = cfg.refine_start or max(1, cfg.iterations // 2)
    common = ["--max-num-iterations", str(cfg.iterations), "--pipeline.model.resolution-schedule", str(schedule),
              "--pipeline.model.warmup-length", str(refine), *shlex.split(cfg.train_args)]
    plain = ["--pipeline.model.regularise", "False", "--pipeline.datamanager.seed", "sparse"]
    wanted = [("-", "splatfacto", plain)]
    for source, folder in maps.items():
        wanted.append((source, "mvsa-splatfacto", ["--pipeline.datamanager.mvsa-dir", str(folder), *shlex.split(cfg.mvsa_args)]))
    runs = []
    for source, label, flags in wanted:
        # the key: what changes the model (flags, and the maps by their folder name), not where it is written
        key = short_hash([label, f"eval_every={cfg.eval_every}", *common, *[Path(f).name if f.startswith("/") else f for f in flags]])
        folder = work / "runs" / f"{label}-{key}"
        ns_train = Path(sys.executable).with_name("ns-train")
        command = (str(ns_train), "mvsa-splatfacto", "--data", str(capture), "--output-dir", str(folder.parent),
                   "--experiment-name", folder.name, "--timestamp", "run", "--vis", "tensorboard",
                   "--machine.device-type", "cpu", "--pipeline.datamanager.cache-images", "cpu",
                   "--steps-per-save", str(cfg.iterations), *common, *flags,
                   "nerfstudio-data", "--eval-mode", "interval", "--eval-interval", str(cfg.eval_every))
        runs.append(Run(scene, source, label, folder, command))
    return runs


def _train(run: Run, env: Dict[str, str], redo: bool) -> Dict:
    done = run.folder / "bench_run.json"
    if done.is_file() and run.config.is_file() and not redo:
        return json.loads(done.read_text())
    (run.folder / "psnr.json").unlink(missing_ok=True)
    seconds = _run(run.command, run.folder / "train.log", env)
    if not list((run.config.parent / "nerfstudio_models").glob("*.ckpt")):
        raise SystemExit(f"[bench] {run.folder}: ns-train wrote no checkpoint")
    record = {"train_s": seconds, "command": list(run.command)}
    done.write_text(json.dumps(record, indent=2))
    return record


def _mesh(command: List[str], output: Path, env: Dict[str, str], redo: bool) -> Optional[float]:
    """Seconds of the mesh extraction; None when it failed (e.g. an empty mesh): a result of the
    benchmark (its row says so, its criteria fail), not a reason to lose the other rows."""
    done = output.with_suffix(".bench.json")
    if done.is_file() and output.is_file() and not redo:
        return json.loads(done.read_text())["mesh_s"]
    output.unlink(missing_ok=True)
    try:
        seconds = _run(command + ["--output", str(output)], output.with_suffix(".log"), env)
    except SystemExit as failure:
        print(f"[bench] no mesh, its row counts as failed: {failure}", flush=True)
        return None
    done.write_text(json.dumps({"mesh_s": seconds, "command": command}, indent=2))
    return seconds


def _compare(capture: Path, meshes: Dict[str, Path], threshold: float, work: Path, samples: int, env: Dict[str, str],
             redo: bool) -> Dict:
    from mvsa_splat.captures import load_capture

    key = short_hash([f"{threshold:.6g}", str(samples), *[f"{k}={v.name}" for k, v in meshes.items()]])
    report = work / "compare" / f"t{threshold:.4g}-{key}"
    if redo or not (report / "metrics.json").is_file():
        reference = load_capture(capture, check_images=False).ground_truth.mesh_path
        _run(_mvsa_cli() + ["compare", "--reference", str(reference), "--meshes", *map(str, meshes.values()),
                            "--labels", *meshes.keys(), "--threshold", f"{threshold:.6g}", "--samples", str(samples),
                            "--cull-to-views", str(capture), "--no-render", "--report", str(report)],
             report.with_suffix(".log"), env)
    return json.loads((report / "metrics.json").read_text())


def heldout_psnr(config_path: Path) -> float:
    """Mean PSNR over the run's held-out (eval) views, rendered in this process."""
    import numpy as np
    import torch
    from nerfstudio.utils.eval_utils import eval_setup

    from mvsa_splat.splat.checkpoint_globals import register_checkpoint_globals

    register_checkpoint_globals()
    _, pipeline, _, _ = eval_setup(config_path, test_mode="test")
    dataset, model = pipeline.datamanager.eval_dataset, pipeline.model
    values = []
    with torch.no_grad():
        for index in range(len(dataset)):
            rendered = model.get_outputs_for_camera(dataset.cameras[index : index + 1])
            image = dataset.get_image_float32(index)[..., :3]
            mse = float(((rendered["rgb"].clamp(0, 1).cpu() - image) ** 2).mean())
            values.append(-10.0 * math.log10(max(mse, 1e-12)))
    return float(np.mean(values)) if values else float("nan")


def _cached_psnr(run: Run) -> float:
    cache = run.folder / "psnr.json"
    if not cache.is_file():
        cache.write_text(json.dumps({"psnr_eval": heldout_psnr(run.config)}))
    return json.loads(cache.read_text())["psnr_eval"]


# ------------------------------------------------------------------------------ table and criteria

COLUMNS = (("F@1%", "f1", "{:.3f}"), ("F@2%", "f2", "{:.3f}"), ("chamfer", "chamfer", "{:.4f}"),
           ("accuracy", "accuracy", "{:.4f}"), ("P@2%", "precision2", "{:.3f}"), ("R@2%", "recall2", "{:.3f}"),
           ("normal c.", "normal_consistency", "{:.3f}"), ("PSNR", "psnr", "{:.2f}"), ("train s", "train_s", "{:.0f}"))


def table_row(scene: str, source: str, run: str, at: Optional[Dict[float, Dict[str, float]]]) -> Dict:
    """One mesh's metrics from its comparisons at THRESHOLDS (threshold-free ones from the 2 % one);
    all None when there is no mesh (``at`` None)."""
    if at is None:
        return {"scene": scene, "source": source, "run": run, **{key: None for _, key, _ in COLUMNS}}
    low, high = at[THRESHOLDS[0]], at[THRESHOLDS[1]]
    return {"scene": scene, "source": source, "run": run, "f1": low["fscore"], "f2": high["fscore"],
            "chamfer": high["chamfer"], "accuracy": high["accuracy"], "precision2": high["precision"],
            "recall2": high["recall"], "normal_consistency": high["normal_consistency"], "psnr": None, "train_s": None}


def format_table(rows: Sequence[Dict]) -> str:
    lines = [f"{'scene':<9} {'source':<11} {'run':<16} " + " ".join(f"{title:>9}" for title, _, _ in COLUMNS)]
    for row in rows:
        cells = [("-" if row[key] is None else fmt.format(row[key])) for _, key, fmt in COLUMNS]
        lines.append(f"{row['scene']:<9} {row['source']:<11} {row['run']:<16} " + " ".join(f"{c:>9}" for c in cells))
    return "\n".join(lines)


def acceptance(rows: Sequence[Dict]) -> List[Dict]:
    """Issue 11's criteria, each over every (scene, source): passed, and the failing pairs with numbers.
    Each check gets (mvsa, fusion, plain) rows; a row lacking a value the check reads fails it."""
    def find(scene, source, run):
        return next(r for r in rows if r["scene"] == scene and r["source"] == source and r["run"] == run)

    checks = {  # name: (the values read, of which rows, check)
        "mvsa F >= fusion F (1 % and 2 %)": (("f1", "f2"), "mf", lambda m, f, p: (
            m["f1"] >= f["f1"] and m["f2"] >= f["f2"], f"F {m['f1']:.3f}/{m['f2']:.3f} vs {f['f1']:.3f}/{f['f2']:.3f}")),
        "mvsa F >= 2 x plain F (1 % and 2 %)": (("f1", "f2"), "mp", lambda m, f, p: (
            m["f1"] >= 2 * p["f1"] and m["f2"] >= 2 * p["f2"], f"F {m['f1']:.3f}/{m['f2']:.3f} vs plain {p['f1']:.3f}/{p['f2']:.3f}")),
        "mvsa chamfer and accuracy < plain": (("chamfer", "accuracy"), "mp", lambda m, f, p: (
            m["chamfer"] < p["chamfer"] and m["accuracy"] < p["accuracy"],
            f"{m['chamfer']:.4f}/{m['accuracy']:.4f} vs {p['chamfer']:.4f}/{p['accuracy']:.4f}")),
        "mvsa precision@2% >= 0.6": (("precision2",), "m", lambda m, f, p: (m["precision2"] >= 0.6, f"{m['precision2']:.3f}")),
        "mvsa PSNR >= plain PSNR - 0.5 dB": (("psnr",), "mp", lambda m, f, p: (
            m["psnr"] >= p["psnr"] - 0.5, f"{m['psnr']:.2f} vs {p['psnr']:.2f}")),
    }
    pairs = sorted({(r["scene"], r["source"]) for r in rows if r["run"] == "mvsa-splatfacto"})
    results = []
    for name, (keys, of_rows, check) in checks.items():
        outcomes = {}
        for scene, source in pairs:
            mvsa, fusion, plain = find(scene, source, "mvsa-splatfacto"), find(scene, source, "fusion"), find(scene, "-", "splatfacto")
            read = [row for letter, row in zip("mfp", (mvsa, fusion, plain)) if letter in of_rows]
            lacking = [row["run"] for row in read if any(row[key] is None or math.isnan(row[key]) for key in keys)]
            outcomes[f"{scene}/{source}"] = (False, "no value: " + ", ".join(lacking)) if lacking else check(mvsa, fusion, plain)
        failing = {pair: detail for pair, (ok, detail) in outcomes.items() if not ok}
        results.append({"criterion": name, "passed": not failing, "failing": failing,
                        "details": {pair: detail for pair, (_, detail) in outcomes.items()}})
    return results


def format_acceptance(results: Sequence[Dict]) -> str:
    lines = []
    for r in results:
        verdict = "PASS" if r["passed"] else "FAIL"
        detail = "" if r["passed"] else "  failing: " + "; ".join(f"{k} ({v})" for k, v in r["failing"].items())
        lines.append(f"{verdict}  {r['criterion']}{detail}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------ main


def main(cfg: GeometryBenchConfig) -> Dict:
    cfg.out = cfg.out.resolve()
    env = _env(cfg.jobs)
    steps = ("train", "mesh", "compare")
    redo = {step for step in steps if any(steps.index(step) >= steps.index(asked) for asked in cfg.redo)}
    print(f"CPU: {cpu_model()} ({os.cpu_count()} logical cores; {cfg.jobs} job(s) at once)", flush=True)
    scenes = {}
    for scene in cfg.scenes:
        work = cfg.out / f"{scene}{'-' + cfg.texture if cfg.texture else ''}_{cfg.views}v_{cfg.width}x{cfg.height}_s{cfg.seed}"
        capture = _synth(cfg, scene, work, env)
        maps = {source: _maps(cfg, source, capture) for source in cfg.sources}
        extent_file = work / "extent.json"
        if not extent_file.is_file():
            extent_file.write_text(json.dumps({"extent": scene_extent(capture)}))
        extent = json.loads(extent_file.read_text())["extent"]
        scenes[scene] = (work, capture, maps, extent, _train_runs(cfg, scene, work, capture, maps))
    runs = [run for *_, scene_runs in scenes.values() for run in scene_runs]
    with ThreadPoolExecutor(max(1, cfg.jobs)) as pool:
        trained = dict(zip(runs, pool.map(lambda run: _train(run, env, "train" in redo), runs)))
    mesh_jobs = []  # (scene, source, run label, command, output)
    for scene, (work, capture, maps, extent, scene_runs) in scenes.items():
        for run in scene_runs:
            output = work / "meshes" / f"{run.folder.name}-{short_hash([cfg.mesh_args])}.ply"
            mesh_jobs.append((scene, run.source, run.label, _mvsa_cli() + ["mesh", "--load-config", str(run.config), *shlex.split(cfg.mesh_args)], output))
        for source, folder in maps.items():
            output = work / "meshes" / f"fusion-{folder.name}-{short_hash([cfg.fusion_args])}.ply"
            mesh_jobs.append((scene, source, "fusion", _mvsa_cli() + ["mesh", "--from-depths", str(folder), *shlex.split(cfg.fusion_args)], output))
    with ThreadPoolExecutor(max(1, cfg.jobs)) as pool:
        mesh_seconds = list(pool.map(lambda job: _mesh(job[3], job[4], env, "mesh" in redo), mesh_jobs))
    rows = []
    for scene, (work, capture, maps, extent, scene_runs) in scenes.items():
        jobs = [(job, seconds) for job, seconds in zip(mesh_jobs, mesh_seconds) if job[0] == scene]
        labels = {f"{label}@{source}" if source != "-" else label: output
                  for (_, source, label, _, output), seconds in jobs if seconds is not None}
        at = {t: _compare(capture, labels, t * extent, work, cfg.samples, env, "compare" in redo) for t in THRESHOLDS} if labels else {}
        for (_, source, label, _, output), seconds in jobs:
            key = f"{label}@{source}" if source != "-" else label
            row = table_row(scene, source, label, {t: at[t][key] for t in THRESHOLDS} if key in labels else None)
            row.update(mesh=str(output), mesh_s=seconds, extent=extent,
                       prior_abs_rel_median=_map_error(capture, maps[source]) if source in maps else None)
            if seconds is None:
                log_lines = output.with_suffix(".log").read_text(errors="replace").strip().splitlines()
                row["mesh_error"] = f"{log_lines[-1] if log_lines else 'no output'} (log: {output.with_suffix('.log')})"
            run = next((r for r in scene_runs if r.label == label and r.source == source), None)
            if run is not None:
                row.update(psnr=_cached_psnr(run), train_s=trained[run]["train_s"], run_folder=str(run.folder))
            rows.append(row)
    rows.sort(key=lambda r: (cfg.scenes.index(r["scene"]), r["source"] != "-", r["source"], r["run"] == "fusion"))
    print(f"\n{len(cfg.scenes)} scene(s), {cfg.views} views {cfg.width}x{cfg.height}, {cfg.iterations} iterations; CPU {cpu_model()}")
    print("thresholds: " + ", ".join(f"{s}: 1 % = {e * 0.01:.4g}, 2 % = {e * 0.02:.4g} (extent {e:.3g})"
                                     for s, (_, _, _, e, _) in scenes.items()))
    print(format_table(rows))
    for row in rows:
        if row.get("mesh_error"):
            print(f"no mesh for {row['scene']}/{row['source']}/{row['run']}: {row['mesh_error']}")
    criteria = acceptance(rows)
    print("\n" + format_acceptance(criteria))
    report = {"config": {k: str(v) for k, v in asdict(cfg).items()}, "cpu": cpu_model(), "cpu_count": os.cpu_count(),
              "thresholds_of_extent": list(THRESHOLDS), "rows": rows, "acceptance": criteria}
    (cfg.out / "bench_geometry.json").write_text(json.dumps(report, indent=2))
    print(f"\nwrote {cfg.out / 'bench_geometry.json'}")
    return report


if __name__ == "__main__":
    main(tyro.cli(GeometryBenchConfig))
