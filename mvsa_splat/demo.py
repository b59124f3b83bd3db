"""`mvsa_splat demo` (what `make demo` runs): the main job end to end on a built-in synthetic capture.

1. `mvsa_splat synth`: a synthetic room with true depth, normals and mesh;
2. `mvsa_splat precompute`: MVSA depths, normals and confidences for every view — the real network
   when ``MVSA_CHECKPOINT`` (or ``--checkpoint``) points to the official weights, otherwise the
   weights-free classical estimator (plane sweep + planar completion, said so loudly);
3. `ns-train`: plain Splatfacto (the capture's sparse points as seed, no MVSA term) and
   mvsa-splatfacto (seeded from the maps, regularised by them) for the same schedule, on the same
   rasteriser (our CPU tile rasteriser on a CPU, gsplat on a GPU);
4. `mvsa_splat mesh`: a TSDF mesh from each trained model and one from the MVSA depths directly;
5. `mvsa_splat compare`: every mesh against the true mesh -> table, report.md / report.html.

Every step is a subprocess running the same command a user would type, and a step whose result is
already there is skipped, so an interrupted demo resumes where it stopped.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

from mvsa_splat.precompute.maps_folder import MapsFolder


@dataclass
class DemoConfig:
    """The main job on a built-in synthetic capture."""

    output: Path = Path("demo_out")
    """Folder for the capture, the runs, the meshes and the report."""
    scene: str = "room"
    """Synthetic scene (room, objects, outdoor)."""
    views: int = 24
    """Number of views of the synthetic capture."""
    width: int = 192
    """Image width of the synthetic capture."""
    height: int = 144
    """Image height of the synthetic capture."""
    iterations: int = 1200
    """Training iterations of each Splatfacto run (same schedule for both)."""
    max_depth: float = 8.0
    """Max depth fused into every mesh (capture units). The paper's 3.5 m (ScanNet) would drop the far
    half of the synthetic room, whose depths reach 6 units; every mesh uses the same value."""
    checkpoint: Path | None = None
    """Official MVSAnywhere checkpoint (default: $MVSA_CHECKPOINT; without one, the weights-free classical estimator is used)."""
    device: str = "auto"
    """cpu, cuda or auto."""
    seed: int = 0
    """Seed of the synthetic capture."""
    fresh: bool = False
    """Redo every step even if its result exists."""
    debug: bool = False
    """Show the Python traceback of a failure (default: one line naming the option or file)."""

    def __post_init__(self) -> None:
        check_demo_options(self)


class DemoInputError(ValueError):
    """A demo option that cannot be used (the message names it and its allowed values)."""


def check_demo_options(config: DemoConfig) -> None:
    """Every option usable before the first step runs (the steps would fail minutes later)."""
    scenes = ("room", "objects", "outdoor")
    if config.scene not in scenes:
        raise DemoInputError(f"--scene {config.scene!r}: one of {', '.join(scenes)}")
    for flag, value, low in (("--views", config.views, 2), ("--width", config.width, 32),
                             ("--height", config.height, 32), ("--iterations", config.iterations, 1)):
        if value < low:
            raise DemoInputError(f"{flag} {value}: must be >= {low}")
    if not config.max_depth > 0:
        raise DemoInputError(f"--max-depth {config.max_depth}: must be > 0 (capture units)")
    if config.device not in ("auto", "cpu") and not config.device.startswith("cuda"):
        raise DemoInputError(f"--device {config.device!r}: cpu, cuda[:N] or auto")
    if config.checkpoint is not None and not Path(config.checkpoint).is_file():
        raise DemoInputError(f"--checkpoint {config.checkpoint}: no such file; pass the path of "
                             f"mvsanywhere_hero.ckpt, or leave it out to use the weights-free classical estimator")


def _device(name: str) -> str:
    if name != "auto":
        return name
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def _step(title: str, command: list[str], done: Path | None, fresh: bool, log_dir: Path) -> float:
    """Run one step as a subprocess (skipped when ``done`` exists); returns its seconds."""
    if done is not None and done.exists() and not fresh:
        print(f"[demo] {title}: already done ({done})")
        return 0.0
    print(f"[demo] {title}:\n    {' '.join(command)}", flush=True)
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / (title.split()[0].lower() + ".log")
    start = time.perf_counter()
    with open(log_path, "a") as log:
        process = subprocess.run(command, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    seconds = time.perf_counter() - start
    if process.returncode != 0:
        tail = "".join(open(log_path).readlines()[-25:])
        raise SystemExit(f"[demo] {title} failed (exit {process.returncode}); last lines of {log_path}:\n{tail}")
    print(f"[demo] {title}: {seconds:.0f} s", flush=True)
    return seconds


def _ns_train() -> list[str]:
    exe = Path(sys.executable).with_name("ns-train")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("ns-train")
    if found is None:
        raise SystemExit("[demo] ns-train not found: install nerfstudio in this environment (make setup)")
    return [found]


def _latest_config(run_dir: Path) -> Path | None:
    configs = sorted(run_dir.glob("*/config.yml"))
    return configs[-1] if configs else None


def _reference_mesh(capture: Path) -> Path:
    from mvsa_splat.captures import load_capture

    truth = load_capture(capture).ground_truth
    if truth is None or truth.mesh_path is None:
        raise SystemExit(f"[demo] {capture}: the synthetic capture has no ground-truth mesh")
    return truth.mesh_path


def run(config: DemoConfig) -> dict:
    out = config.output.resolve()
    logs = out / "logs"
    capture = out / "capture"
    mvsa = [sys.executable, "-m", "mvsa_splat"]
    device = _device(config.device)
    checkpoint = config.checkpoint or (Path(os.environ["MVSA_CHECKPOINT"]) if os.environ.get("MVSA_CHECKPOINT") else None)
    timings: dict[str, float] = {}
    start = time.perf_counter()

    timings["synth"] = _step(
        "synth capture",
        mvsa + ["synth", str(capture), "--scene", config.scene, "--views", str(config.views), "--width", str(config.width),
                "--height", str(config.height), "--seed", str(config.seed), *(["--overwrite"] if config.fresh else [])],
        capture / "ground_truth.json", config.fresh, logs,
    )

    if checkpoint is not None:
        estimator = ["--checkpoint", str(checkpoint)]
        print(f"[demo] depth estimator: MVSAnywhere from {checkpoint}")
    else:
        estimator = ["--model", "classical"]
        print("[demo] depth estimator: NO MVSA checkpoint given (set MVSA_CHECKPOINT=path/to/mvsanywhere_hero.ckpt for the "
              "real network) -> using the weights-free classical estimator (plane sweep + planar completion)")
    timings["precompute"] = _step(
        "precompute MVSA maps",
        mvsa + ["precompute", "--data", str(capture), *estimator, "--device", device, *(["--overwrite"] if config.fresh else [])],
        None, config.fresh, logs,
    )

    # plain Splatfacto: no MVSA term and the capture's sparse points as its only seed (as Splatfacto)
    runs = {"splatfacto": ["--pipeline.model.regularise", "False", "--pipeline.datamanager.seed", "sparse"],
            "mvsa-splatfacto": []}
    configs: dict[str, Path] = {}
    for label, extra in runs.items():
        run_dir = out / "runs" / label / "mvsa-splatfacto"
        existing = _latest_config(run_dir)
        if existing is not None and (existing.parent / "nerfstudio_models").is_dir() and not config.fresh:
            print(f"[demo] train {label}: already done ({existing})")
            configs[label] = existing
            continue
        timings[f"train {label}"] = _step(
            f"train {label}",
            _ns_train() + ["mvsa-splatfacto", "--data", str(capture), "--output-dir", str(out / "runs"),
                           "--experiment-name", label, "--timestamp", "run", "--max-num-iterations", str(config.iterations),
                           "--vis", "tensorboard", "--machine.device-type", device, "--steps-per-save", str(config.iterations),
                           "--pipeline.datamanager.cache-images", "cpu", *extra],
            None, True, logs,
        )
        found = _latest_config(run_dir)
        if found is None:
            raise SystemExit(f"[demo] train {label}: no config.yml under {run_dir}")
        configs[label] = found

    meshes: dict[str, Path] = {}
    for label, cfg in configs.items():
        meshes[label] = out / "meshes" / f"{label}.ply"
        timings[f"mesh {label}"] = _step(
            f"mesh {label}", mvsa + ["mesh", "--load-config", str(cfg), "--max-depth", str(config.max_depth), "--output", str(meshes[label])],
            meshes[label], config.fresh, logs,
        )
    meshes["mvsa-fusion"] = out / "meshes" / "mvsa-fusion.ply"
    timings["mesh fusion"] = _step(
        "mesh MVSA-depth fusion", mvsa + ["mesh", "--from-depths", str(MapsFolder.of_capture(capture).root), "--max-depth", str(config.max_depth),
                                    "--output", str(meshes["mvsa-fusion"])],
        meshes["mvsa-fusion"], config.fresh, logs,
    )

    report = out / "report"
    timings["compare"] = _step(
        "compare meshes",
        mvsa + ["compare", "--reference", str(_reference_mesh(capture)), "--meshes", *map(str, meshes.values()),
                "--labels", *meshes.keys(), "--cull-to-views", str(capture), "--report", str(report)],
        None, True, logs,
    )
    metrics = json.loads((report / "metrics.json").read_text())
    total = time.perf_counter() - start
    print(f"\n[demo] depth estimator: {'MVSAnywhere ' + str(checkpoint) if checkpoint else 'classical (no checkpoint)'}")
    print(f"[demo] {'mesh':<18} {'F-score':>8} {'chamfer':>9} {'accuracy':>9} {'completion':>10}")
    for label, m in metrics.items():
        print(f"[demo] {label:<18} {m['fscore']:8.3f} {m['chamfer']:9.4f} {m['accuracy']:9.4f} {m['completion']:10.4f}")
    print(f"[demo] report: {report / 'report.html'} ({total:.0f} s in all; step logs in {logs})")
    summary = {"metrics": metrics, "timings_s": timings, "total_s": total, "device": device,
               "estimator": str(checkpoint) if checkpoint else "classical"}
    (out / "demo_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main(argv: list[str] | None = None, prog: str = "mvsa_splat demo") -> None:
    config = tyro.cli(DemoConfig, args=argv, prog=prog)
    try:
        run(config)
    except (OSError, ValueError) as err:  # a step's own failure already ends in SystemExit with its log
        if config.debug:
            raise
        raise SystemExit(f"{prog}: {err} (--debug shows the traceback)") from None
