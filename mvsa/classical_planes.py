"""Robust plane fits of confident depths, batched over image segments, for :mod:`mvsa.classical`.

A 3-D plane ``n . X = d`` seen by a pinhole camera has an inverse depth that is affine in the
normalised image coordinates ``r = K^-1 [u, v, 1]`` (z = 1 rays): ``1 / z = a x + b y + c``. So a
plane is three numbers ``theta = (a, b, c)`` and fitting one is linear. Residuals are relative
(``(theta . r - rho) / rho`` with ``rho = 1 / z``), so every threshold is scale-free: a capture ×37
gives theta / 37 and the same inliers.

RANSAC (``hypotheses`` random triplets per group, all groups at once) picks the plane with the most
inliers; the inliers are then refitted by least squares (twice, re-selecting the inliers). Calling
``fit_planes`` again on the points that are not yet inliers gives a second plane per group, etc.

A plane of known orientation class is a fit in fewer numbers: ``theta = n / c`` for the plane ``n . X = c``, so
a horizontal plane (n = the camera-frame down direction) is ``theta = t * down`` (one number, one point per
hypothesis) and a vertical one (n orthogonal to down) ``theta = E t`` with E the two directions orthogonal to
down (two numbers, two points). ``fit_planes(basis=B)`` fits ``theta = B t`` for any such [3, k] basis.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mvsa.planesweep import PlaneSweepInputError
from mvsa.numba_kernels import compiled_or_none

__all__ = ["PlaneFit", "fit_planes", "oriented_bases", "plane_inverse_depth", "segment_planes", "segment_points"]


@dataclass
class PlaneFit:
    theta: torch.Tensor
    """[G, 3] (a, b, c) of each group's plane: 1 / z = a x + b y + c (float64)."""
    support: torch.Tensor
    """[G] number of inliers (0 where a group had too few points)."""
    inlier: torch.Tensor
    """[N] bool, the point is an inlier of its group's plane."""


