"""Plane-sweep cost volumes of MVSAnywhere: the hero view-agnostic metadata MLP and the dot volume.

Both sweep ``D`` log-spaced fronto-parallel planes of the reference camera, warp every source
view's matching features onto each plane (bilinear ``grid_sample``, zero padding, pixel centres at
``+0.5``) and reduce over sources:

- ``DotCostVolume``: the mean over sources of the masked feature dot product;
- ``ViewAgnosticCostVolume`` (hero): an MLP 46 -> 32 -> 32 -> 2 on a per-source vector of
  features and metadata; its two outputs are a score and a weight, the weights are soft-maxed
  over sources and the scores summed with them, so any number of sources works.

The official code loops over planes and sources with many small ops. Here planes are processed
in chunks: all sources and several planes are warped with one ``grid_sample`` (planes stacked
along the output height); the hero MLP's first layer is split into a per-pixel, a
per-(source, plane) and a per-sample part, and its layers are GEMMs over the chunk's samples.
The arithmetic is the same, so results agree to float rounding.

Submodule and buffer names follow the official state dict: ``linear_ramp_1d11``,
``backprojector.pix_coords_13N``, ``projector.eps`` and ``mlp.net.{0,2,4}``.

Longer than our ~450-line rule on purpose: the two volumes share the chunked sweep, the warping and
the thread pool; splitting them would put one algorithm in two files.
"""

from __future__ import annotations

import threading

import torch
import torch.nn.functional as F
from torch import nn

from mvsa.camera import pixel_grid
from mvsa.depth_range import depth_planes as make_depth_planes

# Per-source MLP input of the hero volume, in the official channel order (46 for C = 16).
HERO_INPUT_CHANNELS = (
    "src_feats[C]",
    "cur_feats[C]",
    "mask",
    "(src_depth - min) / max",
    "(plane_depth - min) / max",
    "masked dot product",
    "ray angle cosine",
    "cur_ray[3]",
    "src_ray[3]",
    "pose_distance / max",
    "rotation_measure",
    "translation / max",
)


def hero_input_channels(feature_dims: int = 16) -> int:
    return 2 * feature_dims + 1 + 1 + 1 + 1 + 1 + 3 + 3 + 3


def homogeneous_pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Homogeneous pixel centres [1, 3, H*W] (rows u, v, 1; x fastest): ``mvsa.camera.pixel_grid``
    in the layout of the official ``backprojector.pix_coords_13N`` buffer."""
    uv = pixel_grid(height, width, dtype=dtype, device=device).reshape(height * width, 2).T  # [2, H*W]
    return torch.cat((uv, torch.ones_like(uv[:1])))[None]  # [1, 3, H*W]


class BackprojectDepth(nn.Module):
    """Holds the matching-grid pixel centres (``pix_coords_13N``) and backprojects depths."""

    def __init__(self, height: int, width: int) -> None:
        super().__init__()
        self.height = height
        self.width = width
        self.register_buffer("pix_coords_13N", homogeneous_pixel_grid(height, width))
        self._other: dict[tuple, torch.Tensor] = {}

    def reset_buffers(self) -> None:
        self.pix_coords_13N = homogeneous_pixel_grid(self.height, self.width, device=self.pix_coords_13N.device)
        self._other.clear()

    def grid(self, height: int, width: int, device, dtype) -> torch.Tensor:
        """Pixel grid for a feature map of this size (recomputed when it is not the stored one)."""
        if (height, width) == (self.height, self.width) and self.pix_coords_13N.device == torch.device(device):
            return self.pix_coords_13N.to(dtype)
        key = (height, width, str(device), dtype)
        if key not in self._other:
            self._other = {key: homogeneous_pixel_grid(height, width, device=device, dtype=dtype)}
        return self._other[key]

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # The grid is a function of the resolution only. A checkpoint made at another resolution
        # (or the official 120x160 one in a model built for 384x512) keeps this model's grid.
        key = prefix + "pix_coords_13N"
        if key in state_dict and state_dict[key].shape != self.pix_coords_13N.shape:
            state_dict[key] = self.pix_coords_13N.detach().clone()
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, depth_b1hw: torch.Tensor, invK_b44: torch.Tensor) -> torch.Tensor:
        """Camera points [B, 4, H*W] at the given depths (homogeneous)."""
        h, w = depth_b1hw.shape[-2:]
        rays = invK_b44[:, :3, :3] @ self.grid(h, w, depth_b1hw.device, depth_b1hw.dtype)
        points = depth_b1hw.flatten(2) * rays
        return torch.cat([points, torch.ones_like(points[:, :1])], dim=1)


class Project3D(nn.Module):
    """Pinhole projection with the official guard: depth ``z + eps``, no division when |z| <= eps."""

    def __init__(self, eps: float = 1e-8) -> None:
        super().__init__()
        self.register_buffer("eps", torch.tensor(eps).view(1, 1, 1))

    def reset_buffers(self) -> None:
        self.eps = torch.tensor(1e-8, device=self.eps.device).view(1, 1, 1)

    def divide(self, cam_xyz: torch.Tensor, dim: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(u, v, depth) from camera-frame points stacked along ``dim`` (depth includes eps)."""
        x, y, z = cam_xyz.unbind(dim)
        eps = self.eps.reshape(()).to(z.dtype)
        depth = z + eps
        scale = torch.where(z.abs() > eps, 1.0 / depth, torch.ones_like(depth))
        return x * scale, y * scale, depth

    def forward(self, points_b4N: torch.Tensor, K_b44: torch.Tensor, cam_T_world_b44: torch.Tensor) -> torch.Tensor:
        cam = (K_b44 @ cam_T_world_b44)[:, :3] @ points_b4N
        u, v, depth = self.divide(cam, dim=1)
        return torch.stack([u, v, depth], dim=1)


