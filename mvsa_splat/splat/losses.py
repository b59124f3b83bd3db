"""Geometry regularisers of mvsa-splatfacto: depth, normal, depth-normal consistency, flattening,
opacity entropy.

Pure functions on one image (no nerfstudio): scalar maps are ``[H, W]``, normal maps ``[3, H, W]``
(channels first, as ``mvsa.geometry.normals_from_depth``: on a CPU, reductions over a trailing
axis of 3 and ops such as ``torch.where``, ``norm`` and ``linalg.cross`` cost 10-200x an
elementwise product, so the training-loop code here uses products and sums over planes only).
Every image term is a weighted mean over pixels with a per-pixel ``weight`` ``[H, W]`` that is zero
where the MVSA depth is invalid (sky, no match) and otherwise the MVSA confidence (see
:func:`prior_weight`). Normals are unit vectors in one camera frame, the same for both arguments
(mvsa-splatfacto uses the OpenCV camera frame of gsplat's view matrices, facing the camera).

Each term's weight and warm-up (and form) is a small config class here (:class:`TermConfig` and
kin), one field of the model config per term; their values are written only in
``configs/splat_losses.yaml`` (:func:`load_loss_defaults`).
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from functools import lru_cache
from typing import Callable, Literal

import torch
import torch.nn.functional as F

from mvsa.camera import camera_rays
from mvsa.config import ConfigFileError, dataclass_from_mapping, read_config_file

DepthLossKind = Literal["l1", "log_l1", "edge_aware_log_l1", "scale_invariant"]
DEPTH_LOSS_KINDS: tuple[str, ...] = typing.get_args(DepthLossKind)
LOSS_DEFAULTS_FILE = "splat_losses.yaml"


# ----------------------------------------------------------------------------- configuration


@dataclass
class TermConfig:
    """Weight and warm-up of one regulariser term."""

    weight: float
    """Multiplier of the term in the training loss (0 = off)."""
    start: int
    """Training step at which the term switches on (off before it)."""
    ramp: int
    """Steps over which the weight then rises linearly from 0 to `weight` (0 = at once)."""

    def weight_at(self, step: int) -> float:
        """The term's weight at training step ``step`` (:func:`ramp_weight`)."""
        return ramp_weight(step, self.weight, self.start, self.ramp)


@dataclass
class DepthTermConfig(TermConfig):
    """The depth term: its weight, warm-up and form."""

    kind: DepthLossKind
    """l1: |d - d_mvsa| (the official MVSAnywhere regulariser); log_l1: log(1 + |d - d_mvsa|)
    (DN-Splatter), gentler on outliers; edge_aware_log_l1: log_l1 down-weighted on image edges;
    scale_invariant: std of log d - log d_mvsa (0 for any d = s d_mvsa)."""
    edge_gamma: float
    """edge_aware_log_l1 only: per-pixel weight exp(-edge_gamma |grad image|), image in [0, 1]."""


@dataclass
class DepthNormalTermConfig(TermConfig):
    """The depth-normal term: its weight, warm-up and VCR-GauS weighting."""

    temperature: float
    """Per-pixel weight exp((cos(n_gaussian, n_mvsa) - 1) / temperature) (VCR-GauS, detached);
    <= 0 disables the weighting."""


@dataclass
class ConfidenceConfig:
    """Which pixels of the MVSA maps the image terms use, and how much each counts."""

    threshold: float
    """Ignore pixels whose MVSA confidence is below this."""
    soft: bool
    """Weight the remaining pixels by their MVSA confidence (else each counts 1)."""


LOSS_TERM_CONFIGS: dict[str, type] = {
    "depth": DepthTermConfig,
    "normal": TermConfig,
    "depth_normal": DepthNormalTermConfig,
    "flatten": TermConfig,
    "opacity": TermConfig,
    "confidence": ConfidenceConfig,
}
"""The sections of configs/splat_losses.yaml and the config class each fills."""


@lru_cache(maxsize=1)
def load_loss_defaults() -> dict[str, TermConfig | ConfidenceConfig]:
    """The default of each section of ``configs/splat_losses.yaml``; ConfigFileError naming the
    file when a section or key is missing, unknown or of the wrong type."""
    data, where = read_config_file(LOSS_DEFAULTS_FILE)
    unknown, missing = sorted(set(data) - set(LOSS_TERM_CONFIGS)), sorted(set(LOSS_TERM_CONFIGS) - set(data))
    if unknown or missing:
        raise ConfigFileError(
            f"{where}: unknown sections {unknown}, missing sections {missing} (the sections are "
            f"{list(LOSS_TERM_CONFIGS)}); restore the file from the repository"
        )
    return {term: dataclass_from_mapping(cls, data[term], f"{where}: {term}") for term, cls in LOSS_TERM_CONFIGS.items()}


