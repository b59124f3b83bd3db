"""One training forward and its loss: :class:`TrainForward` (what DDP wraps) and :func:`batch_loss`.

The forward is the official training pass: the depth range is the batch's perturbed ground-truth
range (no heuristic, no refinement pass), all four depth and sky heads run, and with ``flip`` the
image-prior branch sees mirrored images (:class:`mvsa.training.hooks.PriorFlip`).

The loss is :func:`mvsa.losses.mvsa_loss` (official weights) computed per sample and averaged
over the batch, so that a batch split over N ranks (DDP averages the ranks' gradients) gives the
gradient of the whole batch in one process. (The official code pools the pixels of the batch; a
per-sample mean weighs each reference equally whatever its number of valid pixels.)
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from mvsa.losses import mvsa_loss
from mvsa.training.hooks import PriorFlip, SkyLogits

__all__ = ["TrainForward", "batch_loss"]


class TrainForward(nn.Module):
    """``model`` as a module whose forward takes a collated batch (the ``model.`` prefix is the
    only change to the state dict; checkpoints store ``model.state_dict()``)."""

    def __init__(self, model: nn.Module, batched_matching: bool) -> None:
        super().__init__()
        self.model = model
        self.batched_matching = batched_matching
        """One matching-encoder call for all frames (BN frozen) instead of one per frame (BN in
        train mode normalises with each image's own statistics, so the result does not depend
        on how a batch is split over ranks)."""
        self.flip = PriorFlip(model)
        self.sky = SkyLogits(model)

    def forward(self, batch: dict[str, torch.Tensor], flip: bool = False) -> dict[str, Any]:
        model = self.model
        inputs = model.prepare_inputs(
            batch["ref_image"], batch["src_images"], batch["K"], batch["ref_world_T_cam"],
            batch["src_world_T_cam"], src_K=batch["src_K"],
        )
        ref, src = inputs.ref_image, inputs.src_images  # [B, 3, H, W], [B, M, 3, H, W] normalised
        B, M = src.shape[:2]
        mirror = (lambda t: torch.flip(t, (-1,))) if flip else (lambda t: t)
        frames = mirror(torch.cat([ref[:, None], src], dim=1).flatten(0, 1))  # [B * (M + 1), 3, H, W]
        feats = model.matching_model(frames) if self.batched_matching else model.matching_features(frames)
        feats = mirror(feats).unflatten(0, (B, M + 1))  # back to the true geometry for the sweep
        mono = model.mono_features(mirror(ref))
        self.flip.active = flip
        try:
            out = model(
                inputs, batch["min_depth"], batch["max_depth"], mono_feats=mono,
                ref_matching_feats=feats[:, 0], src_matching_feats=feats[:, 1:].contiguous(), heads="all",
            )
        finally:
            self.flip.active = False
        sky = [mirror(s) for s in self.sky.pop()]
        return {
            "depths": [mirror(out[f"depth_pred_s{i}_b1hw"]) for i in range(4)],  # finest first, [B, 1, h, w]
            "sky_logits": sky,
        }


def batch_loss(outputs: dict[str, Any], batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Mean over the batch of each sample's ``mvsa_loss`` terms (``loss`` is the one to minimise)."""
    B = batch["depth"].shape[0]
    terms: dict[str, torch.Tensor] = {}
    for b in range(B):
        one = mvsa_loss(
            [d[b : b + 1].float() for d in outputs["depths"]],
            batch["depth"][b : b + 1],
            batch["K"][b : b + 1],
            sky_logits=[s[b : b + 1] for s in outputs["sky_logits"]],
            sky_gt=batch["sky"][b : b + 1],
        )
        for key, value in one.items():
            terms[key] = terms[key] + value / B if key in terms else value / B
    return terms
