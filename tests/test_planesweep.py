"""The weights-free plane sweep recovers the parity scene's true depth through the MVSA interface."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mvsa.config import MVSAInputError
from mvsa.metrics import abs_rel, inlier_ratio
from mvsa.planesweep import PlaneSweep, PlaneSweepConfig, PlaneSweepInputError
from mvsa.prediction import MVSAPrediction

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
HERO_A = SHARED / "parity" / "hero_A.npz"
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32).reshape(3, 1, 1)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32).reshape(3, 1, 1)


def _uint8(normalised: np.ndarray) -> torch.Tensor:
    """Undo the fixture's ImageNet normalisation exactly (README: max distance to an integer 2e-5)."""
    return torch.from_numpy(np.round((normalised * IMAGENET_STD + IMAGENET_MEAN) * 255).astype(np.uint8))


@pytest.fixture(scope="module")
def scene():
    assert HERO_A.exists(), f"parity fixture missing: {HERO_A} (the shared folder beside the repo)"
    data = np.load(HERO_A)
    return {
        "ref": _uint8(data["image_b3hw"][0]),
        "src": torch.stack([_uint8(x) for x in data["src_image_bm3hw"][0]]),
        "K": torch.from_numpy(data["K_b44"][0, :3, :3]),
        "ref_pose": torch.from_numpy(data["world_T_cam_b44"][0]),
        "src_pose": torch.from_numpy(data["src_world_T_cam_bm44"][0]),
        "gt": torch.from_numpy(data["synthetic_scene_depth_matching_hw"]),
        "range1": (float(data["min_depth_pass1"].ravel()[0]), float(data["max_depth_pass1"].ravel()[0])),
    }


def _at_matching_grid(depth: torch.Tensor) -> torch.Tensor:
    """[480, 640] -> [120, 160]: the 4x4 block mean is the value at the matching pixel centre."""
    return F.avg_pool2d(depth[None, None], 4)[0, 0]


@pytest.fixture(scope="module")
def prediction(scene) -> MVSAPrediction:
    torch.set_num_threads(min(2, torch.get_num_threads()))
    return PlaneSweep().predict(scene["ref"], scene["src"], scene["K"], scene["ref_pose"], scene["src_pose"])


def test_recovers_fixture_depth(scene, prediction):
    assert isinstance(prediction, MVSAPrediction)
    assert prediction.depth.shape == (480, 640)  # unbatched inputs, as MVSA.predict
    assert prediction.sky is None
    assert prediction.num_passes == 2
    depth = _at_matching_grid(prediction.depth)
    err = abs_rel(depth, scene["gt"])
    median = float(((depth - scene["gt"]).abs() / scene["gt"]).median())
    assert median <= 0.03, f"median abs-rel {median:.4f}"
    assert float(err) < 0.05
    assert float(inlier_ratio(depth, scene["gt"])) > 0.8


def test_uses_the_heuristic_range_and_the_cascade(scene, prediction):
    (lo1, hi1), (lo2, hi2) = prediction.depth_ranges
    # pass 1: the official pose heuristic, the fixture's recorded range
    assert float(lo1) == pytest.approx(scene["range1"][0], rel=1e-6)
    assert float(hi1) == pytest.approx(scene["range1"][1], rel=1e-6)
    # pass 2: the cascade rule on pass 1's depth, tighter and still around the truth (2.25-3.66)
    depth1 = prediction.outputs[0]["depth_bhw"]
    q05, q95 = torch.quantile(depth1.flatten().double(), torch.tensor([0.05, 0.95], dtype=torch.float64))
    assert float(lo2) == pytest.approx(max(float(lo1), 0.75 * float(q05)), rel=1e-5)
    assert float(hi2) == pytest.approx(min(float(hi1), 1.25 * float(q95)), rel=1e-5)
    assert float(lo1) < float(lo2) < 2.25 and 3.66 < float(hi2) < float(hi1)
    planes = prediction.outputs[1]["depth_planes_bd"]
    assert planes.shape == (1, 64)
    assert float(planes[0, 0]) == pytest.approx(float(lo2), rel=1e-5)


