"""What one MVSA forward pass consumes, and the checks and conversions of ``predict``'s inputs."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch

from mvsa.config import MVSAInputError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# ---------------------------------------------------------------------------------------------
# Inputs of one forward pass
# ---------------------------------------------------------------------------------------------


@dataclass
class MVSAInputs:
    """Everything a forward pass needs, at the model resolution (what the official dataset feeds).

    Images are ImageNet-normalised; K_matching is the K of the matching grid (fx, cx, fy, cy
    scaled by matching_scale, no half-pixel shift). Images may be None when features are given.
    """

    ref_image: torch.Tensor | None  # [B, 3, H, W]
    src_images: torch.Tensor | None  # [B, M, 3, H, W]
    ref_invK_matching: torch.Tensor  # [B, 4, 4]
    src_K_matching: torch.Tensor  # [B, M, 4, 4]
    ref_world_T_cam: torch.Tensor  # [B, 4, 4]
    ref_cam_T_world: torch.Tensor  # [B, 4, 4]
    src_world_T_cam: torch.Tensor  # [B, M, 4, 4]
    src_cam_T_world: torch.Tensor  # [B, M, 4, 4]

    @property
    def batch_size(self) -> int:
        return self.ref_world_T_cam.shape[0]

    @property
    def num_sources(self) -> int:
        return self.src_world_T_cam.shape[1]


def _to_tensor(x, name: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x))
    raise MVSAInputError(f"{name}: expected a torch.Tensor or numpy array, got {type(x).__name__}")


def _as_4x4(K: torch.Tensor) -> torch.Tensor:
    if K.shape[-2:] == (4, 4):
        return K.clone()
    if K.shape[-2:] != (3, 3):
        raise MVSAInputError(f"intrinsics must be [..., 3, 3] or [..., 4, 4], got {tuple(K.shape)}")
    out = torch.zeros(*K.shape[:-2], 4, 4, dtype=K.dtype, device=K.device)
    out[..., :3, :3] = K
    out[..., 3, 3] = 1
    return out


def _check_finite(t: torch.Tensor, name: str) -> None:
    if t.is_floating_point() and not torch.isfinite(t).all():
        raise MVSAInputError(f"{name} contains NaN or infinite values")


_WARNED_CPU_BF16 = False


def cpu_has_native_bf16() -> bool:
    """Whether oneDNN has native bf16 kernels here (AVX512-BF16 / AMX); False on AVX2-only CPUs."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def _warn_if_slow_cpu_bf16() -> None:
    global _WARNED_CPU_BF16
    if not _WARNED_CPU_BF16 and not cpu_has_native_bf16():
        _WARNED_CPU_BF16 = True
        warnings.warn(
            "precision='bf16' on a CPU without native bf16 support (no AVX512-BF16/AMX): matmuls and "
            "convolutions are emulated and run several times slower than fp32; use fp32 here",
            RuntimeWarning,
            stacklevel=3,
        )


def _inverse_pose(world_T_cam: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """cam_T_world inverted in float64 (from the caller's precision), then cast, as the official
    dataset computes it."""
    return torch.linalg.inv(world_T_cam.double()).to(dtype)
