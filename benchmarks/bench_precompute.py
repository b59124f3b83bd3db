"""Speed and memory of `mvsa_splat precompute` on a synthetic room capture.

Prints frames/s (depth phase, and whole run) and peak RSS for the hero network with the parity
recipe's synthetic weights (fp32 and bf16) and for the weights-free plane sweep, each with and
without the per-frame feature cache (same invocation, same capture, same frames), plus the effect of
``--keep-aspect`` on depth accuracy for a 16:9 capture (plane sweep, true depth known).

Every configuration runs in a fresh child process so that its peak RSS is its own. The defaults
(40 views at 160x120, 10 reference frames, model input 128x96) finish in a few minutes on 2 cores:

    .venv/bin/python benchmarks/bench_precompute.py
    .venv/bin/python benchmarks/bench_precompute.py --width 640 --height 480 --resolution 640x480 --frames 40
    .venv/bin/python benchmarks/bench_precompute.py --device cuda --configs hero-fp32,hero-bf16
    # issue 14's figure: the weights-free precompute of a 40-view 640x480 capture, all phases, and the
    # sweep's accuracy on three matching grids
    .venv/bin/python benchmarks/bench_precompute.py --width 640 --height 480 --resolution 640x480 --frames 40 \
        --configs planesweep --no-cache-for "" --no-aspect --sweep-grids 160x120,320x240,640x480
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
if str(REPO) not in sys.path:  # run from a checkout: import this repository's packages
    sys.path.insert(0, str(REPO))

from parity_weights import parity_checkpoint  # noqa: E402  (beside this script)

from mvsa_splat.precompute.phases import phase_table  # noqa: E402
from machine import cpu_model  # benchmarks/machine.py (scripts run from benchmarks/)


def _rss_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


class PeakRSS:
    """Samples this process's RSS every 10 ms while active."""

    def __init__(self) -> None:
        self.peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_bytes())
            time.sleep(0.01)

    def __enter__(self) -> "PeakRSS":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_bytes())


def sweep_grid_accuracy(spec: dict) -> dict:
    """Depth error of PlaneSweep.predict matching on ``spec['grid']`` (every 8th frame, capture size)."""
    import numpy as np
    import torch

    from mvsa.frames import select_sources, translation_unit
    from mvsa.planesweep import PlaneSweep, PlaneSweepConfig
    from mvsa_splat.captures import load_capture
    from mvsa_splat.precompute.estimator import read_frame_image

    capture = load_capture(spec["capture"])
    poses = capture.world_T_cams()
    scale = translation_unit(poses)
    width, height = (int(v) for v in spec["grid"].split("x"))
    sweep = PlaneSweep(PlaneSweepConfig(max_working_pixels=width * height))
    errors, cpu = [], 0.0
    refs = range(0, len(capture.frames), 8)
    for ref in refs:
        srcs = select_sources(poses, ref, num_sources=spec["num_sources"], mode="scale_free", translation_scale=scale)
        images = [torch.from_numpy(read_frame_image(capture, i)[0]) for i in [ref, *srcs]]
        frame = capture.frames[ref]
        c0 = time.process_time()
        pred = sweep.predict(images[0], torch.stack(images[1:]), torch.from_numpy(frame.K).float(),
                             torch.from_numpy(frame.world_T_cam).float(), torch.from_numpy(poses[srcs]).float(),
                             src_K=torch.from_numpy(np.stack([capture.frames[s].K for s in srcs])).float())
        cpu += time.process_time() - c0
        true = capture.ground_truth.load_depth(frame.stem)
        valid = true > 0
        errors.append(np.abs(pred.depth.numpy()[valid] - true[valid]) / true[valid])
    errors = np.concatenate(errors)
    return {"median": float(np.median(errors)), "mean": float(errors.mean()), "inliers": float((errors < 0.03).mean()),
            "cpu_s": cpu / len(refs)}


