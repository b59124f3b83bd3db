"""MVSASplatfactoModel: Splatfacto regularised by MVSA depths and normals, trainable on a CPU.

What it changes in nerfstudio's SplatfactoModel (1.1.5, gsplat 1.4):
- rasterises with gsplat on CUDA and with ``mvsa_splat.raster.tiles`` (the same signature, pure
  PyTorch, tile-based) elsewhere (``--pipeline.model.rasterizer``);
- does itself what Splatfacto hard-codes with ``.cuda()`` (seed-point colours, intrinsics), in this
  subclass only, and builds the view matrix without ``torch.compile`` (slow to compile on CPUs);
- renders colour, expected depth (``RGB+ED``) and the Gaussian normals (shortest scale axis,
  facing the camera, OpenCV camera frame) in *one* rasterisation: the SH colours are evaluated
  first and the normals ride along as three extra colour channels;
- adds the depth, normal, depth-normal (VCR-GauS weighted) and flattening terms of
  ``mvsa_splat.splat.losses``, each logged as its own entry of the loss dict (weighted) and of the
  metrics dict (raw, ``mvsa/...``); ``--pipeline.model.regularise False`` turns them all off and
  renders exactly as Splatfacto does (plain splatfacto on the same rasteriser, for comparisons);
- LPIPS: torchmetrics downloads AlexNet when it is built; without the weights in the torch hub
  cache it is skipped with one warning instead of failing (or touching the network).
"""

from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterator, List, Literal, Optional, Tuple, Type, Union

import torch
import torch.nn.functional as F
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.models.splatfacto import RGB2SH, SplatfactoModel, SplatfactoModelConfig

from mvsa_splat.splat import losses
from mvsa_splat.splat.datamanager import MAP_KEYS, batch_maps, downscale_maps, nearest_resize, resize_maps


def masked_area_mean(mask: torch.Tensor, factor: int) -> torch.Tensor:
    """A [H, W, 1] mask area-averaged with Splatfacto's blocks (as its resize_image)."""
    return F.avg_pool2d(mask.permute(2, 0, 1)[None], factor, stride=factor)[0].permute(1, 2, 0)


_D = losses.load_loss_defaults()
REGULARISER_TERMS = ("depth", "normal", "depth_normal", "flatten")


@dataclass
class MVSASplatfactoModelConfig(SplatfactoModelConfig):
    """Splatfacto with MVSA depth / normal priors (defaults from configs/splat_losses.yaml)."""

    _target: Type = field(default_factory=lambda: MVSASplatfactoModel)
    regularise: bool = True
    """Use the MVSA priors. False = plain Splatfacto (same rasteriser), for comparisons."""
    rasterizer: Literal["auto", "gsplat", "torch"] = "auto"
    """auto: gsplat's CUDA rasteriser on CUDA devices, the pure-PyTorch tile rasteriser elsewhere."""
    depth_loss: losses.DepthLossKind = _D["depth"]["kind"]
    """Depth term: l1 (official), log_l1, edge_aware_log_l1 or scale_invariant."""
    depth_weight: float = _D["depth"]["weight"]
    """Weight of the depth term (0 = off)."""
    depth_start: int = _D["depth"]["start"]
    """Step at which the depth term starts."""
    depth_ramp: int = _D["depth"]["ramp"]
    """Steps over which the depth weight ramps linearly from 0 to depth_weight."""
    depth_edge_gamma: float = _D["depth"]["edge_gamma"]
    """edge_aware_log_l1: per-pixel weight exp(-gamma |grad image|)."""
    normal_weight: float = _D["normal"]["weight"]
    """Weight of L1 + (1 - cos) between rendered Gaussian normals and MVSA normals (0 = off)."""
    normal_start: int = _D["normal"]["start"]
    """Step at which the normal term starts."""
    normal_ramp: int = _D["normal"]["ramp"]
    """Steps over which the normal weight ramps up."""
    depth_normal_weight: float = _D["depth_normal"]["weight"]
    """Weight of L1 + (1 - cos) between normals of the rendered depth and MVSA normals (0 = off)."""
    depth_normal_start: int = _D["depth_normal"]["start"]
    """Step at which the depth-normal term starts."""
    depth_normal_ramp: int = _D["depth_normal"]["ramp"]
    """Steps over which the depth-normal weight ramps up."""
    depth_normal_temperature: float = _D["depth_normal"]["temperature"]
    """VCR-GauS weight exp((cos(n_gaussian, n_mvsa) - 1) / temperature); <= 0 disables the weighting."""
    flatten_weight: float = _D["flatten"]["weight"]
    """Weight of the mean smallest Gaussian scale (0 = off)."""
    flatten_start: int = _D["flatten"]["start"]
    """Step at which the flattening term starts."""
    flatten_ramp: int = _D["flatten"]["ramp"]
    """Steps over which the flattening weight ramps up."""
    confidence_threshold: float = _D["confidence"]["threshold"]
    """Ignore pixels whose MVSA confidence is below this."""
    confidence_soft: bool = _D["confidence"]["soft"]
    """Weight the remaining pixels by their MVSA confidence (else 1)."""


