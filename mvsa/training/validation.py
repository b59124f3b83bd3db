"""Validation on held-out frames with the RMVD metrics (abs-rel, tau < 1.03) and depth previews.

Each held-out reference is predicted the way inference runs (``predict``: the pose heuristic's
range, one refinement pass, its candidate sources in order; or with its true depth range given), on the images resized (centred
largest crop of the model's aspect) to the model resolution, against its true depth resized with
nearest neighbours. Metrics are per image, then averaged (RMVD); sky / missing depth is ignored.
Anything with ``MVSA.predict``'s signature works (``mvsa.planesweep.PlaneSweep`` too).
"""

from __future__ import annotations

import contextlib
from typing import Any, Iterator

import numpy as np
import torch
from torch import nn

from mvsa.metrics import abs_rel, inlier_ratio
from mvsa.training.data import Item, TrainingData

__all__ = ["evaluate", "eval_mode", "depth_preview"]


@contextlib.contextmanager
def eval_mode(model: nn.Module) -> Iterator[None]:
    """Every module in eval mode, each module's own mode restored after (frozen parts stay eval)."""
    modes = {m: m.training for m in model.modules()}
    model.eval()
    try:
        yield
    finally:
        for m, training in modes.items():
            m.training = training


def depth_preview(image: torch.Tensor, gt: torch.Tensor, pred: torch.Tensor) -> np.ndarray:
    """uint8 [H, 3W, 3]: image | true depth | predicted depth (inverse depth, one shared colour scale)."""
    from matplotlib import colormaps

    valid = gt > 0
    inv_gt = torch.where(valid, 1.0 / gt.clamp_min(1e-6), torch.zeros_like(gt))
    inv_pred = 1.0 / pred.clamp_min(1e-6)
    ref = inv_gt[valid] if valid.any() else inv_pred.flatten()
    lo, hi = float(torch.quantile(ref, 0.02)), float(torch.quantile(ref, 0.98))
    scale = max(hi - lo, 1e-9)
    cmap = colormaps["turbo"]

    def colour(inv: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
        rgb = cmap(((inv - lo) / scale).clamp(0, 1).numpy())[..., :3]
        rgb[~mask.numpy()] = 0
        return (rgb * 255).astype(np.uint8)

    img = (image.permute(1, 2, 0).clamp(0, 1).numpy() * 255).astype(np.uint8)
    return np.concatenate([img, colour(inv_gt, valid), colour(inv_pred, torch.ones_like(valid))], axis=1)


@torch.no_grad()
def evaluate(
    predictor: Any,
    data: TrainingData,
    items: list[Item],
    max_frames: int | None = None,
    previews: int = 0,
    device: str | torch.device = "cpu",
    depth_range: str = "heuristic",
) -> dict[str, Any]:
    """``{"abs_rel", "inlier_1.03", "frames", "per_frame": [...], "previews": [uint8 arrays]}``.

    ``depth_range``: "heuristic" (inference: the pose heuristic's range, one refinement pass) or
    "true" (the reference's true depth range given, one pass: what training sees, without the
    perturbation; RMVD's known-range setting).
    """
    if depth_range not in ("heuristic", "true"):
        raise ValueError(f"depth_range must be 'heuristic' or 'true', got {depth_range!r}")
    chosen = items if max_frames is None or len(items) <= max_frames else [
        items[i] for i in np.linspace(0, len(items) - 1, max_frames).round().astype(int)
    ]
    rows, images = [], []
    context = eval_mode(predictor) if isinstance(predictor, nn.Module) else contextlib.nullcontext()
    with context:
        for item in chosen:
            s = data.sample(item, 0, num_sources=len(item.sources), augment=False)
            known = depth_range == "true"
            pred = predictor.predict(
                s["ref_image"][None].to(device), s["src_images"][None].to(device), s["K"][None],
                s["ref_world_T_cam"][None], s["src_world_T_cam"][None], src_K=s["src_K"][None],
                depth_range=(float(s["min_depth"]), float(s["max_depth"])) if known else None,
                num_refinements=0 if known else 1,
            )
            depth = pred.depth[0].float().cpu()
            gt = s["depth"]
            if not (gt > 0).any():
                continue
            rows.append({
                "scene": data.scenes[item.scene].name, "ref": item.ref,
                "abs_rel": float(abs_rel(depth, gt)), "inlier_1.03": float(inlier_ratio(depth, gt, threshold=1.03)),
            })
            if len(images) < previews:
                images.append(depth_preview(s["ref_image"], gt, depth))
    return {
        "abs_rel": float(np.mean([r["abs_rel"] for r in rows])) if rows else float("nan"),
        "inlier_1.03": float(np.mean([r["inlier_1.03"] for r in rows])) if rows else float("nan"),
        "frames": len(rows),
        "per_frame": rows,
        "previews": images,
    }
