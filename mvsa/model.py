"""MVSAnywhere: the network, one forward pass, and ``predict`` (preprocessing + the depth cascade).

Children are named as in the official ``DepthModel`` state dict: ``encoder`` (mono DINOv2),
``cost_volume_net`` (patchifier + CV ViT), ``depth_decoder`` (DPT), ``cost_volume`` and
``matching_model``. The training-only buffers ``compute_normals.*`` / ``mv_depth_loss.*`` of the
official model are not part of this one.

Conventions: OpenCV cameras (x right, y down, z forward), ``world_T_cam`` camera-to-world, K at
the image resolution with pixel centres at +0.5, depth = z in the units of the poses.

Longer than our ~450-line rule on purpose: it is one ``nn.Module`` whose encoders, single pass,
input preparation and cascade share the model's state and the official state-dict names; the
pieces without state already live apart (``config``, ``inputs``, ``depth_range``, ``prediction``).
"""

from __future__ import annotations

import contextlib
import dataclasses
from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from mvsa.camera import resize_intrinsics
from mvsa.combiner import CostVolumeViT
from mvsa.config import MVSAConfig, MVSAInputError, check_resolution, load_config
from mvsa.cost_volume import DotCostVolume, ViewAgnosticCostVolume
from mvsa.decoder import DPTHead
from mvsa.depth_range import heuristic_depth_range, refine_depth_range
from mvsa.encoders import MatchingEncoder, MonoEncoder
from mvsa.inputs import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    MVSAInputs,
    _as_4x4,
    _check_finite,
    _inverse_pose,
    _to_tensor,
    _warn_if_slow_cpu_bf16,
    check_camera_geometry,
    check_camera_ranks,
    images_channels_first,
)
from mvsa.prediction import MVSAPrediction

# ---------------------------------------------------------------------------------------------
# The model
# ---------------------------------------------------------------------------------------------


