"""CPU tile rasteriser: today's pure-PyTorch path vs the compiled (numba) one, side by side.

    .venv/bin/python benchmarks/bench_raster.py [--scenes 20000:128x96 200000:640x480]
        [--threads 1] [--repeats 5] [--dense]

Scene: Gaussians spread through a camera frustum at depths 2-6, log-uniform scales 0.01-0.1
(projected 3-sigma radii ~6 px at 128x96, ~25 px at 640x480), opacities 0.1-0.9, SH degree 3,
rendered "RGB+ED" with absgrad (what Splatfacto asks); loss = sum of colours and alphas.
For each scene the two rasterisers run alternately, `--repeats` times after a warm-up, and the
medians of this process's CPU time (robust to other load on a shared machine) and of wall time
are printed with their ratio, next to the machine's fp32 GEMM rate and load average. Accuracy:
the largest differences between the two (float32), and of each against the float64 render of
the PyTorch path (the 20k scene; the 640x480 one with --f64-all), values and gradients, relative
to the largest value. `--dense` also times the dense every-Gaussian-every-pixel oracle (minutes).
With CUDA, also renders with gsplat and prints max abs differences.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import torch

from mvsa_splat.raster import fast
from mvsa_splat.raster.tiles import rasterization, rasterize_dense_reference
from machine import cpu_model  # benchmarks/machine.py (scripts run from benchmarks/)


def make_scene(n: int, width: int, height: int, device: str = "cpu", seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    focal = 0.8 * width
    z = torch.rand(n, generator=g) * 4 + 2
    half = torch.tensor([width / 2 / focal, height / 2 / focal]) * 1.1
    xy = (torch.rand(n, 2, generator=g) * 2 - 1) * half * z[:, None]
    means = torch.cat([xy, z[:, None]], 1)
    quats = torch.randn(n, 4, generator=g)
    scales = torch.exp(torch.rand(n, 3, generator=g) * math.log(10)) * 0.01
    opacities = torch.rand(n, generator=g) * 0.8 + 0.1
    sh = torch.randn(n, 16, 3, generator=g) * 0.2
    viewmats = torch.eye(4)[None]
    Ks = torch.tensor([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]])[None]
    params = [t.to(device).requires_grad_(True) for t in (means, quats, scales, opacities, sh)]
    return params, viewmats.to(device), Ks.to(device)


def gemm_gflops(threads: int, n: int = 1024) -> float:
    """fp32 GEMM rate of this machine (best of 3), the yardstick beside the timings."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = math.inf
    for _ in range(3):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return 2 * n**3 / best / 1e9


def render(fn, params, viewmats, Ks, width, height, backward: bool):
    for p in params:
        p.grad = None
    with torch.set_grad_enabled(backward):
        colours, alphas, meta = fn(*params, viewmats, Ks, width, height, sh_degree=3, render_mode="RGB+ED",
                                   packed=False, absgrad=backward)
        if backward:
            (colours.sum() + alphas.sum()).backward()
    return colours.detach(), alphas.detach(), [p.grad for p in params], meta


def side_by_side(fns: dict, args_fn, repeats: int) -> dict:
    """{name: {"fwd"|"all": (median cpu s, median wall s)}}, the rasterisers run alternately."""
    samples = {name: {"fwd": [], "all": []} for name in fns}
    for fn in fns.values():  # warm-up (and numba's compile or cache load)
        render(fn, *args_fn(), backward=True)
    for _ in range(repeats):
        for name, fn in fns.items():
            for key, backward in (("fwd", False), ("all", True)):
                cpu, wall = time.process_time(), time.perf_counter()
                render(fn, *args_fn(), backward=backward)
                samples[name][key].append((time.process_time() - cpu, time.perf_counter() - wall))
    return {name: {key: tuple(statistics.median(x[i] for x in v) for i in (0, 1)) for key, v in d.items()}
            for name, d in samples.items()}


def max_rel(a, b) -> float:
    return float((a.double() - b.double()).abs().max() / b.double().abs().max().clamp(min=1e-12))


