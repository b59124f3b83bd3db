"""Render-speed figure for `mvsa_splat synth`: N views at W x H per scene (target: 100 x 640x480 <= 60 s).

    .venv/bin/python benchmarks/bench_synth.py [--views 100] [--width 640] [--height 480] [--scenes room objects outdoor]

Prints, per scene, the ray-cast + shading time, the total wall time (including PNG/npy writing, the
sparse points, the mesh and both capture files, excluding Python imports), the process CPU time (the
figure to trust on a shared machine: wall time grows with the load average) and the true depth range.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=100)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--scenes", nargs="+", default=["room"], choices=["room", "objects", "outdoor"])
    parser.add_argument("--keep", type=Path, default=None, help="write the captures here instead of a temp dir")
    args = parser.parse_args()

    tick = time.perf_counter()
    import open3d  # noqa: F401  - import time is reported separately

    from mvsa_splat.captures.synthetic.synth import synthesize_capture

    print(f"imports: {time.perf_counter() - tick:.1f} s; cpu cores visible: {os.cpu_count()}")
    base = args.keep or Path(tempfile.mkdtemp(prefix="bench_synth_"))
    try:
        for scene in args.scenes:
            cpu = time.process_time()
            result = synthesize_capture(base / scene, scene=scene, views=args.views, width=args.width,
                                        height=args.height, overwrite=True)
            cpu = time.process_time() - cpu
            lo, hi = result.depth_range
            print(f"{scene:8s} {args.views} views {args.width}x{args.height}: render {result.render_seconds:5.1f} s, "
                  f"total {result.total_seconds:5.1f} s wall ({1000 * result.total_seconds / args.views:.0f} ms/view), "
                  f"{cpu:5.1f} s CPU, load average {os.getloadavg()[0]:.1f}; true depth {lo:.3g}-{hi:.3g}")
    finally:
        if args.keep is None:
            shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    main()