class MVSA(nn.Module):
    """MVSAnywhere depth network (hero or dot)."""

    def __init__(self, config: MVSAConfig) -> None:
        super().__init__()
        self.config = config
        h, w = check_resolution(config.resolution)
        vit = dataclasses.asdict(config.vit)
        n_embed = len(config.mono_layers) - len(config.fused_blocks)
        if n_embed != 2:
            raise ValueError("MVSA config: mono_layers must be 2 patchifier layers + one per fused block")
        self.encoder = MonoEncoder(config.mono_layers, **vit)
        self.cost_volume_net = CostVolumeViT(
            num_ch_cv=config.num_depth_planes,
            fused_blocks=config.fused_blocks,
            output_blocks=config.cv_output_blocks,
            num_ch_outs=config.patch_embed_channels,
            num_ch_proj=config.patch_embed_projections,
            **vit,
        )
        self.depth_decoder = DPTHead(
            in_channels=config.vit.embed_dim,
            features=config.dpt_features,
            out_channels=config.dpt_out_channels,
            head_features=config.dpt_head_features,
            prediction_scale=config.prediction_scale,
        )
        mh, mw = self._matching_size(h, w)
        if config.cost_volume == "view_agnostic_mlp":
            self.cost_volume = ViewAgnosticCostVolume(
                mh, mw, config.num_depth_planes, config.matching_feature_dims, tuple(config.mlp_channels),
                max_chunk_samples=config.max_cost_volume_chunk,
            )
        elif config.cost_volume == "dot":
            self.cost_volume = DotCostVolume(mh, mw, config.num_depth_planes, max_chunk_samples=config.max_cost_volume_chunk)
        else:
            raise ValueError(f"unknown cost volume {config.cost_volume!r}: use 'view_agnostic_mlp' or 'dot'")
        self.matching_model = MatchingEncoder(config.matching_feature_dims)
        self._resolution = (h, w)
        self.eval()

    # -- properties ------------------------------------------------------------------------

    @property
    def kind(self) -> str:
        return self.config.kind

    @property
    def resolution(self) -> tuple[int, int]:
        """Model input (H, W). Setting it re-initialises the cost volume's pixel grid."""
        return self._resolution

    @resolution.setter
    def resolution(self, value: Sequence[int]) -> None:
        h, w = check_resolution(value)
        self._resolution = (h, w)
        self.config = dataclasses.replace(self.config, resolution=(h, w))
        self.cost_volume.set_matching_size(*self._matching_size(h, w))

    def _matching_size(self, h: int, w: int) -> tuple[int, int]:
        return int(h * self.config.matching_scale), int(w * self.config.matching_scale)

    @property
    def device(self) -> torch.device:
        return self.matching_model.net[0].weight.device

    @property
    def dtype(self) -> torch.dtype:
        return self.matching_model.net[0].weight.dtype

    def reset_buffers(self) -> None:
        """Recompute every non-learned buffer (after ``to_empty``): grids, filters, BN stats."""
        for module in self.modules():
            if module is not self and hasattr(module, "reset_buffers"):
                module.reset_buffers()
            if isinstance(module, nn.modules.batchnorm._BatchNorm):
                module.reset_running_stats()

    # -- building blocks (cacheable per frame) ----------------------------------------------

    def matching_features(self, images_n3hw: torch.Tensor) -> torch.Tensor:
        """Matching features [N, C, H/4, W/4] of normalised images, one frame at a time."""
        return torch.cat([self.matching_model(img[None]) for img in images_n3hw], dim=0)

    def missing_features(
        self,
        inputs: MVSAInputs,
        mono_feats: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
        ref_matching_feats: torch.Tensor | None = None,
        src_matching_feats: torch.Tensor | None = None,
    ) -> tuple[list[tuple[torch.Tensor, torch.Tensor]], torch.Tensor, torch.Tensor]:
        """(mono, reference matching [B, C, h, w], source matching [B, M, C, h, w]) features: the
        given ones as they are, the others computed from ``inputs``' images (matching features
        one frame at a time, as the official test path)."""
        if mono_feats is None:
            mono_feats = self.mono_features(self._need(inputs.ref_image, "ref_image"))
        if ref_matching_feats is None or src_matching_feats is None:
            B, M = inputs.batch_size, inputs.num_sources
            ref_img = self._need(inputs.ref_image, "ref_image")
            src_img = self._need(inputs.src_images, "src_images")
            frames = torch.cat([ref_img[:, None], src_img], dim=1).flatten(0, 1)  # [B * (M + 1), 3, H, W]
            feats = self.matching_features(frames).unflatten(0, (B, M + 1))
            ref_matching_feats = feats[:, 0] if ref_matching_feats is None else ref_matching_feats
            src_matching_feats = feats[:, 1:].contiguous() if src_matching_feats is None else src_matching_feats
        return mono_feats, ref_matching_feats, src_matching_feats

    def mono_features(self, image_b3hw: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The mono DINOv2 layers: list of 6 (tokens [B, (H/16)(W/16), D], cls [B, D])."""
        return self.encoder(image_b3hw)

    # -- one pass ----------------------------------------------------------------------------

    def forward(
        self,
        inputs: MVSAInputs,
        min_depth: torch.Tensor | None = None,
        max_depth: torch.Tensor | None = None,
        *,
        mono_feats: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
        ref_matching_feats: torch.Tensor | None = None,
        src_matching_feats: torch.Tensor | None = None,
        return_mask: bool = True,
        return_intermediates: bool = False,
        heads: str = "all",
    ) -> dict[str, Any]:
        """One pass of the network (the official ``DepthModel.forward`` without refinement).

        ``min_depth``/``max_depth`` ([B] or [B, 1, 1, 1]) default to the pose heuristic.
        Features not given are computed (matching: unbatched, as the official test path).
        Returns official output names: ``depth_pred_s{0..3}_b1hw``, ``log_depth_pred_*``,
        ``sky_pred_*`` (probabilities), ``lowest_cost_bhw``, ``overall_mask_bhw`` (hero),
        ``min_depth``/``max_depth`` [B, 1, 1, 1], ``depth_planes_bd``, ``cost_volume_bdhw``,
        and the features used (``mono_feats``, ``ref_matching_feats``, ``src_matching_feats``);
        with ``return_intermediates`` also ``cv_feats`` (the 4 CV-ViT (tokens, cls) pairs).
        ``heads="depth_s0"`` runs only the full-resolution depth head (enough for the cascade's
        intermediate passes); "all" runs the 4 depth and 4 sky heads.
        """
        if heads not in ("all", "depth_s0"):
            raise ValueError(f"heads must be 'all' or 'depth_s0', got {heads!r}")
        B = inputs.batch_size
        H, W = self.resolution
        if inputs.ref_image is not None and tuple(inputs.ref_image.shape[-2:]) != (H, W):
            raise MVSAInputError(f"forward: images must be {H}x{W} (model.resolution), got {tuple(inputs.ref_image.shape[-2:])}")
        mono_feats, ref_matching_feats, src_matching_feats = self.missing_features(
            inputs, mono_feats, ref_matching_feats, src_matching_feats
        )

        geo_dtype = torch.promote_types(inputs.ref_world_T_cam.dtype, torch.float32)
        device_type = inputs.ref_world_T_cam.device.type
        with torch.autocast(device_type, enabled=False):
            src_K = inputs.src_K_matching.to(geo_dtype)
            if min_depth is None or max_depth is None:
                full_res_fx = src_K[:, 0, 0, 0] / self.config.matching_scale
                h_min, h_max = heuristic_depth_range(
                    inputs.ref_world_T_cam.to(geo_dtype), inputs.src_cam_T_world.to(geo_dtype), full_res_fx, W
                )
                min_depth = h_min if min_depth is None else min_depth
                max_depth = h_max if max_depth is None else max_depth
            min_depth = torch.as_tensor(min_depth, dtype=geo_dtype, device=src_K.device).reshape(-1, 1, 1, 1)
            max_depth = torch.as_tensor(max_depth, dtype=geo_dtype, device=src_K.device).reshape(-1, 1, 1, 1)
            if min_depth.shape[0] != B or max_depth.shape[0] != B:
                raise MVSAInputError(f"depth range needs one value per reference frame ({B}), got {min_depth.shape[0]}")
            if not bool((min_depth > 0).all() and (max_depth > min_depth).all()):
                raise MVSAInputError("depth range must satisfy 0 < min_depth < max_depth")

            src_cam_T_cur_cam = inputs.src_cam_T_world.to(geo_dtype) @ inputs.ref_world_T_cam.to(geo_dtype)[:, None]
            cur_cam_T_src_cam = inputs.ref_cam_T_world.to(geo_dtype)[:, None] @ inputs.src_world_T_cam.to(geo_dtype)
            cost_volume, lowest_cost, planes, overall_mask = self.cost_volume(
                ref_matching_feats.to(geo_dtype),
                src_matching_feats.to(geo_dtype),
                src_cam_T_cur_cam,
                cur_cam_T_src_cam,
                src_K,
                inputs.ref_invK_matching.to(geo_dtype),
                min_depth,
                max_depth,
                return_mask=return_mask,
            )

        cv_feats = self.cost_volume_net(cost_volume.to(self._compute_dtype(cost_volume)), mono_feats)
        # The DPT head runs in fp32 even under bf16 autocast: its logits set the depth through
        # exp(log dmin + log(dmax / dmin) * sigmoid(x)), and bf16 there alone made the median depth
        # differ from fp32 by ~1 % (0.27 % with an fp32 head; parity weights, 128x160). 640x480, the
        # head alone on the same tokens: bf16 only in the reassemble convs 0.33 %, the fusion blocks
        # 0.75 %, the output heads 0.35 %, all 0.87-0.93 % (2.2x faster with AMX); oneDNN bf16 math on fp32
        # tensors 0.33-0.68 % and 1.1x. The cost volume above stays fp32 too: its MLP in bf16 math was
        # no faster and moved the volume by 13x its own bf16 rounding (issue 14).
        with torch.autocast(device_type, enabled=False):
            head_dtype = self.depth_decoder.projects[0].weight.dtype  # fp32 (fp64 for a .double() model)
            cv_feats_fp32 = [(tokens.to(head_dtype), cls.to(head_dtype)) for tokens, cls in cv_feats]
            raw = self.depth_decoder(
                cv_feats_fp32, H // 16, W // 16, None if heads == "all" else {"log_depth_pred_s0_b1hw"}
            )
            del cv_feats_fp32

        out: dict[str, Any] = {}
        with torch.autocast(device_type, enabled=False):
            for i in range(4):
                if f"log_depth_pred_s{i}_b1hw" not in raw:
                    continue
                logits = raw[f"log_depth_pred_s{i}_b1hw"].float()
                log_depth = torch.log(min_depth) + torch.log(max_depth / min_depth) * torch.sigmoid(logits)
                out[f"log_depth_pred_s{i}_b1hw"] = log_depth
                out[f"depth_pred_s{i}_b1hw"] = torch.exp(log_depth)
            for i in range(4):
                if f"sky_pred_s{i}_b1hw" in raw:
                    out[f"sky_pred_s{i}_b1hw"] = torch.sigmoid(raw[f"sky_pred_s{i}_b1hw"].float())
        out["lowest_cost_bhw"] = lowest_cost
        out["overall_mask_bhw"] = overall_mask
        out["min_depth"] = min_depth
        out["max_depth"] = max_depth
        out["depth_planes_bd"] = planes
        out["cost_volume_bdhw"] = cost_volume
        out["mono_feats"] = mono_feats
        out["ref_matching_feats"] = ref_matching_feats
        out["src_matching_feats"] = src_matching_feats
        if return_intermediates:
            out["cv_feats"] = cv_feats
        return out

    @staticmethod
    def _need(t: torch.Tensor | None, name: str) -> torch.Tensor:
        if t is None:
            raise MVSAInputError(f"forward: {name} is needed when its features are not given")
        return t

    @staticmethod
    def _compute_dtype(t: torch.Tensor) -> torch.dtype:
        """The autocast dtype for ``t``'s device when autocast is on there, else ``t.dtype``."""
        device = t.device.type
        try:
            if torch.is_autocast_enabled(device):
                return torch.get_autocast_dtype(device)
        except TypeError:  # torch < 2.4: per-device functions
            if device == "cpu" and torch.is_autocast_cpu_enabled():
                return torch.get_autocast_cpu_dtype()
            if device == "cuda" and torch.is_autocast_enabled():
                return torch.get_autocast_gpu_dtype()
        return t.dtype

    # -- preprocessing -----------------------------------------------------------------------

    def preprocess_images(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 / float-in-[0, 1] images [..., 3, h, w] -> ImageNet-normalised at model.resolution."""
        if images.shape[-3] != 3:
            raise MVSAInputError(f"images must be [..., 3, H, W] RGB, got {tuple(images.shape)}")
        lead = images.shape[:-3]
        x = images.reshape(-1, *images.shape[-3:])
        dtype = self.dtype if self.dtype.is_floating_point else torch.float32
        if x.dtype == torch.uint8:
            x = x.to(dtype) / 255
        elif x.is_floating_point():
            _check_finite(x, "images")
            if float(x.min()) < -1e-3 or float(x.max()) > 1 + 1e-3:
                raise MVSAInputError("float images must be in [0, 1] (or pass uint8)")
            x = x.to(dtype)
        else:
            raise MVSAInputError(f"images must be uint8 or float, got {x.dtype}")
        H, W = self.resolution
        if tuple(x.shape[-2:]) != (H, W):
            x = F.interpolate(x, size=(H, W), mode="bilinear", align_corners=False, antialias=True)
        mean = torch.tensor(IMAGENET_MEAN, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
        x = (x - mean) / std
        return x.reshape(*lead, 3, H, W)

    def matching_K(self, K: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
        """K [..., 3|4, 3|4] at ``image_hw`` -> 4x4 K of the matching grid (``mvsa.camera`` resize)."""
        H, W = self.resolution
        s = self.config.matching_scale
        return resize_intrinsics(_as_4x4(K), image_hw, (s * H, s * W))

    def prepare_inputs(
        self,
        ref_image: torch.Tensor,  # [B, 3, h, w]
        src_images: torch.Tensor,  # [B, M, 3, h, w]
        K: torch.Tensor,  # [B, 3, 3] or [B, 4, 4] at (h, w)
        ref_world_T_cam: torch.Tensor,  # [B, 4, 4]
        src_world_T_cam: torch.Tensor,  # [B, M, 4, 4]
        src_K: torch.Tensor | None = None,  # [B, M, 3|4, 3|4]; default: K for every source
        image_hw: tuple[int, int] | None = None,
    ) -> MVSAInputs:
        """Batched tensors on the model's device as the official test path sees them."""
        device = self.device
        h, w = image_hw if image_hw is not None else tuple(ref_image.shape[-2:])
        B, M = src_world_T_cam.shape[:2]
        geo = torch.float64 if self.dtype == torch.float64 else torch.float32
        K = K.to(device=device, dtype=geo)
        src_K = K[:, None].expand(B, M, *K.shape[-2:]) if src_K is None else src_K.to(device=device, dtype=geo)
        K_m = self.matching_K(K, (h, w))
        src_K_m = self.matching_K(src_K, (h, w))
        ref_pose = ref_world_T_cam.to(device=device)
        src_pose = src_world_T_cam.to(device=device)
        return MVSAInputs(
            ref_image=self.preprocess_images(ref_image.to(device)) if ref_image is not None else None,
            src_images=self.preprocess_images(src_images.to(device)) if src_images is not None else None,
            ref_invK_matching=torch.linalg.inv(K_m),
            src_K_matching=src_K_m,
            ref_world_T_cam=ref_pose.to(geo),
            ref_cam_T_world=_inverse_pose(ref_pose, geo),
            src_world_T_cam=src_pose.to(geo),
            src_cam_T_world=_inverse_pose(src_pose, geo),
        )

    # -- the cascade ---------------------------------------------------------------------------

    @torch.inference_mode()
    def predict(
        self,
        ref_image,
        src_images,
        K,
        ref_world_T_cam,
        src_world_T_cam,
        depth_range=None,
        num_refinements: int = 1,
        src_K=None,
        *,
        ref_matching_feats: torch.Tensor | None = None,
        src_matching_feats: torch.Tensor | None = None,
        mono_feats: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
        precision: str = "fp32",
        return_intermediates: bool = False,
    ) -> MVSAPrediction:
        """Depth of each reference frame from its posed source views.

        Args:
            ref_image: [B, 3, h, w] (or [3, h, w]), or channels-last [B, h, w, 3] (or [h, w, 3])
                as imageio / PIL / OpenCV (after BGR -> RGB) give them; NumPy or torch, uint8 or
                float in [0, 1]; any size, resized (bilinear) to ``model.resolution``; outputs
                come back at (h, w). A shape whose layout is ambiguous (axes -3 and -1 both of
                size 3) is refused.
            src_images: [B, M, 3, h, w] (or [M, 3, h, w]), or channels-last [B, M, h, w, 3]
                (or [M, h, w, 3]); same size as the reference.
            K: [B, 3, 3] / [3, 3] (or 4x4) at (h, w), pixel centres at +0.5.
            ref_world_T_cam / src_world_T_cam: [B, 4, 4] / [B, M, 4, 4] OpenCV camera-to-world.
            depth_range: None for the pose heuristic, or (min, max) (floats or [B] tensors)
                used as is for the first pass; the cascade then refines it ``num_refinements``
                times (pass ``num_refinements=0`` to keep it for the only pass).
            num_refinements: extra passes, each with the range refined from the previous depth.
            src_K: per-source intrinsics [B, M, 3, 3] (default: K).
            ref_matching_feats / src_matching_feats / mono_feats: precomputed features
                ([B, C, h/4, w/4], [B, M, C, ...], ``mono_features`` output) or None.
            precision: "fp32" or "bf16" (autocast for the networks; geometry stays fp32).
                On CPUs without native bf16 (e.g. AVX2 only) bf16 is several times slower.
            return_intermediates: keep every pass's features and all heads in ``outputs``
                (otherwise intermediate passes carry only the full-resolution depth).
        """
        ref_image, src_images, unbatched = images_channels_first(ref_image, src_images)  # [B, 3, h, w], [B, M, 3, h, w]
        K = _to_tensor(K, "K")
        ref_world_T_cam = _to_tensor(ref_world_T_cam, "ref_world_T_cam")
        src_world_T_cam = _to_tensor(src_world_T_cam, "src_world_T_cam")
        src_K = None if src_K is None else _to_tensor(src_K, "src_K")
        check_camera_ranks(K, ref_world_T_cam, src_world_T_cam, src_K, unbatched)
        if unbatched:
            K, ref_world_T_cam, src_world_T_cam = K[None], ref_world_T_cam[None], src_world_T_cam[None]
            src_K = None if src_K is None else src_K[None]
        self._check_predict_shapes(src_images, K, ref_world_T_cam, src_world_T_cam, src_K)
        if precision not in ("fp32", "bf16"):
            raise MVSAInputError(f"precision must be 'fp32' or 'bf16', got {precision!r}")
        if precision == "bf16" and self.device.type == "cpu":
            _warn_if_slow_cpu_bf16()
        h, w = ref_image.shape[-2:]
        B = ref_image.shape[0]

        inputs = self.prepare_inputs(ref_image, src_images, K, ref_world_T_cam, src_world_T_cam, src_K)
        min_depth = max_depth = None
        if depth_range is not None:
            if len(depth_range) != 2:
                raise MVSAInputError(f"depth_range must be (min, max), got {depth_range!r}")
            bounds = [torch.as_tensor(v, dtype=torch.float32).reshape(-1).cpu() for v in depth_range]
            if any(b.numel() not in (1, B) for b in bounds):
                raise MVSAInputError(f"depth_range values must be scalars or have one value per reference frame ({B})")
            min_depth, max_depth = (b.expand(B) for b in bounds)

        device_type = self.device.type
        autocast = (
            torch.autocast(device_type, dtype=torch.bfloat16) if precision == "bf16" else contextlib.nullcontext()
        )
        passes: list[dict[str, Any]] = []
        ranges = []
        del ref_image, src_images  # only ``inputs`` (resized, normalised) is used from here
        with autocast:
            mono_feats, ref_matching_feats, src_matching_feats = self.missing_features(
                inputs, mono_feats, ref_matching_feats, src_matching_feats
            )
            # the encoders have run: the images are not needed again (60 MB for 1+7 at 480x640)
            inputs = dataclasses.replace(inputs, ref_image=None, src_images=None)
            for p in range(num_refinements + 1):
                last = p == num_refinements
                out = self(
                    inputs, min_depth, max_depth,
                    mono_feats=mono_feats, ref_matching_feats=ref_matching_feats, src_matching_feats=src_matching_feats,
                    return_intermediates=return_intermediates,
                    heads="all" if last or return_intermediates else "depth_s0",
                )
                mono_feats = out.pop("mono_feats")
                ref_matching_feats = out.pop("ref_matching_feats")
                src_matching_feats = out.pop("src_matching_feats")
                if return_intermediates:
                    out["mono_feats"] = mono_feats
                    out["ref_matching_feats"] = ref_matching_feats
                    out["src_matching_feats"] = src_matching_feats
                passes.append(out)
                ranges.append((out["min_depth"].reshape(B), out["max_depth"].reshape(B)))
                if p < num_refinements:
                    with torch.autocast(device_type, enabled=False):
                        min_depth, max_depth = refine_depth_range(out["depth_pred_s0_b1hw"], out["min_depth"], out["max_depth"])

        last = passes[-1]
        depth = self._to_input_size(last["depth_pred_s0_b1hw"], (h, w))[:, 0]
        sky = self._to_input_size(last["sky_pred_s0_b1hw"], (h, w))[:, 0]
        if unbatched:
            depth, sky = depth[0], sky[0]
        return MVSAPrediction(depth=depth, sky=sky, depth_ranges=ranges, outputs=passes)

    @staticmethod
    def _to_input_size(x: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
        if tuple(x.shape[-2:]) == tuple(hw):
            return x
        return F.interpolate(x, size=hw, mode="bilinear", align_corners=False)

    @staticmethod
    def _check_predict_shapes(src_images, K, ref_pose, src_pose, src_K) -> None:
        """Camera shapes against the sources [B, M, 3, h, w] (images checked by images_channels_first)."""
        B, M = src_images.shape[:2]
        if K.shape[0] != B or K.shape[-2:] not in ((3, 3), (4, 4)):
            raise MVSAInputError(f"K must be [B, 3, 3] with B = {B}, got {tuple(K.shape)}")
        if tuple(ref_pose.shape) != (B, 4, 4) or tuple(src_pose.shape) != (B, M, 4, 4):
            raise MVSAInputError(
                f"poses must be [B, 4, 4] and [B, M, 4, 4] = [{B}, 4, 4], [{B}, {M}, 4, 4]; got "
                f"{tuple(ref_pose.shape)} and {tuple(src_pose.shape)}"
            )
        if src_K is not None and (src_K.shape[:2] != (B, M) or src_K.shape[-2:] not in ((3, 3), (4, 4))):
            raise MVSAInputError(f"src_K must be [B, M, 3, 3] = [{B}, {M}, 3, 3], got {tuple(src_K.shape)}")
        for t, name in ((K, "K"), (ref_pose, "ref_world_T_cam"), (src_pose, "src_world_T_cam")):
            _check_finite(t, name)
        check_camera_geometry(K, ref_pose, src_pose, src_K)  # fx > 0, rigid poses, a baseline


# ---------------------------------------------------------------------------------------------
# Construction
# ---------------------------------------------------------------------------------------------


def build_model(
    kind: str = "hero",
    resolution: Sequence[int] | None = None,
    *,
    device: str | torch.device = "cpu",
    init: str = "random",
    config: MVSAConfig | None = None,
) -> MVSA:
    """An untrained MVSA model (no network access, no CUDA needed).

    Args:
        kind: "hero" or "dot" (architecture read from ``configs/mvsa_<kind>.yaml``).
        resolution: model input (H, W); None keeps the config's (480x640 for both kinds).
        device: where parameters and buffers live.
        init: "random" (PyTorch default initialisation); "empty": parameters allocated but not
            initialised (built on the meta device, then ``to_empty``); "meta": parameters left on
            the meta device (no memory at all), buffers computed. The last two are for loading
            weights right after with ``load_state_dict(..., assign=True)`` (one copy in memory).
    """
    if config is None:
        config = load_config(kind)
    if resolution is not None:
        config = dataclasses.replace(config, resolution=check_resolution(resolution))
    if init == "random":
        with torch.device(device):
            model = MVSA(config)
        return model.eval()
    if init in ("empty", "meta"):
        with torch.device("meta"):
            model = MVSA(config)
        if init == "empty":
            model = model.to_empty(device=device)
        else:  # buffers real, parameters left on the meta device
            for module in model.modules():
                for name, buf in module._buffers.items():
                    if buf is not None:
                        module._buffers[name] = torch.empty_like(buf, device=device)
        model.reset_buffers()
        return model.eval()
    raise ValueError(f"init must be 'random', 'empty' or 'meta', got {init!r}")


__all__ = ["MVSA", "build_model"]
