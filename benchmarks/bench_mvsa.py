"""Seconds per reference frame and peak RSS of MVSA inference (hero and dot, both passes).

    .venv/bin/python benchmarks/bench_mvsa.py                      # hero + dot, fp32 + bf16, CPU
    .venv/bin/python benchmarks/bench_mvsa.py --kinds hero --precisions fp32 --repeats 3
    .venv/bin/python benchmarks/bench_mvsa.py --devices cpu cuda   # cuda when available

One frame = what the official test path does per reference frame: matching features of the
reference and its 7 sources, the mono ViT, then two passes (heuristic range + one refinement)
of cost volume, cost-volume ViT and DPT head; 640x480. Inputs are the recorded parity scene
(../shared/parity/hero_A.npz); weights are the parity recipe's, saved once to a temporary
checkpoint and loaded with ``mvsa.load_model`` as a user would (random init without ../shared).
Each configuration runs in its own process, so peak RSS is per configuration: ``load`` is the
peak after loading the model (weights are memory-mapped: they become resident during the first
frame), ``peak`` the peak including inference; ``cpu`` is the process CPU time per frame (all
threads), which is less sensitive than wall time to other processes on a shared machine.
Each configuration also prints the wall time of every stage for one more frame and the
architecture's floor on this machine: the three ViT-B passes (mono encoder + the cost-volume
ViT of each pass) are a fixed number of GEMM FLOPs, divided by the GEMM rate measured here,
and (CPU fp32) the whole frame's counted GEMM + convolution + attention FLOPs at that rate.
bf16 configurations also print the floor at the measured bf16 GEMM rate. Ratios to the official code
are measured side by side with ../shared/official-bench/official_bench.py (its README), never against
figures recorded on another machine.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from parity_weights import SHARED_PARITY, parity_checkpoint

REPO = Path(__file__).resolve().parents[1]
SHARED = SHARED_PARITY


def peak_rss_gb() -> float:
    """This process's peak RSS (VmHWM; ru_maxrss would include the parent's peak after spawn)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024**2  # KiB -> GiB
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def load_inputs(device, num_sources: int):
    import numpy as np
    import torch

    fixture = SHARED / "hero_A.npz"
    if fixture.is_file():
        with np.load(fixture) as d:
            mean = np.array([0.485, 0.456, 0.406], np.float32).reshape(3, 1, 1)
            std = np.array([0.229, 0.224, 0.225], np.float32).reshape(3, 1, 1)
            to_u8 = lambda x: torch.from_numpy(np.clip(np.rint((x * std + mean) * 255), 0, 255).astype(np.uint8))  # noqa: E731
            ref, src = to_u8(d["image_b3hw"]), to_u8(d["src_image_bm3hw"])[:, :num_sources]
            K = torch.from_numpy(d["K_b44"][:, :3, :3])
            ref_pose = torch.from_numpy(d["world_T_cam_b44"])
            src_pose = torch.from_numpy(d["src_world_T_cam_bm44"])[:, :num_sources]
        source = "parity scene hero_A"
    else:
        g = torch.Generator().manual_seed(0)
        ref = torch.randint(0, 256, (1, 3, 480, 640), dtype=torch.uint8, generator=g)
        src = torch.randint(0, 256, (1, num_sources, 3, 480, 640), dtype=torch.uint8, generator=g)
        K = torch.tensor([[[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]])
        ref_pose = torch.eye(4)[None]
        src_pose = torch.eye(4).repeat(1, num_sources, 1, 1)
        src_pose[0, :, 0, 3] = torch.linspace(0.1, 0.3, num_sources)
        source = "random images (no ../shared)"
    return [t.to(device) for t in (ref, src, K, ref_pose, src_pose)], source


def build(kind: str, device: str, checkpoint: str | None):
    import torch

    import mvsa

    if checkpoint:
        return mvsa.load_model(checkpoint, device=device), "parity recipe (mvsa.load_model)"
    with torch.device("cpu"):
        model = mvsa.build_model(kind, (480, 640), init="random")
    return model.to(device).eval(), "random init"


STAGES = {  # module -> label; the cost-volume ViT is cost_volume_net minus its patchifier
    "encoder": "mono ViT", "matching_model": "matching", "cost_volume": "cost volume",
    "cost_volume_net.patch_embed": "CV patchifier", "cost_volume_net": "CV ViT", "depth_decoder": "DPT head",
}


def stage_seconds(model, run) -> dict[str, float]:
    """Wall seconds per stage of one ``run()`` (forward hooks around each stage module)."""
    import torch

    totals = dict.fromkeys(STAGES.values(), 0.0)
    starts: dict[str, float] = {}
    handles = []

    def sync():
        if model.device.type == "cuda":
            torch.cuda.synchronize()

    for name, label in STAGES.items():
        module = model.get_submodule(name)
        handles.append(module.register_forward_pre_hook(lambda m, i, n=name: (sync(), starts.__setitem__(n, time.perf_counter()), None)[-1]))
        handles.append(module.register_forward_hook(
            lambda m, i, o, n=name, l=label: (sync(), totals.__setitem__(l, totals[l] + time.perf_counter() - starts[n]), None)[-1]))
    try:
        run()
    finally:
        for h in handles:
            h.remove()
    totals["CV ViT"] -= totals["CV patchifier"]
    return totals


def vit_gflop(tokens: int, dim: int = 768, blocks: int = 12, mlp_ratio: int = 4, attention_only: bool = False) -> float:
    """Multiply-adds x 2 of a ViT's blocks: qkv, projection and MLP GEMMs plus attention."""
    gemm = 2 * tokens * (4 * dim * dim + 2 * mlp_ratio * dim * dim)
    attention = 4 * tokens * tokens * dim
    return blocks * (attention if attention_only else gemm + attention) / 1e9


def counted_gflop(run, attention_gflop: float) -> float:
    """GEMM + convolution GFLOP of one ``run()`` (torch's FlopCounterMode, main thread only) plus
    the attention's, which the counter does not see for the CPU flash kernel. The cost-volume
    sweep runs on worker threads and is left out: the result is a lower bound."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        run()
    counted = counter.get_flop_counts().get("Global", {})
    has_attention = any("scaled_dot_product" in str(op) for op in counted)
    return counter.get_total_flops() / 1e9 + (0.0 if has_attention else attention_gflop)


def gemm_gflops(device: str, tokens: int = 1201, dtype: str = "fp32") -> float:
    """This machine's GEMM rate at the ViT's MLP shape ([tokens, 768] x [768, 3072]), fp32 or bf16."""
    import torch

    dt = {"fp32": torch.float32, "bf16": torch.bfloat16}[dtype]
    a = torch.randn(tokens, 768, device=device).to(dt)
    b = torch.randn(768, 3072, device=device).to(dt)
    for _ in range(3):
        a @ b
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    n, t = 10, time.perf_counter()
    for _ in range(n):
        a @ b
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return 2 * tokens * 768 * 3072 * n / (time.perf_counter() - t) / 1e9


def worker(kind: str, precision: str, device: str, repeats: int, threads: int, num_sources: int,
           checkpoint: str | None, with_stages: bool = True) -> dict:
    import torch

    torch.set_num_threads(threads)
    start_rss = peak_rss_gb()  # after import torch (imported at the top of this function)
    t0 = time.perf_counter()
    model, weights = build(kind, device, checkpoint)
    load_s = time.perf_counter() - t0
    load_rss = peak_rss_gb()
    args, source = load_inputs(device, num_sources)

    def sync():
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    times, cpu_times, pred = [], [], None
    for _ in range(repeats):
        sync()
        t, c = time.perf_counter(), time.process_time()
        pred = model.predict(*args, num_refinements=1, precision=precision)
        sync()
        times.append(time.perf_counter() - t)
        cpu_times.append(time.process_time() - c)
    depth = pred.depth.float().cpu()
    peak_gb = peak_rss_gb()  # before the instrumented frames below (the FLOP counter holds memory)
    stages = stage_seconds(model, lambda: model.predict(*args, num_refinements=1, precision=precision)) if with_stages else {}
    h, w = model.resolution
    tokens = (h * 14 // 16 // 14) * (w * 14 // 16 // 14) + 1  # both ViTs: 1/16 grid + cls
    frame_gflop = None
    counted = None
    if with_stages and device == "cpu":  # the FLOP count is the network's, whatever the precision
        counted = counted_gflop(lambda: model.predict(*args, num_refinements=1, precision="fp32"),
                                3 * vit_gflop(tokens, attention_only=True))
        frame_gflop = counted if precision == "fp32" else None
    result = {
        "kind": kind, "precision": precision, "device": device, "threads": threads, "sources": num_sources,
        "seconds": times, "cpu_seconds": cpu_times, "load_s": load_s, "load_rss_gb": load_rss, "peak_rss_gb": peak_gb,
        "import_rss_gb": start_rss,
        "weights": weights, "inputs": source, "depth_median": float(depth.median()),
        "load_avg": os.getloadavg()[0], "stages": stages,
        "vit_tokens": tokens, "vit_gflop": vit_gflop(tokens), "gemm_gflops": gemm_gflops(device),
        "gemm_gflops_bf16": gemm_gflops(device, dtype="bf16") if precision == "bf16" else None,
        "frame_gflop": frame_gflop, "frame_gflop_fp32_count": counted,
    }
    if precision != "fp32":  # accuracy against fp32 on the same inputs
        ref = model.predict(*args, num_refinements=1, precision="fp32").depth.float().cpu()
        result["median_rel_diff_vs_fp32"] = float(((depth - ref).abs() / ref).median())
    if device.startswith("cuda"):
        result["cuda_peak_gb"] = torch.cuda.max_memory_allocated() / 1024**3
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--kinds", nargs="+", default=["hero", "dot"], choices=["hero", "dot"])
    parser.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    parser.add_argument("--devices", nargs="+", default=None, help="default: cpu, plus cuda when available")
    parser.add_argument("--repeats", type=int, default=2, help="frames timed per configuration")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--sources", type=int, default=7)
    parser.add_argument("--no-stages", action="store_true", help="skip the per-stage frame and the FLOP count")
    parser.add_argument("--worker", nargs=3, metavar=("KIND", "PRECISION", "DEVICE"), help=argparse.SUPPRESS)
    parser.add_argument("--checkpoint", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker:
        kind, precision, device = args.worker
        result = worker(kind, precision, device, args.repeats, args.threads, args.sources, args.checkpoint,
                        with_stages=not args.no_stages)
        print(json.dumps(result))
        return

    devices = args.devices
    if devices is None:
        import torch

        devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    print(f"# MVSA benchmark: 640x480, {args.sources} sources, 2 passes, {args.threads} CPU threads, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"{'model':6s} {'prec':5s} {'device':6s} {'s/frame (min)':>13s} {'all runs':>18s} "
          f"{'load RSS':>9s} {'peak RSS':>9s}  notes")
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    tmp = tempfile.TemporaryDirectory(prefix="bench_mvsa_")
    checkpoints = {kind: parity_checkpoint(kind, Path(tmp.name)) for kind in args.kinds}
    for device in devices:
        for kind in args.kinds:
            for precision in args.precisions:
                cmd = [sys.executable, __file__, "--worker", kind, precision, device, "--repeats", str(args.repeats),
                       "--threads", str(args.threads), "--sources", str(args.sources)]
                if args.no_stages:
                    cmd.append("--no-stages")
                if checkpoints[kind] is not None:
                    cmd += ["--checkpoint", str(checkpoints[kind])]
                proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
                if proc.returncode != 0:
                    print(f"{kind:6s} {precision:5s} {device:6s} FAILED: {proc.stderr.strip().splitlines()[-1:]}")
                    continue
                r = json.loads(proc.stdout.strip().splitlines()[-1])
                notes = [f"cpu {min(r['cpu_seconds']):.1f} s/frame", r["weights"], f"load {r['load_s']:.1f} s",
                         f"RSS after import torch {r['import_rss_gb']:.2f}G", f"loadavg {r['load_avg']:.1f}"]
                if "median_rel_diff_vs_fp32" in r:
                    notes.append(f"median |d - d_fp32| / d_fp32 = {100 * r['median_rel_diff_vs_fp32']:.3f} %")
                if "cuda_peak_gb" in r:
                    notes.append(f"cuda peak {r['cuda_peak_gb']:.2f} GB")
                runs = ", ".join(f"{s:.2f}" for s in r["seconds"])
                print(f"{kind:6s} {precision:5s} {device:6s} {min(r['seconds']):13.2f} {runs:>18s} "
                      f"{r['load_rss_gb']:8.2f}G {r['peak_rss_gb']:8.2f}G  {'; '.join(notes)}", flush=True)
                if not r["stages"]:
                    continue
                stage_text = ", ".join(f"{label} {sec:.2f}" for label, sec in r["stages"].items())
                vit_floor = 3 * r["vit_gflop"] / r["gemm_gflops"]
                print(f"{'':20s} stages (s, one more frame): {stage_text}")
                print(f"{'':20s} floor: 3 ViT-B passes x {r['vit_gflop']:.0f} GFLOP ({r['vit_tokens']} tokens) at this "
                      f"machine's {r['gemm_gflops']:.0f} GFLOP/s GEMM rate = {vit_floor:.1f} s; measured ViTs "
                      f"{r['stages']['mono ViT'] + r['stages']['CV ViT']:.2f} s", flush=True)
                if r.get("gemm_gflops_bf16"):
                    bf16_floor = 3 * r["vit_gflop"] / r["gemm_gflops_bf16"]
                    print(f"{'':20s} floor at this machine's bf16 GEMM rate, {r['gemm_gflops_bf16']:.0f} GFLOP/s "
                          f"({r['gemm_gflops_bf16'] / r['gemm_gflops']:.1f}x fp32): 3 ViT-B passes = {bf16_floor:.1f} s"
                          + (f"; the whole frame's {r['frame_gflop_fp32_count']:.0f} counted GFLOP = "
                             f"{r['frame_gflop_fp32_count'] / r['gemm_gflops_bf16']:.1f} s (the cost volume, DPT head and "
                             "depth range stay fp32 and run at the fp32 pace)" if r.get("frame_gflop_fp32_count") else ""),
                          flush=True)
                if r["frame_gflop"]:
                    floor = r["frame_gflop"] / r["gemm_gflops"]
                    print(f"{'':20s} floor: the whole frame's GEMMs, convolutions and attention, {r['frame_gflop']:.0f} GFLOP "
                          f"(without the cost-volume sweep) = {floor:.1f} s at that rate; this frame ran at "
                          f"{r['frame_gflop'] / min(r['seconds']):.0f} GFLOP/s ({floor / min(r['seconds']):.0%} of the floor's pace)",
                          flush=True)
    tmp.cleanup()


if __name__ == "__main__":
    main()
