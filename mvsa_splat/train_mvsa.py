"""`mvsa_splat train-mvsa`: train or fine-tune MVSAnywhere on captures with ground-truth depth.

Every capture `load_capture` reads is a training set when its frames have depth: the true depth of
our synthetic captures (ground_truth.json; pixels without depth are sky there), or the
`depth_file_path` of nerfstudio frames (× --depth-unit-scale, and × the capture's applied_scale
when transforms.json states one; pixels without depth are unknown, not sky). Frames without depth
still serve as source views. Every --hold-out-every-th frame of each capture, and every frame of
the --val-data captures, is held out for validation. The recipe itself is `mvsa.training`.

    mvsa_splat train-mvsa --data room objects --kind tiny --output runs/tiny --max-steps 2000
    torchrun --nproc-per-node 8 -m mvsa_splat train-mvsa --data ... --init mvsanywhere_hero.ckpt \
        --device cuda --freeze mono-encoder --output runs/finetune
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Tuple

import numpy as np
import tyro

from mvsa.training.config import TrainConfig


@dataclass
class TrainMVSAConfig(TrainConfig):
    """Train or fine-tune MVSAnywhere (the paper's recipe) on captures with ground-truth depth."""

    data: Tuple[Path, ...] = ()
    """Training captures (folders with transforms.json or a COLMAP model) whose frames carry depth."""
    val_data: Tuple[Path, ...] = ()
    """Captures used only for validation (every frame held out)."""
    hold_out_every: int = 8
    """Hold out every K-th frame of each training capture for validation (0 = none)."""
    depth_unit_scale: float = 0.001
    """Stored value x this = metres, for nerfstudio depth_file_path maps (nerfstudio's default: millimetre PNGs)."""


def capture_scene(path: Path, hold_out_every: int, depth_unit_scale: float, validation_only: bool = False):
    """A `mvsa.training.Scene` of one capture (frames in capture order)."""
    from mvsa.training.data import Scene, TrainingDataError, View
    from mvsa_splat.captures import load_capture

    capture = load_capture(path)
    gt = capture.ground_truth
    views = []
    for frame in capture.frames:
        if frame.is_distorted:
            raise TrainingDataError(
                f"{path}: frame {frame.stem} is {frame.camera_model} with distortion; train-mvsa needs pinhole frames: "
                "undistort the capture first (ns-process-data / COLMAP image_undistorter)"
            )
        true_depth = gt.depth_path(frame.stem) if gt is not None else None
        if true_depth is not None:
            depth, scale, sky = true_depth, 1.0, True
        elif frame.depth_path is not None:
            depth, scale, sky = frame.depth_path, depth_unit_scale * (capture.applied_scale or 1.0), False
        else:
            depth, scale, sky = None, 1.0, False
        views.append(View(frame.image_path, np.asarray(frame.K, dtype=np.float64), np.asarray(frame.world_T_cam),
                          depth, scale, sky))
    if not any(v.depth_path is not None for v in views):
        raise TrainingDataError(
            f"{path}: no frame has depth (neither ground_truth/ nor depth_file_path in transforms.json); "
            "train-mvsa needs ground-truth depth (e.g. a capture from `mvsa_splat synth`)"
        )
    if validation_only:
        held = set(range(len(views)))
    elif hold_out_every > 0:
        held = {i for i in range(len(views)) if i % hold_out_every == hold_out_every // 2}
    else:
        held = set()
    return Scene(name=str(path), views=views, val_views=held)


def main(argv: list[str] | None = None, prog: str = "mvsa_splat train-mvsa") -> dict | None:
    config = tyro.cli(TrainMVSAConfig, args=argv, prog=prog)
    from mvsa.checkpoint import CheckpointError
    from mvsa.config import MVSAInputError
    from mvsa.frames import SourceSelectionError
    from mvsa.training import TrainingDataError, TrainingError, train
    from mvsa_splat.captures import CaptureError

    try:
        if not config.data:
            raise TrainingError("--data: pass at least one capture with ground-truth depth")
        scenes = [capture_scene(p, config.hold_out_every, config.depth_unit_scale) for p in config.data]
        scenes += [capture_scene(p, 0, config.depth_unit_scale, validation_only=True) for p in config.val_data]
        base = {k: getattr(config, k) for k in TrainConfig.__dataclass_fields__}
        summary = train(TrainConfig(**base), scenes)
    except KeyboardInterrupt:
        raise SystemExit(130)
    except (CaptureError, TrainingDataError, TrainingError, CheckpointError, MVSAInputError, SourceSelectionError) as err:
        print(f"{prog}: {err}")
        raise SystemExit(2)
    return summary


if __name__ == "__main__":
    main()