def loss_default(term: str) -> Callable[[], TermConfig | ConfidenceConfig]:
    """``default_factory`` of a model-config field: a fresh copy of ``term``'s defaults."""
    if term not in LOSS_TERM_CONFIGS:
        raise KeyError(f"no loss term {term!r} in {LOSS_DEFAULTS_FILE}; terms: {list(LOSS_TERM_CONFIGS)}")
    return lambda: dataclasses.replace(load_loss_defaults()[term])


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
    # invalid targets (0) have weight 0; a finite render keeps their product 0
    if kind == "l1":
        return weighted_mean((pred - target).abs(), weight)
    if kind == "log_l1":
        return weighted_mean(torch.log1p((pred - target).abs()), weight)
    if kind == "edge_aware_log_l1":
        if image is None:
            raise ValueError("depth_loss: kind 'edge_aware_log_l1' needs the image")
        edge = image_edge_weight(image.to(pred.dtype), edge_gamma)
        return weighted_mean(torch.log1p((pred - target).abs()), weight * edge)
    if kind == "scale_invariant":
        safe_target = torch.where(weight > 0, target, torch.ones_like(target))
        g = torch.log(pred.clamp_min(1e-6)) - torch.log(safe_target.clamp_min(1e-6))  # [H, W]
        mean_g = weighted_mean(g, weight)
        variance = weighted_mean(g * g, weight) - mean_g * mean_g
        return torch.sqrt(variance.clamp_min(0.0) + 1e-12) - 1e-6
    raise ValueError(f"depth_loss: unknown kind {kind!r}; use one of {DEPTH_LOSS_KINDS}")


# ----------------------------------------------------------------------------- normals


def dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-pixel dot product [H, W] of vector maps [3, H, W]."""
    return (a * b).sum(dim=0)


def normalise(v: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Unit vectors along dim 0 of v [3, ...] (zero stays zero)."""
    return v * (v * v).sum(dim=0, keepdim=True).clamp_min(eps * eps).rsqrt()


def cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product along dim 0 of [3, ...] tensors."""
    (ax, ay, az), (bx, by, bz) = a.unbind(0), b.unbind(0)
    return torch.stack((ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx))


def normal_error(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-pixel L1 + (1 - cos) [H, W] between normal maps [3, H, W] (both unit, same frame)."""
    return ((pred - target).abs() - pred * target).sum(dim=0) + 1.0


