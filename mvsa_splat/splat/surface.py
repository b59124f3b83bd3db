"""The depth of the surface a splat render describes: planar (PGSR's unbiased depth) or expected.

The expected depth alpha-blends the Gaussians' *centre* depths, so on a tilted surface it is
biased towards the Gaussians in front (a few percent for Gaussians a few pixels wide) and at a
surface's edges, where only the Gaussians on one side of a ray reach it, it is the depth of
their centres, not of the surface the ray meets. The planar depth (PGSR, Chen et al. 2024)
instead blends each Gaussian's *plane*: its normal n_i (the shortest scale axis, facing the
camera, ``losses.gaussian_normals``) and its distance delta_i = -n_i . mu_i from the camera
(mu_i its centre in the OpenCV camera frame). Both ride along as colour channels of the same
rasterisation, and the ray r = K^-1 [u, v, 1] (z = 1, +0.5 pixel centres) meets the blended plane
at z-depth Delta / (-N . r); for Gaussians lying in one plane this is that plane's depth at every
pixel, whatever the blending weights.

Pure functions on one image: per-Gaussian rows [N, ...], rendered maps channels first [3, H, W]
or [H, W] (as losses.py). A surface depth is 0 where it is undefined.
"""

from __future__ import annotations

import typing
from typing import Literal

import torch

from mvsa_splat.splat.losses import camera_rays_chw

SurfaceDepthKind = Literal["planar", "expected"]
SURFACE_DEPTH_KINDS: tuple[str, ...] = typing.get_args(SurfaceDepthKind)
SURFACE_MIN_ALPHA = 0.01
"""Below this accumulated opacity a pixel has no surface depth (0): too little of anything."""
SURFACE_MIN_FACING = 0.1
"""The planar depth is undefined (0) where the blended normal per unit opacity, projected on the
unit ray towards the camera, is below this: rays grazing the plane, or normals of several
Gaussians that cancel (their blended plane is no plane), where the division explodes."""


def plane_distances(normals_cam: torch.Tensor, means: torch.Tensor, viewmat: torch.Tensor) -> torch.Tensor:
    """delta_i = -n_i . mu_i [N, 1]: each Gaussian's plane n . x + delta = 0 in the OpenCV camera
    frame of viewmat [4, 4] (world -> camera), from its camera-frame normals [N, 3] (facing the
    camera, so delta >= 0 in front of it) and world centres means [N, 3]. Differentiable in both
    (the depth term moves the centres and turns the planes)."""
    means_cam = means @ viewmat[:3, :3].T + viewmat[:3, 3]  # [N, 3]
    return -(normals_cam * means_cam).sum(dim=-1, keepdim=True)


def plane_channels(normals_cam: torch.Tensor, means: torch.Tensor, viewmat: torch.Tensor) -> torch.Tensor:
    """The four extra colour channels [N, 4] that render a planar depth: normal (3) and plane
    distance (1); rasterised with the colours, they give the blended N and Delta of
    :func:`planar_depth`."""
    return torch.cat((normals_cam, plane_distances(normals_cam, means, viewmat)), dim=-1)


def planar_depth(
    normal_sum: torch.Tensor,
    distance_sum: torch.Tensor,
    alpha: torch.Tensor,
    K: torch.Tensor,
    min_alpha: float = SURFACE_MIN_ALPHA,
    min_facing: float = SURFACE_MIN_FACING,
) -> torch.Tensor:
    """PGSR's unbiased depth [H, W]: Delta / (-N . r), the z-depth where the ray r (z = 1) of each
    pixel meets the blended plane; 0 where alpha [H, W] < min_alpha or -N . r / (alpha |r|) <
    min_facing. normal_sum [3, H, W] and distance_sum [H, W] are the rendered (alpha-weighted, not
    normalised) normal and plane-distance channels: their common weights cancel in the ratio.
    K [3, 3] at the render's resolution. Differentiable where defined."""
    if normal_sum.shape[0] != 3 or normal_sum.shape[1:] != distance_sum.shape or alpha.shape != distance_sum.shape:
        raise ValueError(
            f"planar_depth: shapes differ: normal_sum {tuple(normal_sum.shape)} (want [3, H, W]), "
            f"distance_sum {tuple(distance_sum.shape)}, alpha {tuple(alpha.shape)} (want [H, W])"
        )
    height, width = distance_sum.shape
    rays = camera_rays_chw(K.to(distance_sum.dtype), height, width)  # [3, H, W], z = 1
    facing = -(normal_sum * rays).sum(dim=0)  # [H, W], alpha-weighted -N . r
    with torch.no_grad():
        ray_length = (rays * rays).sum(dim=0).sqrt()  # [H, W]
        defined = (alpha >= min_alpha) & (facing >= min_facing * alpha * ray_length)
        defined = defined.to(distance_sum.dtype)
    # products instead of torch.where (slow on CPUs); undefined pixels divide by 1, get 0 and no gradient
    return defined * distance_sum / (facing * defined + (1.0 - defined))


def expected_surface_depth(expected_depth: torch.Tensor, alpha: torch.Tensor, min_alpha: float = SURFACE_MIN_ALPHA) -> torch.Tensor:
    """The expected depth [H, W] as a surface depth: 0 where alpha [H, W] < min_alpha."""
    return expected_depth * (alpha >= min_alpha).to(expected_depth.dtype)