def test_metric_scale_follows_the_poses(scene, prediction):
    """Poses x10 -> depths x10: the range heuristic and the sweep are scale-equivariant."""
    factor = 10.0
    ref_pose, src_pose = scene["ref_pose"].clone(), scene["src_pose"].clone()
    ref_pose[:3, 3] *= factor
    src_pose[:, :3, 3] *= factor
    scaled = PlaneSweep().predict(
        scene["ref"], scene["src"], scene["K"], ref_pose, src_pose, num_refinements=0
    )
    assert float(scaled.depth_ranges[0][0]) == pytest.approx(factor * float(prediction.depth_ranges[0][0]), rel=1e-5)
    ratio = (scaled.outputs[0]["depth_bhw"] / prediction.outputs[0]["depth_bhw"]).flatten()
    assert float(ratio.median()) == pytest.approx(factor, rel=0.01)


def test_range_pass_on_a_coarser_grid(scene):
    """``range_pass_pixels``: the first pass, which only narrows the range, on a quarter of the last pass's
    pixels; the cascade rule reads that pass's depth, and the depth (from the last pass) is as right as with both
    passes on the fine grid."""
    torch.set_num_threads(min(2, torch.get_num_threads()))
    config = PlaneSweepConfig(max_working_pixels=320 * 240, range_pass_pixels=160 * 120)
    pred = PlaneSweep(config).predict(scene["ref"], scene["src"], scene["K"], scene["ref_pose"], scene["src_pose"])
    assert pred.outputs[0]["depth_bhw"].shape == (1, 120, 160) and pred.outputs[1]["depth_bhw"].shape == (1, 240, 320)
    (lo1, hi1), (lo2, hi2) = pred.depth_ranges
    q05, q95 = torch.quantile(pred.outputs[0]["depth_bhw"].flatten().double(),
                              torch.tensor([0.05, 0.95], dtype=torch.float64))
    assert float(lo2) == pytest.approx(max(float(lo1), 0.75 * float(q05)), rel=1e-5)
    assert float(hi2) == pytest.approx(min(float(hi1), 1.25 * float(q95)), rel=1e-5)
    with pytest.raises(PlaneSweepInputError, match="range_pass_pixels must be a positive"):
        PlaneSweep(PlaneSweepConfig(range_pass_pixels=0))
    fine = PlaneSweep(PlaneSweepConfig(max_working_pixels=320 * 240)).predict(
        scene["ref"], scene["src"], scene["K"], scene["ref_pose"], scene["src_pose"])
    depth, fine_depth = _at_matching_grid(pred.depth), _at_matching_grid(fine.depth)
    median = float(((depth - scene["gt"]).abs() / scene["gt"]).median())
    inliers, fine_inliers = float(inlier_ratio(depth, scene["gt"])), float(inlier_ratio(fine_depth, scene["gt"]))
    assert median <= 0.03 and inliers > fine_inliers - 0.02, (median, inliers, fine_inliers)


@pytest.fixture(scope="module")
def small(scene):
    """A fast setup: the fixture at a quarter of the resolution, two sources (uint8, channels-first)."""
    ref_u8 = F.interpolate(scene["ref"][None].float(), size=(120, 160), mode="area").round().to(torch.uint8)[0]
    src_u8 = F.interpolate(scene["src"][:2].float(), size=(120, 160), mode="area").round().to(torch.uint8)
    K = scene["K"].clone()
    K[:2] *= 0.25
    return ref_u8, src_u8, K


def test_given_range_batching_and_dtypes(scene, small):
    ref_u8, src_u8, K = small
    ref, src = ref_u8[None].float() / 255, src_u8.float() / 255
    sweep = PlaneSweep(PlaneSweepConfig(num_planes=32))
    given = sweep.predict(ref, src[None], K[None], scene["ref_pose"][None], scene["src_pose"][None, :2],
                          depth_range=(2.0, 4.0), num_refinements=0)
    assert given.num_passes == 1
    assert float(given.depth_ranges[0][0]) == 2.0 and float(given.depth_ranges[0][1]) == 4.0
    assert given.depth.shape == (1, 120, 160)
    assert float(given.depth.min()) >= 2.0 - 1e-4 and float(given.depth.max()) <= 4.0 + 1e-4
    # unbatched inputs, uint8 images and per-source intrinsics give the same answer
    same = sweep.predict(ref_u8, src_u8, K, scene["ref_pose"], scene["src_pose"][:2],
                         depth_range=(2.0, 4.0), num_refinements=0, src_K=K.expand(2, 3, 3))
    assert same.depth.shape == (120, 160)
    assert torch.allclose(same.depth, given.depth[0], rtol=1e-4)
    # a batch of two identical references gives two identical maps
    two = sweep.predict(ref.expand(2, -1, -1, -1), src[None].expand(2, -1, -1, -1, -1), K,
                        scene["ref_pose"][None].expand(2, 4, 4), scene["src_pose"][None, :2].expand(2, -1, -1, -1),
                        depth_range=(torch.tensor([2.0, 2.0]), torch.tensor([4.0, 4.0])), num_refinements=0)
    assert two.depth.shape == (2, 120, 160)
    assert torch.allclose(two.depth[0], two.depth[1]) and torch.allclose(two.depth[0], given.depth[0], rtol=1e-4)


