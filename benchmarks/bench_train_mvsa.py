"""Train the tiny MVSA on a CPU for a fixed budget and measure what it learnt (issue 15).

    python benchmarks/bench_train_mvsa.py [--budget-minutes 30] [--out bench_train_mvsa_out]

Renders three synthetic captures (``mvsa_splat synth``: room and objects for training, every 8th
frame held out for the trainer's validation; outdoor held out whole), trains ``--kind tiny`` from
random weights with ``mvsa.training.train`` until the budget is spent, and evaluates on the
outdoor frames, before and after, with the RMVD metrics (abs-rel, tau < 1.03; per image, then
averaged) through ``predict`` (pose-heuristic range + one refinement; and with the true depth range
given, one pass), beside the weights-free
plane sweep (``--model planesweep``) on the same frames, images and sources. Prints a table, the
machine and its load, and writes OUT/bench_train_mvsa.json. Captures are reused when present.

The learning rates are raised for training from scratch (the official 5e-6 of the mono encoder is
for a pretrained DINOv2): every group --lr (default 5e-4), decayed on the official schedule's
shape over --lr-decay-steps.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import mvsa  # noqa: E402
from mvsa.planesweep import PlaneSweep  # noqa: E402
from mvsa.training import TrainConfig, TrainingData, train  # noqa: E402
from mvsa.training.augment import AugmentConfig  # noqa: E402
from mvsa.training.validation import evaluate  # noqa: E402
from mvsa_splat.train_mvsa import capture_scene  # noqa: E402
from machine import cpu_model  # benchmarks/machine.py (scripts run from benchmarks/)


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def synth(out: Path, scene: str, views: int, width: int, height: int, seed: int) -> Path:
    from mvsa_splat.captures.synthetic.synth import synthesize_capture

    path = out / scene
    if not (path / "transforms.json").is_file():
        synthesize_capture(path, scene=scene, views=views, width=width, height=height, seed=seed, colmap=False)
    return path


def row(name: str, result: dict) -> str:
    known = result["true_range"]
    return (f"| {name} | {result['abs_rel']:.4f} | {result['inlier_1.03']:.3f} | {known['abs_rel']:.4f} | "
            f"{known['inlier_1.03']:.3f} | {result['frames']} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--budget-minutes", type=float, default=30.0, help="training wall-time budget")
    parser.add_argument("--out", type=Path, default=Path("bench_train_mvsa_out"))
    parser.add_argument("--views", type=int, default=24, help="views per synthetic capture")
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--height", type=int, default=96)
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--num-sources", type=int, default=4)
    parser.add_argument("--lr", type=float, default=5e-4)
    parser.add_argument("--lr-decay-steps", type=int, default=3000)
    parser.add_argument("--eval-frames", type=int, default=12, help="outdoor frames evaluated")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a shared machine)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    out = args.out
    captures = out / "captures"
    print(f"machine: {cpu_model()}, {os.cpu_count()} CPUs, load {load()} (1/5/15 min), torch threads {args.threads}")

    room = synth(captures, "room", args.views, args.width, args.height, 0)
    objects = synth(captures, "objects", args.views, args.width, args.height, 1)
    outdoor = synth(captures, "outdoor", args.views, args.width, args.height, 2)
    scenes = [capture_scene(p, 8, 1.0) for p in (room, objects)]
    held_out = capture_scene(outdoor, 0, 1.0, validation_only=True)
    resolution = (args.height // 16 * 16, args.width // 16 * 16)
    eval_data = TrainingData([held_out], resolution, 7, AugmentConfig(), for_training=False)
    items = eval_data.validation_items()

    def measure(predictor) -> dict:
        result = evaluate(predictor, eval_data, items, args.eval_frames)
        known = evaluate(predictor, eval_data, items, args.eval_frames, depth_range="true")
        return {**result, "true_range": {k: known[k] for k in ("abs_rel", "inlier_1.03", "frames")}}

    tick = time.perf_counter()
    plane = measure(PlaneSweep())
    plane_s = time.perf_counter() - tick
    torch.manual_seed(0)
    before = measure(mvsa.build_model("tiny", resolution))
    config = TrainConfig(
        output=out / "run", kind="tiny", resolution=f"{resolution[1]}x{resolution[0]}", max_steps=10**7,
        time_budget_minutes=args.budget_minutes, batch_size=args.batch_size, grad_accumulation=1,
        num_sources=args.num_sources, lr=args.lr, lr_mono_encoder=args.lr, lr_decoder=args.lr,
        lr_decay_steps=args.lr_decay_steps, val_every=250, val_frames=8, checkpoint_every=250, log_every=25,
        num_threads=args.threads, overwrite=True,
    )
    print(f"training tiny for {args.budget_minutes:g} min (load {load()}) ...", flush=True)
    summary = train(config, scenes)
    model = mvsa.load_model(out / "run" / "model.ckpt")
    after = measure(model)

    steps, seconds = summary["steps"], summary["seconds"]
    lines = [
        f"tiny MVSA, {steps} steps in {seconds / 60:.1f} min ({seconds / max(steps, 1):.2f} s/step, batch "
        f"{args.batch_size}, 1-{args.num_sources} sources, {resolution[1]}x{resolution[0]}), load {load()}",
        "",
        f"held-out synthetic outdoor, {after['frames']} frames ({args.views} views {args.width}x{args.height}):",
        "| depth from | abs-rel | tau<1.03 | abs-rel, true range given | tau<1.03, true range given | frames |",
        "|---|---|---|---|---|---|",
        row("tiny, random init (before)", before),
        row(f"tiny, trained {steps} steps (after)", after),
        row("plane sweep (--model planesweep)", plane),
        "",
        f"in-domain held-out room/objects frames (trainer validation): before {summary['validation_start']}, "
        f"after {summary['validation_end']}",
        f"plane sweep took {plane_s:.1f} s for {plane['frames']} frames",
    ]
    print("\n".join(lines))
    record = {
        "machine": cpu_model(), "load_end": load(), "args": {k: str(v) for k, v in vars(args).items()},
        "summary": summary, "outdoor": {"before": before, "after": after, "planesweep": plane},
    }
    for result in record["outdoor"].values():
        result.pop("previews", None)
    (out / "bench_train_mvsa.json").write_text(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