def child(spec: dict) -> dict:
    """One configuration, in this (fresh) process."""
    import torch

    if spec["name"] == "sweep-grid":
        torch.set_num_threads(spec["threads"])
        return sweep_grid_accuracy(spec)

    from mvsa_splat.precompute.run import PrecomputeConfig, model_resolution, run_precompute

    torch.set_num_threads(spec["threads"])
    model = info = None
    build_s = 0.0
    if spec["model"] != "planesweep":
        t0 = time.perf_counter()
        resolution = model_resolution((spec["image_w"], spec["image_h"]), spec["resolution"], None, spec["keep_aspect"])
        import mvsa

        model = mvsa.load_model(spec["checkpoint"], device=spec["device"], resolution=resolution)
        info = {"name": Path(spec["checkpoint"]).name, "sha256": None}
        build_s = time.perf_counter() - t0
    config = PrecomputeConfig(
        data=Path(spec["capture"]), output=Path(spec["output"]),
        model="planesweep" if spec["model"] == "planesweep" else "mvsa",
        resolution=spec["resolution"], keep_aspect=spec["keep_aspect"], num_sources=spec["num_sources"],
        device=spec["device"], precision=spec["precision"], batch_size=spec["batch_size"],
        frames=f"0:{spec['frames']}", overwrite=True, cache_mb=spec["cache_mb"], progress=False,
    )
    import resource

    rss_before = _rss_bytes()
    usage0 = resource.getrusage(resource.RUSAGE_SELF)
    with PeakRSS() as peak:
        summary = run_precompute(config, model=model, model_info=info)
    usage = resource.getrusage(resource.RUSAGE_SELF)
    result = {
        "frames": summary.frames,
        "depth_s": summary.seconds["depth"],
        "total_s": summary.seconds["total"],
        "depth_fps": summary.frames / summary.seconds["depth"],
        "depth_cpu_s": summary.seconds["depth_cpu"],
        "total_fps": summary.frames / summary.seconds["total"],
        "build_s": build_s,
        "rss_before_gb": rss_before / 2**30,
        "peak_rss_gb": peak.peak / 2**30,
        "cache": summary.cache,
        "phases": summary.phases,
        "user_s": usage.ru_utime - usage0.ru_utime,
        "sys_s": usage.ru_stime - usage0.ru_stime,
        "precision": json.loads(Path(spec["output"], "mvsa_index.json").read_text())["settings"]["precision"],
    }
    if spec.get("ground_truth"):
        result.update(_accuracy(Path(spec["capture"]), Path(spec["output"])))
    return result


def _accuracy(capture: Path, output: Path) -> dict:
    import numpy as np

    from mvsa_splat.precompute.maps_folder import MapsFolder

    maps = MapsFolder(output)
    index = maps.read_index()
    errors, confident = [], []
    for stem in index["frames"]:
        depth = maps.load_depth(stem)
        conf = maps.load_confidence(stem, depth.shape)
        true = np.load(capture / "ground_truth" / "depth" / f"{stem}.npy")
        valid = (depth > 0) & (true > 0)
        rel = np.abs(depth - true)[valid] / true[valid]
        errors.append(rel)
        confident.append(rel[conf[valid] >= 0.5])
    errors, confident = np.concatenate(errors), np.concatenate(confident)
    return {"abs_rel_median": float(np.median(errors)), "abs_rel_confident_median": float(np.median(confident)),
            "inlier_1.03": float((errors < 0.03).mean()), "model_hw": index["resolution"]["model_hw"]}


def _synth(root: Path, views: int, width: int, height: int) -> Path:
    if not (root / "transforms.json").is_file():
        from mvsa_splat.captures.synthetic.synth import synthesize_capture

        synthesize_capture(root, scene="room", views=views, width=width, height=height, seed=0, colmap=False,
                           nthreads=1, overwrite=True)
    return root