def plane_inverse_depth(theta: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Inverse depth of planes ``theta`` [..., 3] at normalised coordinates x, y [...]."""
    return theta[..., 0] * x + theta[..., 1] * y + theta[..., 2]


def _solve(rows: torch.Tensor, weights: torch.Tensor, group: torch.Tensor, groups: int) -> torch.Tensor:
    """Per group the least-squares theta of ``rows . theta = 1`` (rows [N, k], weights [N]) -> [G, k]."""
    k = rows.shape[1]
    outer = (rows[:, :, None] * rows[:, None, :] * weights[:, None, None]).flatten(1)  # [N, k * k]
    A = torch.zeros(groups, k * k, dtype=rows.dtype, device=rows.device).index_add_(0, group, outer).view(groups, k, k)
    b = torch.zeros(groups, k, dtype=rows.dtype, device=rows.device).index_add_(0, group, rows * weights[:, None])
    # a tiny ridge keeps empty and degenerate groups solvable; their support is 0 and they are dropped
    scale = A.diagonal(dim1=-2, dim2=-1).sum(-1).clamp_min(1e-30)
    A = A + (1e-9 * scale)[:, None, None] * torch.eye(k, dtype=rows.dtype, device=rows.device)
    return torch.linalg.solve(A, b.unsqueeze(-1)).squeeze(-1)


def fit_planes(
    group: torch.Tensor,  # [N] long, group (segment) of each point, 0..G-1
    x: torch.Tensor,  # [N] normalised image coordinates
    y: torch.Tensor,  # [N]
    rho: torch.Tensor,  # [N] inverse depth, > 0
    groups: int,
    threshold: float = 0.01,
    hypotheses: int = 96,
    min_points: int = 12,
    max_scored: int = 24000,
    generator: torch.Generator | None = None,
    behind_weight: float = 0.0,
    behind_factor: float = 3.0,
    basis: torch.Tensor | None = None,
) -> PlaneFit:
    """One RANSAC plane per group (see the module docstring); ``threshold`` is the relative residual.

    ``basis`` [3, k] (k = 1 or 2; None = the identity, any plane): only planes ``theta = basis @ t``, i.e. of
    the orientations that basis allows (module docstring); hypotheses then take k points.

    ``behind_weight``: a hypothesis also loses this many votes per point that lies clearly *behind* it
    (farther than the plane by more than ``behind_factor`` x ``threshold``): a visible face hides what is
    behind it, so its own edge depths can be in front of its plane (occluders, the foreground depths
    the sweep's window spreads over the face's border) but not behind it."""
    device = x.device
    f64 = torch.float64
    x, y, rho = x.to(f64), y.to(f64), rho.to(f64)
    rows = torch.stack((x, y, torch.ones_like(x)), -1) / rho[:, None]  # [N, 3]: rows . theta = 1
    basis = torch.eye(3, dtype=f64, device=device) if basis is None else basis.to(device=device, dtype=f64)
    rows = rows @ basis  # [N, k]: rows . t = 1
    k = basis.shape[1]
    if len(x) == 0:  # no point in any group: no plane
        empty = torch.zeros(groups, 3, dtype=f64, device=device)
        return PlaneFit(theta=empty, support=torch.zeros(groups, dtype=torch.long, device=device),
                        inlier=torch.zeros(0, dtype=torch.bool, device=device))
    count = torch.bincount(group, minlength=groups)  # [G]
    order = torch.argsort(group, stable=True)
    start = torch.cumsum(count, 0) - count  # [G] first point of each group in `order`

    # hypotheses: k random points of the same group, [G, H, k]
    rand = torch.rand(groups, hypotheses, k, generator=generator, dtype=f64, device="cpu").to(device)
    pick = start[:, None, None] + (rand * count[:, None, None]).long().clamp_max((count - 1).clamp_min(0)[:, None, None])
    pick = order[pick.clamp(0, max(len(order) - 1, 0))]
    M = rows[pick]  # [G, H, k, k]
    det = torch.linalg.det(M)
    ok = det.abs() > 1e-12 * M.abs().amax((-1, -2)).pow(k).clamp_min(1e-300)
    M = torch.where(ok[..., None, None], M, torch.eye(k, dtype=f64, device=device))
    theta_h = torch.linalg.solve(M, torch.ones(*M.shape[:-1], dtype=f64, device=device))  # [G, H, k]

    # score on at most max_scored points (a random subset), counted per group
    scored = torch.arange(len(x), device=device)
    if len(x) > max_scored:
        keep = torch.randperm(len(x), generator=generator, device="cpu")[:max_scored].to(device)
        scored = scored[keep]
    support_h = torch.zeros(groups, hypotheses, dtype=f64, device=device)
    kernel = _support_kernel() if device.type == "cpu" else None
    if kernel is not None:  # the same votes without the [n, H, k] temporaries (mvsa.classical_planes_fused)
        kernel(rows[scored].contiguous().numpy(), group[scored].contiguous().numpy(), theta_h.contiguous().numpy(),
               float(threshold), float(behind_weight), float(behind_factor), support_h.numpy())
    else:
        residual = (rows[scored, None, :] * theta_h[group[scored]]).sum(-1) - 1.0  # [n, H] relative
        votes = (residual.abs() < threshold).to(f64)
        if behind_weight > 0:  # the plane point is nearer than the seed: the plane would hide the seed
            votes = votes - behind_weight * (residual > behind_factor * threshold).to(f64)
        support_h.index_add_(0, group[scored], votes)
    support_h = torch.where(ok, support_h, torch.full_like(support_h, -1.0))
    best = support_h.argmax(1)  # [G]
    theta = theta_h[torch.arange(groups, device=device), best]  # [G, 3]

    # refit on the inliers, re-select, refit again
    for _ in range(2):
        residual = (rows * theta[group]).sum(-1) - 1.0
        inlier = residual.abs() < threshold
        theta = torch.where(
            (torch.bincount(group[inlier], minlength=groups) >= k)[:, None],
            _solve(rows, inlier.to(f64), group, groups), theta,
        )
    residual = (rows * theta[group]).sum(-1) - 1.0
    inlier = residual.abs() < threshold
    support = torch.bincount(group[inlier], minlength=groups)
    support = torch.where(count >= min_points, support, torch.zeros_like(support))
    support = torch.where(support >= min_points, support, torch.zeros_like(support))
    inlier = inlier & (support[group] > 0)
    return PlaneFit(theta=theta @ basis.T, support=support, inlier=inlier)


@compiled_or_none
def _support_kernel():
    """mvsa.classical_planes_fused.ransac_support where numba imports and compiles here, else None."""
    import numpy as np

    from mvsa.classical_planes_fused import ransac_support

    ransac_support(np.ones((1, 3)), np.zeros(1, np.int64), np.ones((1, 1, 3)), 0.01, 0.0, 3.0, np.zeros((1, 1)))
    return ransac_support


def segment_planes(
    rays: torch.Tensor,  # [h, w, 3] z = 1 camera rays
    segments: torch.Tensor,  # [h, w] long segment id (-1 = none)
    depth: torch.Tensor,  # [h, w] (0 = none)
    points: torch.Tensor,  # [h, w] bool: the pixels that take part
    threshold: float = 0.01,
    hypotheses: int = 96,
    min_points: int = 12,
    behind_weight: float = 0.0,
    generator: torch.Generator | None = None,
) -> PlaneFit:
    """One RANSAC plane per segment of the depths at ``points`` (:func:`fit_planes` on the pixels' rays); theta
    [S, 3] and support [S] for S = ``segments.max() + 1`` segments, ``inlier`` over the points taken, row-major."""
    num_segments = max(int(segments.max()) + 1, 1) if segments.numel() else 1
    _, group, x, y, rho = segment_points(rays, segments, depth, points)
    return fit_planes(group, x, y, rho, num_segments, threshold, hypotheses, min_points,
                      generator=generator, behind_weight=behind_weight)


def segment_points(rays: torch.Tensor, segments: torch.Tensor, depth: torch.Tensor, points: torch.Tensor
                   ) -> tuple[torch.Tensor, ...]:
    """The usable points of ``points`` [h, w] bool (in a segment, finite depth > 0), row-major, as the inputs of
    :func:`fit_planes`: pixel index [N], segment [N], x, y [N] (``rays`` [h, w, 3], z = 1) and inverse depth
    rho [N] float64."""
    points = points & (segments >= 0) & (depth > 0) & torch.isfinite(depth)
    index = points.flatten().nonzero().squeeze(1)  # [N] pixel index of each point
    x, y = rays[..., 0].flatten()[index], rays[..., 1].flatten()[index]
    return index, segments.flatten()[index], x, y, 1.0 / depth.flatten()[index].double()


def oriented_bases(down: torch.Tensor | None, kinds: tuple[str, ...], setting: str = "oriented_planes"
                   ) -> list[torch.Tensor]:
    """The [3, k] bases of ``mvsa.classical_planes.fit_planes`` for the plane orientations ``kinds`` ("horizontal":
    normal = ``down``, the camera-frame down direction [3]; "vertical": normal orthogonal to it); [] without down.
    An unknown kind is an error that names ``setting`` (the ClassicalConfig field the kinds came from)."""
    if down is None:
        return []
    down = (down / down.norm()).double()
    helper = torch.zeros(3, dtype=torch.float64, device=down.device)
    helper[int(down.abs().argmin())] = 1.0
    e1 = torch.linalg.cross(down, helper)
    e1 = e1 / e1.norm()
    e2 = torch.linalg.cross(down, e1)
    known = {"horizontal": down[:, None], "vertical": torch.stack((e1, e2), 1)}
    unknown = set(kinds) - set(known)
    if unknown:
        raise PlaneSweepInputError(f"{setting}: unknown kind(s) {sorted(unknown)}; use 'horizontal', 'vertical'")
    return [known[kind] for kind in kinds]
