"""`mvsa_splat` command line: one tyro subcommand per pipeline step.

Each step lives in its own module and exposes ``main(argv)``, which parses its own dataclass
config with tyro. Dispatching lazily keeps ``mvsa_splat --help`` fast (nerfstudio and open3d
are imported only by the steps that need them).
"""

from __future__ import annotations

import importlib
import os
import sys

# subcommand -> (module, one-line description)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("mvsa_splat.captures.synthetic.cli", "Render a synthetic capture with ground truth depth, normals and mesh."),
    "precompute": ("mvsa_splat.precompute.run", "Run MVSA for every training view of a capture: depth, normal, confidence."),
    "mesh": ("mvsa_splat.meshing.extract", "Extract a mesh from a trained Splatfacto model or from precomputed depths."),
    "compare": ("mvsa_splat.meshing.compare", "Compare meshes with a reference mesh: accuracy, completion, F-score, report."),
    "train-mvsa": ("mvsa_splat.train_mvsa", "Train or fine-tune MVSAnywhere on captures with ground-truth depth (torchrun for many GPUs)."),
    "eval-depth": ("mvsa_splat.depth_eval", "Compare precomputed depth maps with ground-truth depth: abs-rel, tau, per confidence."),
    "demo": ("mvsa_splat.demo", "The main job end to end on a built-in synthetic capture."),
}


def _usage() -> str:
    width = max(len(name) for name in SUBCOMMANDS)
    lines = ["usage: mvsa_splat {" + ",".join(SUBCOMMANDS) + "} [OPTIONS]", "", "subcommands:"]
    lines += [f"  {name:<{width}}  {desc}" for name, (_, desc) in SUBCOMMANDS.items()]
    lines += ["", "Run `mvsa_splat SUBCOMMAND --help` for the options of one step."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"mvsa_splat: unknown subcommand {name!r}\n\n{_usage()}", file=sys.stderr)
        raise SystemExit(2)
    # libgomp's worker threads spin while they wait; on a shared 2-core machine that made CPU
    # training 20x slower (4.5 s vs 0.23 s per iteration). Set before the step imports torch, and
    # inherited by the processes a step starts (the demo's ns-train runs).
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    module = importlib.import_module(SUBCOMMANDS[name][0])
    module.main(rest, prog=f"mvsa_splat {name}")


if __name__ == "__main__":
    main()
