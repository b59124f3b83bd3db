"""The ``MVSA.predict`` API on a tiny configuration of the same architecture (fast on CPU).

Parity with the official code is in test_parity.py; here: batching, resizing and K scaling,
given depth ranges, precomputed features, precision/dtype, and clear errors for bad input.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest
import torch

import mvsa
from mvsa.config import MVSAConfig, MVSAInputError, load_config

H, W = 64, 96


def tiny_config(kind: str = "hero") -> MVSAConfig:
    """The architecture of ``configs/mvsa_<kind>.yaml``, narrowed and shortened."""
    full = load_config(kind)
    return dataclasses.replace(
        full,
        resolution=(H, W),
        num_depth_planes=16,
        mlp_channels=(46, 16, 16, 2),
        vit=dataclasses.replace(full.vit, embed_dim=48, depth=4, num_heads=2, mlp_ratio=2.0),
        mono_layers=(0, 1, 2, 3),
        fused_blocks=(2, 3),
        cv_output_blocks=(0, 1, 2, 3),
        patch_embed_channels=(16, 32),
        patch_embed_projections=(8, 16),
        dpt_features=16,
        dpt_out_channels=(8, 16, 32, 48),
        dpt_head_features=8,
    )


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return mvsa.build_model(config=tiny_config("hero"))


def look_at(eye, target) -> np.ndarray:
    """OpenCV camera-to-world looking from ``eye`` at ``target`` (world y down)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = eye
    return pose


def scene(seed: int, num_src: int = 3, h: int = H, w: int = W):
    rng = np.random.default_rng(seed)
    images = torch.from_numpy(rng.integers(0, 256, size=(num_src + 1, 3, h, w), dtype=np.uint8))
    f = 0.8 * w
    K = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], dtype=torch.float32)
    target = np.array([0.0, 0.0, 3.0])
    eyes = [np.zeros(3)] + [rng.normal(scale=0.15, size=3) for _ in range(num_src)]
    poses = torch.from_numpy(np.stack([look_at(e, target) for e in eyes])).float()
    return images[0], images[1:], K, poses[0], poses[1:]


def test_unbatched_and_batched_calls_agree(tiny):
    a, b = scene(1), scene(2)
    single = [tiny.predict(*s) for s in (a, b)]
    assert tuple(single[0].depth.shape) == (H, W) and tuple(single[0].sky.shape) == (H, W)
    batched = tiny.predict(*(torch.stack([x, y]) for x, y in zip(a, b)))
    assert tuple(batched.depth.shape) == (2, H, W)
    assert batched.num_passes == 2 and len(batched.outputs) == 2
    for i in range(2):
        torch.testing.assert_close(batched.depth[i], single[i].depth, rtol=1e-4, atol=1e-6)
        for p in range(2):
            torch.testing.assert_close(batched.depth_ranges[p][0][i], single[i].depth_ranges[p][0][0])
            torch.testing.assert_close(batched.depth_ranges[p][1][i], single[i].depth_ranges[p][1][0])
    d = single[0].depth
    (lo2, hi2) = single[0].depth_ranges[1]
    assert torch.isfinite(d).all() and float(d.min()) >= float(lo2) * 0.999 and float(d.max()) <= float(hi2) * 1.001


def test_heuristic_range_scales_with_the_poses(tiny):
    ref, src, K, ref_pose, src_pose = scene(3)
    base = tiny.predict(ref, src, K, ref_pose, src_pose, num_refinements=0)
    scaled_ref, scaled_src = ref_pose.clone(), src_pose.clone()
    scaled_ref[:3, 3] *= 10
    scaled_src[:, :3, 3] *= 10
    scaled = tiny.predict(ref, src, K, scaled_ref, scaled_src, num_refinements=0)
    for (lo, hi), (lo10, hi10) in zip(base.depth_ranges, scaled.depth_ranges):
        torch.testing.assert_close(lo10, 10 * lo, rtol=1e-5, atol=0)
        torch.testing.assert_close(hi10, 10 * hi, rtol=1e-5, atol=0)
    # baseline heuristic by hand: min = min_i |c_i - c_ref| fx / W, max = max_i |...| fx / (0.01 W)
    dist = torch.linalg.norm(src_pose[:, :3, 3] - ref_pose[:3, 3], dim=-1)
    fx = float(K[0, 0])
    assert float(base.depth_ranges[0][0]) == pytest.approx(float(dist.min()) * fx / W, rel=1e-5)
    assert float(base.depth_ranges[0][1]) == pytest.approx(float(dist.max()) * fx / (0.01 * W), rel=1e-5)