def test_bad_inputs_get_clear_errors(scene):
    sweep = PlaneSweep()
    ref, src = scene["ref"], scene["src"][:2]
    K, ref_pose, src_pose = scene["K"], scene["ref_pose"], scene["src_pose"][:2]
    with pytest.raises(PlaneSweepInputError, match="ref_image"):
        sweep.predict(ref[:2], src, K, ref_pose, src_pose)
    with pytest.raises(PlaneSweepInputError, match="src_images"):
        sweep.predict(ref, src[:, :2], K, ref_pose, src_pose)
    with pytest.raises(PlaneSweepInputError, match="reference size"):
        sweep.predict(ref, src[..., :100], K, ref_pose, src_pose)
    with pytest.raises(PlaneSweepInputError, match="src_world_T_cam"):
        sweep.predict(ref, src, K, ref_pose, scene["src_pose"][:3])
    nan_pose = src_pose.clone()
    nan_pose[0, 0, 3] = float("nan")
    with pytest.raises(PlaneSweepInputError, match="NaN"):
        sweep.predict(ref, src, K, ref_pose, nan_pose)
    with pytest.raises(PlaneSweepInputError, match="distinct camera centres"):
        sweep.predict(ref, src, K, ref_pose, ref_pose.expand(2, 4, 4))
    with pytest.raises(PlaneSweepInputError, match="odd"):
        PlaneSweep(PlaneSweepConfig(patch_size=4))


def test_channels_last_images_give_the_same_depth(scene, small):
    from PIL import Image

    ref_u8, src_u8, K = small  # [3, h, w], [M, 3, h, w]
    poses = (scene["ref_pose"], scene["src_pose"][:2])
    sweep = PlaneSweep(PlaneSweepConfig(num_planes=32))
    channels_first = sweep.predict(ref_u8, src_u8, K, *poses, depth_range=(2.0, 4.0), num_refinements=0)
    ref_hw3 = ref_u8.permute(1, 2, 0).numpy().copy()  # [h, w, 3] as imageio.imread gives it
    src_mhw3 = src_u8.permute(0, 2, 3, 1).numpy().copy()  # [M, h, w, 3]
    pil_ref = np.asarray(Image.fromarray(ref_hw3))  # read-only
    pil_src = np.stack([np.asarray(Image.fromarray(s)) for s in src_mhw3])
    for ref_in, src_in in ((ref_hw3, src_mhw3), (pil_ref, pil_src)):
        pred = sweep.predict(ref_in, src_in, K, *poses, depth_range=(2.0, 4.0), num_refinements=0)
        # exact: the conversion gives the same contiguous channels-first tensors
        torch.testing.assert_close(pred.depth, channels_first.depth, rtol=0, atol=0)


@pytest.mark.parametrize(
    "ref_shape, src_shape, message",
    [
        ((3, 8, 3), (2, 3, 8, 3), r"ref_image \(3, 8, 3\) is ambiguous.*\[3, H, W\].*\[H, W, 3\].*np\.moveaxis"),
        ((8, 3, 3), (2, 3, 8, 3), r"src_images \(2, 3, 8, 3\) is ambiguous.*\[M, 3, H, W\].*\[M, H, W, 3\]"),
        ((120, 160), (2, 120, 160), r"grayscale.*convert it to RGB"),
        ((120, 160, 4), (2, 120, 160, 4), r"looks like RGBA \[H, W, 4\].*convert it to RGB"),
    ],
)
def test_ambiguous_and_non_rgb_layouts_are_refused(scene, ref_shape, src_shape, message):
    with pytest.raises(MVSAInputError, match=message) as raised:
        PlaneSweep().predict(np.zeros(ref_shape, np.uint8), np.zeros(src_shape, np.uint8), scene["K"],
                             scene["ref_pose"], scene["src_pose"][:2])
    assert isinstance(raised.value, PlaneSweepInputError)
