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


def _to_tensor(x, name: str, error: type[Exception] = MVSAInputError) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x
    if isinstance(x, np.ndarray):
        # np.asarray(PIL image) is read-only and OpenCV's img[..., ::-1] has negative strides:
        # torch.from_numpy takes neither as is
        x = np.ascontiguousarray(x)
        return torch.from_numpy(x if x.flags.writeable else x.copy())
    raise error(f"{name}: expected a torch.Tensor or numpy array, got {type(x).__name__}")


# ---------------------------------------------------------------------------------------------
# Image layouts: channels-first as the network takes them, channels-last as imageio, PIL
# (np.asarray(img)) and OpenCV (after BGR -> RGB) give them
# ---------------------------------------------------------------------------------------------

_TO_RGB = "convert it to RGB first (PIL: img.convert('RGB'); NumPy: "


def _layouts(lead: tuple[str, ...]) -> tuple[str, str]:
    """The channels-first and channels-last layout names with the leading axes ``lead``."""
    axes = "".join(f"{axis}, " for axis in lead)
    return f"[{axes}3, H, W]", f"[{axes}H, W, 3]"


def _ambiguity_error(shape: tuple[int, ...], name: str, lead: tuple[str, ...], error: type[Exception]) -> Exception:
    first, last = _layouts(lead)
    h_first, w_first = shape[-2:]
    h_last, w_last = shape[-3:-1]
    hint = (
        "with the middle axis also 3 no layout tells them apart (and 3 pixels are too few to match); resize it"
        if shape[-2] == 3
        else f"if it is channels-last, pass np.moveaxis(x, -1, -3) (or x.movedim(-1, -3)), shape "
        f"{(*shape[:-3], 3, h_last, w_last)}; if it is channels-first, pass np.moveaxis(x, -3, -1), "
        f"shape {(*shape[:-3], h_first, w_first, 3)}"
    )
    return error(
        f"{name} {shape} is ambiguous: it could be channels-first {first} with H={h_first}, W={w_first} "
        f"or channels-last {last} with H={h_last}, W={w_last}; {hint}"
    )


def _channels_first(x: torch.Tensor, name: str, lead: tuple[str, ...], error: type[Exception]) -> torch.Tensor:
    """One image array [*lead, 3, H, W] or [*lead, H, W, 3] -> contiguous [*lead, 3, H, W].

    The layout is read from the shape: the channel axis is the one of size 3 (-3 or -1).
    """
    first, last = _layouts(lead)
    shape = tuple(x.shape)
    if x.dim() == len(lead) + 2 and lead and 3 in (shape[-1], shape[-3]):
        one = "one source per reference: x[:, None]" if len(lead) == 2 else "a single source: x[None]"
        raise error(f"{name} {shape} has no {lead[-1]} axis: it must be {first} or {last} ({one})")
    if x.dim() == len(lead) + 2:
        raise error(f"{name} {shape} looks like grayscale (no channel axis): it must be RGB {first} "
                    f"or {last}; {_TO_RGB}np.repeat(x[..., None], 3, axis=-1))")
    if x.dim() != len(lead) + 3:
        raise error(f"{name} must be RGB {first} or {last}, got shape {shape}")
    is_first, is_last = shape[-3] == 3, shape[-1] == 3
    if is_first and is_last:
        raise _ambiguity_error(shape, name, lead, error)
    if is_first:
        return x.contiguous()
    if is_last:
        # contiguous: the same tensor as the caller's channels-first copy (not a channels_last view,
        # on which interpolation may pick other kernels)
        return x.movedim(-1, -3).contiguous()
    for channels, layout in ((shape[-1], last), (shape[-3], first)):
        if channels == 4:
            raise error(f"{name} {shape} looks like RGBA {layout.replace('3', '4')}: it must be RGB; "
                        f"{_TO_RGB}x[..., :3])")
        if channels == 1:
            raise error(f"{name} {shape} looks like grayscale {layout.replace('3', '1')}: it must be RGB; "
                        f"{_TO_RGB}np.repeat(x, 3, axis=-1))")
    raise error(f"{name} must be RGB {first} or {last}, got shape {shape}")


def images_channels_first(
    ref_image, src_images, error: type[Exception] = MVSAInputError
) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """``predict``'s images in any accepted layout -> (ref [B, 3, H, W], src [B, M, 3, H, W], unbatched).

    Accepted (NumPy or torch, each array's layout read from its own shape): reference [3, H, W] /
    [H, W, 3], sources [M, 3, H, W] / [M, H, W, 3]; or batched [B, 3, H, W] / [B, H, W, 3] and
    [B, M, 3, H, W] / [B, M, H, W, 3]. ``error`` is the exception class raised on bad input.
    """
    ref = _to_tensor(ref_image, "ref_image", error)
    src = _to_tensor(src_images, "src_images", error)
    if ref.dim() > 4:
        raise error(f"ref_image must be RGB [3, H, W] / [H, W, 3] or batched [B, 3, H, W] / [B, H, W, 3], "
                    f"got shape {tuple(ref.shape)}")
    unbatched = ref.dim() <= 3
    ref = _channels_first(ref, "ref_image", () if unbatched else ("B",), error)
    src = _channels_first(src, "src_images", ("M",) if unbatched else ("B", "M"), error)
    if unbatched:
        ref, src = ref[None], src[None]
    batch, num_src = src.shape[:2]
    if num_src < 1:
        raise error("src_images: at least one source view is needed")
    if ref.shape[0] != batch:
        raise error(f"src_images has {batch} batch entries but ref_image has {ref.shape[0]}")
    if src.shape[-2:] != ref.shape[-2:]:
        raise error(
            f"src_images of {src.shape[-2]}x{src.shape[-1]} do not match the reference size "
            f"{ref.shape[-2]}x{ref.shape[-1]}: resize them and scale src_K accordingly"
        )
    return ref, src, unbatched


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


