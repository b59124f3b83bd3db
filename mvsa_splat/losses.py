"""Geometry regularisers of mvsa-splatfacto: depth, normal, depth-normal consistency, flattening.

Pure functions on one image (no nerfstudio): maps are ``[H, W]`` (scalars) or ``[H, W, 3]``
(vectors, nerfstudio's channels-last layout). Every image term is a weighted mean over pixels with
a per-pixel ``weight`` ``[H, W]`` that is zero where the MVSA depth is invalid (sky, no match) and
otherwise the MVSA confidence (see :func:`prior_weight`). Normals are unit vectors in one camera
frame, the same for both arguments (mvsa-splatfacto uses the OpenCV camera frame of gsplat's
view matrices, facing the camera).

The default weights and warm-ups live in ``configs/splat_losses.yaml`` (:func:`load_loss_defaults`).
"""

from __future__ import annotations

import importlib.resources
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F
import yaml

DepthLossKind = Literal["l1", "log_l1", "edge_aware_log_l1", "scale_invariant"]
DEPTH_LOSS_KINDS: tuple[str, ...] = ("l1", "log_l1", "edge_aware_log_l1", "scale_invariant")
LOSS_DEFAULTS_FILE = "splat_losses.yaml"


class LossConfigError(ValueError):
    """The loss defaults file is missing or malformed."""


# ----------------------------------------------------------------------------- defaults


def _defaults_text() -> tuple[str, str]:
    """(text, where) of the loss defaults: the installed `mvsa_configs` package, else the repo."""
    try:
        resource = importlib.resources.files("mvsa_configs") / LOSS_DEFAULTS_FILE
        if resource.is_file():
            return resource.read_text(encoding="utf-8"), str(resource)
    except ModuleNotFoundError:
        pass
    path = Path(__file__).resolve().parents[1] / "configs" / LOSS_DEFAULTS_FILE
    if not path.is_file():
        raise LossConfigError(
            f"{LOSS_DEFAULTS_FILE} not found (looked in the mvsa_configs package and {path}); "
            "reinstall mvsa-splat (`pip install -e .`)"
        )
    return path.read_text(encoding="utf-8"), str(path)


@lru_cache(maxsize=1)
def load_loss_defaults() -> dict[str, dict[str, Any]]:
    """The default weights / warm-ups of each term, from ``configs/splat_losses.yaml``."""
    text, where = _defaults_text()
    data = yaml.safe_load(text)
    required = {
        "depth": ("kind", "weight", "start", "ramp", "edge_gamma"),
        "normal": ("weight", "start", "ramp"),
        "depth_normal": ("weight", "start", "ramp", "temperature"),
        "flatten": ("weight", "start", "ramp"),
        "confidence": ("threshold", "soft"),
    }
    if not isinstance(data, dict):
        raise LossConfigError(f"{where}: expected a mapping of loss terms, got {type(data).__name__}")
    for term, keys in required.items():
        missing = [k for k in keys if not isinstance(data.get(term), dict) or k not in data[term]]
        if missing:
            raise LossConfigError(f"{where}: term '{term}' lacks {missing}; restore the file from the repository")
    if data["depth"]["kind"] not in DEPTH_LOSS_KINDS:
        raise LossConfigError(f"{where}: depth.kind must be one of {DEPTH_LOSS_KINDS}, got {data['depth']['kind']!r}")
    return data


def ramp_weight(step: int, weight: float, start: int, ramp: int) -> float:
    """``weight`` scaled by the warm-up: 0 before ``start``, then linear to 1 over ``ramp`` steps."""
    if weight == 0.0 or step < start:
        return 0.0
    if ramp <= 0:
        return float(weight)
    return float(weight) * min(1.0, (step - start + 1) / ramp)


# ----------------------------------------------------------------------------- masks and means