def _fused_linear_available() -> bool:
    try:
        x = torch.ones(2, 3)
        torch.ops.mkldnn._linear_pointwise(x, torch.ones(4, 3), torch.zeros(4), "leaky_relu", [0.01], "")
        return True
    except (AttributeError, RuntimeError, NotImplementedError):
        return False


_FUSED_LINEAR: bool | None = None


def linear_leaky_rows(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``leaky_relu(x @ weight.T + bias, 0.01)`` for row-major ``x`` [S, C_in] -> [S, C_out].

    On CPU (fp32, no autograd) this is oneDNN's fused linear + activation, about twice as fast
    as MKL's GEMM followed by a separate activation pass for these narrow layers (32 wide, 65k
    rows); elsewhere the two plain ops. Results agree to float rounding.
    """
    global _FUSED_LINEAR
    if (
        x.device.type == "cpu" and x.dtype == torch.float32 and not torch.is_grad_enabled()
        and not torch.is_autocast_enabled("cpu")
    ):
        if _FUSED_LINEAR is None:
            _FUSED_LINEAR = _fused_linear_available()
        if _FUSED_LINEAR:
            return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "leaky_relu", [0.01], "")
    return F.leaky_relu_(F.linear(x, weight, bias), 0.01)


class MLP(nn.Module):
    """Linear / LeakyReLU(0.01) stack without a final activation (``net.0, net.2, net.4``)."""

    def __init__(self, channels: list[int]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for i in range(len(channels) - 1):
            layers.append(nn.Linear(channels[i], channels[i + 1]))
            layers.append(nn.LeakyReLU(inplace=True))
        self.net = nn.Sequential(*layers[:-1])
        self.widths = tuple(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)

    def forward_rows(self, x_sc: torch.Tensor, start_layer: int = 0) -> torch.Tensor:
        """The MLP on a row-major [S, C_in] matrix: [S, C_out]; ``start_layer`` as above."""
        linears = [m for m in self.net if isinstance(m, nn.Linear)]
        h = x_sc
        for i in range(start_layer, len(linears)):
            w, b = linears[i].weight.to(h.dtype), linears[i].bias.to(h.dtype)
            h = linear_leaky_rows(h, w, b) if i < len(linears) - 1 else F.linear(h, w, b)
        return h


def pose_distance(pose_b44: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """DVMVS pose distance of relative poses: (combined, rotation measure, translation norm)."""
    trace = pose_b44[..., :3, :3].diagonal(dim1=-2, dim2=-1).sum(-1)
    r_measure = torch.sqrt(2 * (1 - torch.minimum(torch.ones_like(trace) * 3.0, trace) / 3))
    t_measure = torch.linalg.vector_norm(pose_b44[..., :3, 3], dim=-1)
    return torch.sqrt(t_measure**2 + r_measure**2), r_measure, t_measure


def _normalise3(x: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """``F.normalize(x, dim=0)`` for 3-vectors stacked on dim 0 (elementwise: a reduction over a
    leading dim of size 3 is slow on CPU)."""
    norm = torch.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).clamp_min_(1e-12)
    return torch.div(x, norm, out=out) if out is not None else x / norm


def _normalise_over_sources(x_bk: torch.Tensor) -> torch.Tensor:
    """x / max over sources, leaving all-zero rows as they are (official behaviour)."""
    peak = x_bk.max(dim=1, keepdim=True).values
    peak = torch.where((x_bk == 0).all(dim=1, keepdim=True), torch.ones_like(peak), peak)
    return x_bk / peak


def _run_chunks(sweep, chunks: list[tuple[int, int, int, int]], state: dict, device: torch.device) -> None:
    """Run ``sweep(*chunk, state)`` over all chunks.

    On CPU with several torch threads the chunks are shared out to as many Python threads, each
    running its ops single-threaded (torch releases the GIL inside ops). A sweep is thousands of
    small ops; with intra-op parallelism every one of them ends in an OpenMP barrier, which
    costs ~1 ms as soon as another process holds a core (measured: 120 s instead of 3 s per pass
    on a loaded 2-core machine). Chunks are independent and write disjoint outputs, so results
    do not depend on the thread count.
    """
    workers = torch.get_num_threads() if device.type == "cpu" else 1
    workers = min(workers, len(chunks))
    if workers <= 1:
        for chunk in chunks:
            sweep(*chunk, state)
        return
    grad_enabled, inference = torch.is_grad_enabled(), torch.is_inference_mode_enabled()
    queue = list(reversed(chunks))
    lock = threading.Lock()
    errors: list[BaseException] = []

    def worker() -> None:
        local = {**state, "buffers": {}}  # scratch buffers are per thread
        try:
            with torch.inference_mode(inference), torch.set_grad_enabled(grad_enabled):
                while not errors:
                    with lock:
                        if not queue:
                            return
                        chunk = queue.pop()
                    sweep(*chunk, local)
        except BaseException as e:  # re-raised in the calling thread
            errors.append(e)

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        threads = [threading.Thread(target=worker, name=f"mvsa-sweep-{i}", daemon=True) for i in range(workers)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        torch.set_num_threads(previous)
    if errors:
        raise errors[0]


class CostVolume(nn.Module):
    """Shared plane-sweep machinery. Subclasses reduce the per-source matches of a chunk."""

    returns_mask = False

    def __init__(
        self, matching_height: int, matching_width: int, num_depth_bins: int = 64, max_chunk_samples: int = 1 << 16
    ) -> None:
        super().__init__()
        self.num_depth_bins = num_depth_bins
        self.max_chunk_samples = max_chunk_samples
        """Upper bound on (batch x sources x planes x pixels) processed at once (memory vs speed)."""
        self.register_buffer("linear_ramp_1d11", torch.linspace(0, 1, num_depth_bins).view(1, -1, 1, 1))
        self.backprojector = BackprojectDepth(matching_height, matching_width)
        self.projector = Project3D()

    def reset_buffers(self) -> None:
        dev = self.linear_ramp_1d11.device
        self.linear_ramp_1d11 = torch.linspace(0, 1, self.num_depth_bins, device=dev).view(1, -1, 1, 1)
        self.backprojector.reset_buffers()
        self.projector.reset_buffers()

    def set_matching_size(self, height: int, width: int) -> None:
        """Re-initialise the stored pixel grid for another matching resolution."""
        dev = self.backprojector.pix_coords_13N.device
        self.backprojector.height, self.backprojector.width = height, width
        self.backprojector.pix_coords_13N = homogeneous_pixel_grid(height, width, device=dev)
        self.backprojector._other.clear()

    # -- geometry --------------------------------------------------------------------------

    def _geometry(self, cur_invK, src_K, src_cam_T_cur_cam, height, width, dtype):
        """Reference rays [B, 3, N] (``invK @ pixel``) and source projections [B, K, 3, 4]."""
        pix = self.backprojector.grid(height, width, cur_invK.device, dtype)  # [1, 3, N]
        rays = torch.matmul(cur_invK[:, :3, :3].to(dtype), pix)  # [B, 3, N] camera rays at depth 1
        proj = src_K.to(dtype) @ src_cam_T_cur_cam.to(dtype)  # [B, K, 4, 4]
        return rays, proj[:, :, :3].contiguous()

    def _chunks(self, batch: int, num_src: int, num_pix: int):
        """(plane step, pixel step): chunks of about ``max_chunk_samples`` samples, small enough
        for the per-chunk buffers to stay in cache (the sweep is memory bound)."""
        per_plane = batch * num_src * num_pix
        if per_plane <= self.max_chunk_samples:
            return max(1, min(self.num_depth_bins, self.max_chunk_samples // per_plane)), num_pix
        return 1, max(1, self.max_chunk_samples // (batch * num_src))

    def forward(
        self,
        cur_feats: torch.Tensor,  # [B, C, H, W]
        src_feats: torch.Tensor,  # [B, K, C, H, W]
        src_extrinsics: torch.Tensor,  # [B, K, 4, 4] src_cam_T_cur_cam
        src_poses: torch.Tensor,  # [B, K, 4, 4] cur_cam_T_src_cam
        src_Ks: torch.Tensor,  # [B, K, 4, 4] source matching K
        cur_invK: torch.Tensor,  # [B, 4, 4] reference inverse matching K
        min_depth: torch.Tensor,  # [B, 1, 1, 1]
        max_depth: torch.Tensor,  # [B, 1, 1, 1]
        return_mask: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(cost volume [B, D, H, W], lowest-cost depth [B, H, W], planes [B, D], mask [B, H, W] | None).

        Higher is better: ``lowest_cost`` is the plane depth of the argmax. The mask (hero only,
        as in the official code) is that of the farthest plane: some source sees the point in
        front of it and some source projects it inside its image (2 px margin).
        """
        B, K, C, H, W = src_feats.shape
        if cur_feats.shape != (B, C, H, W):
            raise ValueError(f"cost volume: reference features {tuple(cur_feats.shape)} vs sources {tuple(src_feats.shape)}")
        dtype = cur_feats.dtype
        N = H * W
        D = self.num_depth_bins
        min_b = min_depth.reshape(B).to(dtype)
        max_b = max_depth.reshape(B).to(dtype)
        planes = make_depth_planes(min_b, max_b, D)  # [B, D]

        rays, proj = self._geometry(cur_invK, src_Ks, src_extrinsics, H, W, dtype)
        uv_scale = torch.tensor([1 / W, 1 / H], dtype=dtype, device=cur_feats.device)
        src_flat = src_feats.reshape(B * K, C, H, W)
        state = self._prepare(cur_feats, src_poses, min_b, max_b, rays)

        volume = cur_feats.new_empty(B, D, N)
        mask_out = torch.zeros(B, N, dtype=torch.bool, device=cur_feats.device) if return_mask and self.returns_mask else None
        d_step, n_step = self._chunks(B, K, N)
        chunks = [(d0, min(D, d0 + d_step), n0, min(N, n0 + n_step)) for d0 in range(0, D, d_step) for n0 in range(0, N, n_step)]

        def sweep(d0: int, d1: int, n0: int, n1: int, local: dict) -> None:
            dc, n = d1 - d0, n1 - n0
            planes_c = planes[:, d0:d1]  # [B, dc]
            # Reference-camera points on the planes, projected into every source (the official
            # op order: homogeneous points through P[:3] = (K @ src_T_cur)[:3]).
            points = rays[:, :, None, n0:n1] * planes_c[:, None, :, None]  # [B, 3, dc, n]
            points_h = torch.cat([points, torch.ones_like(points[:, :1])], dim=1).view(B, 1, 4, dc * n)
            cam = torch.matmul(proj, points_h).view(B, K, 3, dc, n)
            u, v, z_eps = self.projector.divide(cam, dim=2)  # [B, K, dc, n] each
            grid = torch.stack([2 * u * uv_scale[0] - 1, 2 * v * uv_scale[1] - 1], dim=-1)
            warped = F.grid_sample(
                src_flat, grid.view(B * K, 1, dc * n, 2), mode="bilinear", padding_mode="zeros", align_corners=False
            ).view(B, K, C, dc, n)
            valid = z_eps > 0  # [B, K, dc, n]
            volume[:, d0:d1, n0:n1] = self._reduce(local, warped, valid, z_eps, points, (n0, n1), (d0, d1))
            if mask_out is not None and d1 == D:
                u_l, v_l = u[:, :, -1], v[:, :, -1]
                in_bounds = (u_l > 2) & (u_l < W - 2) & (v_l > 2) & (v_l < H - 2)
                mask_out[:, n0:n1] = valid[:, :, -1].any(dim=1) & in_bounds.any(dim=1)

        _run_chunks(sweep, chunks, state, cur_feats.device)

        volume = volume.view(B, D, H, W)
        best = volume.argmax(dim=1)  # [B, H, W]
        lowest_cost = torch.gather(planes, 1, best.view(B, -1)).view(B, H, W)
        return volume, lowest_cost, planes, None if mask_out is None else mask_out.view(B, H, W)

    def _prepare(self, cur_feats, src_poses, min_b, max_b, rays_3bn) -> dict:
        return {"cur": cur_feats.flatten(2)}  # [B, C, N]

    def _reduce(self, state, warped, valid, z_eps, points, pix_range, plane_range) -> torch.Tensor:
        raise NotImplementedError


