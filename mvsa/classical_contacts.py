"""Contact planes: a face's plane through the line where it meets a neighbouring face, for :mod:`mvsa.classical`.

A floor meets a wall along a horizontal image line, and a sideways-moving camera cannot measure depth along
a line that runs with its epipolar lines (the aperture problem): the plane sweep finds no seed there, so the
floor's own planes come from the few points it has elsewhere (often the foreground depths beside a table's
edge). The wall's plane, fitted on its vertical edges, already knows where that line is in 3-D. Each segment
A therefore also gets, per orientation (``bases``, :func:`mvsa.classical_planes.oriented_bases`), the plane
through the points of a neighbour B's plane along their shared boundary: a horizontal plane (the floor)
through a wall's bottom line, a vertical plane (a wall, a box side, a facade) through its line on the floor.
Such a line fixes a horizontal plane with one point and a vertical one with two. A vertical line (two walls
meeting at a corner) fixes no horizontal plane, and the vertical fit through it only gives back the
neighbour's own plane, which A already has as a neighbour's candidate. Across an occluding edge the plane is
wrong (a floor at the table's height); like every candidate it has to win the selection's multi-view cost.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from mvsa.classical_planes import fit_planes, plane_inverse_depth

__all__ = ["boundary_points", "contact_planes"]


def boundary_points(rays: torch.Tensor, segments: torch.Tensor, planes: torch.Tensor, theta: torch.Tensor,
                    max_gap: int = 3) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Points of each neighbour's plane on the boundary of each segment.

    For every pixel p of a segment A whose next pixel along a row or a column (either way) that is not A's,
    after at most ``max_gap`` pixels of neither segment (the slivers a blurred step leaves between two faces), is
    a pixel q of another segment B with a plane (``planes[q]`` >= 0, the plane id into ``theta`` [P, 3]): the
    inverse depth of that plane at the middle of p and q, where the edge between the faces is. Returns
    ``key`` [N] long (A * P + the plane id), ``x``, ``y`` [N] (normalised coordinates) and ``rho`` [N] (> 0)
    as float64. ``rays`` [h, w, 3] (z = 1), ``segments`` [h, w] (-1 = none), ``planes`` [h, w] (-1 = none).
    """
    num_planes = theta.shape[0]
    keys, xs, ys = [], [], []
    x_map, y_map = rays[..., 0].double(), rays[..., 1].double()
    h, w = segments.shape

    def rows_or_cols(axis: int, lo: int, hi: int):
        return (slice(lo, hi), slice(None)) if axis == 0 else (slice(None), slice(lo, hi))

    for axis in (0, 1):
        n = h if axis == 0 else w
        for off in range(1, min(max_gap + 2, n)):
            for forward in (True, False):
                near = rows_or_cols(axis, 0, n - off) if forward else rows_or_cols(axis, off, n)
                far = rows_or_cols(axis, off, n) if forward else rows_or_cols(axis, 0, n - off)
                a, b, plane = segments[near], segments[far], planes[far]
                pair = (a >= 0) & (b >= 0) & (a != b) & (plane >= 0)
                for j in range(1, off):  # the pixels between belong to neither face
                    c = segments[rows_or_cols(axis, j, n - off + j) if forward else rows_or_cols(axis, off - j, n - j)]
                    pair &= (c != a) & (c != b)
                keys.append(a[pair] * num_planes + plane[pair])
                xs.append(0.5 * (x_map[near][pair] + x_map[far][pair]))
                ys.append(0.5 * (y_map[near][pair] + y_map[far][pair]))
    key, x, y = torch.cat(keys), torch.cat(xs), torch.cat(ys)
    rho = plane_inverse_depth(theta[key % max(num_planes, 1)], x, y)
    front = rho > 0
    return key[front], x[front], y[front], rho[front]


def contact_planes(rays: torch.Tensor, segments: torch.Tensor, planes: torch.Tensor, theta: torch.Tensor,
                   bases: list[torch.Tensor], threshold: float, min_points: int, hypotheses: int,
                   generator: torch.Generator | None = None, parallel_angle: float = 0.0
                   ) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per basis (orientation, [3, k]): the plane of that orientation through each segment's longest consistent
    contact line with a neighbour's plane (:func:`boundary_points`; ``planes`` [h, w] are the plane ids into
    ``theta`` [P, 3] of the neighbours' pixels), as (theta [S, 3] float64, support [S] long, 0 = none).

    The support is the number of the pair's boundary points within ``threshold`` (relative inverse depth) of
    the fitted plane. None where it is below ``min_points`` or half the pair's points (a horizontal plane
    crosses a vertical corner line too, at one height), or where the fit gives back the neighbour's own plane,
    or where the neighbour's plane is itself within ``parallel_angle`` degrees of that orientation (0 = no such
    test): the fit is then that plane again up to its noise, which the segment has as a neighbour's candidate
    already, and across an occluding edge it is wrong (a floor or backdrop beside a table top)."""
    device = segments.device
    num_segments = int(segments.max()) + 1 if segments.numel() and int(segments.max()) >= 0 else 0
    if num_segments == 0:
        return []
    key, x, y, rho = boundary_points(rays, segments, planes, theta)
    pairs, group = torch.unique(key, return_inverse=True)  # [G] pair keys, [N] the pair of each point
    owner = pairs // max(theta.shape[0], 1)  # [G] the segment A of each pair
    points = torch.bincount(group, minlength=len(pairs))  # [G]
    neighbour = theta[pairs % max(theta.shape[0], 1)]  # [G, 3]
    normal = neighbour / neighbour.norm(dim=1, keepdim=True).clamp_min(1e-30)  # theta = normal / distance
    out = []
    for basis in bases:
        # |cos| of the angle between the neighbour's normal and the orientation's normals (the basis' span)
        along = (normal @ basis.to(normal)).norm(dim=1)  # [G]
        parallel = along > (math.cos(math.radians(parallel_angle)) if parallel_angle > 0 else math.inf)  # 0: none
        fit = fit_planes(group, x, y, rho, len(pairs), threshold, hypotheses, min_points, generator=generator,
                         basis=basis)
        same = F.cosine_similarity(fit.theta, neighbour, dim=1) > 0.9999
        dropped = same | parallel | (fit.support < 0.5 * points)
        support = torch.where(dropped, torch.zeros_like(fit.support), fit.support)
        # each segment's best-supported pair; ties go to the first pair
        best = torch.zeros(num_segments, dtype=support.dtype, device=device).scatter_reduce(
            0, owner, support, reduce="amax", include_self=True)
        pick = (support > 0) & (support == best[owner])
        round_theta = torch.zeros(num_segments, 3, dtype=torch.float64, device=device)
        round_support = torch.zeros(num_segments, dtype=torch.long, device=device)
        first = torch.full((num_segments,), len(pairs), dtype=torch.long, device=device).scatter_reduce(
            0, owner[pick], pick.nonzero().squeeze(1), reduce="amin", include_self=True)
        chosen = first[first < len(pairs)]
        round_theta[owner[chosen]] = fit.theta[chosen]
        round_support[owner[chosen]] = support[chosen]
        out.append((round_theta, round_support))
    return out