def prior_weight(
    depth: torch.Tensor, confidence: torch.Tensor | None, threshold: float = 0.0, soft: bool = True
) -> torch.Tensor:
    """Per-pixel weight ``[H, W]`` of the MVSA prior: 0 where depth [H, W] is invalid (<= 0,
    non-finite: sky, no match) or confidence [H, W] < threshold; else confidence (``soft``) or 1."""
    valid = torch.isfinite(depth) & (depth > 0)
    if confidence is None:
        return valid.to(depth.dtype)
    conf = torch.nan_to_num(confidence.to(depth.dtype), nan=0.0).clamp(0.0, 1.0)
    keep = valid & (conf >= threshold)
    return torch.where(keep, conf if soft else torch.ones_like(conf), torch.zeros_like(conf))


def weighted_mean(values: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """sum(w v) / sum(w) over all pixels (0 when no weight); values and weight [H, W]."""
    total = weight.sum()
    return (values * weight).sum() / total.clamp_min(1e-12)


# ----------------------------------------------------------------------------- depth


def image_edge_weight(image: torch.Tensor, gamma: float) -> torch.Tensor:
    """exp(-gamma |grad I|) [H, W] of an image [H, W, C] in [0, 1] (forward differences, mean over
    channels, x and y summed): small on image edges, where multi-view depth is least reliable."""
    gx = torch.zeros_like(image[..., 0])  # [H, W]
    gy = torch.zeros_like(image[..., 0])
    gx[:, :-1] = (image[:, 1:] - image[:, :-1]).abs().mean(dim=-1)
    gy[:-1, :] = (image[1:, :] - image[:-1, :]).abs().mean(dim=-1)
    return torch.exp(-gamma * (gx + gy))


def depth_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    weight: torch.Tensor,
    kind: DepthLossKind = "l1",
    image: torch.Tensor | None = None,
    edge_gamma: float = 10.0,
) -> torch.Tensor:
    """Depth term between the rendered depth pred [H, W] and the MVSA depth target [H, W].

    - ``l1``: |pred - target| (the official MVSAnywhere regulariser, metric depth);
    - ``log_l1``: log(1 + |pred - target|) (DN-Splatter), gentler on outliers;
    - ``edge_aware_log_l1``: log_l1 times exp(-edge_gamma |grad image|), image [H, W, 3] in [0, 1];
    - ``scale_invariant``: sqrt(Var_w[log pred - log target]) (Eigen et al. 2014 with lambda = 1):
      0 for any pred = s * target.
    """
    if pred.shape != target.shape or weight.shape != target.shape:
        raise ValueError(f"depth_loss: shapes differ: pred {tuple(pred.shape)}, target {tuple(target.shape)}, weight {tuple(weight.shape)}")
    safe_target = torch.where(weight > 0, target, torch.ones_like(target))
    if kind == "l1":
        return weighted_mean((pred - safe_target).abs(), weight)
    if kind == "log_l1":
        return weighted_mean(torch.log1p((pred - safe_target).abs()), weight)
    if kind == "edge_aware_log_l1":
        if image is None:
            raise ValueError("depth_loss: kind 'edge_aware_log_l1' needs the image")
        edge = image_edge_weight(image.to(pred.dtype), edge_gamma)
        return weighted_mean(torch.log1p((pred - safe_target).abs()), weight * edge)
    if kind == "scale_invariant":
        g = torch.log(pred.clamp_min(1e-6)) - torch.log(safe_target.clamp_min(1e-6))  # [H, W]
        mean_g = weighted_mean(g, weight)
        variance = weighted_mean(g * g, weight) - mean_g * mean_g
        return torch.sqrt(variance.clamp_min(0.0) + 1e-12) - 1e-6
    raise ValueError(f"depth_loss: unknown kind {kind!r}; use one of {DEPTH_LOSS_KINDS}")


# ----------------------------------------------------------------------------- normals


