"""Weights-free depth on weak texture: plane sweep vs classical over the synthetic scenes x textures.

    .venv/bin/python benchmarks/bench_depth.py [--scenes room objects outdoor] [--textures none low full]
        [--models planesweep classical] [--views 40 --width 640 --height 480] [--out bench_depth_out]

For every scene and texture it renders a capture (`mvsa_splat synth --texture T`), runs
`mvsa_splat precompute --model M` for every view (its default model resolution, confidence from the
multi-view consistency of all views' maps) as a child process whose wall time and peak RSS are
measured (``os.wait4``), and evaluates the maps with `mvsa_splat eval-depth` (abs-rel and tau < 1.03
over all valid ground-truth pixels, where a missing prediction is a miss; and over the pixels with
confidence >= 0.5, with their coverage). Prints one markdown table and the acceptance lines of issue
12; writes OUT/bench_depth.json. Resumable: captures and maps that exist are reused (``--redo`` to
recompute the maps after a code change).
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
from typing import Literal, Tuple

import tyro
from machine import cpu_model  # benchmarks/machine.py (scripts run from benchmarks/)

Scene = Literal["room", "objects", "outdoor"]
Texture = Literal["none", "low", "full"]
Model = Literal["planesweep", "classical"]


@dataclass
class BenchDepthConfig:
    """Plane sweep vs classical depth on synthetic scenes with full, low and no texture."""

    out: Path = Path("bench_depth_out")
    """Working folder (captures, maps, bench_depth.json)."""
    scenes: Tuple[Scene, ...] = ("room", "objects", "outdoor")
    """Synthetic scenes."""
    textures: Tuple[Texture, ...] = ("none", "low", "full")
    """`mvsa_splat synth --texture` values."""
    models: Tuple[Model, ...] = ("planesweep", "classical")
    """`mvsa_splat precompute --model` values."""
    views: int = 40
    """Views per capture."""
    width: int = 640
    """Image width."""
    height: int = 480
    """Image height."""
    seed: int = 0
    """Scene seed."""
    precompute_args: str = ""
    """Extra `mvsa_splat precompute` arguments (e.g. "--resolution 320x240")."""
    redo: bool = False
    """Recompute the maps even if they exist."""


def _run(cmd: list[str], log: Path) -> tuple[float, float]:
    """Run ``cmd`` (output to ``log``); (wall seconds, peak RSS GB) of that child alone."""
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    start = time.perf_counter()
    with open(log, "w") as handle:
        child = subprocess.Popen(cmd, stdout=handle, stderr=subprocess.STDOUT, env=env)
        _, status, usage = os.wait4(child.pid, 0)
    wall = time.perf_counter() - start
    if os.waitstatus_to_exitcode(status) != 0:
        tail = log.read_text().strip().splitlines()[-1:] or ["(no output)"]
        raise SystemExit(f"bench_depth: {' '.join(cmd)} failed: {tail[0]} (log {log})")
    return wall, usage.ru_maxrss / 1024**2  # ru_maxrss is in KiB on Linux


def run(config: BenchDepthConfig) -> list[dict]:
    from mvsa_splat.depth_eval import EvalDepthConfig, evaluate

    config.out.mkdir(parents=True, exist_ok=True)
    mvsa = [sys.executable, "-m", "mvsa_splat"]
    rows = []
    for scene in config.scenes:
        for texture in config.textures:
            capture = config.out / f"{scene}_{texture}_{config.views}v{config.width}x{config.height}"
            if not (capture / "ground_truth.json").is_file():
                _run(mvsa + ["synth", str(capture), "--scene", scene, "--texture", texture, "--views", str(config.views),
                             "--width", str(config.width), "--height", str(config.height), "--seed", str(config.seed),
                             "--overwrite"], config.out / f"{capture.name}.synth.log")
            for model in config.models:
                maps = capture / f"maps_{model}"
                timing = maps / "bench_timing.json"
                if config.redo or not timing.is_file():
                    if maps.exists():
                        shutil.rmtree(maps)
                    wall, rss = _run(mvsa + ["precompute", "--data", str(capture), "--model", model, "--output", str(maps),
                                             "--no-progress", *config.precompute_args.split()],
                                     config.out / f"{capture.name}.{model}.log")
                    timing.write_text(json.dumps({"wall_s": wall, "peak_rss_gb": rss}))
                measured = json.loads(timing.read_text())
                result = evaluate(EvalDepthConfig(data=capture, maps=maps, confidence=(0.5,)))
                mean = result["mean"]
                rows.append({
                    "scene": scene, "texture": texture, "model": model,
                    "abs_rel": mean["all"]["abs_rel"], "tau": mean["all"]["tau_1.03"],
                    "abs_rel_c05": mean["confidence"]["0.5"]["abs_rel"], "tau_c05": mean["confidence"]["0.5"]["tau_1.03"],
                    "coverage_c05": mean["confidence"]["0.5"]["coverage"],
                    "s_per_frame": measured["wall_s"] / config.views, "peak_rss_gb": measured["peak_rss_gb"],
                })
                print(_row(rows[-1]), flush=True)
    return rows


def _pct(value) -> str:
    return "–" if value is None else f"{100 * value:.1f}"


HEADER = ("| scene | texture | model | abs-rel % | τ<1.03 % | τ % (c≥0.5) | coverage % (c≥0.5) | s/frame | peak RSS GB |\n"
          "|---|---|---|---|---|---|---|---|---|")


def _row(r: dict) -> str:
    return (f"| {r['scene']} | {r['texture']} | {r['model']} | {_pct(r['abs_rel'])} | {_pct(r['tau'])} | "
            f"{_pct(r['tau_c05'])} | {_pct(r['coverage_c05'])} | {r['s_per_frame']:.2f} | {r['peak_rss_gb']:.2f} |")


def acceptance(rows: list[dict]) -> list[str]:
    """Issue 12's criteria on the classical rows, one line each."""
    lines = []
    classical = [r for r in rows if r["model"] == "classical"]
    weak = [r for r in classical if r["texture"] in ("none", "low")]
    if weak:
        ok = all((r["tau"] or 0) >= 0.80 and (r["abs_rel"] or 1) <= 0.03 for r in weak)
        lines.append(f"{'PASS' if ok else 'FAIL'}: weak texture, all pixels tau >= 80 % and abs-rel <= 3 % "
                     f"(tau {', '.join(_pct(r['tau']) for r in weak)})")
    for r in [r for r in classical if r["texture"] == "full"]:
        today = next((p for p in rows if p["model"] == "planesweep" and p["scene"] == r["scene"]
                      and p["texture"] == "full"), None)
        if today is not None:
            ok = (r["tau"] or 0) >= (today["tau"] or 0) - 0.005
            lines.append(f"{'PASS' if ok else 'FAIL'}: {r['scene']} full texture no worse than the plane sweep "
                         f"(tau {_pct(r['tau'])} vs {_pct(today['tau'])})")
    if classical:
        ok = all((r["tau_c05"] or 0) >= 0.95 and (r["coverage_c05"] or 0) >= 0.70 for r in classical)
        lines.append(f"{'PASS' if ok else 'FAIL'}: confidence >= 0.5 has tau >= 95 % and coverage >= 70 % in every run")
        slowest, biggest = max(r["s_per_frame"] for r in classical), max(r["peak_rss_gb"] for r in classical)
        lines.append(f"{'PASS' if slowest <= 3.0 and biggest <= 2.0 else 'FAIL'}: <= 3 s/frame and <= 2 GB "
                     f"(slowest {slowest:.2f} s/frame, peak {biggest:.2f} GB; whole precompute incl. confidence)")
    return lines


def main() -> None:
    config = tyro.cli(BenchDepthConfig)
    print(f"bench_depth: {config.views} views {config.width}x{config.height}, CPU {cpu_model()} "
          f"({os.cpu_count()} cores), load {os.getloadavg()[0]:.1f}")
    print(HEADER, flush=True)
    rows = run(config)
    print("\n" + HEADER + "\n" + "\n".join(_row(r) for r in rows))
    lines = acceptance(rows)
    print("\n".join(lines))
    payload = {"settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(config).items()},
               "cpu": cpu_model(), "load_after": os.getloadavg()[0], "rows": rows, "acceptance": lines}
    (config.out / "bench_depth.json").write_text(json.dumps(payload, indent=1, default=list))


if __name__ == "__main__":
    main()