def viewmat_from_c2w(camera_to_worlds: torch.Tensor) -> torch.Tensor:
    """gsplat view matrices [C, 4, 4] (world -> OpenCV camera) of nerfstudio camera-to-worlds
    [C, 3, 4] (OpenGL camera frame): flip the y and z axes, then invert the rigid transform."""
    R = camera_to_worlds[:, :3, :3] * camera_to_worlds.new_tensor([1.0, -1.0, -1.0])  # [C, 3, 3]
    T = camera_to_worlds[:, :3, 3:4]  # [C, 3, 1]
    R_inv = R.transpose(1, 2)
    viewmat = torch.zeros(R.shape[0], 4, 4, device=R.device, dtype=R.dtype)
    viewmat[:, 3, 3] = 1.0
    viewmat[:, :3, :3] = R_inv
    viewmat[:, :3, 3:4] = -torch.bmm(R_inv, T)
    return viewmat


def evaluate_sh(sh_degree: int, coeffs: torch.Tensor, means: torch.Tensor, viewmat: torch.Tensor) -> torch.Tensor:
    """View-dependent colours [1, N, 3] as gsplat computes them inside ``rasterization`` for
    SH coefficients [N, K, 3] seen from viewmat [1, 4, 4]: clamp_min(SH(dir) + 0.5, 0)."""
    campos = torch.linalg.inv(viewmat[0])[:3, 3]  # [3]
    dirs = means - campos  # [N, 3]
    if coeffs.is_cuda:
        from gsplat import spherical_harmonics

        colours = spherical_harmonics(sh_degree, dirs, coeffs)
    else:
        from gsplat.cuda._torch_impl import _eval_sh_bases_fast

        # only the bases of the degree in use (gsplat's torch reference pads to all K)
        num_bases = (sh_degree + 1) ** 2
        bases = _eval_sh_bases_fast(num_bases, F.normalize(dirs, dim=-1))  # [N, num_bases]
        colours = (bases[..., None] * coeffs[:, :num_bases]).sum(dim=-2)  # [N, 3]
    return torch.clamp_min(colours + 0.5, 0.0)[None]


# ----------------------------------------------------------------------------- LPIPS offline


class _UnavailableLPIPS(torch.nn.Module):
    """Stands in for LPIPS when its AlexNet weights are not on disk: returns NaN (dropped later)."""

    available = False

    def forward(self, *args, **kwargs) -> torch.Tensor:  # noqa: ARG002
        return torch.tensor(float("nan"))


def _alexnet_weights_path() -> Path:
    from torchvision.models import AlexNet_Weights

    return Path(torch.hub.get_dir()) / "checkpoints" / Path(AlexNet_Weights.IMAGENET1K_V1.url).name


@contextlib.contextmanager
def _offline_lpips() -> Iterator[None]:
    """While Splatfacto builds its metrics: build LPIPS only if AlexNet's weights are cached."""
    import torchmetrics.image.lpip as lpip_module

    real = lpip_module.LearnedPerceptualImagePatchSimilarity

    def build(*args, **kwargs):
        if _alexnet_weights_path().is_file():
            return real(*args, **kwargs)
        warnings.warn(
            f"LPIPS skipped: AlexNet weights not found at {_alexnet_weights_path()} and they cannot be "
            "downloaded offline (copy them there to get LPIPS in evaluations)",
            RuntimeWarning,
            stacklevel=2,
        )
        return _UnavailableLPIPS()

    lpip_module.LearnedPerceptualImagePatchSimilarity = build
    try:
        yield
    finally:
        lpip_module.LearnedPerceptualImagePatchSimilarity = real


# ----------------------------------------------------------------------------- the model


