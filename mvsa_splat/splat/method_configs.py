"""`ns-train mvsa-splatfacto` / `mvsa-splatfacto-big`: the nerfstudio method specifications.

Registered through the ``nerfstudio.method_configs`` entry point (pyproject.toml). The trainer
configs are built here directly: importing ``nerfstudio.configs.method_configs`` would discover
the plugins, i.e. import this module again (a circular import under pytest).

Plain Splatfacto on the same (CPU) rasteriser, for comparisons:
``ns-train mvsa-splatfacto --pipeline.model.regularise False ...`` turns every MVSA term off,
renders exactly as Splatfacto and needs no precomputed maps: the datamanager attaches maps where
they exist, and the model alone decides whether it needs them (it refuses to start without).

Importing this module (nerfstudio does, through the entry point, before any command loads a
checkpoint) also allow-lists the numpy scalars nerfstudio's checkpoints hold for torch's
weights-only loading (``mvsa_splat.splat.checkpoint_globals``), so ``ns-viewer``, ``ns-export``,
``ns-render`` and ``ns-eval`` load our runs under torch >= 2.6, and makes nerfstudio's start-up
skip a slow stack walk (``mvsa_splat.splat.startup``).
"""

from __future__ import annotations

from nerfstudio.configs.base_config import ViewerConfig
from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig
from nerfstudio.plugins.types import MethodSpecification

from mvsa_splat.splat.checkpoint_globals import register_checkpoint_globals
from mvsa_splat.splat.datamanager import MVSADatamanagerConfig
from mvsa_splat.splat.model import MVSASplatfactoModelConfig
from mvsa_splat.splat.startup import speed_up_external_method_placeholders

register_checkpoint_globals()
speed_up_external_method_placeholders()


def _optimizers(bilateral_lr: float) -> dict:
    """Splatfacto's optimisers and schedules (nerfstudio 1.1.5)."""
    return {
        "means": {
            "optimizer": AdamOptimizerConfig(lr=1.6e-4, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(lr_final=1.6e-6, max_steps=30000),
        },
        "features_dc": {"optimizer": AdamOptimizerConfig(lr=0.0025, eps=1e-15), "scheduler": None},
        "features_rest": {"optimizer": AdamOptimizerConfig(lr=0.0025 / 20, eps=1e-15), "scheduler": None},
        "opacities": {"optimizer": AdamOptimizerConfig(lr=0.05, eps=1e-15), "scheduler": None},
        "scales": {"optimizer": AdamOptimizerConfig(lr=0.005, eps=1e-15), "scheduler": None},
        "quats": {"optimizer": AdamOptimizerConfig(lr=0.001, eps=1e-15), "scheduler": None},
        "camera_opt": {
            "optimizer": AdamOptimizerConfig(lr=1e-4, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(lr_final=5e-7, max_steps=30000, warmup_steps=1000, lr_pre_warmup=0),
        },
        "bilateral_grid": {
            "optimizer": AdamOptimizerConfig(lr=bilateral_lr, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(lr_final=1e-4, max_steps=30000, warmup_steps=1000, lr_pre_warmup=0),
        },
    }


def _trainer(method_name: str, model: MVSASplatfactoModelConfig, bilateral_lr: float) -> TrainerConfig:
    return TrainerConfig(
        method_name=method_name,
        steps_per_eval_image=100,
        steps_per_eval_batch=0,
        steps_per_save=2000,
        steps_per_eval_all_images=1000,
        max_num_iterations=30000,
        mixed_precision=False,
        pipeline=VanillaPipelineConfig(
            datamanager=MVSADatamanagerConfig(
                dataparser=NerfstudioDataParserConfig(load_3D_points=True),
                cache_images_type="uint8",
            ),
            model=model,
        ),
        optimizers=_optimizers(bilateral_lr),
        viewer=ViewerConfig(num_rays_per_chunk=1 << 15),
        vis="viewer",
    )


mvsa_splatfacto = MethodSpecification(
    config=_trainer("mvsa-splatfacto", MVSASplatfactoModelConfig(), bilateral_lr=2e-3),
    description="Splatfacto regularised by MVSAnywhere depths and normals (runs on CPU too).",
)

mvsa_splatfacto_big = MethodSpecification(
    config=_trainer(
        "mvsa-splatfacto-big",
        MVSASplatfactoModelConfig(cull_alpha_thresh=0.005, densify_grad_thresh=0.0005),
        bilateral_lr=5e-3,
    ),
    description="Larger mvsa-splatfacto: more Gaussians, lower cull threshold.",
)
