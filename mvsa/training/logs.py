"""Training logs: TensorBoard (as nerfstudio writes them) and ``metrics.jsonl`` (one JSON per line).

Only rank 0 logs. Scalars go to ``OUTPUT/tensorboard`` (``tensorboard --logdir OUTPUT``) as
``train/<term>``, ``lr/<group>``, ``val/abs_rel``, ``val/inlier_1.03``; depth previews as
``val/preview_<i>`` images (image | true | predicted inverse depth). ``metrics.jsonl`` holds the
same numbers for scripts (the benchmark reads it); it is appended to, so a resumed run continues it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["TrainLogger"]


class TrainLogger:
    def __init__(self, output: Path, enabled: bool = True, tensorboard: bool = True) -> None:
        self.enabled = enabled
        self.path = Path(output) / "metrics.jsonl"
        self.writer = None
        if enabled and tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard missing: metrics.jsonl still has everything
                print("train-mvsa: tensorboard is not installed; logging to metrics.jsonl only")
            else:
                self.writer = SummaryWriter(log_dir=str(Path(output) / "tensorboard"))

    def scalars(self, step: int, kind: str, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        clean = {k: (float(v) if math.isfinite(float(v)) else None) for k, v in values.items()}
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps({"step": step, "kind": kind, **clean}) + "\n")
        if self.writer is not None:
            for key, value in clean.items():
                if value is not None:
                    self.writer.add_scalar(f"{kind}/{key}" if "/" not in key else key, value, step)

    def images(self, step: int, images: list[np.ndarray]) -> None:
        if self.enabled and self.writer is not None:
            for i, image in enumerate(images):
                self.writer.add_image(f"val/preview_{i}", image, step, dataformats="HWC")

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def read_metrics(output: Path) -> list[dict[str, Any]]:
    path = Path(output) / "metrics.jsonl"
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