def accuracy(n: int, width: int, height: int, with_f64: bool) -> str:
    """Largest differences compiled vs PyTorch (float32), and of both vs float64, relative to scale."""
    params, viewmats, Ks = make_scene(n, width, height)
    ref = render(rasterization, params, viewmats, Ks, width, height, True)
    new = render(fast.rasterization, params, viewmats, Ks, width, height, True)
    names = ("colour", "alpha", "d/dmeans", "d/dquats", "d/dscales", "d/dopacities", "d/dsh")

    def row(a, b):
        return max_rel(a[0], b[0]), max_rel(a[1], b[1]), *(max_rel(x, y) for x, y in zip(a[2], b[2]))

    lines = ["  max |difference| / max |value|: " + "  ".join(names),
             "  compiled vs PyTorch (fp32):    " + "  ".join(f"{v:.1e}" for v in row(new, ref))]
    if with_f64:
        p64 = [p.detach().double().requires_grad_(True) for p in params]
        truth = render(rasterization, p64, viewmats.double(), Ks.double(), width, height, True)
        lines.append("  PyTorch fp32 vs fp64:          " + "  ".join(f"{v:.1e}" for v in row(ref, truth)))
        lines.append("  compiled fp32 vs fp64:         " + "  ".join(f"{v:.1e}" for v in row(new, truth)))
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", nargs="+", default=["20000:128x96", "200000:640x480"],
                        help="GAUSSIANS:WIDTHxHEIGHT of each scene")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--f64-all", action="store_true", help="float64 accuracy check at every scene size")
    parser.add_argument("--dense", action="store_true", help="also time the dense oracle on the first scene")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if not fast.available():
        raise SystemExit("bench_raster: the compiled rasteriser is unavailable here (is numba installed?)")
    print(f"{cpu_model()}, {os.cpu_count()} CPUs, torch threads {args.threads}, "
          f"fp32 GEMM {gemm_gflops(args.threads):.0f} GFLOP/s, load average {os.getloadavg()[0]:.1f} at start")
    fns = {"pytorch": rasterization, "compiled": fast.rasterization}
    for i, scene in enumerate(args.scenes):
        n, size = scene.split(":")
        n, (width, height) = int(n), (int(v) for v in size.split("x"))
        params, viewmats, Ks = make_scene(n, width, height)
        _, alphas, _, meta = render(rasterization, params, viewmats, Ks, width, height, False)
        visible = meta["radii"] > 0
        print(f"\nscene: {n} Gaussians ({int(visible.sum())} visible), {width}x{height}, "
              f"mean radius {meta['radii'][visible].float().mean():.1f} px, "
              f"{meta['tiles_per_gauss'][visible].float().mean():.2f} tiles per Gaussian, mean alpha {alphas.mean():.3f}")
        times = side_by_side(fns, lambda: (params, viewmats, Ks, width, height), args.repeats)
        for name, t in times.items():
            print(f"  {name:<9} forward {t['fwd'][0] * 1e3:8.1f} ms CPU ({t['fwd'][1] * 1e3:8.1f} wall)   "
                  f"forward+backward {t['all'][0] * 1e3:8.1f} ms CPU ({t['all'][1] * 1e3:8.1f} wall)")
        old, new = times["pytorch"], times["compiled"]
        print(f"  speed-up compiled vs PyTorch: forward {old['fwd'][0] / new['fwd'][0]:.1f}x, "
              f"forward+backward {old['all'][0] / new['all'][0]:.1f}x CPU time "
              f"({old['all'][1] / new['all'][1]:.1f}x wall); load average {os.getloadavg()[0]:.1f}")
        print(accuracy(n, width, height, with_f64=i == 0 or args.f64_all))
        if args.dense and i == 0:
            # one run each: the dense compositor takes minutes and has nothing to warm up
            cpu = time.process_time()
            render(rasterize_dense_reference, params, viewmats, Ks, width, height, False)
            dense_fwd = time.process_time() - cpu
            print(f"  dense oracle: forward {dense_fwd * 1e3:.0f} ms CPU "
                  f"({dense_fwd / new['fwd'][0]:.0f}x the compiled forward)")
    if torch.cuda.is_available():
        n, size = args.scenes[0].split(":")
        compare_with_gsplat(int(n), *(int(v) for v in size.split("x")))


def compare_with_gsplat(n: int, width: int, height: int) -> None:
    """Renders the same scene with gsplat's CUDA rasteriser and with ours (on the CPU)."""
    import gsplat

    params, viewmats, Ks = make_scene(n, width, height, device="cuda")
    for mode in ("classic", "antialiased"):
        kw = dict(sh_degree=3, render_mode="RGB+ED", packed=False, rasterize_mode=mode)
        ref = gsplat.rasterization(*params, viewmats, Ks, width, height, **kw)
        cpu = [p.detach().cpu().requires_grad_(True) for p in params]
        ours = fast.rasterization(*cpu, viewmats.cpu(), Ks.cpu(), width, height, **kw)
        (ref[0].sum() + ref[1].sum()).backward()
        (ours[0].sum() + ours[1].sum()).backward()
        diff = lambda a, b: float((a.detach().cpu() - b.detach().cpu()).abs().max())  # noqa: E731
        print(f"gsplat CUDA vs ours [{mode}]: colour {diff(ref[0][..., :3], ours[0][..., :3]):.2e}, "
              f"alpha {diff(ref[1], ours[1]):.2e}, depth(ED) {diff(ref[0][..., 3], ours[0][..., 3]):.2e}, "
              f"radii mismatches {int((ref[2]['radii'].cpu() != ours[2]['radii']).sum())}")
        names = ("means", "quats", "scales", "opacities", "sh")
        rel = [diff(p.grad, q.grad) / max(float(p.grad.abs().max()), 1e-12) for p, q in zip(params, cpu)]
        print("  max |grad diff| / max |grad|: " + ", ".join(f"{n} {r:.1e}" for n, r in zip(names, rel)))
        for p in params:
            p.grad = None


if __name__ == "__main__":
    main()