class DotCostVolume(CostVolume):
    """Mean over sources of the dot product of warped source and reference features."""

    def _reduce(self, state, warped, valid, z_eps, points, pix_range, plane_range) -> torch.Tensor:
        n0, n1 = pix_range
        B, K, C = warped.shape[:3]
        cur = state["cur"][:, None, :, None, n0:n1]  # [B, 1, C, 1, n]
        if torch.is_grad_enabled():
            dots = (warped * cur).sum(dim=2)
        else:  # channel by channel into one buffer: 2x faster than a product tensor summed over C
            dots = warped[:, :, 0] * cur[:, :, 0]  # [B, K, dc, n]
            for c in range(1, C):
                dots.addcmul_(warped[:, :, c], cur[:, :, c])
        return (dots * valid.to(warped.dtype)).mean(dim=1)


class ViewAgnosticCostVolume(CostVolume):
    """Hero volume: a per-source metadata MLP, soft-max weights over sources, weighted scores."""

    returns_mask = True

    def __init__(
        self,
        matching_height: int,
        matching_width: int,
        num_depth_bins: int = 64,
        matching_dim_size: int = 16,
        mlp_channels: tuple[int, ...] = (46, 32, 32, 2),
        max_chunk_samples: int = 1 << 16,
    ) -> None:
        super().__init__(matching_height, matching_width, num_depth_bins, max_chunk_samples)
        expected = hero_input_channels(matching_dim_size)
        if mlp_channels[0] != expected or mlp_channels[-1] != 2:
            raise ValueError(f"hero MLP channels {list(mlp_channels)}: input must be {expected}, output 2")
        self.feature_dims = matching_dim_size
        self.mlp = MLP(list(mlp_channels))

    # MLP input channels that vary per (source, plane, pixel); the others are folded into a
    # per-pixel term (reference features and rays) and a per-(source, plane) term (pose
    # metadata, plane depth) of the first layer, computed once per forward.
    def _varying_channels(self) -> list[int]:
        f = self.feature_dims
        return list(range(f)) + [2 * f, 2 * f + 1, 2 * f + 3, 2 * f + 4, 2 * f + 8, 2 * f + 9, 2 * f + 10]

    def _prepare(self, cur_feats, src_poses, min_b, max_b, rays_3bn) -> dict:
        f = self.feature_dims
        dtype = cur_feats.dtype
        B = cur_feats.shape[0]
        dist, r_measure, t_measure = pose_distance(src_poses.to(dtype))  # [B, K] each
        pose_meta = torch.stack([_normalise_over_sources(dist), r_measure, _normalise_over_sources(t_measure)])
        cur = cur_feats.flatten(2).permute(1, 0, 2)  # [C, B, N]
        first = self.mlp.net[0]
        w1 = first.weight.to(dtype)  # [32, 46]
        planes = make_depth_planes(min_b, max_b, self.num_depth_bins)  # [B, D]
        planes_meta = (planes - min_b[:, None]) / max_b[:, None]
        # [32, B, N]: bias + reference features
        per_pixel = torch.einsum("oc,cbn->obn", w1[:, f : 2 * f], cur) + first.bias.to(dtype)[:, None, None]
        # [32, B, K, D]: pose metadata + plane depth
        per_src_plane = torch.einsum("oc,cbk->obk", w1[:, 2 * f + 11 : 2 * f + 14], pose_meta)[..., None] + (
            w1[:, 2 * f + 2, None, None, None] * planes_meta[None, :, None, :]
        )
        # A point on a plane is the pixel's ray times a positive depth, so its unit vector (the
        # reference-ray inputs, 3 of the 46) is per pixel: normalised and folded in here once,
        # not per (source, plane) sample. ``per_pixel_rows`` stays without it (training's
        # differentiable reduce in mvsa/training/hooks.py adds the ray share itself).
        unit_rays = _normalise3(rays_3bn.to(dtype).permute(1, 0, 2))  # [3, B, N]
        w_ray = w1[:, 2 * f + 5 : 2 * f + 8]  # [32, 3]
        per_pixel_ray = per_pixel + torch.einsum("oc,cbn->obn", w_ray, unit_rays)  # [32, B, N]
        return {
            "cur": cur,
            "per_pixel_rows": per_pixel.permute(1, 2, 0).contiguous(),  # [B, N, 32]
            "per_pixel_ray_rows": per_pixel_ray.permute(1, 2, 0).contiguous(),  # [B, N, 32]
            "unit_rays": unit_rays[:, :, None, None],  # [3, B, 1, 1, N]
            "per_src_plane_rows": per_src_plane.permute(1, 2, 3, 0).contiguous(),  # [B, K, D, 32]
            "src_centres": src_poses[:, :, :3, 3].to(dtype).permute(2, 0, 1)[..., None, None],  # [3, B, K, 1, 1]
            "min": min_b.view(B, 1, 1, 1),
            "max": max_b.view(B, 1, 1, 1),
            "w_varying": w1[:, self._varying_channels()].contiguous(),  # [32, 23]
            "w_cur_ray": w1[:, 2 * f + 5 : 2 * f + 8].contiguous(),  # [32, 3]
            "buffers": {},
        }

    def _scratch(self, state: dict, name: str, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
        """Reusable per-forward buffers (chunks have the same size but for the last ones)."""
        numel = 1
        for s in shape:
            numel *= s
        buf = state["buffers"].get(name)
        if buf is None or buf.numel() < numel:
            buf = like.new_empty(numel)
            state["buffers"][name] = buf
        return buf[:numel].view(shape)

    def _reduce(self, state, warped, valid, z_eps, points, pix_range, plane_range) -> torch.Tensor:
        B, K, C, dc, n = warped.shape
        n0, n1 = pix_range
        d0, d1 = plane_range
        S = B * K * dc * n
        f = self.feature_dims
        x = self._scratch(state, "x", (f + 7, B, K, dc, n), warped)  # the varying MLP inputs
        x[:f] = warped.permute(2, 0, 1, 3, 4)
        mask = x[f]
        mask.copy_(valid)
        torch.div(z_eps - state["min"], state["max"], out=x[f + 1])
        torch.sum(x[:f] * state["cur"][:, :, None, None, n0:n1], dim=0, out=x[f + 2])
        x[f + 2].mul_(mask)
        points = points.permute(1, 0, 2, 3)[:, :, None]  # [3, B, 1, dc, n]
        cur_rays = state["unit_rays"][..., n0:n1]  # [3, B, 1, 1, n]
        src_rays = x[f + 4 : f + 7]
        _normalise3(points - state["src_centres"], out=src_rays)  # [3, B, K, dc, n]
        torch.sum(cur_rays * src_rays, dim=0, out=x[f + 3])  # cosine of two unit rays
        # The first layer's per-sample terms, then the MLP on row-major [S, 32] activations (the
        # layout of the fused linear + activation kernel). x stays channel-major (cheap to build)
        # and enters the GEMM as a transposed view.
        widths = self.mlp.widths
        h1 = self._scratch(state, "h1", (B, K, dc, n, widths[1]), warped)
        torch.add(state["per_pixel_ray_rows"][:, None, None, n0:n1], state["per_src_plane_rows"][:, :, d0:d1, None], out=h1)
        h1 = h1.view(S, widths[1])
        torch.addmm(h1, x.view(f + 7, S).t(), state["w_varying"].t(), out=h1)
        F.leaky_relu_(h1, 0.01)
        linears = [m for m in self.mlp.net if isinstance(m, nn.Linear)]
        for layer in linears[1:-1]:
            h1 = linear_leaky_rows(h1, layer.weight.to(h1.dtype), layer.bias.to(h1.dtype))
        last = linears[-1]
        # The 2-wide last layer as [2, C] @ [C, S]: channel-major output (score and weight rows
        # contiguous for the soft-max), ~2x faster than an [S, 2] GEMM on CPU.
        out = torch.addmm(last.bias.to(h1.dtype)[:, None], last.weight.to(h1.dtype), h1.t()).view(2, B, K, dc, n)
        weights = torch.softmax(out[1], dim=1)
        return (weights * out[0]).sum(dim=1)  # [B, dc, n]