def _run_child(spec: dict) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS=str(spec["threads"]))
    proc = subprocess.run([sys.executable, __file__, "--child", json.dumps(spec)], cwd=REPO, env=env,
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"benchmark child failed ({spec['name']}):\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--views", type=int, default=40, help="views of the synthetic room capture")
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=120)
    parser.add_argument("--frames", type=int, default=10, help="reference frames processed (0..frames-1)")
    parser.add_argument("--resolution", default="128x96", help="model input budget WxH")
    parser.add_argument("--num-sources", type=int, default=7)
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--configs", default="planesweep,hero-fp32,hero-bf16")
    parser.add_argument("--no-cache-for", default="planesweep,hero-fp32",
                        help="configs also run with the cache disabled (to measure its gain)")
    parser.add_argument("--aspect", action=argparse.BooleanOptionalAction, default=True,
                        help="also measure --keep-aspect vs squashing on a 16:9 capture")
    parser.add_argument("--aspect-capture", default="320x180", help="size of the 16:9 capture")
    parser.add_argument("--aspect-keep", default="224x128", help="budget of the keep-aspect run")
    parser.add_argument("--aspect-squash", default="192x160", help="4:3 size the squashed run uses (as the official 640x480)")
    parser.add_argument("--sweep-grids", default="",
                        help="also the plane sweep's accuracy on these matching grids, e.g. 160x120,320x240,640x480 "
                             "(PlaneSweep.predict on every 8th frame at the capture's size)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/mvsa_bench_precompute"))
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(json.loads(args.child))))
        return

    load_before = f"{os.getloadavg()[0]:.2f}"
    args.workdir.mkdir(parents=True, exist_ok=True)
    capture = _synth(args.workdir / f"room_{args.views}_{args.width}x{args.height}", args.views, args.width, args.height)
    base = dict(capture=str(capture), image_w=args.width, image_h=args.height, resolution=args.resolution,
                keep_aspect=True, num_sources=args.num_sources, device=args.device, batch_size=args.batch_size,
                frames=min(args.frames, args.views), threads=args.threads)
    runs = []
    for name in [c for c in args.configs.split(",") if c]:
        model, _, precision = name.partition("-")
        checkpoint = None
        if model != "planesweep":
            checkpoint = parity_checkpoint(model, args.workdir)
            if checkpoint is None:
                raise SystemExit(f"{SHARED / 'parity'} is missing: the {model} benchmark uses the parity recipe's weights")
        for cache_mb in [2048] + ([0] if name in args.no_cache_for.split(",") else []):
            spec = dict(base, name=name, model=model, precision=precision or "fp32", cache_mb=cache_mb,
                        checkpoint=str(checkpoint) if checkpoint else None,
                        output=str(args.workdir / f"out_{name}_{cache_mb}"), ground_truth=model == "planesweep")
            result = _run_child(spec)
            runs.append((name, cache_mb, result))
            print(f"{name:12s} cache={'on ' if cache_mb else 'off'} depth {result['depth_fps']:.3f} frames/s, "
                  f"whole run {result['total_fps']:.3f} frames/s, peak RSS {result['peak_rss_gb']:.2f} GB "
                  f"(before run {result['rss_before_gb']:.2f} GB), cache hits {result['cache']['hits']}", flush=True)

    print(f"\n## precompute, {base['frames']} frames of a {args.views}-view {args.width}x{args.height} room, "
          f"model input budget {args.resolution}, {args.num_sources} sources, {args.device}, {args.threads} threads")
    print(f"CPU: {cpu_model()}; load average before the runs {load_before}, after {os.getloadavg()[0]:.2f} "
          f"(other jobs share the cores when it is above 0)")
    print("| config | precision | cache | run s/frame | depth frames/s | run frames/s | depth CPU s/frame | "
          "system / user time | peak RSS GB | abs-rel (confident) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, cache_mb, r in runs:
        acc = f"{r['abs_rel_median']:.4f} ({r['abs_rel_confident_median']:.4f})" if "abs_rel_median" in r else "-"
        print(f"| {name} | {r['precision']} | {'on' if cache_mb else 'off'} | {r['total_s'] / r['frames']:.3f} | "
              f"{r['depth_fps']:.3f} | {r['total_fps']:.3f} | {r['depth_cpu_s'] / r['frames']:.2f} | "
              f"{r['sys_s'] / max(r['user_s'], 1e-9):.1%} | {r['peak_rss_gb']:.2f} | {acc} |")
    for name, cache_mb, r in runs:
        print(f"\nphases of {name} (cache {'on' if cache_mb else 'off'}), as `mvsa_splat precompute` prints them:")
        print(phase_table(r["phases"], r["total_s"]))
    by_key = {(n, c): r for n, c, r in runs}
    for name in args.no_cache_for.split(","):
        if (name, 2048) in by_key and (name, 0) in by_key:
            off, on = by_key[(name, 0)], by_key[(name, 2048)]
            print(f"feature cache gain, {name}: depth phase {off['depth_s'] / on['depth_s']:.2f}x faster (wall), "
                  f"{off['depth_cpu_s'] / on['depth_cpu_s']:.2f}x less CPU time with the cache "
                  f"(CPU time is the steadier figure on a shared machine)")

    if args.sweep_grids:
        print(f"\n## plane sweep matching grid: {args.views}-view {args.width}x{args.height} room, every 8th frame, "
              f"{args.num_sources} sources")
        print("| matching grid | abs-rel median | abs-rel mean | inliers < 3 % | CPU s/frame |")
        print("|---|---|---|---|---|")
        for grid in args.sweep_grids.split(","):
            r = _run_child(dict(base, name="sweep-grid", grid=grid))
            print(f"| {grid} | {r['median']:.4f} | {r['mean']:.4f} | {r['inliers']:.3f} | {r['cpu_s']:.2f} |", flush=True)

    if args.aspect:
        wide_w, wide_h = (int(v) for v in args.aspect_capture.split("x"))
        wide = _synth(args.workdir / f"room_{args.views}_{wide_w}x{wide_h}", args.views, wide_w, wide_h)
        print(f"\n## aspect ratio: {wide_w}x{wide_h} capture, plane sweep, {base['frames']} frames")
        print("| mode | model HxW | abs-rel median | abs-rel confident | inliers < 3 % |")
        print("|---|---|---|---|---|")
        for keep, resolution in ((True, args.aspect_keep), (False, args.aspect_squash)):
            spec = dict(base, capture=str(wide), image_w=wide_w, image_h=wide_h, name="aspect", model="planesweep",
                        precision="fp32", cache_mb=2048, keep_aspect=keep, resolution=resolution,
                        output=str(args.workdir / f"out_aspect_{keep}"), ground_truth=True)
            r = _run_child(spec)
            h, w = r["model_hw"]
            print(f"| {'keep-aspect, budget ' + resolution if keep else 'squashed to ' + resolution} | {h}x{w} | "
                  f"{r['abs_rel_median']:.4f} | {r['abs_rel_confident_median']:.4f} | {r['inlier_1.03']:.3f} |",
                  flush=True)


if __name__ == "__main__":
    main()