def test_images_of_another_size_are_resized_and_K_scaled(tiny):
    ref, src, K, ref_pose, src_pose = scene(4, h=2 * H, w=2 * W)
    K[:2] *= 2  # K of the 2x images (pixel-centre convention: fx, cx, fy, cy scale with the image)
    big = tiny.predict(ref, src, K, ref_pose, src_pose, num_refinements=0)
    assert tuple(big.depth.shape) == (2 * H, 2 * W)
    assert tuple(big.outputs[0]["depth_pred_s0_b1hw"].shape) == (1, 1, H, W)  # network resolution

    def shrink(x):  # the resize predict applies: bilinear, antialiased, on [0, 1] values
        return torch.nn.functional.interpolate(x.float() / 255, size=(H, W), mode="bilinear", antialias=True)

    K_small = K.clone()
    K_small[:2] /= 2
    small = tiny.predict(shrink(ref[None])[0], shrink(src), K_small, ref_pose, src_pose, num_refinements=0)
    torch.testing.assert_close(big.depth_ranges, small.depth_ranges, rtol=1e-6, atol=0)
    torch.testing.assert_close(big.outputs[0]["depth_pred_s0_b1hw"], small.outputs[0]["depth_pred_s0_b1hw"],
                               rtol=1e-5, atol=1e-6)
    upsampled = torch.nn.functional.interpolate(small.depth[None, None], size=(2 * H, 2 * W), mode="bilinear")
    torch.testing.assert_close(big.depth, upsampled[0, 0], rtol=1e-5, atol=1e-6)
    K_m = tiny.matching_K(K[None], (2 * H, 2 * W))[0]
    torch.testing.assert_close(K_m[:2, :3], K_small[:2] * 0.25, rtol=0, atol=0)  # no half-pixel shift


def test_given_depth_range_replaces_the_heuristic(tiny):
    ref, src, K, ref_pose, src_pose = scene(5)
    pred = tiny.predict(ref, src, K, ref_pose, src_pose, depth_range=(0.5, 20.0), num_refinements=2)
    assert pred.num_passes == 3
    assert float(pred.depth_ranges[0][0]) == 0.5 and float(pred.depth_ranges[0][1]) == 20.0
    for (lo, hi), (lo_next, hi_next) in zip(pred.depth_ranges, pred.depth_ranges[1:]):
        assert float(lo_next) > 0 and float(lo_next) < float(hi_next)
    planes = pred.outputs[0]["depth_planes_bd"][0]
    assert float(planes[0]) == pytest.approx(0.5) and float(planes[-1]) == pytest.approx(20.0)
    ratios = planes[1:] / planes[:-1]
    torch.testing.assert_close(ratios, torch.full_like(ratios, (20.0 / 0.5) ** (1 / 15)), rtol=1e-5, atol=0)
    single = tiny.predict(ref, src, K, ref_pose, src_pose, depth_range=(0.5, 20.0), num_refinements=0)
    assert single.num_passes == 1 and float(single.depth.max()) <= 20.0 * 1.0001


