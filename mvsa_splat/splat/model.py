"""MVSASplatfactoModel: Splatfacto regularised by MVSA depths and normals, trainable on a CPU.

What it changes in nerfstudio's SplatfactoModel (1.1.5, gsplat 1.4):
- rasterises with gsplat on CUDA, with ``mvsa_splat.raster.fast`` (numba kernels) on a CPU and with
  ``mvsa_splat.raster.tiles`` (pure PyTorch) where numba is unavailable — one signature
  (``--pipeline.model.rasterizer``);
- does itself what Splatfacto hard-codes with ``.cuda()`` (seed-point colours, intrinsics), in this
  subclass only, and builds the view matrix without ``torch.compile`` (slow to compile on CPUs);
- renders colour, expected depth (``RGB+ED``), the Gaussian normals (shortest scale axis,
  facing the camera, OpenCV camera frame) and their plane distances in *one* rasterisation: the
  SH colours are evaluated first and the rest ride along as extra colour channels; from them the
  "surface_depth" output (``--pipeline.model.surface-depth``: PGSR's planar depth, or expected;
  ``mvsa_splat.splat.surface``), which the depth terms and meshing use;
- starts the seed points with the datamanager's seed shapes (``mvsa_seed_shapes`` in the dataset
  metadata) instead of random rotations and nearest-neighbour spheres;
- adds the depth, normal, depth-normal (VCR-GauS weighted), flattening and opacity-entropy terms of
  ``mvsa_splat.splat.losses``, computed once per render in ``get_loss_dict`` and logged as its own
  entry of the loss dict (weighted) and of the metrics dict (raw, detached, ``mvsa/...``), whichever
  of the two nerfstudio asks for first; refuses at set-up to regularise a capture whose training
  views lack maps (the datamanager records which have them); ``--pipeline.model.regularise False``
  turns the terms off, needs no maps and renders exactly as Splatfacto does (for comparisons);
- LPIPS: torchmetrics downloads AlexNet when it is built; without the weights in the torch hub
  cache it is skipped with one warning instead of failing (``mvsa_splat.splat.offline_lpips``);
- ``get_outputs_for_camera`` (nerfstudio's render-for-display path: the viewer, ns-render, ns-eval)
  adds the geometry as images — ``gaussian_normals``, ``surface_depth``, ``depth_normal_consistency``
  — in place of the raw unit "normal" vectors, which ``get_outputs`` keeps (``mvsa_splat.splat.viewer``);
  its ``viewer_panel`` shows the MVSA maps of the view being trained on in the viewer.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Dict, List, Literal, Optional, Tuple, Type, Union

import torch
import torch.nn.functional as F
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.models.splatfacto import RGB2SH, SplatfactoModel, SplatfactoModelConfig

from mvsa.camera import flip_opencv_opengl
from mvsa.geometry import invert_rigid
from mvsa_splat.raster import tiles
from mvsa_splat.raster.select import get_rasterization
from mvsa_splat.splat import losses
from mvsa_splat.splat import pruning
from mvsa_splat.splat.datamanager import (
    MAP_KEYS,
    MAPS_COVERAGE_KEY,
    MissingMVSAMapsError,
    batch_maps,
    downscale_maps,
    nearest_resize,
    resize_maps,
)
from mvsa_splat.splat.channels import RenderNeeds, colours_with_geometry, evaluate_sh, geometry_outputs
from mvsa_splat.splat.offline_lpips import offline_lpips
from mvsa_splat.splat.seeding import SEED_SHAPES_KEY
from mvsa_splat.splat.surface import SurfaceDepthKind
from mvsa_splat.splat.viewer import MVSAViewerPanel, display_outputs


def masked_area_mean(mask: torch.Tensor, factor: int) -> torch.Tensor:
    """A [H, W, 1] mask area-averaged with Splatfacto's blocks (as its resize_image)."""
    return F.avg_pool2d(mask.permute(2, 0, 1)[None], factor, stride=factor)[0].permute(1, 2, 0)


