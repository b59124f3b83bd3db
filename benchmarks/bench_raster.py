"""Tile rasteriser vs the dense every-Gaussian-every-pixel compositor (and vs gsplat CUDA).

    .venv/bin/python benchmarks/bench_raster.py [--gaussians 20000] [--width 128] [--height 96]
        [--threads 1] [--repeats 3]

Scene: Gaussians spread through a camera frustum at depths 2-6, log-uniform scales 0.01-0.1
(projected 3-sigma radii ~2-15 px, ~2.5 tiles each), opacities 0.1-0.9, SH degree 3, rendered
"RGB+ED" at a Splatfacto-like small resolution; loss = sum of colours and alphas.
Prints CPU seconds (process time, robust to other load on the machine) per forward and per
forward+backward. The dense compositor is run with per-chunk checkpointing (its full graph at
20k Gaussians would need ~10 GB), i.e. its forward runs twice; "dense fwd+bwd (no recompute)"
subtracts one forward. With CUDA, also renders with gsplat and prints max abs differences.
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from mvsa_splat.raster.tiles import rasterization, rasterize_dense_reference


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


def timed(fn, repeats: int, warm_up: bool = True) -> float:
    """Median CPU seconds of fn() (after one warm-up call)."""
    if warm_up:
        fn()
    times = []
    for _ in range(repeats):
        start = time.process_time()
        fn()
        times.append(time.process_time() - start)
    return sorted(times)[len(times) // 2]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gaussians", type=int, default=20000)
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--height", type=int, default=96)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--skip-dense", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    params, viewmats, Ks = make_scene(args.gaussians, args.width, args.height)
    kw = dict(sh_degree=3, render_mode="RGB+ED", packed=False)

    def render(fn, backward: bool, **extra):
        with torch.set_grad_enabled(backward):
            colours, alphas, meta = fn(*params, viewmats, Ks, args.width, args.height, **kw, **extra)
            if backward:
                (colours.sum() + alphas.sum()).backward()
        return colours, alphas, meta

    _, alphas, meta = render(rasterization, False)
    visible = meta["radii"] > 0
    print(f"scene: {args.gaussians} Gaussians ({int(visible.sum())} visible), {args.width}x{args.height}, "
          f"mean radius {meta['radii'][visible].float().mean():.1f} px, "
          f"{meta['tiles_per_gauss'][visible].float().mean():.2f} tiles per Gaussian, "
          f"mean alpha {alphas.mean():.3f}, threads {args.threads}")
    tile_fwd = timed(lambda: render(rasterization, False), args.repeats)
    tile_all = timed(lambda: render(rasterization, True, absgrad=True), args.repeats)
    print(f"tile : forward {tile_fwd * 1e3:8.0f} ms   forward+backward {tile_all * 1e3:8.0f} ms (with absgrad)")
    if not args.skip_dense:
        # one run each: the dense compositor takes minutes and has nothing to warm up
        dense_fwd = timed(lambda: render(rasterize_dense_reference, False), 1, warm_up=False)
        dense_all = timed(lambda: render(rasterize_dense_reference, True, checkpoint=True), 1, warm_up=False)
        dense_net = dense_all - dense_fwd
        print(f"dense: forward {dense_fwd * 1e3:8.0f} ms   forward+backward {dense_all * 1e3:8.0f} ms "
              f"(checkpointed), {dense_net * 1e3:.0f} ms without the recompute")
        print(f"speed-up tile vs dense: forward {dense_fwd / tile_fwd:.1f}x, forward+backward "
              f"{dense_all / tile_all:.1f}x ({dense_net / tile_all:.1f}x against dense without recompute)")
    if torch.cuda.is_available():
        compare_with_gsplat(args)


def compare_with_gsplat(args) -> None:
    """Renders the same scene with gsplat's CUDA rasteriser and with ours (on the CPU)."""
    import gsplat

    params, viewmats, Ks = make_scene(args.gaussians, args.width, args.height, device="cuda")
    for mode in ("classic", "antialiased"):
        kw = dict(sh_degree=3, render_mode="RGB+ED", packed=False, rasterize_mode=mode)
        ref = gsplat.rasterization(*params, viewmats, Ks, args.width, args.height, **kw)
        cpu = [p.detach().cpu().requires_grad_(True) for p in params]
        ours = rasterization(*cpu, viewmats.cpu(), Ks.cpu(), args.width, args.height, **kw)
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