# ---------------------------------------------------------------------------------------------
# Camera checks of ``predict`` (named arguments; degenerate geometry would give a silent wrong depth)
# ---------------------------------------------------------------------------------------------

RIGID_TOL = 1e-3
"""Max |R^T R - I| and |det R - 1| of a pose's rotation (a scaled rotation halves or doubles depth)."""


def check_camera_ranks(K, ref_world_T_cam, src_world_T_cam, src_K, unbatched: bool) -> None:
    """With an unbatched image ([3, H, W]) the cameras must be unbatched too (K [3, 3], poses
    [4, 4] and [M, 4, 4]); otherwise the batch axis would be added twice."""
    if not unbatched:
        return
    expected = {"K": (K, 2), "ref_world_T_cam": (ref_world_T_cam, 2), "src_world_T_cam": (src_world_T_cam, 3)}
    if src_K is not None:
        expected["src_K"] = (src_K, 3)
    for name, (tensor, dims) in expected.items():
        if tensor.dim() != dims:
            shape = "[M, 4, 4]" if name == "src_world_T_cam" else "[M, 3, 3]" if name == "src_K" else \
                "[4, 4]" if name == "ref_world_T_cam" else "[3, 3]"
            raise MVSAInputError(
                f"{name} has shape {tuple(tensor.shape)} but ref_image is unbatched ([3, H, W] / [H, W, 3]): "
                f"pass {name} as {shape}, or batch every input (ref_image [B, 3, H, W], K [B, 3, 3], ...)"
            )


def check_camera_geometry(K, ref_world_T_cam, src_world_T_cam, src_K=None) -> None:
    """Batched cameras ([B, 3|4, 3|4], [B, 4, 4], [B, M, 4, 4], [B, M, 3|4, 3|4]) that a depth can be
    computed from: finite, positive focal lengths, rigid poses, sources away from the reference."""
    intrinsics = {"K": K} if src_K is None else {"K": K, "src_K": src_K}
    for name, matrix in intrinsics.items():
        _check_finite(matrix, name)
        focal = torch.stack([matrix[..., 0, 0], matrix[..., 1, 1]], -1)
        if not bool((focal > 0).all()):
            raise MVSAInputError(f"{name}: focal lengths fx, fy must be > 0, got {focal.reshape(-1, 2)[:4].tolist()} "
                                 f"(K is [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels)")
    for name, pose in (("ref_world_T_cam", ref_world_T_cam), ("src_world_T_cam", src_world_T_cam)):
        _check_finite(pose, name)
        rotation = pose[..., :3, :3].double()
        eye = torch.eye(3, dtype=torch.float64, device=pose.device)
        orth = (rotation.transpose(-1, -2) @ rotation - eye).abs().amax(dim=(-1, -2))
        det = (torch.linalg.det(rotation) - 1).abs()
        bottom = (pose[..., 3, :].double() - torch.tensor([0, 0, 0, 1.0], dtype=torch.float64,
                                                           device=pose.device)).abs().amax(-1)
        error = torch.maximum(torch.maximum(orth, det), bottom)
        if bool((error > RIGID_TOL).any()):
            raise MVSAInputError(
                f"{name} is not a rigid camera-to-world transform (rotation not orthonormal with det +1, or "
                f"bottom row not [0, 0, 0, 1]; error {float(error.max()):.3g} > {RIGID_TOL:g}); a scaled "
                f"rotation changes the depth: pass unscaled rotations and put the scale in the translations"
            )
    ref_centre = ref_world_T_cam[:, None, :3, 3].double()  # [B, 1, 3]
    offsets = (src_world_T_cam[..., :3, 3].double() - ref_centre).norm(dim=-1)  # [B, M]
    scale = 1.0 + ref_centre.norm(dim=-1)  # [B, 1]
    no_baseline = (offsets <= 1e-7 * scale).all(dim=1)  # [B]
    if bool(no_baseline.any()):
        batch = no_baseline.nonzero()[:, 0].tolist()
        raise MVSAInputError(
            f"src_world_T_cam: every source camera of batch entry {batch} sits at the reference camera centre "
            f"(no baseline, depth cannot be triangulated); pass sources taken from other positions"
        )