GAUSSIAN_PARAMS = ("means", "quats", "scales", "opacities", "features_dc", "features_rest")
"""Splatfacto's per-Gaussian parameters (scales and opacities before exp / sigmoid)."""
REGULARISER_TERMS = tuple(t for t, cls in losses.LOSS_TERM_CONFIGS.items() if issubclass(cls, losses.TermConfig))
"""depth, normal, depth_normal, flatten, opacity: the terms with a weight and warm-up."""
GAUSSIAN_TERMS = ("flatten", "opacity")
"""The terms of the Gaussians' parameters alone (no render, no maps)."""
SURFACE_TERMS = ("depth", "depth_normal")
"""The terms of the rendered surface depth."""


@dataclass
class MVSASplatfactoModelConfig(SplatfactoModelConfig):
    """Splatfacto with MVSA depth / normal priors (defaults from configs/splat_losses.yaml)."""

    _target: Type = field(default_factory=lambda: MVSASplatfactoModel)
    regularise: bool = True
    """Use the MVSA priors. False = plain Splatfacto (same rasteriser), for comparisons."""
    rasterizer: Literal["auto", "gsplat", "torch"] = "auto"
    """auto: gsplat's CUDA rasteriser on a CUDA device where its backend builds and renders, the compiled
    (numba) tile rasteriser on a CPU, the pure-PyTorch one elsewhere (mvsa_splat.raster.select);
    gsplat / torch: that one."""
    depth: losses.DepthTermConfig = field(default_factory=losses.loss_default("depth"))
    """Depth term between the rendered surface depth (--pipeline.model.surface-depth) and the MVSA depth."""
    normal: losses.TermConfig = field(default_factory=losses.loss_default("normal"))
    """L1 + (1 - cos) between the rendered Gaussian normals (shortest scale axis) and the MVSA normals."""
    depth_normal: losses.DepthNormalTermConfig = field(default_factory=losses.loss_default("depth_normal"))
    """L1 + (1 - cos) between the normals of the rendered surface depth (its gradients) and the MVSA normals."""
    flatten: losses.TermConfig = field(default_factory=losses.loss_default("flatten"))
    """Mean over Gaussians of the smallest scale (nerfstudio units), as the official regsplatfacto."""
    opacity: losses.TermConfig = field(default_factory=losses.loss_default("opacity"))
    """Mean binary entropy of the opacities: drives each to 0 or 1 (floaters fade, surfaces turn opaque)."""
    surface_depth: SurfaceDepthKind = "planar"
    """The depth of the surface ("surface_depth" output, the depth and depth-normal terms, meshing):
    planar = PGSR's unbiased depth, where each ray meets the alpha-blended plane of the Gaussians
    (their normals and plane distances render as extra colour channels); expected = the
    alpha-blended Gaussian centre depth (Splatfacto's "depth", biased on tilted surfaces and edges)."""
    confidence: losses.ConfidenceConfig = field(default_factory=losses.loss_default("confidence"))
    """Which pixels of the MVSA maps the image terms use (all are also limited to valid MVSA depth)."""
    prior_prune: pruning.PriorPruneConfig = field(default_factory=pruning.PriorPruneConfig)
    """Prior-aware pruning: remove Gaussians in front of a confident MVSA depth in every view that sees them."""


def viewmat_from_c2w(camera_to_worlds: torch.Tensor) -> torch.Tensor:
    """gsplat view matrices [C, 4, 4] (world -> OpenCV camera) of nerfstudio camera-to-worlds
    [C, 3, 4] (OpenGL camera frame): the inverse of the OpenCV camera-to-world (differentiable)."""
    return invert_rigid(flip_opencv_opengl(camera_to_worlds))  # [C, 4, 4]


TERMS_KEY = "mvsa_terms"
"""Key of a training render's outputs under which get_loss_dict keeps its raw regulariser values."""


