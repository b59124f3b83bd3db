"""A weights-free classical plane sweep with the MVSA interface.

``PlaneSweep.predict`` takes exactly what ``MVSA.predict`` takes and returns an
:class:`~mvsa.prediction.MVSAPrediction`. It uses the same test-time depth range (the pose
heuristic of :mod:`mvsa.depth_range`, or the caller's range) and the same cascade
(``num_refinements`` extra passes on the range refined from the previous pass), so it exercises the
geometry end to end and gives the pipeline depths when no checkpoint is present.

One pass:

1. grey images at a working grid of at most ``max_working_pixels`` (aspect kept), intrinsics
   scaled with the +0.5 rule;
2. ``num_planes`` fronto-parallel planes log-spaced over the range (:func:`mvsa.depth_range.depth_planes`);
   every source is warped onto the reference for every plane (bilinear, via the plane-induced
   mapping ``p_src ~ K_src (d R ray + t)``);
3. the zero-mean normalised cross-correlation (NCC) of ``patch_size`` x ``patch_size`` patches
   between the reference and each warped source;
4. aggregation over sources: the mean of the ``top_k`` best NCCs, which ignores sources where the
   pixel is occluded or out of view;
5. winner-take-all over the planes with parabolic sub-plane refinement (in log depth, where the
   planes are evenly spaced), then bilinear upsampling to the input resolution.

With ``range_pass_pixels`` the passes before the last, whose depth only sets the next pass's range,
match on a coarser grid than the last one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F

from mvsa.camera import resize_intrinsics
from mvsa.config import MVSAInputError
from mvsa.depth_range import depth_planes, heuristic_depth_range, refine_depth_range
from mvsa.inputs import images_channels_first
from mvsa.numba_kernels import compiled_or_none
from mvsa.prediction import MVSAPrediction
from mvsa.planesweep_topk import SweepBuffers, mean_top_k, mean_top_k_with_terms
from mvsa.sweep_brightness import brightness_gains, unambiguous_matches, with_gains

__all__ = ["PlaneSweepConfig", "PlaneSweep", "PlaneSweepInputError"]


class PlaneSweepInputError(MVSAInputError):
    """Inputs of the wrong shape, type or value (an MVSAInputError: one ``except`` for both models)."""


@dataclass
class PlaneSweepConfig:
    """Settings of the classical plane sweep."""

    num_planes: int = 64
    """Depth hypotheses per pass (log-spaced, as the network's cost volume)."""
    max_working_pixels: int = 160 * 120
    """Matching runs on a grid of at most this many pixels (aspect kept; default: the network's
    160x120 matching grid of a 640x480 image); depth is upsampled to the input size after."""
    patch_size: int = 7
    """Side of the square NCC window on the working grid (odd)."""
    top_k: int = 3
    """Average of the ``top_k`` best source NCCs per pixel and plane (robust to occlusion)."""
    min_seen: int = 0
    """0: an unseen source (plane point behind it or outside its image) is one of the ``top_k`` with NCC -1.
    1 <= min_seen < top_k: the mean of the best ``top_k`` among the sources that see the point, over at least
    ``min_seen`` of them (-1 for each missing one): points that only ``min_seen`` sources see can still match."""
    backend: Literal["auto", "numba", "torch"] = "auto"
    """auto: the fused numba kernel (mvsa.planesweep_fused) where numba is installed, else PyTorch, one
    plane at a time (a few [sources, h, w] buffers); both give the same scores to float32 rounding."""
    variance_eps: float = 1e-4
    """Floor on patch intensity variance (intensities in [0, 1]); flat patches give NCC ~ 0."""
    mean_weight: float = 0.0
    """Each source's NCC less ``mean_weight * min(|window mean difference| / mean_tolerance, 1)`` (0: plain NCC).
    NCC ignores a patch's brightness, so on a row of uniform facets any edge matches any other; under constant
    exposure a matching patch also keeps its brightness. Each pass but the last measures every source's exposure
    gain (``mvsa.sweep_brightness``) and the next divides it out; a single pass takes the views' exposure as equal."""
    mean_tolerance: float = 0.02
    """Window-mean difference (intensities in [0, 1]) at which the mean term reaches its weight."""
    mean_contrast: float | None = None
    """The term's weight at a pixel is ``mean_weight * c / (c + v)`` with ``v`` the variance of its reference window
    and ``c`` this (None: ``mean_weight`` everywhere): NCC alone decides where a window has texture."""
    range_pass_pixels: int | None = None
    """The passes before the last, which only narrow the depth range of the next, match on a grid of at most this
    many pixels (None: ``max_working_pixels``, as every pass). Their ``outputs`` entries are on that grid."""


def _as_float_images(images: torch.Tensor, name: str) -> torch.Tensor:
    if images.dtype == torch.uint8:
        return images.float() / 255.0
    if not torch.is_floating_point(images):
        raise PlaneSweepInputError(f"{name} must be uint8 or float in [0, 1], got {images.dtype}")
    if not torch.isfinite(images).all():
        raise PlaneSweepInputError(f"{name} contains NaN or inf values")
    return images.float()


def _grey(images: torch.Tensor) -> torch.Tensor:
    """[..., 3, H, W] RGB in [0, 1] -> [..., 1, H, W] luma."""
    weights = torch.tensor([0.299, 0.587, 0.114], dtype=images.dtype, device=images.device)
    return (images * weights.view(3, 1, 1)).sum(dim=-3, keepdim=True)


def _working_size(height: int, width: int, max_pixels: int) -> tuple[int, int]:
    if height * width <= max_pixels:
        return height, width
    factor = math.sqrt(max_pixels / (height * width))
    return max(8, int(round(height * factor))), max(8, int(round(width * factor)))


def _resize(images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """[N, C, H, W] -> [N, C, h, w], antialiased when shrinking."""
    if tuple(images.shape[-2:]) == tuple(size):
        return images
    return F.interpolate(images, size=size, mode="bilinear", align_corners=False, antialias=True)


def _box_sum(x: torch.Tensor, size: int) -> torch.Tensor:
    """Sum over ``size`` x ``size`` windows of [N, C, H, W] (zero outside), same size.

    Two cumulative sums: ~5x faster than ``avg_pool2d`` on CPU for the 7x7 windows used here.
    """
    pad = size // 2
    c = F.pad(x, (pad + 1, pad)).cumsum(-1)
    x = c[..., size:] - c[..., :-size]
    c = F.pad(x, (0, 0, pad + 1, pad)).cumsum(-2)
    return c[..., size:, :] - c[..., :-size, :]


class PlaneSweep:
    """Classical NCC plane sweep with the ``MVSA.predict`` signature (no weights, no training)."""

    def __init__(self, config: PlaneSweepConfig | None = None):
        self.config = config or PlaneSweepConfig()
        if self.config.patch_size % 2 != 1 or self.config.patch_size < 1:
            raise PlaneSweepInputError(f"patch_size must be odd, got {self.config.patch_size}")
        if self.config.num_planes < 3:
            raise PlaneSweepInputError(f"num_planes must be >= 3, got {self.config.num_planes}")
        if self.config.min_seen != 0 and not 1 <= self.config.min_seen < self.config.top_k:
            raise PlaneSweepInputError(f"min_seen must be 0 (off) or in [1, top_k = {self.config.top_k}), "
                                       f"got {self.config.min_seen}")
        for name in ("max_working_pixels", "range_pass_pixels"):
            pixels = getattr(self.config, name)
            if pixels is not None and pixels < 1:
                raise PlaneSweepInputError(f"{name} must be a positive number of pixels, got {pixels}")
        cfg = self.config
        if not (math.isfinite(cfg.mean_weight) and cfg.mean_weight >= 0):
            raise PlaneSweepInputError(f"mean_weight must be >= 0 (0: plain NCC), got {cfg.mean_weight}")
        if not (math.isfinite(cfg.mean_tolerance) and cfg.mean_tolerance > 0):
            raise PlaneSweepInputError(f"mean_tolerance must be > 0 (an intensity step), got {cfg.mean_tolerance}")
        if cfg.mean_contrast is not None and not (math.isfinite(cfg.mean_contrast) and cfg.mean_contrast > 0):
            raise PlaneSweepInputError(f"mean_contrast must be > 0 (a variance) or None, got {cfg.mean_contrast}")

    # ------------------------------------------------------------------ input handling

    @staticmethod
    def _batch_inputs(ref_image, src_images, K, ref_world_T_cam, src_world_T_cam, src_K):
        # [B, 3, H, W], [B, M, 3, H, W] from either layout, as MVSA.predict takes them
        ref_image, src_images, unbatched = images_channels_first(ref_image, src_images, PlaneSweepInputError)
        batch, _, height, width = ref_image.shape
        num_src = src_images.shape[1]

        def batched(x: torch.Tensor, shape: tuple[int, ...], name: str) -> torch.Tensor:
            x = torch.as_tensor(x)
            if not torch.is_floating_point(x):
                x = x.double()
            while x.dim() < len(shape):
                x = x.unsqueeze(0)
            if x.shape[-2:] == (4, 4) and shape[-1] == 3:
                x = x[..., :3, :3]
            try:
                x = x.expand(*shape)
            except RuntimeError:
                raise PlaneSweepInputError(
                    f"{name} must broadcast to {list(shape)}, got {list(x.shape)}"
                ) from None
            if not torch.isfinite(x).all():
                raise PlaneSweepInputError(f"{name} contains NaN or inf values")
            return x.to(torch.float64)

        K = batched(K, (batch, 3, 3), "K")
        src_K = K.unsqueeze(1).expand(batch, num_src, 3, 3) if src_K is None else src_K
        src_K = batched(src_K, (batch, num_src, 3, 3), "src_K")
        ref_pose = batched(ref_world_T_cam, (batch, 4, 4), "ref_world_T_cam")
        src_pose = batched(src_world_T_cam, (batch, num_src, 4, 4), "src_world_T_cam")
        return ref_image, src_images, K, src_K, ref_pose, src_pose, (height, width), unbatched

    # ------------------------------------------------------------------ one pass

    def _scores(
        self,
        ref_grey: torch.Tensor,  # [B, 1, h, w]
        src_grey: torch.Tensor,  # [B, M, 1, h, w]
        K_w: torch.Tensor,  # [B, 3, 3] reference intrinsics on the working grid, float64
        src_KR_t: tuple[torch.Tensor, torch.Tensor],  # [B, M, 3, 3], [B, M, 3], float64
        planes: torch.Tensor,  # [B, D]
        normals: torch.Tensor | None = None,  # [B, 3] unit plane normals in the reference camera frame
        first_row: int = 0,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Aggregated NCC [B, D, h, w] of every plane, one plane at a time: the buffers are a few [M, h, w] arrays
        reused for every plane (a chunk of planes at once cost GBs of fresh pages per chunk). ``planes``: the
        fronto-parallel planes' depths, or with ``normals`` the planes ``normal . X = planes[d]`` (see
        ``_plane_warps``). With ``mean_weight`` the scores include the window-mean term (they rank the planes), and
        the second tensor is the same sources' NCC without it; else None. Rows above ``first_row`` are not swept
        (score -1, as where no source sees the point; the ground sweep's rows above the horizon)."""
        cfg = self.config
        batch, num_src = src_grey.shape[:2]
        height, width = ref_grey.shape[-2:]
        src_hw = tuple(src_grey.shape[-2:])  # the same grid, or the reference is a crop of it
        num_planes = planes.shape[1]
        top_k = min(cfg.top_k, num_src)
        size = cfg.patch_size

        # window means of the reference (border windows are normalised by their pixel count)
        count = _box_sum(torch.ones(1, 1, height, width), size)[0, 0]  # [h, w]
        mean_r = _box_sum(ref_grey, size)[:, 0] / count  # [B, h, w]
        var_r = (_box_sum(ref_grey * ref_grey, size)[:, 0] / count - mean_r**2).clamp_min(0)
        mean_weights = None  # [B, h, w] the window-mean term's weight at each pixel
        if cfg.mean_weight > 0:
            mean_weights = torch.full_like(var_r, cfg.mean_weight)
            if cfg.mean_contrast is not None:
                mean_weights = mean_weights * cfg.mean_contrast / (cfg.mean_contrast + var_r)
        var_r = var_r + cfg.variance_eps
        inv_count = 1.0 / count
        if first_row > 0:  # the rows from first_row on, with the full grid's window statistics
            ref_grey, mean_r, var_r, inv_count = (ref_grey[..., first_row:, :], mean_r[:, first_row:],
                                                  var_r[:, first_row:], inv_count[first_row:])
            mean_weights = None if mean_weights is None else mean_weights[:, first_row:]
            K_w = K_w.clone()
            K_w[:, 1, 2] -= first_row  # +0.5 pixel centres: row i of the crop is row i + first_row
            height -= first_row

        scores = torch.empty(batch, num_planes, height, width)
        plain = torch.empty(batch, num_planes, height, width) if cfg.mean_weight > 0 else None
        kernel = _fused_kernel() if cfg.backend != "torch" else None
        if cfg.backend == "numba" and kernel is None:
            raise PlaneSweepInputError("backend='numba' but numba is not installed or its kernel does not compile here")
        if kernel is not None:
            for b in range(batch):
                cols, rows, _, _ = _plane_warps(K_w[b], src_KR_t[0][b], src_KR_t[1][b], planes[b], height, width,
                                                grid_units=False, normal=None if normals is None else normals[b],
                                                src_hw=src_hw)
                kernel(src_grey[b, :, 0].contiguous().numpy(), ref_grey[b, 0].contiguous().numpy(),
                       mean_r[b].double().numpy(), var_r[b].double().numpy(), inv_count.double().numpy(),
                       cols.numpy(), rows.numpy(), top_k, size, cfg.variance_eps, _numba_threads(), scores[b].numpy(),
                       cfg.min_seen, (mean_weights[b].double() if plain is not None else torch.empty(0, 0)).numpy(),
                       cfg.mean_tolerance, (plain[b] if plain is not None else torch.empty(0, 0, 0)).numpy())
            return _rows_from(first_row, scores, plain)
        buffers = SweepBuffers(num_src, height, width, top_k)
        for b in range(batch):
            cols, rows, in_front, inside = _plane_warps(
                K_w[b], src_KR_t[0][b], src_KR_t[1][b], planes[b], height, width,
                normal=None if normals is None else normals[b], src_hw=src_hw)
            src = src_grey[b].contiguous()  # [M, 1, h, w]
            ref = ref_grey[b, 0]  # [h, w]
            for d in range(num_planes):
                ncc = self._plane_ncc(
                    src, ref, mean_r[b], var_r[b], inv_count, cols[d], rows[d], bool(in_front[d]),
                    bool(inside[d]), buffers, None if mean_weights is None else mean_weights[b])  # [M, h, w]
                if plain is None:
                    mean_top_k(ncc, top_k, scores[b, d], buffers, cfg.min_seen)
                else:
                    mean_top_k_with_terms(ncc, buffers.sums[0], top_k, scores[b, d], plain[b, d], cfg.min_seen)
        return _rows_from(first_row, scores, plain)

    def _plane_ncc(self, src, ref, mean_r, var_r, inv_count, cols, rows, in_front: bool, inside: bool,
                   buf: "SweepBuffers", mean_weights: torch.Tensor | None = None) -> torch.Tensor:
        """NCC [M, h, w] of every source warped by one plane (-1 where the plane point is not seen), less the
        window-mean term with ``mean_weights`` [h, w] (the term is left in ``buf.sums[0]``, 0 where not seen)."""
        import cv2

        cfg = self.config
        height, width = ref.shape
        # homogeneous source pixels p = (column part) + (row part), [M, h, w] per coordinate
        p = buf.p
        torch.add(cols.unsqueeze(-2), rows.unsqueeze(-1), out=p)  # [M, 3, h, w]
        z = p[:, 2]
        if not in_front:  # some plane point is behind a source: sample its un-divided p (masked below)
            behind = z <= 1e-6
            z.masked_fill_(behind, 1.0)
        grid = buf.grid  # [M, h, w, 2] in grid_sample units (pixel edges at -1 / +1)
        torch.div(p[:, 0], z, out=grid[..., 0])
        torch.div(p[:, 1], z, out=grid[..., 1])
        grid.sub_(1.0)
        if not in_front:
            grid.clamp_(-2.0, 2.0)
        warped = F.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=False)[:, 0]
        torch.mul(warped, warped, out=buf.products[0])
        torch.mul(warped, ref, out=buf.products[1])
        # window sums (zero outside the image, as _box_sum): OpenCV's running sums, [3, M, h, w]
        sums_np, warped_np, products_np = buf.sums.numpy(), warped.numpy(), buf.products.numpy()
        for m in range(warped.shape[0]):
            for src_np, dst_np in ((warped_np[m], sums_np[0, m]), (products_np[0, m], sums_np[1, m]),
                                   (products_np[1, m], sums_np[2, m])):
                cv2.boxFilter(src_np, -1, (cfg.patch_size, cfg.patch_size), dst=dst_np, normalize=False,
                              borderType=cv2.BORDER_CONSTANT)
        mean_s, var_s, ncc = buf.sums.unbind(0)
        mean_s.mul_(inv_count)
        var_s.mul_(inv_count).addcmul_(mean_s, mean_s, value=-1.0).clamp_min_(0).add_(cfg.variance_eps)
        ncc.mul_(inv_count).addcmul_(mean_s, mean_r, value=-1.0).div_(var_s.mul_(var_r).sqrt_())
        if mean_weights is not None:
            term = mean_s.sub_(mean_r).abs_().div_(cfg.mean_tolerance).clamp_max_(1.0).mul_(mean_weights)
            torch.minimum(term, ncc + 0.999, out=term)  # a seen source stays above -1, the mark of an unseen one
            ncc.sub_(term)
        if not inside:
            outside = torch.gt(grid.abs_().amax(-1), 1.0, out=buf.outside)
            if not in_front:
                outside |= behind
            ncc.masked_fill_(outside, -1.0)
            if mean_weights is not None:
                term.masked_fill_(outside, 0.0)
        return ncc

    @staticmethod
    def _winner_take_all(
        scored: torch.Tensor | tuple[torch.Tensor, torch.Tensor | None], planes: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Best plane per pixel with parabolic sub-plane refinement: (depth, score) [B, h, w]. ``scored``: the
        scores [B, D, h, w], or what ``_scores`` returns: the best plane by its scores, the score reported without
        the window-mean term where it has one."""
        scores, plain = scored if isinstance(scored, tuple) else (scored, None)
        num_planes = scores.shape[1]
        best_score, best = scores.max(dim=1)  # [B, h, w]
        lo = (best - 1).clamp_min(0)
        hi = (best + 1).clamp_max(num_planes - 1)
        s_lo = scores.gather(1, lo.unsqueeze(1)).squeeze(1)
        s_hi = scores.gather(1, hi.unsqueeze(1)).squeeze(1)
        curvature = s_lo - 2.0 * best_score + s_hi
        interior = (best > 0) & (best < num_planes - 1) & (curvature < 0)
        offset = 0.5 * (s_lo - s_hi) / torch.where(interior, curvature, -torch.ones_like(curvature))
        offset = torch.where(interior, offset.clamp(-0.5, 0.5), torch.zeros_like(offset))
        log_lo = torch.log(planes[:, 0]).view(-1, 1, 1)
        log_step = (torch.log(planes[:, -1] / planes[:, 0]) / (num_planes - 1)).view(-1, 1, 1)
        depth = torch.exp(log_lo + (best.to(log_lo.dtype) + offset.to(log_lo.dtype)) * log_step)
        if plain is not None:
            best_score = plain.gather(1, best.unsqueeze(1)).squeeze(1)
        return depth.float(), best_score

    # ------------------------------------------------------------------ the interface

    @torch.no_grad()
    def predict(
        self,
        ref_image: torch.Tensor,
        src_images: torch.Tensor,
        K: torch.Tensor,
        ref_world_T_cam: torch.Tensor,
        src_world_T_cam: torch.Tensor,
        depth_range: tuple | None = None,
        num_refinements: int = 1,
        src_K: torch.Tensor | None = None,
    ) -> MVSAPrediction:
        """Depth of each reference image from its source views (same contract as ``MVSA.predict``).

        Args:
            ref_image: [B, 3, H, W] or [3, H, W], or channels-last [B, H, W, 3] or [H, W, 3]
                (imageio / PIL / OpenCV after BGR -> RGB); NumPy or torch, uint8 or float in [0, 1].
            src_images: [B, M, 3, H, W] or [M, 3, H, W], or channels-last [B, M, H, W, 3] or
                [M, H, W, 3]; same size as the reference.
            K: [B, 3, 3] or [3, 3] reference intrinsics at (H, W), +0.5 pixel centres.
            ref_world_T_cam: [B, 4, 4] or [4, 4] camera-to-world, OpenCV frame.
            src_world_T_cam: [B, M, 4, 4] or [M, 4, 4].
            depth_range: optional ``(min, max)`` (floats or [B] tensors) used as is for the
                first pass instead of the pose heuristic.
            num_refinements: cascade passes after the first (official test time: 1).
            src_K: [B, M, 3, 3] or [M, 3, 3] source intrinsics (default: ``K`` for all).

        Returns:
            MVSAPrediction with ``depth`` [B, H, W] (input resolution; [H, W] for unbatched
            inputs, as ``MVSA.predict``), ``sky = None``, the range of
            every pass and per pass ``depth_bhw`` / ``score_bhw`` (that pass's working grid: with
            ``range_pass_pixels`` all but the last are coarser; the score is the aggregated NCC of the
            chosen plane, in [-1, 1]) and ``depth_planes_bd``.
        """
        cfg = self.config
        ref_image, src_images, K, src_K, ref_pose, src_pose, (H, W), unbatched = self._batch_inputs(
            ref_image, src_images, K, ref_world_T_cam, src_world_T_cam, src_K
        )
        if num_refinements < 0:
            raise PlaneSweepInputError(f"num_refinements must be >= 0, got {num_refinements}")
        batch, num_src = src_images.shape[:2]
        ref_image = _as_float_images(ref_image.cpu(), "ref_image")
        src_images = _as_float_images(src_images.cpu(), "src_images")
        K, src_K, ref_pose, src_pose = (x.cpu() for x in (K, src_K, ref_pose, src_pose))

        centres = src_pose[..., :3, 3] - ref_pose[:, None, :3, 3]  # [B, M, 3]
        scale = 1.0 + ref_pose[:, None, :3, 3].norm(dim=-1)
        if (centres.norm(dim=-1) <= 1e-9 * scale).all(dim=1).any():
            raise PlaneSweepInputError(
                "every source camera sits at the reference camera centre: a plane sweep needs "
                "distinct camera centres (a baseline)"
            )
        # pass-1 range: the caller's, or the official pose heuristic at the input resolution
        if depth_range is None:
            min_d, max_d = heuristic_depth_range(
                ref_pose, torch.linalg.inv(src_pose), src_K[:, 0, 0, 0], W
            )
        else:
            lo, hi = depth_range
            min_d = torch.as_tensor(lo, dtype=torch.float64).reshape(-1).expand(batch)
            max_d = torch.as_tensor(hi, dtype=torch.float64).reshape(-1).expand(batch)
            min_d, max_d = min_d.reshape(-1, 1, 1, 1), max_d.reshape(-1, 1, 1, 1)
        if not (torch.isfinite(min_d).all() and torch.isfinite(max_d).all()):
            raise PlaneSweepInputError("the depth range is not finite (coincident camera centres?)")
        if not ((min_d > 0).all() and (max_d > min_d).all()):
            raise PlaneSweepInputError(
                f"depth range must satisfy 0 < min < max, got min={min_d.flatten().tolist()} "
                f"max={max_d.flatten().tolist()} (do the sources have distinct camera centres?)"
            )

        grids = pass_grids(ref_image, src_images, K, src_K, ref_pose, src_pose, cfg, num_refinements)

        depth_ranges: list[tuple[torch.Tensor, torch.Tensor]] = []
        outputs: list[dict[str, torch.Tensor]] = []
        depth_w = score = None
        for pass_index, grid in enumerate(grids):
            if pass_index > 0:
                min_d, max_d = refine_depth_range(depth_w.unsqueeze(1).double(), min_d, max_d)
                if cfg.mean_weight > 0:  # the mean term compares brightness: take out the exposure changes first
                    grid = with_gains(grid, brightness_gains(grids[pass_index - 1], depth_w, reliable))
            ref_grey, src_grey, K_w, src_KR_t = grid
            planes = depth_planes(min_d, max_d, cfg.num_planes)  # [B, D]
            scored = self._scores(ref_grey, src_grey, K_w, src_KR_t, planes)
            depth_w, score = self._winner_take_all(scored, planes)
            if cfg.mean_weight > 0 and pass_index + 1 < len(grids):
                reliable = unambiguous_matches(scored[0], score)
            del scored
            depth_ranges.append((min_d.reshape(-1).float(), max_d.reshape(-1).float()))
            outputs.append(
                {"depth_bhw": depth_w, "score_bhw": score, "depth_planes_bd": planes.float()}
            )

        depth = depth_w
        h, w = depth_w.shape[-2:]
        if (h, w) != (H, W):
            log_depth = F.interpolate(
                torch.log(depth_w).unsqueeze(1), size=(H, W), mode="bilinear", align_corners=False
            )
            depth = torch.exp(log_depth).squeeze(1)
        if unbatched:  # as MVSA.predict: unbatched inputs give a [H, W] depth map
            depth = depth[0]
        return MVSAPrediction(depth=depth, sky=None, depth_ranges=depth_ranges, outputs=outputs)


def _rows_from(first_row: int, *scores: torch.Tensor | None) -> tuple[torch.Tensor | None, ...]:
    """Scores [B, D, h - first_row, w] of the rows from ``first_row`` on, padded back to [B, D, h, w] with -1."""
    if first_row == 0:
        return scores
    return tuple(None if x is None else F.pad(x, (0, 0, first_row, 0), value=-1.0) for x in scores)


def working_inputs(
    ref_image: torch.Tensor,  # [B, 3, H, W] float in [0, 1]
    src_images: torch.Tensor,  # [B, M, 3, H, W]
    K: torch.Tensor,  # [B, 3, 3] at (H, W), float64
    src_K: torch.Tensor,  # [B, M, 3, 3] at (H, W), float64
    ref_pose: torch.Tensor,  # [B, 4, 4] world_T_cam, float64
    src_pose: torch.Tensor,  # [B, M, 4, 4]
    max_pixels: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
    """A sweep's working grid: grey reference [B, 1, h, w] and sources [B, M, 1, h, w], the reference K
    [B, 3, 3] at (h, w) and the sources' (K_src R [B, M, 3, 3], K_src t [B, M, 3]) of source_T_ref at (h, w)."""
    batch, num_src, _, H, W = src_images.shape
    h, w = _working_size(H, W, max_pixels)
    ref_grey = _resize(_grey(ref_image), (h, w))
    src_grey = _resize(_grey(src_images).flatten(0, 1), (h, w)).view(batch, num_src, 1, h, w)
    K_w = resize_intrinsics(K, (H, W), (h, w))
    src_K_w = resize_intrinsics(src_K, (H, W), (h, w))
    src_T_ref = torch.linalg.inv(src_pose) @ ref_pose.unsqueeze(1)  # [B, M, 4, 4]
    KR = src_K_w @ src_T_ref[..., :3, :3]
    Kt = (src_K_w @ src_T_ref[..., :3, 3:]).squeeze(-1)
    return ref_grey, src_grey, K_w, (KR, Kt)


def pass_grids(ref_image, src_images, K, src_K, ref_pose, src_pose, config: PlaneSweepConfig,
               num_refinements: int) -> list[tuple]:
    """:func:`working_inputs` of each of the ``num_refinements + 1`` passes: ``config.range_pass_pixels`` for all
    but the last, whose depth is the result, ``config.max_working_pixels`` for that one (one grid computed once
    where they are the same)."""
    fine = working_inputs(ref_image, src_images, K, src_K, ref_pose, src_pose, config.max_working_pixels)
    coarse = fine
    if num_refinements > 0 and config.range_pass_pixels is not None:
        coarse = working_inputs(ref_image, src_images, K, src_K, ref_pose, src_pose, config.range_pass_pixels)
    return [coarse] * num_refinements + [fine]


def _plane_warps(
    K_w: torch.Tensor,  # [3, 3] reference intrinsics on the working grid (+0.5 centres), float64
    KR: torch.Tensor,  # [M, 3, 3] K_src R (source from reference), float64
    Kt: torch.Tensor,  # [M, 3] K_src t, float64
    planes: torch.Tensor,  # [D]
    height: int,
    width: int,
    grid_units: bool = True,
    normal: torch.Tensor | None = None,  # [3] unit normal in the reference camera frame (None: fronto-parallel)
    src_hw: tuple[int, int] | None = None,  # the sources' grid (None: the reference's, (height, width))
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The plane-induced mapping p_src ~ K_src (d R ray + t) of every plane and source, split into a
    column part [D, M, 3, w] and a row part [D, M, 3, h] (float32) whose sum at (row, column) is the
    homogeneous source pixel, x and y scaled by 2 / the source grid's width and height so that x/z - 1, y/z - 1
    are grid_sample coordinates: a ray is affine in the pixel centre (K^-1 [u, v, 1]), so no [h, w] arrays are
    needed. A reference grid other than the sources' (a crop, with K_w's principal point moved) is fine.

    Also, per plane, whether every pixel's plane point is certainly in front of every source
    (z > 1e-6, checked at the image corners: z is affine in (u, v)) and, if so, whether every pixel
    certainly lands inside every source (the warp maps the image rectangle onto the quadrilateral
    of its corners' images), with margins that cover float32 rounding of the per-pixel values.

    With ``normal`` n, plane d is ``{X : n . X = planes[d]}`` (reference camera frame): the point of ray r is
    X = planes[d] r / (n . r) and p ~ planes[d] K_src R r + (n . r) K_src t, still affine in the pixel; pixels
    whose ray misses the plane (n . r <= 0) are not masked here (the caller's job).
    """
    f64 = torch.float64
    H = KR.to(f64) @ torch.linalg.inv(K_w.to(f64))  # [M, 3, 3]: p = d H [u, v, 1] + Kt
    d = planes.to(f64).view(-1, 1, 1, 1)  # [D, 1, 1, 1]
    src_h, src_w = src_hw or (height, width)
    scale = torch.tensor([2.0 / src_w, 2.0 / src_h, 1.0], dtype=f64).view(1, 1, 3, 1)
    u = torch.arange(width, dtype=f64) + 0.5  # pixel centres
    v = torch.arange(height, dtype=f64) + 0.5
    cols = d * H[None, :, :, 0:1] * u * scale  # [D, M, 3, w]
    if normal is None:
        rows = (d * (H[None, :, :, 1:2] * v + H[None, :, :, 2:3]) + Kt.to(f64)[None, :, :, None]) * scale  # [D, M, 3, h]
    else:  # n . r = m . [u, v, 1] with m = n^T K^-1: the translation term scales with it
        m = normal.to(f64) @ torch.linalg.inv(K_w.to(f64))  # [3]
        kt = Kt.to(f64)[None, :, :, None]  # [1, M, 3, 1]
        cols = cols + kt * (m[0] * u) * scale
        rows = (d * (H[None, :, :, 1:2] * v + H[None, :, :, 2:3]) + kt * (m[1] * v + m[2])) * scale

    corners = cols[..., [0, -1, 0, -1]] + rows[..., [0, 0, -1, -1]]  # [D, M, 3, 4]
    magnitude = cols.abs().amax(-1) + rows.abs().amax(-1)  # [D, M, 3]: bounds the rounding of a sum
    z = corners[:, :, 2]  # [D, M, 4]
    in_front = (z > 1e-6 + 1e-5 * magnitude[:, :, 2:3]).flatten(1).all(1)  # [D]
    safe_z = torch.where(z > 0, z, torch.ones_like(z))
    g = corners[:, :, :2] / safe_z[:, :, None] - 1.0  # [D, M, 2, 4]
    margin = 1e-4 + 1e-5 * (magnitude[:, :, :2] / safe_z.amin(-1, keepdim=True)).unsqueeze(-1)
    inside = in_front & (g.abs() + margin < 1.0).flatten(1).all(1)
    if not grid_units:  # pixel units, float64, for the fused kernel
        unscale = 1.0 / scale[:, :, :, 0, None]
        return (cols * unscale).contiguous(), (rows * unscale).contiguous(), in_front, inside
    return cols.float().contiguous(), rows.float().contiguous(), in_front, inside


def _numba_threads() -> int:
    """As many numba threads as torch uses (set_num_threads / OMP_NUM_THREADS), at most numba's pool."""
    import numba

    threads = max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(threads)
    return threads


@compiled_or_none
def _fused_kernel():
    """The numba kernel (mvsa.planesweep_fused) when numba imports and compiles here, else None."""
    import numpy as np

    from mvsa.planesweep_fused import sweep_scores

    ones = np.ones((8, 8))
    sweep_scores(np.zeros((1, 8, 8), np.float32), np.zeros((8, 8), np.float32), ones, ones, ones,
                 np.ones((1, 1, 3, 8)), np.ones((1, 1, 3, 8)), 1, 3, 1e-4, 1, np.empty((1, 8, 8), np.float32),
                 0, np.empty((0, 0)), 1.0, np.empty((0, 0, 0), np.float32))
    return sweep_scores
