"""Planes carried over from the other views' own completions, for :mod:`mvsa.classical` (second stage).

A uniform face is fixed by its outline only. Where the outline is one straight edge (a ceiling seen under its
far wall, a floor cut off by the bottom of the image) every tilt about that edge fits the seeds and matches
photometrically, and a view can keep the wrong one while a neighbouring view, which sees another edge of the
same face, found it. ``transferred_planes`` moves every source's completed depth into the reference
(forward, with a z-buffer, so that what the reference cannot see drops out) and fits one plane per
reference segment to the points that land on it (the RANSAC of :mod:`mvsa.classical_planes`, so a minority
of wrong or foreign points does not move it). The selection then weighs that plane against the view's own
planes like any other candidate, with the same photometric and geometric (visibility) terms.

Conventions as ``mvsa/``: OpenCV cameras, ``world_T_cam``, K at each map's own resolution with pixel centres
at +0.5 (pixel ``i`` covers ``[i, i + 1)``), z-depth, 0 = no depth.
"""

from __future__ import annotations

import torch

from mvsa.camera import camera_rays
from mvsa.classical_planes import PlaneFit, fit_planes

__all__ = ["transferred_planes", "transferred_points"]


def transferred_points(
    K: torch.Tensor,  # [3, 3] reference intrinsics at (h, w)
    world_T_cam: torch.Tensor,  # [4, 4]
    src_depths: torch.Tensor,  # [M, hs, ws] the sources' depths (0 = none)
    src_K: torch.Tensor,  # [M, 3, 3] at (hs, ws)
    src_world_T_cam: torch.Tensor,  # [M, 4, 4]
    size_hw: tuple[int, int],
    stride: int = 2,
    occlusion_tol: float = 0.03,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The sources' depth points seen from the reference: ``(x, y, rho, pixel)``, each [N].

    ``x, y`` are the reference's normalised image coordinates (z = 1 rays), ``rho`` = 1 / z in the reference and
    ``pixel`` the flat index (row * w + column) of the reference pixel the point lands in. Every ``stride``-th
    source pixel in each direction is moved. Points behind the reference or outside its image are dropped, and so
    is a point more than ``occlusion_tol`` (relative) behind the nearest point of its pixel: the reference sees
    the nearest surface only. Computed in float64.
    """
    f64 = torch.float64
    device = src_depths.device
    h, w = size_hw
    ref_T_world = torch.linalg.inv(world_T_cam.to(device=device, dtype=f64))
    xs, ys, rhos, pixels = [], [], [], []
    for depth, K_s, pose_s in zip(src_depths, src_K, src_world_T_cam):
        rays = camera_rays(K_s.to(device=device, dtype=f64), *depth.shape)[::stride, ::stride]  # [hs', ws', 3]
        d = depth[::stride, ::stride].to(f64)
        valid = torch.isfinite(d) & (d > 0)
        points = rays[valid] * d[valid][:, None]  # [n, 3] in the source camera
        ref_T_src = ref_T_world @ pose_s.to(device=device, dtype=f64)
        points = points @ ref_T_src[:3, :3].T + ref_T_src[:3, 3]  # [n, 3] in the reference camera
        z = points[:, 2]
        front = z > 1e-9
        points, z = points[front], z[front]
        homog = points @ K.to(device=device, dtype=f64).T  # [n, 3]
        u, v = homog[:, 0] / z, homog[:, 1] / z
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        points, z, u, v = points[inside], z[inside], u[inside], v[inside]
        xs.append(points[:, 0] / z)
        ys.append(points[:, 1] / z)
        rhos.append(1.0 / z)
        pixels.append(v.long().clamp_max(h - 1) * w + u.long().clamp_max(w - 1))
    if not xs:
        empty = torch.zeros(0, dtype=f64, device=device)
        return empty, empty, empty, torch.zeros(0, dtype=torch.long, device=device)
    x, y, rho, pixel = torch.cat(xs), torch.cat(ys), torch.cat(rhos), torch.cat(pixels)
    nearest = torch.zeros(h * w, dtype=f64, device=device).scatter_reduce_(0, pixel, rho, "amax")  # [h * w]
    seen = rho * (1.0 + occlusion_tol) >= nearest[pixel]
    return x[seen], y[seen], rho[seen], pixel[seen]


def transferred_planes(
    segments: torch.Tensor,  # [h, w] long, -1 = none
    K: torch.Tensor,
    world_T_cam: torch.Tensor,
    src_depths: torch.Tensor,
    src_K: torch.Tensor,
    src_world_T_cam: torch.Tensor,
    threshold: float,
    hypotheses: int,
    min_points: int,
    min_fraction: float,
    generator: torch.Generator | None = None,
    stride: int = 2,
) -> PlaneFit:
    """One plane per segment of the sources' points that land on it (:func:`transferred_points`): ``theta`` [S, 3]
    and ``support`` [S] as :func:`mvsa.classical_planes.fit_planes` (``threshold``, ``hypotheses``, ``min_points``).
    A plane also needs ``min_fraction`` of its segment's landed points as inliers (support 0 otherwise): where
    the sources disagree among themselves there is no view's plane to carry over."""
    h, w = segments.shape
    num_segments = int(segments.max()) + 1 if segments.numel() and int(segments.max()) >= 0 else 0
    x, y, rho, pixel = transferred_points(K, world_T_cam, src_depths, src_K, src_world_T_cam, (h, w), stride)
    group = segments.flatten()[pixel]
    keep = group >= 0
    x, y, rho, group = x[keep], y[keep], rho[keep], group[keep]
    fit = fit_planes(group, x, y, rho, max(num_segments, 1), threshold, hypotheses, min_points, generator=generator)
    landed = torch.bincount(group, minlength=max(num_segments, 1))
    enough = fit.support >= min_fraction * landed
    support = torch.where(enough, fit.support, torch.zeros_like(fit.support))
    return PlaneFit(theta=fit.theta[:num_segments], support=support[:num_segments],
                    inlier=fit.inlier & enough[group])