def normal_loss(pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Gaussian-normal term: weighted mean of L1 + (1 - cos) between the rendered Gaussian normals
    pred [3, H, W] and the MVSA normals target [3, H, W]; weight [H, W]."""
    return weighted_mean(normal_error(pred, target), weight)


def vcr_weight(render_normal: torch.Tensor, prior_normal: torch.Tensor, temperature: float) -> torch.Tensor:
    """VCR-GauS confidence [H, W] of the prior normal: exp((cos(n_render, n_prior) - 1) / t).

    1 where the rendered Gaussian normal [3, H, W] agrees with the MVSA normal [3, H, W], falling
    as the angle grows, so that a wrong prior (or a not yet converged surface) does not drag the
    depth. Detached."""
    with torch.no_grad():
        cos = dot(render_normal, prior_normal).clamp_(-1.0, 1.0)
        return cos.sub_(1.0).div_(temperature).exp_()


def depth_normal_loss(
    depth_normal: torch.Tensor,
    prior_normal: torch.Tensor,
    weight: torch.Tensor,
    render_normal: torch.Tensor | None = None,
    temperature: float = 0.2,
) -> torch.Tensor:
    """Depth-normal consistency: L1 + (1 - cos) between the normals of the rendered depth
    depth_normal [3, H, W] and the MVSA normals [3, H, W], weighted by ``weight`` [H, W] (zero
    where either normal is undefined) and, given the rendered Gaussian normals [3, H, W], by
    :func:`vcr_weight`."""
    w = weight
    if render_normal is not None:
        w = w * vcr_weight(render_normal, prior_normal, temperature)
    return weighted_mean(normal_error(depth_normal, prior_normal), w)


def camera_rays_chw(K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """``mvsa.camera.camera_rays`` of K [3, 3] channels first, [3, H, W] (z = 1), cached: the
    training loop asks for the same few cameras every step."""
    return _cached_rays(tuple(K.detach().flatten().tolist()), height, width, K.dtype, str(K.device))


@lru_cache(maxsize=64)
def _cached_rays(K_entries: tuple[float, ...], height: int, width: int, dtype: torch.dtype, device: str) -> torch.Tensor:
    K = torch.tensor(K_entries, dtype=torch.float64).view(3, 3)  # rays in float64, then rounded once
    return camera_rays(K, height, width).permute(2, 0, 1).to(dtype=dtype, device=device).contiguous()


def _one_sided_tangent(points: torch.Tensor, dim: int) -> torch.Tensor:
    """Per-pixel tangent [3, H, W] along dim (1 rows, 2 columns) of points [3, H, W]: the
    difference to the neighbour (before or after) with the smaller depth change, so a pixel beside
    a depth edge keeps its own surface's tangent instead of spanning the jump."""
    n = points.shape[dim]
    diff = points.narrow(dim, 1, n - 1) - points.narrow(dim, 0, n - 1)  # [3, ..., n-1, ...]
    after_pad = (0, 1) if dim == 2 else (0, 0, 0, 1)
    before_pad = (1, 0) if dim == 2 else (0, 0, 1, 0)
    with torch.no_grad():
        jump = diff[2].abs()  # [H, W-1] or [H-1, W]
        inf = float("inf")
        use_after = (F.pad(jump, after_pad, value=inf) <= F.pad(jump, before_pad, value=inf)).to(points.dtype)
    after, before = F.pad(diff, after_pad), F.pad(diff, before_pad)  # [3, H, W]
    return before + (after - before) * use_after


def normals_from_rendered_depth(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Normals [3, H, W] of a rendered depth [H, W], differentiable: OpenCV camera frame, facing
    the camera (n . p <= 0), the convention of ``mvsa.geometry.normals_from_depth``. On each axis
    the tangent is the difference to the neighbour with the smaller depth change, so a pixel beside
    a depth edge keeps its own surface. (``mvsa.geometry`` also handles invalid depth; a rendered
    depth is valid everywhere, so this leaner version suffices in the training loop.)
    K [3, 3] at the depth's resolution, +0.5 pixel centres."""
    height, width = depth.shape
    points = depth[None] * camera_rays_chw(K.to(depth.dtype), height, width)  # [3, H, W]
    along_u = _one_sided_tangent(points, 2)
    along_v = _one_sided_tangent(points, 1)
    normals = cross(along_v, along_u)  # x right, y down: v x u faces the camera
    with torch.no_grad():
        facing = 1.0 - 2.0 * (dot(normals, points) > 0).to(depth.dtype)  # -1 flips the odd fold
    return normalise(normals * facing)


# ----------------------------------------------------------------------------- Gaussians


def flatten_loss(log_scales: torch.Tensor) -> torch.Tensor:
    """Mean over Gaussians of the smallest scale; log_scales [N, 3] (Splatfacto stores log scales)."""
    if log_scales.numel() == 0:
        return log_scales.sum()
    return torch.exp(log_scales).amin(dim=-1).mean()


def gaussian_normals(
    means: torch.Tensor, quats: torch.Tensor, log_scales: torch.Tensor, viewmat: torch.Tensor
) -> torch.Tensor:
    """Camera-frame normals [N, 3] of Gaussians: the axis of the smallest scale, rotated into the
    camera of viewmat [4, 4] (world -> camera, OpenCV frame as gsplat's) and flipped to face it.

    means [N, 3], quats [N, 4] (w, x, y, z; normalised here), log_scales [N, 3]. Differentiable in
    quats; the choice of axis and the sign are discrete.
    """
    q = F.normalize(quats, dim=-1)
    w, xyz = q[:, :1], q[:, 1:]  # [N, 1], [N, 3]
    axis = F.one_hot(log_scales.detach().argmin(dim=-1), 3).to(q.dtype)  # [N, 3] local short axis
    # rotate the axis by the quaternion: v' = v + w t + xyz x t with t = 2 xyz x v
    t = 2.0 * torch.linalg.cross(xyz, axis, dim=-1)
    normal_world = axis + w * t + torch.linalg.cross(xyz, t, dim=-1)  # [N, 3]
    R = viewmat[:3, :3]
    normal_cam = normal_world @ R.T  # [N, 3]
    mean_cam = means.detach() @ R.T + viewmat[:3, 3]  # [N, 3]
    with torch.no_grad():
        facing = 1.0 - 2.0 * ((normal_cam * mean_cam).sum(dim=-1, keepdim=True) > 0).to(normal_cam.dtype)
    return normal_cam * facing


def opacity_entropy_loss(opacity_logits: torch.Tensor) -> torch.Tensor:
    """Mean over Gaussians of the binary entropy (nats) of their opacities sigmoid(logits), logits
    [N, 1] or [N] (Splatfacto stores logits): 0 at opacities 0 and 1, ln 2 at 0.5; its gradient
    pushes every opacity away from 0.5 towards the nearer of 0 and 1 (floaters fade, surfaces
    become opaque). Written in |x| (H is even), softplus(-|x|) + |x| sigmoid(-|x|): two positive
    terms, no cancellation for large logits."""
    if opacity_logits.numel() == 0:
        return opacity_logits.sum()
    magnitude = opacity_logits.abs()
    return (F.softplus(-magnitude) + magnitude * torch.sigmoid(-magnitude)).mean()
