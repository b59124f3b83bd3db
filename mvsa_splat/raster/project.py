"""Projection stage of the CPU rasteriser: 3D Gaussians -> 2D conics, SH colours, tile ranges.

Pure PyTorch, differentiable by autograd, with the semantics of gsplat 1.4.0's CUDA kernels
(`fully_fused_projection_fwd.cu`, `isect_tiles.cu`, `spherical_harmonics.cuh`): the same EWA
Jacobian with its frustum clamp, the same eps2d blur and antialiasing compensation, the same
3-sigma radius, the same culling rules and the same tile bounding boxes. gsplat's own vectorised
torch helpers are reused where they are plain torch (they import and run without CUDA).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from gsplat.cuda._torch_impl import (
    _eval_sh_bases_fast,
    _persp_proj,
    _quat_scale_to_covar_preci,
    _world_to_cam,
)
from torch import Tensor


@dataclass
class Projection:
    """Per-camera projected Gaussians. Entries with radii == 0 are culled and never rendered."""

    radii: Tensor  # [C, N] int32, ceil(3 sigma) in pixels, 0 = culled
    means2d: Tensor  # [C, N, 2] pixel coordinates (pixel centres at +0.5)
    depths: Tensor  # [C, N] camera z
    conics: Tensor  # [C, N, 3] upper triangle of the inverse blurred 2D covariance
    compensations: Optional[Tensor]  # [C, N] sqrt(det(cov) / det(cov + eps2d I)) or None


def project_gaussians(
    means: Tensor,  # [N, 3]
    quats: Optional[Tensor],  # [N, 4] wxyz, not necessarily normalised
    scales: Optional[Tensor],  # [N, 3]
    viewmats: Tensor,  # [C, 4, 4] world -> camera
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    eps2d: float = 0.3,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    radius_clip: float = 0.0,
    calc_compensations: bool = False,
    covars: Optional[Tensor] = None,  # [N, 3, 3] replaces quats/scales when given
) -> Projection:
    """EWA-project Gaussians into every camera (pinhole), culling as gsplat's CUDA kernel does."""
    if covars is None:
        covars, _ = _quat_scale_to_covar_preci(quats, scales, True, False, triu=False)  # [N, 3, 3]
    means_c, covars_c = _world_to_cam(means, covars, viewmats)  # [C, N, 3], [C, N, 3, 3]
    z = means_c[..., 2]  # [C, N]
    in_depth = (z >= near_plane) & (z <= far_plane)
    # Culled Gaussians still flow through the maths below; a safe depth keeps their values and
    # (zero) gradients finite, so that no NaN can leak into the gradients of the visible ones.
    z_safe = torch.where(in_depth, z, torch.ones_like(z))
    means_c = torch.cat([means_c[..., :2], z_safe[..., None]], dim=-1)
    means2d, cov2d = _persp_proj(means_c, covars_c, Ks, width, height)  # [C, N, 2], [C, N, 2, 2]

    a, b, d = cov2d[..., 0, 0], 0.5 * (cov2d[..., 0, 1] + cov2d[..., 1, 0]), cov2d[..., 1, 1]
    det_orig = a * d - b * b
    a, d = a + eps2d, d + eps2d
    det = a * d - b * b  # [C, N]
    visible = in_depth & (det > 0)
    det_safe = torch.where(visible, det, torch.ones_like(det))
    conics = torch.stack([d / det_safe, -b / det_safe, a / det_safe], dim=-1)  # [C, N, 3]
    compensations = None
    if calc_compensations:
        ratio = torch.where(visible, det_orig / det_safe, torch.zeros_like(det))
        # sqrt has an infinite slope at 0; clamp away from it, the value there is 0 anyway.
        compensations = torch.where(
            ratio > 0, torch.sqrt(ratio.clamp(min=1e-30)), torch.zeros_like(ratio)
        )

    with torch.no_grad():
        half_trace = 0.5 * (a + d)
        v1 = half_trace + torch.sqrt(torch.clamp(half_trace * half_trace - det, min=0.01))
        radius = torch.ceil(3.0 * torch.sqrt(v1.clamp(min=0)))  # [C, N]
        mx, my = means2d[..., 0], means2d[..., 1]
        on_image = (mx + radius > 0) & (mx - radius < width) & (my + radius > 0) & (my - radius < height)
        keep = visible & (radius > radius_clip) & on_image
        radii = torch.where(keep, radius, torch.zeros_like(radius)).to(torch.int32)
    return Projection(radii, means2d, z, conics, compensations)


def sh_colors(
    sh_degree: int,
    coeffs: Tensor,  # [N, K, 3] or [C, N, K, 3]
    means: Tensor,  # [N, 3]
    viewmats: Tensor,  # [C, 4, 4]
    radii: Tensor,  # [C, N]
) -> Tensor:
    """View-dependent colours [C, N, 3] as gsplat: SH of the camera->Gaussian direction, +0.5, >= 0."""
    C, N = radii.shape
    campos = torch.inverse(viewmats)[:, :3, 3]  # [C, 3]
    dirs = means[None, :, :] - campos[:, None, :]  # [C, N, 3]
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    num_bases = (sh_degree + 1) ** 2
    bases = _eval_sh_bases_fast(num_bases, dirs)  # [C, N, num_bases]
    coeffs = coeffs.expand(C, N, -1, 3) if coeffs.dim() == 3 else coeffs  # [C, N, K, 3]
    colors = (bases[..., None] * coeffs[:, :, :num_bases, :]).sum(dim=-2)  # [C, N, 3]
    colors = colors * (radii > 0)[..., None].to(colors.dtype)  # gsplat zeroes culled ones
    return torch.clamp_min(colors + 0.5, 0.0)


@torch.no_grad()
def tile_ranges(
    means2d: Tensor,  # [C, N, 2]
    radii: Tensor,  # [C, N]
    tile_size: int,
    tile_width: int,
    tile_height: int,
) -> tuple[Tensor, Tensor]:
    """Half-open tile bounding boxes [C, N, 2] (x, y) min and max, empty for culled Gaussians.

    Same float arithmetic as gsplat's isect_tiles kernel; a Gaussian is composited into every
    pixel of every tile of its box (the kernel's rule), which the dense reference reproduces.
    """
    centre = means2d.detach().float() / tile_size  # [C, N, 2]
    tile_radius = (radii.float() / tile_size)[..., None]  # [C, N, 1]
    limits = torch.tensor([tile_width, tile_height], device=means2d.device)
    lo = torch.floor(centre - tile_radius).clamp(min=0).long()
    hi = torch.ceil(centre + tile_radius).clamp(min=0).long()
    lo, hi = torch.minimum(lo, limits), torch.minimum(hi, limits)
    hi = torch.where((radii > 0)[..., None], hi, lo)
    return lo, hi