def test_precomputed_features_give_the_same_depth(tiny):
    ref, src, K, ref_pose, src_pose = scene(6)
    full = tiny.predict(ref, src, K, ref_pose, src_pose, return_intermediates=True)
    with torch.inference_mode():
        ref_n = tiny.preprocess_images(ref[None])  # [1, 3, H, W]
        src_n = tiny.preprocess_images(src)  # [M, 3, H, W]
        ref_feats = tiny.matching_features(ref_n)  # [1, C, H/4, W/4]
        src_feats = tiny.matching_features(src_n)[None]  # [1, M, C, H/4, W/4]
        mono = tiny.mono_features(ref_n)
    assert tuple(ref_feats.shape) == (1, 16, H // 4, W // 4) and len(mono) == 4
    assert tuple(mono[0][0].shape) == (1, (H // 16) * (W // 16), 48) and tuple(mono[0][1].shape) == (1, 48)
    cached = tiny.predict(ref, src, K, ref_pose, src_pose, ref_matching_feats=ref_feats,
                          src_matching_feats=src_feats, mono_feats=mono)
    torch.testing.assert_close(cached.depth, full.depth, rtol=0, atol=0)
    torch.testing.assert_close(full.outputs[0]["ref_matching_feats"], ref_feats, rtol=0, atol=0)


def test_precision_and_dtype(tiny):
    ref, src, K, ref_pose, src_pose = scene(7)
    fp32 = tiny.predict(ref, src, K, ref_pose, src_pose)
    with warnings.catch_warnings():  # slow-CPU-bf16 warning on AVX2-only machines
        warnings.simplefilter("ignore", RuntimeWarning)
        bf16 = tiny.predict(ref, src, K, ref_pose, src_pose, precision="bf16")
    assert bf16.depth.dtype == torch.float32
    rel = (bf16.depth - fp32.depth).abs() / fp32.depth
    assert float(rel.median()) < 0.05
    double = mvsa.build_model(config=tiny_config("dot"))
    double.load_state_dict(tiny.state_dict(), strict=False)
    d32 = double.predict(ref, src, K, ref_pose, src_pose)
    double.double()
    d64 = double.predict(ref, src, K, ref_pose, src_pose)
    assert d64.depth.dtype == torch.float64
    torch.testing.assert_close(d64.depth.float(), d32.depth, rtol=1e-3, atol=1e-5)


def test_resolution_can_be_changed(tiny):
    model = mvsa.build_model(config=tiny_config("dot"))
    model.resolution = (96, 128)
    ref, src, K, ref_pose, src_pose = scene(8, h=96, w=128)
    pred = model.predict(ref, src, K, ref_pose, src_pose)
    assert tuple(pred.depth.shape) == (96, 128)
    assert tuple(pred.outputs[-1]["depth_pred_s3_b1hw"].shape) == (1, 1, 1, 2)  # floor(H/64), floor(W/64)
    assert tuple(pred.outputs[-1]["depth_pred_s2_b1hw"].shape) == (1, 1, 96 // 16, 128 // 16)
    assert model.cost_volume.backprojector.pix_coords_13N.shape == (1, 3, 24 * 32)
    assert pred.outputs[-1]["overall_mask_bhw"] is None


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda a: {**a, "ref_image": a["ref_image"][:2]}, "RGB"),
        (lambda a: {**a, "src_images": a["src_images"][:, :, :10]}, "do not match"),
        (lambda a: {**a, "ref_image": a["ref_image"].float() * 2}, r"\[0, 1\]"),
        (lambda a: {**a, "K": a["K"][:2]}, "K must be"),
        (lambda a: {**a, "ref_world_T_cam": a["ref_world_T_cam"] * math.nan}, "NaN"),
        (lambda a: {**a, "src_world_T_cam": a["src_world_T_cam"][:, :3]}, "poses must be"),
        (lambda a: {**a, "src_images": a["src_images"][:0], "src_world_T_cam": a["src_world_T_cam"][:0]}, "at least one"),
        (lambda a: {**a, "depth_range": (5.0, 1.0)}, "min_depth < max_depth"),
        (lambda a: {**a, "precision": "fp8"}, "precision"),
        (lambda a: {**a, "ref_image": a["ref_image"].tolist()}, "expected a torch.Tensor"),
    ],
)
def test_bad_inputs_get_clear_errors(tiny, mutate, message):
    ref, src, K, ref_pose, src_pose = scene(9)
    args = {"ref_image": ref, "src_images": src, "K": K, "ref_world_T_cam": ref_pose, "src_world_T_cam": src_pose}
    with pytest.raises(MVSAInputError, match=message):
        tiny.predict(**mutate(args))


def test_channels_last_images_as_imageio_pil_and_opencv_give_them(tiny):
    from PIL import Image

    ref, src, K, ref_pose, src_pose = scene(10)  # [3, H, W], [M, 3, H, W] uint8
    channels_first = tiny.predict(ref, src, K, ref_pose, src_pose, num_refinements=0)
    ref_hw3 = ref.permute(1, 2, 0).numpy().copy()  # [H, W, 3] as imageio.imread gives it
    src_mhw3 = src.permute(0, 2, 3, 1).numpy().copy()  # [M, H, W, 3]
    # exact: the conversion gives the same contiguous channels-first tensor, so the same forward
    inputs = {
        "imageio": (ref_hw3, src_mhw3),
        "PIL": (np.asarray(Image.fromarray(ref_hw3)), np.stack([np.asarray(Image.fromarray(s)) for s in src_mhw3])),
        "OpenCV": (np.ascontiguousarray(ref_hw3[..., ::-1])[..., ::-1], src_mhw3),  # BGR image, then [..., ::-1]
        "mixed": (ref_hw3, src),
    }
    assert not inputs["PIL"][0].flags.writeable and inputs["OpenCV"][0].strides[-1] < 0
    for source, (ref_in, src_in) in inputs.items():
        pred = tiny.predict(ref_in, src_in, K, ref_pose, src_pose, num_refinements=0)
        torch.testing.assert_close(pred.depth, channels_first.depth, rtol=0, atol=0, msg=source)
    # batched float torch channels-last [B, H, W, 3] / [B, M, H, W, 3]
    batched = tiny.predict(torch.from_numpy(ref_hw3)[None].float() / 255, torch.from_numpy(src_mhw3)[None].float() / 255,
                           K[None], ref_pose[None], src_pose[None], num_refinements=0)
    expected = tiny.predict(ref[None].float() / 255, src[None].float() / 255, K[None], ref_pose[None], src_pose[None],
                            num_refinements=0)
    assert tuple(batched.depth.shape) == (1, H, W)
    torch.testing.assert_close(batched.depth, expected.depth, rtol=0, atol=0)


@pytest.mark.parametrize(
    "ref_shape, src_shape, message",
    [
        ((3, 8, 3), (2, 3, 8, 3), r"ref_image \(3, 8, 3\) is ambiguous.*\[3, H, W\] with H=8, W=3.*\[H, W, 3\] with H=3, W=8"
                                  r".*np\.moveaxis"),
        ((8, 3, 3), (2, 3, 8, 3), r"src_images \(2, 3, 8, 3\) is ambiguous.*\[M, 3, H, W\].*\[M, H, W, 3\]"),
        ((1, 3, 8, 3), (1, 2, 8, 3, 3), r"ref_image \(1, 3, 8, 3\) is ambiguous.*\[B, 3, H, W\].*\[B, H, W, 3\]"),
        ((3, 3, 3), (2, 3, 3, 3), r"ambiguous.*resize it"),
        ((H, W), (2, H, W), r"grayscale.*convert it to RGB"),
        ((H, W, 1), (2, H, W, 1), r"grayscale \[H, W, 1\].*convert it to RGB"),
        ((H, W, 4), (2, H, W, 4), r"ref_image \(64, 96, 4\) looks like RGBA \[H, W, 4\].*convert it to RGB"),
        ((H, W, 3), (2, H, W, 4), r"src_images .* looks like RGBA \[M, H, W, 4\]"),
        ((H, W, 3), (H, W, 3), r"src_images .* has no M axis.*x\[None\]"),
    ],
)
def test_ambiguous_and_non_rgb_layouts_are_refused(tiny, ref_shape, src_shape, message):
    _, _, K, ref_pose, src_pose = scene(11, num_src=2)
    if len(ref_shape) == 4:
        K, ref_pose, src_pose = K[None], ref_pose[None], src_pose[None]
    with pytest.raises(MVSAInputError, match=message):
        tiny.predict(np.zeros(ref_shape, np.uint8), np.zeros(src_shape, np.uint8), K, ref_pose, src_pose)
