"""What training needs from the network, installed from outside (``mvsa/model.py`` and its parts
stay the inference code the parity tests pin down).

- :func:`make_trainable`: the hero cost volume's reduction writes into scratch buffers with
  ``out=`` ops, which autograd refuses; the instance gets :func:`_differentiable_hero_reduce`
  instead (the same arithmetic, fresh tensors). The sweep's chunk threads write slices of one
  volume, which autograd must not see concurrently, so a training forward runs the sweep on one
  thread (pre/post hooks on ``cost_volume``). Parameters the forward never uses (DINOv2's
  ``mask_token``, the cost-volume ViT's own patch embedding and final norm, blocks past the last
  one read, the deepest DPT fusion block's skip unit) stop requiring gradients, so every
  trainable parameter trains and DDP needs no ``find_unused_parameters``.
- :class:`PriorFlip`: the official flip augmentation of the image-prior branch: the mono encoder
  and the matching encoder see the mirrored images, the cost volume is swept in the true geometry
  and mirrored to meet the mirrored prior, and the predictions are mirrored back.
- :class:`SkyLogits`: the raw sky logits of the DPT head (the model returns probabilities; the
  loss wants logits).
- :func:`enable_gradient_checkpointing`: recompute the ViT blocks in the backward pass.
"""

from __future__ import annotations

import functools
import types

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from mvsa.cost_volume import ViewAgnosticCostVolume, _normalise3

__all__ = ["make_trainable", "unused_parameter_names", "PriorFlip", "SkyLogits", "enable_gradient_checkpointing"]


def _differentiable_hero_reduce(self, state, warped, valid, z_eps, points, pix_range, plane_range) -> torch.Tensor:
    """``ViewAgnosticCostVolume._reduce`` without ``out=``/in-place writes: [B, dc, n] scores
    (without autograd, e.g. validation, the faster original)."""
    if not torch.is_grad_enabled():
        return ViewAgnosticCostVolume._reduce(self, state, warped, valid, z_eps, points, pix_range, plane_range)
    B, K, C, dc, n = warped.shape
    n0, n1 = pix_range
    d0, d1 = plane_range
    S = B * K * dc * n
    mask = valid.to(warped.dtype)  # [B, K, dc, n]
    feats = warped.permute(2, 0, 1, 3, 4)  # [C, B, K, dc, n]
    src_depth = (z_eps - state["min"]) / state["max"]
    dot = (feats * state["cur"][:, :, None, None, n0:n1]).sum(0) * mask
    pts = points.permute(1, 0, 2, 3)[:, :, None]  # [3, B, 1, dc, n]
    cur_rays = _normalise3(pts)
    src_rays = _normalise3(pts - state["src_centres"])  # [3, B, K, dc, n]
    cosine = (cur_rays * src_rays).sum(0)
    # the varying inputs in the order of ViewAgnosticCostVolume._varying_channels
    x = torch.cat([feats, mask[None], src_depth[None], dot[None], cosine[None], src_rays], dim=0)  # [C + 7, B, K, dc, n]
    width = self.mlp.widths[1]
    h1 = state["per_pixel_rows"][:, None, None, n0:n1] + state["per_src_plane_rows"][:, :, d0:d1, None]  # [B, K, dc, n, 32]
    h1 = h1 + torch.einsum("cbdn,oc->bdno", cur_rays[:, :, 0], state["w_cur_ray"])[:, None]
    h1 = h1.reshape(S, width) + x.reshape(C + 7, S).t() @ state["w_varying"].t()
    out = self.mlp.forward_rows(F.leaky_relu(h1, 0.01), start_layer=1).view(B, K, dc, n, 2)
    weights = torch.softmax(out[..., 1], dim=1)
    return (weights * out[..., 0]).sum(dim=1)


def unused_parameter_names(model: nn.Module) -> list[str]:
    """Parameters no forward pass reads (by the architecture, see the module docstring)."""
    cfg = model.config
    names = ["encoder.model.mask_token", "cost_volume_net.model.mask_token"]
    # the deepest DPT fusion block has no skip input, so its first residual unit never runs
    unused_prefixes = ["cost_volume_net.model.patch_embed.", "cost_volume_net.model.norm.",
                       "depth_decoder.scratch.refinenet4.resConfUnit1."]
    unused_prefixes += [f"encoder.model.blocks.{i}." for i in range(max(cfg.mono_layers) + 1, cfg.vit.depth)]
    unused_prefixes += [f"cost_volume_net.model.blocks.{i}." for i in range(max(cfg.cv_output_blocks) + 1, cfg.vit.depth)]
    return [n for n, _ in model.named_parameters() if n in names or n.startswith(tuple(unused_prefixes))]


def make_trainable(model: nn.Module) -> list[str]:
    """Install the differentiable cost volume and freeze the unused parameters (names returned)."""
    cv = model.cost_volume
    if isinstance(cv, ViewAgnosticCostVolume):
        cv._reduce = types.MethodType(_differentiable_hero_reduce, cv)
    if not getattr(cv, "_mvsa_single_thread_hooks", False):
        saved: list[int] = []

        def pre(_module, _args):
            if torch.is_grad_enabled():
                saved.append(torch.get_num_threads())
                torch.set_num_threads(1)

        def post(_module, _args, _output):
            if saved:
                torch.set_num_threads(saved.pop())

        cv.register_forward_pre_hook(pre)
        cv.register_forward_hook(post)
        cv._mvsa_single_thread_hooks = True
    unused = unused_parameter_names(model)
    params = dict(model.named_parameters())
    for name in unused:
        params[name].requires_grad_(False)
    return unused


class PriorFlip:
    """Mirror the cost volume while ``active`` (a forward hook on ``model.cost_volume``)."""

    def __init__(self, model: nn.Module) -> None:
        self.active = False
        model.cost_volume.register_forward_hook(self._hook)

    def _hook(self, _module, _args, output):
        if not self.active:
            return output
        volume, *rest = output
        return (torch.flip(volume, (-1,)), *rest)


class SkyLogits:
    """Keeps the raw ``sky_pred_s{i}_b1hw`` logits of the last ``depth_decoder`` forward."""

    def __init__(self, model: nn.Module) -> None:
        self.logits: dict[str, torch.Tensor] = {}
        model.depth_decoder.register_forward_hook(self._hook)

    def _hook(self, _module, _args, output):
        self.logits = {k: v for k, v in output.items() if k.startswith("sky_pred")}

    def pop(self) -> list[torch.Tensor]:
        """The four logits maps [B, 1, h, w], finest first."""
        logits = [self.logits[f"sky_pred_s{i}_b1hw"].float() for i in range(4)]
        self.logits = {}
        return logits


def _checkpointed_forward(block: nn.Module, forward, x: torch.Tensor) -> torch.Tensor:
    if torch.is_grad_enabled() and block.training:
        return checkpoint(forward, x, use_reentrant=False)
    return forward(x)


def enable_gradient_checkpointing(model: nn.Module) -> int:
    """Recompute every ViT block (mono and cost-volume ViT) in the backward pass instead of keeping
    its activations; the state dict is unchanged (the blocks' ``forward`` is wrapped per instance).
    Returns the number of blocks wrapped."""
    count = 0
    for vit in (model.encoder.model, model.cost_volume_net.model):
        for block in vit.blocks:
            if "forward" not in vars(block):
                block.forward = functools.partial(_checkpointed_forward, block, type(block).forward.__get__(block))
                count += 1
    return count
