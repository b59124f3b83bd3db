"""What mvsa-splatfacto's one rasterisation carries besides Splatfacto's colour, and what it gives.

The SH colours are evaluated before the rasteriser (:func:`evaluate_sh`) so that the Gaussian
normals (``losses.gaussian_normals``: shortest scale axis, OpenCV camera frame, facing the camera)
and their plane distances (``surface.plane_channels``) can ride along as extra colour channels of
the same pass: render [1, H, W, 3 rgb | 3 normal | 1 plane distance | 2 depth moments | 1 expected depth (RGB+ED)],
each block present only when :class:`RenderNeeds` asks for it.

The depth moments (each Gaussian's camera-frame centre depth z and z², alpha-blended) give the
``depth_spread``: the standard deviation of the depth along the ray over the depth,
sqrt(E[z²] − E[z]²) / E[z] with E = blended / alpha. Where a ray meets one surface the Gaussians it
crosses lie at one depth and the spread is small; where it mixes a foreground and a background (the
"skins" a silhouette leaves between them) or crosses a thick cloud, it is large. Rendered for
evaluation (the viewer, ``mvsa_splat mesh``), not in training.
"""

from __future__ import annotations

from typing import Dict, NamedTuple

import torch

from mvsa_splat.raster.project import sh_colors
from mvsa_splat.raster.select import gsplat_cuda_works
from mvsa_splat.splat import losses, surface


class RenderNeeds(NamedTuple):
    """What one rasterisation carries besides the colours, and what it outputs."""

    expected_depth: bool
    """The expected depth channel (RGB+ED): outputs["depth"]."""
    normals: bool
    """The Gaussian normals as three colour channels: outputs["normal"]."""
    planes: bool
    """Their plane distances as one more channel (the planar surface depth)."""
    surface_depth: bool
    """outputs["surface_depth"] (planar with planes, else from the expected depth)."""
    depth_spread: bool = False
    """The two depth-moment channels: outputs["depth_spread"] (needs normals)."""


def evaluate_sh(sh_degree: int, coeffs: torch.Tensor, means: torch.Tensor, viewmat: torch.Tensor) -> torch.Tensor:
    """View-dependent colours [1, N, 3] of SH coefficients [N, K, 3] seen from viewmat [1, 4, 4],
    clamp_min(SH(dir) + 0.5, 0), as the rasteriser computes them inside ``rasterization``: with
    gsplat's kernel on a GPU where it works, with the CPU rasteriser's elsewhere."""
    if coeffs.is_cuda and gsplat_cuda_works(coeffs.device.index or 0):
        from gsplat import spherical_harmonics

        campos = torch.linalg.inv(viewmat[0])[:3, 3]  # [3]
        return torch.clamp_min(spherical_harmonics(sh_degree, means - campos, coeffs) + 0.5, 0.0)[None]
    every_one_visible = torch.ones(1, means.shape[0], dtype=torch.int32, device=means.device)  # [1, N]
    return sh_colors(sh_degree, coeffs, means, viewmat, every_one_visible)


def colours_with_geometry(
    rgb: torch.Tensor, means: torch.Tensor, quats: torch.Tensor, log_scales: torch.Tensor, viewmat: torch.Tensor,
    with_planes: bool, with_depth_moments: bool = False,
) -> torch.Tensor:
    """Colours [1, N, 6] (rgb [1, N, 3] and the Gaussian normals) or, with_planes, [1, N, 7]
    (and their plane distances), plus with_depth_moments two more (z, z² of the centres), of
    Gaussians means [N, 3], quats [N, 4], log_scales [N, 3] seen from viewmat [1, 4, 4]."""
    normals = losses.gaussian_normals(means, quats, log_scales, viewmat[0])  # [N, 3]
    if with_planes:
        normals = surface.plane_channels(normals, means, viewmat[0])  # [N, 4]
    blocks = [rgb, normals[None]]
    if with_depth_moments:
        z = means @ viewmat[0, 2, :3] + viewmat[0, 2, 3]  # [N] camera-frame z of the centres
        blocks.append(torch.stack((z, z * z), dim=-1)[None])  # [1, N, 2]
    return torch.cat(blocks, dim=-1)


def depth_spread(moment_sums: torch.Tensor, alpha: torch.Tensor, min_alpha: float = surface.SURFACE_MIN_ALPHA) -> torch.Tensor:
    """sqrt(E[z²] − E[z]²) / E[z] [H, W] from the rendered (alpha-weighted) depth moments
    [H, W, 2] and alpha [H, W]; 0 where alpha < min_alpha (no surface to judge)."""
    defined = alpha >= min_alpha
    weight = alpha.clamp_min(min_alpha)
    mean, mean_sq = moment_sums[..., 0] / weight, moment_sums[..., 1] / weight  # [H, W]
    spread = (mean_sq - mean * mean).clamp_min(0.0).sqrt() / mean.clamp_min(1e-12)
    return torch.where(defined, spread, torch.zeros_like(spread))


def geometry_outputs(render: torch.Tensor, alpha: torch.Tensor, needs: RenderNeeds, K: torch.Tensor) -> Dict[str, torch.Tensor]:
    """"normal" [H, W, 3] (unit), "surface_depth" [H, W, 1] (0 where undefined) and "depth_spread"
    [H, W, 1] of a render [1, H, W, X] laid out as the module docstring says and its alpha
    [1, H, W, 1], as needs asks; K [3, 3] of the render."""
    outputs: Dict[str, torch.Tensor] = {}
    if needs.normals or needs.planes:
        normal_sum = render[0, ..., 3:6].permute(2, 0, 1).contiguous()  # [3, H, W], alpha-weighted
    if needs.normals:
        outputs["normal"] = losses.normalise(normal_sum).permute(1, 2, 0)  # [H, W, 3] (a view)
    if needs.surface_depth and needs.planes:
        outputs["surface_depth"] = surface.planar_depth(normal_sum, render[0, ..., 6], alpha[0, ..., 0], K)[..., None]
    elif needs.surface_depth:
        if not needs.expected_depth:
            raise ValueError("geometry_outputs: a surface depth without planes needs the expected depth channel (RGB+ED)")
        outputs["surface_depth"] = surface.expected_surface_depth(render[0, ..., -1], alpha[0, ..., 0])[..., None]
    if needs.depth_spread:
        first = 7 if needs.planes else 6
        outputs["depth_spread"] = depth_spread(render[0, ..., first:first + 2], alpha[0, ..., 0])[..., None]
    return outputs