class MVSASplatfactoModel(SplatfactoModel):
    """Splatfacto with MVSA priors; see the module docstring."""

    config: MVSASplatfactoModelConfig

    def populate_modules(self) -> None:
        seed = self.seed_points
        seed_colours = None
        if seed is not None and not self.config.random_init and seed[1].shape[0] > 0:
            # Splatfacto builds the seed colours with .cuda(); hand it no colours and set them here.
            seed_colours = seed[1].float()
            self.seed_points = (seed[0], seed[1][:0])
        try:
            with _offline_lpips():
                super().populate_modules()
        finally:
            self.seed_points = seed
        if seed_colours is not None:
            rgb = seed_colours / 255.0
            dc = RGB2SH(rgb) if self.config.sh_degree > 0 else torch.logit(rgb, eps=1e-10)
            self.gauss_params["features_dc"].data.copy_(dc)
            self.gauss_params["features_rest"].data.zero_()
        self._last_K: Optional[torch.Tensor] = None

    # --------------------------------------------------------------- rendering

    def _rasterization(self):
        choice = self.config.rasterizer
        if choice == "auto":
            choice = "gsplat" if self.device.type == "cuda" else "torch"
        if choice == "gsplat":
            from gsplat.rendering import rasterization
        else:
            from mvsa_splat.raster.tiles import rasterization
        return rasterization

    def _needed_renders(self) -> Tuple[bool, bool]:
        """(expected depth, Gaussian normals): what this render must carry. Evaluation renders
        both; training only what the regularisers active at this step use."""
        if not self.training:
            return True, True
        cfg = self.config
        active = {t for t in REGULARISER_TERMS if cfg.regularise and self._term_weight(t) > 0}
        depth = cfg.output_depth_during_training or bool(active & {"depth", "depth_normal"})
        normals = "normal" in active or ("depth_normal" in active and cfg.depth_normal_temperature > 0)
        return depth or normals, normals

    def get_outputs(self, camera: Cameras) -> Dict[str, Union[torch.Tensor, List]]:
        if not isinstance(camera, Cameras):
            print("Called get_outputs with not a camera")
            return {}
        if self.training:
            assert camera.shape[0] == 1, "Only one camera at a time"
            camera_to_worlds = self.camera_optimizer.apply_to_camera(camera)
        else:
            camera_to_worlds = camera.camera_to_worlds

        crop_ids = None
        if self.crop_box is not None and not self.training:
            crop_ids = self.crop_box.within(self.means).squeeze()
            if crop_ids.sum() == 0:
                return self.get_empty_outputs(int(camera.width.item()), int(camera.height.item()), self.background_color)
        pick = (lambda t: t[crop_ids]) if crop_ids is not None else (lambda t: t)
        means, quats, log_scales = pick(self.means), pick(self.quats), pick(self.scales)
        opacities, features_dc, features_rest = pick(self.opacities), pick(self.features_dc), pick(self.features_rest)

        scale_fac = self._get_downscale_factor()
        camera.rescale_output_resolution(1 / scale_fac)
        viewmat = viewmat_from_c2w(camera_to_worlds.to(self.device))  # [1, 4, 4]
        K = camera.get_intrinsics_matrices().to(self.device)  # [1, 3, 3]
        W, H = int(camera.width.item()), int(camera.height.item())
        self.last_size = (H, W)
        camera.rescale_output_resolution(scale_fac)  # type: ignore
        self._last_K = K[0]
        if self.config.rasterize_mode not in ["antialiased", "classic"]:
            raise ValueError(f"Unknown rasterize_mode: {self.config.rasterize_mode}")

        sh_degree_to_use = None
        if self.config.sh_degree > 0:
            sh_degree_to_use = min(self.step // self.config.sh_degree_interval, self.config.sh_degree)
        with_depth, with_normals = self._needed_renders()
        if with_normals:
            if sh_degree_to_use is not None:
                coeffs = torch.cat((features_dc[:, None, :], features_rest), dim=1)  # [N, K, 3]
                rgb_colours = evaluate_sh(sh_degree_to_use, coeffs, means, viewmat)  # [1, N, 3]
            else:
                rgb_colours = torch.sigmoid(features_dc)[None]  # [1, N, 3]
            normals = losses.gaussian_normals(means, quats, log_scales, viewmat[0])[None]  # [1, N, 3]
            colours = torch.cat((rgb_colours, normals), dim=-1)  # [1, N, 6]
            sh_arg, render_mode = None, "RGB+ED"
        else:
            colours = torch.cat((features_dc[:, None, :], features_rest), dim=1)
            if sh_degree_to_use is None:
                colours = torch.sigmoid(colours).squeeze(1)
            sh_arg = sh_degree_to_use
            render_mode = "RGB+ED" if with_depth else "RGB"

        render, alpha, self.info = self._rasterization()(
            means=means,
            quats=quats,
            scales=torch.exp(log_scales),
            opacities=torch.sigmoid(opacities).squeeze(-1),
            colors=colours,
            viewmats=viewmat,
            Ks=K,
            width=W,
            height=H,
            packed=False,
            near_plane=0.01,
            far_plane=1e10,
            render_mode=render_mode,
            sh_degree=sh_arg,
            sparse_grad=False,
            absgrad=self.strategy.absgrad,
            rasterize_mode=self.config.rasterize_mode,
        )
        if self.training:
            self.strategy.step_pre_backward(self.gauss_params, self.optimizers, self.strategy_state, self.step, self.info)

        background = self._get_background_color()
        rgb = torch.clamp(render[..., :3] + (1 - alpha) * background, 0.0, 1.0)
        if self.config.use_bilateral_grid and self.training:
            if camera.metadata is not None and "cam_idx" in camera.metadata:
                rgb = self._apply_bilateral_grid(rgb, camera.metadata["cam_idx"], H, W)

        outputs: Dict[str, Union[torch.Tensor, List]] = {}
        if render_mode == "RGB+ED":
            depth = render[..., -1:]
            outputs["depth"] = torch.where(alpha > 0, depth, depth.detach().max()).squeeze(0)  # [H, W, 1]
        else:
            outputs["depth"] = None  # type: ignore[assignment]
        if with_normals:
            normal = losses.normalise(render[0, ..., 3:6].permute(2, 0, 1).contiguous())  # [3, H, W]
            outputs["normal"] = normal.permute(1, 2, 0)  # [H, W, 3] (a view)
        if background.shape[0] == 3 and not self.training:
            background = background.expand(H, W, 3)
        outputs.update({"rgb": rgb.squeeze(0), "accumulation": alpha.squeeze(0), "background": background})
        return outputs

    # --------------------------------------------------------------- regularisers

    def _term_weight(self, term: str) -> float:
        cfg = self.config
        return losses.ramp_weight(
            self.step, getattr(cfg, f"{term}_weight"), getattr(cfg, f"{term}_start"), getattr(cfg, f"{term}_ramp")
        )

    def _priors_at_render_size(self, batch: Dict, size: Tuple[int, int]) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(depth [H, W], normal [3, H, W], weight [H, W]) of the MVSA maps at the render's size:
        area-averaged by Splatfacto's current downscale factor (else resized to match), weighted
        by confidence and validity. Cached per training image, factor and size below full resolution
        (the maps are fixed; the cache is at most 1/4 + 1/16 of the maps' size)."""
        factor = self._get_downscale_factor()
        key = (int(batch["image_idx"]), factor, size) if self.training and factor > 1 and "image_idx" in batch else None
        cache: Dict = self.__dict__.setdefault("_prior_cache", {})
        if key is not None and key in cache:
            return cache[key]
        maps = batch_maps(batch, self.device)
        if maps is None:
            raise KeyError(
                "mvsa-splatfacto: the batch has no MVSA maps (mvsa_depth); train with the mvsa-splatfacto "
                "datamanager on a capture processed by `mvsa_splat precompute`, or pass --pipeline.model.regularise False"
            )
        depth, normal, conf = maps["mvsa_depth"], maps["mvsa_normal"], maps["mvsa_confidence"]
        if factor > 1 and depth.shape[0] // factor == size[0] and depth.shape[1] // factor == size[1]:
            depth, normal, conf = downscale_maps(depth, normal, conf, factor)
        depth, normal, conf = resize_maps(depth, normal, conf, size)
        if self.config.confidence_threshold <= 0 and self.config.confidence_soft:
            weight = conf[..., 0]  # the dataset zeroes the confidence of invalid depth
        else:
            weight = losses.prior_weight(depth[..., 0], conf[..., 0], self.config.confidence_threshold, self.config.confidence_soft)
        if "mask" in batch:
            mask = batch["mask"].float().to(self.device)
            mask = nearest_resize(masked_area_mean(mask, factor) if factor > 1 else mask, size)[..., 0]
            weight = weight * (mask > 0.5).to(weight.dtype)
        priors = (depth[..., 0], normal.permute(2, 0, 1).contiguous(), weight)  # [H, W], [3, H, W], [H, W]
        if key is not None:
            cache[key] = priors
        return priors

    def regulariser_terms(self, outputs: Dict, batch: Dict, all_terms: bool = False) -> Dict[str, torch.Tensor]:
        """Raw (unweighted) regulariser values of one render: ``depth``, ``normal``,
        ``depth_normal``, ``flatten`` — those with a non-zero current weight (all with all_terms)."""
        wanted = [t for t in REGULARISER_TERMS if all_terms or self._term_weight(t) > 0]
        if not self.config.regularise or not wanted:
            return {}
        terms: Dict[str, torch.Tensor] = {}
        if "flatten" in wanted:
            terms["flatten"] = losses.flatten_loss(self.scales)
        image_terms = [t for t in wanted if t != "flatten"]
        if not image_terms:
            return terms
        size = tuple(outputs["rgb"].shape[:2])
        prior_depth, prior_normal, weight = self._priors_at_render_size(batch, size)  # type: ignore[arg-type]
        depth = outputs["depth"][..., 0]  # [H, W]
        normal = outputs.get("normal")  # rendered when a term needs it
        normal = normal.permute(2, 0, 1) if normal is not None else None  # [3, H, W]
        if "depth" in image_terms:
            image = self.get_gt_img(batch["image"])[..., :3] if self.config.depth_loss == "edge_aware_log_l1" else None
            terms["depth"] = losses.depth_loss(
                depth, prior_depth, weight, self.config.depth_loss, image, self.config.depth_edge_gamma
            )
        if "normal" in image_terms and normal is not None:
            terms["normal"] = losses.normal_loss(normal, prior_normal, weight)
        if "depth_normal" in image_terms:
            assert self._last_K is not None
            depth_normal = losses.normals_from_rendered_depth(depth, self._last_K)
            temperature = self.config.depth_normal_temperature
            terms["depth_normal"] = losses.depth_normal_loss(
                depth_normal, prior_normal, weight, normal if temperature > 0 and normal is not None else None,
                max(temperature, 1e-6),
            )
        return terms

    def get_metrics_dict(self, outputs, batch) -> Dict[str, torch.Tensor]:
        metrics = super().get_metrics_dict(outputs, batch)
        if self.training:
            for name, value in self.regulariser_terms(outputs, batch).items():
                metrics[f"mvsa/{name}"] = value
        return metrics

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, torch.Tensor]:
        loss_dict = super().get_loss_dict(outputs, batch, metrics_dict)
        if not self.training or not self.config.regularise:
            return loss_dict
        cached = {k[len("mvsa/"):]: v for k, v in (metrics_dict or {}).items() if k.startswith("mvsa/")}
        terms = cached if cached else self.regulariser_terms(outputs, batch)
        for name, value in terms.items():
            loss_dict[f"{name}_loss"] = self._term_weight(name) * value
            if metrics_dict is not None:
                metrics_dict[f"mvsa/{name}"] = value.detach()
        return loss_dict

    # --------------------------------------------------------------- evaluation

    @property
    def lpips_available(self) -> bool:
        return getattr(self.lpips, "available", True)

    def get_image_metrics_and_images(self, outputs, batch):
        metrics, images = super().get_image_metrics_and_images(outputs, batch)
        if not self.lpips_available:
            for key in ("lpips", "cc_lpips"):
                metrics.pop(key, None)
        if outputs.get("depth") is not None:
            depth = outputs["depth"]
            images["depth"] = depth / depth.max().clamp_min(1e-12)
        if "normal" in outputs:
            images["normal"] = (outputs["normal"] + 1.0) / 2.0
        maps = batch_maps(batch, self.device)
        if maps is not None and outputs.get("depth") is not None:
            size = tuple(outputs["rgb"].shape[:2])
            prior = resize_maps(maps["mvsa_depth"], maps["mvsa_normal"], maps["mvsa_confidence"], size)[0][..., 0]
            valid = prior > 0
            if valid.any():
                rel = (outputs["depth"][..., 0][valid] - prior[valid]).abs() / prior[valid]
                metrics["mvsa_depth_abs_rel"] = float(rel.mean())
        return metrics, images


__all__ = ["MVSASplatfactoModel", "MVSASplatfactoModelConfig", "MAP_KEYS", "viewmat_from_c2w", "evaluate_sh"]