def as_metrics(terms: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """Raw regulariser values as metrics: ``mvsa/<term>``, detached (logged, never back-propagated)."""
    return {f"mvsa/{name}": value.detach() for name, value in terms.items()}


# ----------------------------------------------------------------------------- the model


class MVSASplatfactoModel(SplatfactoModel):
    """Splatfacto with MVSA priors; see the module docstring."""

    config: MVSASplatfactoModelConfig

    def populate_modules(self) -> None:
        self._refuse_training_without_maps()
        seed = self.seed_points
        seed_colours = None
        if seed is not None and not self.config.random_init and seed[1].shape[0] > 0:
            # Splatfacto builds the seed colours with .cuda(); hand it no colours and set them here.
            seed_colours = seed[1].float()
            self.seed_points = (seed[0], seed[1][:0])
        try:
            with offline_lpips():
                super().populate_modules()
        finally:
            self.seed_points = seed
        if seed_colours is not None:
            rgb = seed_colours / 255.0
            dc = RGB2SH(rgb) if self.config.sh_degree > 0 else torch.logit(rgb, eps=1e-10)
            self.gauss_params["features_dc"].data.copy_(dc)
            self.gauss_params["features_rest"].data.zero_()
        self._apply_seed_shapes()
        self._last_K: Optional[torch.Tensor] = None
        self.viewer_panel = MVSAViewerPanel()  # found and set up by nerfstudio's viewer, when there is one
        self._trained_view: Optional[int] = None  # the image of the last training step, for the panel
        if self.config.rasterize_mode not in ("antialiased", "classic"):  # Splatfacto checks it at each render
            raise ValueError(f"--pipeline.model.rasterize-mode {self.config.rasterize_mode!r}: use 'classic' or 'antialiased'")

    def _apply_seed_shapes(self) -> None:
        """Orient and size the first n Gaussians as the datamanager's seed shapes say (flat along
        the MVSA normal, as wide as a pixel's footprint) instead of Splatfacto's random rotations and
        nearest-neighbour spheres; nothing without shapes or with random_init (no seed points used)."""
        shapes = self.kwargs.get("metadata", {}).get(SEED_SHAPES_KEY)
        if shapes is None or self.config.random_init:
            return
        quats = torch.as_tensor(shapes.quats, dtype=torch.float32)  # [n, 4] wxyz
        log_scales = torch.as_tensor(shapes.log_scales, dtype=torch.float32)  # [n, 3]
        n = quats.shape[0]
        if quats.shape != (n, 4) or log_scales.shape != (n, 3):
            raise ValueError(
                f"dataset metadata {SEED_SHAPES_KEY!r}: quats must be [n, 4] and log_scales [n, 3], got "
                f"{tuple(quats.shape)} and {tuple(log_scales.shape)}; the datamanager wrote inconsistent seed shapes"
            )
        available = 0 if self.seed_points is None else int(self.seed_points[0].shape[0])
        if n > available:
            raise ValueError(
                f"dataset metadata {SEED_SHAPES_KEY!r}: shapes for {n} seed points but the model was seeded with "
                f"{available}; the datamanager must put the shaped points first in points3D_xyz (or drop the shapes)"
            )
        with torch.no_grad():
            self.gauss_params["quats"][:n] = quats.to(self.gauss_params["quats"].device)
            self.gauss_params["scales"][:n] = log_scales.to(self.gauss_params["scales"].device)

    def _refuse_training_without_maps(self) -> None:
        """Before training starts: the regularisers need maps for every training view, and the
        datamanager says in the dataset metadata whether there are (a datamanager that does not say
        is caught at the first batch without maps, in _priors_at_render_size)."""
        coverage = self.kwargs.get("metadata", {}).get(MAPS_COVERAGE_KEY)
        problem = coverage.problem() if self.config.regularise and coverage is not None else None
        if problem is not None:
            raise problem

    # --------------------------------------------------------------- rendering

    def _rasterization(self) -> Callable:
        """gsplat's ``rasterization`` or ours (the same signature), as --pipeline.model.rasterizer says."""
        if self.config.rasterizer == "auto":
            return get_rasterization(self.device)
        if self.config.rasterizer == "gsplat":
            from gsplat.rendering import rasterization

            return rasterization
        return tiles.rasterization

    def uses_cpu_rasteriser(self) -> bool:
        """True when renders go through one of our CPU rasterisers (mvsa_splat.raster) instead of gsplat's CUDA one."""
        return getattr(self._rasterization(), "__module__", "").startswith("mvsa_splat.raster")

    def _needed_renders(self) -> RenderNeeds:
        """What this render must carry: evaluation everything (the surface depth as configured);
        training only what the regularisers active at this step use."""
        cfg = self.config
        planar = cfg.surface_depth == "planar"
        if not self.training:
            return RenderNeeds(expected_depth=True, normals=True, planes=planar, surface_depth=True, depth_spread=True)
        active = {t for t in REGULARISER_TERMS if cfg.regularise and self._term_weight(t) > 0}
        surface_depth = bool(active & set(SURFACE_TERMS))
        normals = "normal" in active or ("depth_normal" in active and cfg.depth_normal.temperature > 0)
        return RenderNeeds(
            expected_depth=cfg.output_depth_during_training or (surface_depth and not planar),
            normals=normals or (surface_depth and planar),
            planes=surface_depth and planar,
            surface_depth=surface_depth,
        )

    def _gaussians_in_crop(self) -> Optional[Dict[str, torch.Tensor]]:
        """The Gaussians' parameters (N rows each) inside the viewer's crop box, as Splatfacto crops
        them (evaluation only); None when the box holds none."""
        params = {name: self.gauss_params[name] for name in GAUSSIAN_PARAMS}
        if self.crop_box is None or self.training:
            return params
        inside = self.crop_box.within(self.means).squeeze()
        return {name: value[inside] for name, value in params.items()} if inside.sum() > 0 else None

    def _camera_matrices(self, camera: Cameras) -> Tuple[torch.Tensor, torch.Tensor, int, int]:
        """(view matrix [1, 4, 4], K [1, 3, 3], width, height) at the render's resolution, on the
        model's device: Splatfacto puts K on ``.cuda()`` and builds its view matrix with a
        torch.compile'd function (slow to compile on a CPU)."""
        if self.training:
            assert camera.shape[0] == 1, "Only one camera at a time"
            camera_to_worlds = self.camera_optimizer.apply_to_camera(camera)
        else:
            camera_to_worlds = camera.camera_to_worlds
        factor = self._get_downscale_factor()
        camera.rescale_output_resolution(1 / factor)
        K = camera.get_intrinsics_matrices().to(self.device)  # [1, 3, 3]
        width, height = int(camera.width.item()), int(camera.height.item())
        camera.rescale_output_resolution(factor)
        return viewmat_from_c2w(camera_to_worlds.to(self.device)), K, width, height

    def _colours(self, gaussians: Dict[str, torch.Tensor], viewmat: torch.Tensor, with_normals: bool,
                 with_planes: bool = False, with_depth_moments: bool = False) -> Tuple[torch.Tensor, Optional[int]]:
        """(colours, sh_degree) for the rasteriser. Without normals Splatfacto's: the SH coefficients
        [N, K, 3] (sigmoid colours [N, 3] at SH degree 0). With them the colours are evaluated here
        and the Gaussian normals ride along as three more channels, [1, N, 6], so that one pass
        renders both; with_planes adds their plane distances, [1, N, 7] (mvsa_splat.splat.channels)."""
        cfg = self.config
        sh_degree = min(self.step // cfg.sh_degree_interval, cfg.sh_degree) if cfg.sh_degree > 0 else None
        coeffs = torch.cat((gaussians["features_dc"][:, None, :], gaussians["features_rest"]), dim=1)  # [N, K, 3]
        if not with_normals:
            return (coeffs if sh_degree is not None else torch.sigmoid(coeffs).squeeze(1)), sh_degree
        if sh_degree is None:
            rgb = torch.sigmoid(gaussians["features_dc"])[None]  # [1, N, 3]
        else:
            rgb = evaluate_sh(sh_degree, coeffs, gaussians["means"], viewmat)  # [1, N, 3]
        geometry = (gaussians["means"], gaussians["quats"], gaussians["scales"], viewmat)
        return colours_with_geometry(rgb, *geometry, with_planes, with_depth_moments), None  # [1, N, 6 to 9]

    def _outputs(self, camera: Cameras, render: torch.Tensor, alpha: torch.Tensor, needs: RenderNeeds, K: torch.Tensor) -> Dict:
        """Splatfacto's outputs of render [1, H, W, 3 (+3 normals (+1 plane distance)) (+1 expected
        depth)] and alpha [1, H, W, 1]: rgb over the background (bilateral grid in training), depth
        (None without), accumulation, background; plus "normal" [H, W, 3] (unit) and
        "surface_depth" [H, W, 1] (0 where undefined) when rendered. K [3, 3] of the render."""
        height, width = alpha.shape[1:3]
        background = self._get_background_color()  # [3]
        rgb = torch.clamp(render[..., :3] + (1 - alpha) * background, 0.0, 1.0)  # [1, H, W, 3]
        if self.config.use_bilateral_grid and self.training and camera.metadata is not None and "cam_idx" in camera.metadata:
            rgb = self._apply_bilateral_grid(rgb, camera.metadata["cam_idx"], height, width)
        depth = render[..., -1:] if needs.expected_depth else None  # [1, H, W, 1]
        outputs: Dict = {
            "rgb": rgb.squeeze(0),
            "depth": torch.where(alpha > 0, depth, depth.detach().max()).squeeze(0) if depth is not None else None,
            "accumulation": alpha.squeeze(0),
            "background": background if self.training else background.expand(height, width, 3),
        }
        outputs.update(geometry_outputs(render, alpha, needs, K))
        return outputs

    def get_outputs(self, camera: Cameras) -> Dict[str, Union[torch.Tensor, List]]:
        """Splatfacto's render, step for step, with three differences (one method each): the
        camera matrices on the model's device, the rasteriser, and the extra channels."""
        if not isinstance(camera, Cameras):
            raise TypeError(f"{type(self).__name__}.get_outputs takes a nerfstudio Cameras, got {type(camera).__name__}")
        gaussians = self._gaussians_in_crop()
        if gaussians is None:
            return self.get_empty_outputs(int(camera.width.item()), int(camera.height.item()), self.background_color)
        viewmat, K, width, height = self._camera_matrices(camera)
        self._last_K = K[0]  # the depth-normal term differentiates the depth with it
        needs = self._needed_renders()
        colours, sh_degree = self._colours(gaussians, viewmat, needs.normals, needs.planes, needs.depth_spread)
        render, alpha, self.info = self._rasterization()(
            means=gaussians["means"], quats=gaussians["quats"], scales=torch.exp(gaussians["scales"]),
            opacities=torch.sigmoid(gaussians["opacities"]).squeeze(-1), colors=colours, viewmats=viewmat, Ks=K,
            width=width, height=height, packed=False, near_plane=0.01, far_plane=1e10,
            render_mode="RGB+ED" if needs.expected_depth else "RGB", sh_degree=sh_degree, sparse_grad=False,
            absgrad=self.strategy.absgrad, rasterize_mode=self.config.rasterize_mode,
        )
        if self.training:
            self.strategy.step_pre_backward(self.gauss_params, self.optimizers, self.strategy_state, self.step, self.info)
        return self._outputs(camera, render, alpha, needs, K[0])

    def get_outputs_for_camera(self, camera: Cameras, obb_box=None) -> Dict[str, torch.Tensor]:
        """Splatfacto's display render plus the geometry as images (mvsa_splat.splat.viewer); the raw
        unit normals are left out (as colours they would wrap around), get_outputs has them."""
        outputs = super().get_outputs_for_camera(camera, obb_box=obb_box)
        if self._last_K is not None:
            outputs.update(display_outputs(outputs, self._last_K))
        outputs.pop("normal", None)
        return outputs

    # --------------------------------------------------------------- regularisers

    def _term_weight(self, term: str) -> float:
        """The current weight of regulariser ``term`` (one of REGULARISER_TERMS)."""
        term_config: losses.TermConfig = getattr(self.config, term)
        return term_config.weight_at(self.step)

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
            raise MissingMVSAMapsError(
                f"mvsa-splatfacto: training image {batch.get('image_idx')} has no MVSA maps (no mvsa_depth in the "
                "batch); run `mvsa_splat precompute --data CAPTURE` and train with the mvsa-splatfacto datamanager, "
                "or train plain Splatfacto with --pipeline.model.regularise False"
            )
        depth, normal, conf = maps["mvsa_depth"], maps["mvsa_normal"], maps["mvsa_confidence"]
        if factor > 1 and depth.shape[0] // factor == size[0] and depth.shape[1] // factor == size[1]:
            depth, normal, conf = downscale_maps(depth, normal, conf, factor)
        depth, normal, conf = resize_maps(depth, normal, conf, size)
        confidence = self.config.confidence
        if confidence.threshold <= 0 and confidence.soft:
            weight = conf[..., 0]  # the dataset zeroes the confidence of invalid depth
        else:
            weight = losses.prior_weight(depth[..., 0], conf[..., 0], confidence.threshold, confidence.soft)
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
        ``depth_normal``, ``flatten``, ``opacity`` — those with a non-zero current weight (all with
        all_terms). The depth terms use outputs["surface_depth"], only where it is defined."""
        wanted = [t for t in REGULARISER_TERMS if all_terms or self._term_weight(t) > 0]
        if not self.config.regularise or not wanted:
            return {}
        terms: Dict[str, torch.Tensor] = {}
        if "flatten" in wanted:
            terms["flatten"] = losses.flatten_loss(self.scales)
        if "opacity" in wanted:
            terms["opacity"] = losses.opacity_entropy_loss(self.opacities)
        image_terms = [t for t in wanted if t not in GAUSSIAN_TERMS]
        if not image_terms:
            return terms
        size = tuple(outputs["rgb"].shape[:2])
        prior_depth, prior_normal, weight = self._priors_at_render_size(batch, size)  # type: ignore[arg-type]
        if "surface_depth" in outputs:
            depth = outputs["surface_depth"][..., 0]  # [H, W]
            # 0 = no surface there: compared with the prior it would be a (gradient-free) error
            surface_weight = weight * (depth > 0).to(weight.dtype)
        else:  # all_terms asked for a term this step's render does not carry
            depth, surface_weight = None, weight
        normal = outputs.get("normal")  # rendered when a term needs it
        normal = normal.permute(2, 0, 1) if normal is not None else None  # [3, H, W]
        if "depth" in image_terms and depth is not None:
            depth_cfg = self.config.depth
            image = self.get_gt_img(batch["image"])[..., :3] if depth_cfg.kind == "edge_aware_log_l1" else None
            terms["depth"] = losses.depth_loss(
                depth, prior_depth, surface_weight, depth_cfg.kind, image, depth_cfg.edge_gamma
            )
        if "normal" in image_terms and normal is not None:
            terms["normal"] = losses.normal_loss(normal, prior_normal, weight)
        if "depth_normal" in image_terms and depth is not None:
            assert self._last_K is not None
            depth_normal = losses.normals_from_rendered_depth(depth, self._last_K)
            temperature = self.config.depth_normal.temperature
            terms["depth_normal"] = losses.depth_normal_loss(
                depth_normal, prior_normal, surface_weight, normal if temperature > 0 and normal is not None else None,
                max(temperature, 1e-6),
            )
        return terms

    def get_metrics_dict(self, outputs, batch) -> Dict[str, torch.Tensor]:
        metrics = super().get_metrics_dict(outputs, batch)
        # nerfstudio calls this first and hands the dict to get_loss_dict, which adds the terms to it;
        # called after get_loss_dict, this copies the terms that call computed for these outputs
        metrics.update(as_metrics(outputs.get(TERMS_KEY, {})))
        return metrics

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, torch.Tensor]:
        loss_dict = super().get_loss_dict(outputs, batch, metrics_dict)
        if not self.training:
            return loss_dict
        self._trained_view = int(batch["image_idx"]) if "image_idx" in batch else None
        if TERMS_KEY not in outputs:  # computed once per render, kept with it (nothing stale later)
            outputs[TERMS_KEY] = self.regulariser_terms(outputs, batch)
        terms: Dict[str, torch.Tensor] = outputs[TERMS_KEY]
        loss_dict.update({f"{name}_loss": self._term_weight(name) * value for name, value in terms.items()})
        if metrics_dict is not None:
            metrics_dict.update(as_metrics(terms))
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
        if "surface_depth" in outputs:
            surface_depth = outputs["surface_depth"]
            images["surface_depth"] = surface_depth / surface_depth.max().clamp_min(1e-12)
        if "gaussian_normals" in outputs:
            images["normal"] = outputs["gaussian_normals"]
        elif "normal" in outputs:
            images["normal"] = (1.0 - outputs["normal"]) / 2.0
        maps = batch_maps(batch, self.device)
        if maps is not None and outputs.get("depth") is not None:
            size = tuple(outputs["rgb"].shape[:2])
            prior = resize_maps(maps["mvsa_depth"], maps["mvsa_normal"], maps["mvsa_confidence"], size)[0][..., 0]
            valid = prior > 0
            if valid.any():
                rel = (outputs["depth"][..., 0][valid] - prior[valid]).abs() / prior[valid]
                metrics["mvsa_depth_abs_rel"] = float(rel.mean())
            surface_depth = outputs["surface_depth"][..., 0] if "surface_depth" in outputs else None
            defined = valid & (surface_depth > 0) if surface_depth is not None else None
            if defined is not None and defined.any():
                rel = (surface_depth[defined] - prior[defined]).abs() / prior[defined]
                metrics["mvsa_surface_depth_abs_rel"] = float(rel.mean())
        return metrics, images

    # --------------------------------------------------------------- prior-aware pruning

    def get_training_callbacks(self, training_callback_attributes: TrainingCallbackAttributes) -> List[TrainingCallback]:
        """Splatfacto's callbacks, then (regularising, pruning on) the prior-aware pruning after its refinement."""
        callbacks = super().get_training_callbacks(training_callback_attributes)
        if self.config.regularise and self.config.prior_prune.every > 0:
            datamanager = training_callback_attributes.pipeline.datamanager
            callbacks.append(TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], self.prune_floaters, args=[datamanager]))
        callbacks.append(TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], self._follow_in_viewer))
        return callbacks

    def _follow_in_viewer(self, step: int) -> None:
        """Show the MVSA maps of the view just trained on in the viewer's prior panel (no viewer: nothing)."""
        self.viewer_panel.after_train_step(self._trained_view)

    def prune_floaters(self, datamanager, step: int) -> int:
        """At the pruning steps: remove the Gaussians in front of the training views' MVSA depth
        (mvsa_splat.splat.pruning); returns how many."""
        if not self.config.prior_prune.due(step):
            return 0
        if "_prune_views" not in self.__dict__:  # fixed priors and cameras (the camera optimiser is off by default)
            self._prune_views = pruning.prior_views_of(datamanager, viewmat_from_c2w, self.config.prior_prune.max_views, self.device)
        if self._prune_views is None:  # no training view has maps: nothing to compare with
            return 0
        return pruning.prune_floaters(self.gauss_params, self.optimizers, self.strategy_state, self._prune_views, self.config.prior_prune, step)


__all__ = ["MVSASplatfactoModel", "MVSASplatfactoModelConfig", "MAP_KEYS", "viewmat_from_c2w"]