def normal_error(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-pixel L1 + (1 - cos) [H, W] between normals [H, W, 3] (both unit, same frame)."""
    l1 = (pred - target).abs().sum(dim=-1)
    cos = (pred * target).sum(dim=-1)
    return l1 + (1.0 - cos)


def normal_loss(pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Gaussian-normal term: weighted mean of L1 + (1 - cos) between the rendered Gaussian normals
    pred [H, W, 3] and the MVSA normals target [H, W, 3]; weight [H, W]."""
    return weighted_mean(normal_error(pred, target), weight)


def vcr_weight(render_normal: torch.Tensor, prior_normal: torch.Tensor, temperature: float) -> torch.Tensor:
    """VCR-GauS confidence [H, W] of the prior normal: exp((cos(n_render, n_prior) - 1) / t).

    1 where the rendered Gaussian normal agrees with the MVSA normal, falling as the angle grows, so
    that a wrong prior (or a not yet converged surface) does not drag the depth. Detached."""
    cos = (render_normal * prior_normal).sum(dim=-1).clamp(-1.0, 1.0)
    return torch.exp((cos - 1.0) / temperature).detach()


def depth_normal_loss(
    depth_normal: torch.Tensor,
    prior_normal: torch.Tensor,
    weight: torch.Tensor,
    render_normal: torch.Tensor | None = None,
    temperature: float = 0.2,
) -> torch.Tensor:
    """Depth-normal consistency: L1 + (1 - cos) between the normals of the rendered depth
    depth_normal [H, W, 3] (zero vector = undefined, ignored) and the MVSA normals [H, W, 3],
    weighted by ``weight`` [H, W] and, given the rendered Gaussian normals, by :func:`vcr_weight`."""
    defined = (depth_normal.detach().abs().sum(dim=-1) > 0).to(weight.dtype)
    w = weight * defined
    if render_normal is not None:
        w = w * vcr_weight(render_normal, prior_normal, temperature)
    return weighted_mean(normal_error(depth_normal, prior_normal), w)


def normals_from_rendered_depth(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Normals [H, W, 3] of a rendered depth [H, W] (OpenCV camera frame, facing the camera,
    zero where undefined), differentiable; K [3, 3] at the depth's resolution, +0.5 pixel centres."""
    from mvsa.geometry import normals_from_depth  # [3, H, W]

    return normals_from_depth(depth, K.to(depth.dtype)).permute(1, 2, 0)


# ----------------------------------------------------------------------------- Gaussians


def flatten_loss(log_scales: torch.Tensor) -> torch.Tensor:
    """Mean over Gaussians of the smallest scale; log_scales [N, 3] (Splatfacto stores log scales)."""
    if log_scales.numel() == 0:
        return log_scales.sum()
    return torch.exp(log_scales).amin(dim=-1).mean()


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [N, 3, 3] of quaternions [N, 4] (w, x, y, z; normalised here)."""
    w, x, y, z = F.normalize(quats, dim=-1).unbind(-1)
    return torch.stack(
        (
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ),
        dim=-1,
    ).reshape(quats.shape[:-1] + (3, 3))


def gaussian_normals(
    means: torch.Tensor, quats: torch.Tensor, log_scales: torch.Tensor, viewmat: torch.Tensor
) -> torch.Tensor:
    """Camera-frame normals [N, 3] of Gaussians: the axis of the smallest scale, rotated into the
    camera of viewmat [4, 4] (world -> camera, OpenCV frame as gsplat's) and flipped to face it.

    means [N, 3], quats [N, 4] (w, x, y, z), log_scales [N, 3]. Differentiable in quats; the choice
    of axis and the sign are discrete."""
    rot = quat_to_rotmat(quats)  # [N, 3, 3], columns = local axes in the world
    axis = log_scales.detach().argmin(dim=-1)  # [N]
    normal_world = torch.gather(rot, 2, axis.view(-1, 1, 1).expand(-1, 3, 1)).squeeze(-1)  # [N, 3]
    R = viewmat[:3, :3]
    normal_cam = normal_world @ R.T  # [N, 3]
    mean_cam = means @ R.T + viewmat[:3, 3]  # [N, 3]
    towards = ((normal_cam * mean_cam.detach()).sum(dim=-1, keepdim=True) > 0).to(normal_cam.dtype)
    return normal_cam * (1.0 - 2.0 * towards)
