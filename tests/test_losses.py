"""Known answers for the MVSA training losses and the depth metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mvsa.camera import camera_rays
from mvsa.losses import (
    inverse_depth_gradient_loss,
    multiscale_log_l1,
    mvsa_loss,
    normal_loss,
    normal_loss_from_depth,
    sky_loss,
    spatial_gradient,
)
from mvsa.metrics import abs_rel, depth_metrics, inlier_ratio, rmse, sq_rel

K = torch.tensor([[40.0, 0.0, 32.0], [0.0, 40.0, 24.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def blocky_depth(seed: int = 0) -> torch.Tensor:
    """[2, 1, 48, 64] depth constant over 2x2 blocks, so nearest down/up-sampling is lossless."""
    gen = torch.Generator().manual_seed(seed)
    coarse = torch.rand(2, 1, 24, 32, generator=gen, dtype=torch.float64) * 3 + 1
    return F.interpolate(coarse, scale_factor=2, mode="nearest")


# ----------------------------------------------------------------------------- log-depth L1


def test_multiscale_log_l1_known_answer():
    gt = blocky_depth()
    s0 = gt * math.exp(0.1)
    s1 = F.interpolate(gt, scale_factor=0.5, mode="nearest") * math.exp(-0.2)
    assert float(multiscale_log_l1([s0, s1], gt)) == pytest.approx(0.1 + 0.2 / 2, rel=1e-9)
    assert float(multiscale_log_l1(gt, gt)) == 0.0
    # invalid ground truth and the mask are ignored
    gt_holes = gt.clone()
    gt_holes[:, :, :10] = 0.0
    wrong = s0.clone()
    wrong[:, :, :10] = 100.0
    assert float(multiscale_log_l1([wrong], gt_holes)) == pytest.approx(0.1, rel=1e-9)
    mask = torch.ones_like(gt, dtype=torch.bool)
    mask[:, :, :10] = False
    assert float(multiscale_log_l1([wrong], gt, mask)) == pytest.approx(0.1, rel=1e-9)
    # no valid pixel: 0 instead of NaN
    assert float(multiscale_log_l1([s0], torch.zeros_like(gt))) == 0.0


# ----------------------------------------------------------------------------- gradient loss


def test_spatial_gradient_of_a_ramp():
    ramp = torch.arange(8, dtype=torch.float64).view(1, 1, 1, 8).expand(1, 1, 5, 8) * 0.5
    grad = spatial_gradient(ramp)
    assert torch.allclose(grad[0, 0, :, 1:-1], torch.full((5, 6), 0.5, dtype=torch.float64))
    assert torch.allclose(grad[0, 0, :, 0], torch.full((5,), 0.25, dtype=torch.float64))  # replicate
    assert torch.allclose(grad[0, 1], torch.zeros(5, 8, dtype=torch.float64))


def test_inverse_depth_gradient_loss_known_answer():
    H, W = 32, 64
    slope = 0.01
    u = torch.arange(W, dtype=torch.float64).view(1, 1, 1, W).expand(1, 1, H, W)
    inv_gt = 0.5 + slope * u
    gt = 1.0 / inv_gt - 1e-6  # so that 1 / (gt + 1e-6) is exactly the ramp
    assert float(inverse_depth_gradient_loss(gt, gt)) == 0.0
    # an inverse-depth offset changes depth but not its gradient
    shifted = 1.0 / (inv_gt + 0.1) - 1e-6
    assert float(inverse_depth_gradient_loss(shifted, gt)) == pytest.approx(0.0, abs=1e-12)
    # a constant prediction misses the whole gradient: per level the mean over both directions
    # of |grad| of the ramp (d/du: slope inside, slope / 2 in the two border columns; d/dv: 0),
    # the slope doubling per level
    flat = torch.full_like(gt, 1.0)
    expected = sum(0.5 * slope * 2**s * ((W // 2**s) - 1) / (W // 2**s) for s in range(4))
    assert float(inverse_depth_gradient_loss(flat, gt)) == pytest.approx(expected, rel=1e-9)


def test_inverse_depth_gradient_loss_ignores_windows_touching_invalid_depth():
    gt = blocky_depth()
    pred = gt.clone()
    pred[:, :, :, 40:] *= 3.0  # wrong only where the ground truth is invalid
    gt_holes = gt.clone()
    gt_holes[:, :, :, 38:] = float("nan")
    assert float(inverse_depth_gradient_loss(pred, gt_holes)) == pytest.approx(0.0, abs=1e-12)
    assert float(inverse_depth_gradient_loss(pred, gt)) > 0.01


# ----------------------------------------------------------------------------- normals


def test_normal_loss_known_angles():
    a = torch.zeros(1, 3, 4, 4, dtype=torch.float64)
    a[:, 2] = -1.0
    b = torch.zeros_like(a)
    b[:, 0] = 1.0
    assert float(normal_loss(a, a)) == 0.0
    assert float(normal_loss(a, b)) == pytest.approx(0.5)
    assert float(normal_loss(a, -a)) == pytest.approx(1.0)
    mixed = a.clone()
    mixed[..., :2] = b[..., :2]  # half the pixels at 90 degrees
    assert float(normal_loss(mixed, a)) == pytest.approx(0.25)
    invalid = a.clone()
    invalid[..., :2] = 0.0  # zero normals do not count
    assert float(normal_loss(invalid, -a)) == pytest.approx(1.0)


def test_normal_loss_from_depth_of_two_planes():
    angle = 0.4

    def plane(n):
        rays = camera_rays(K.double(), 48, 64)  # [48, 64, 3], z = 1
        return -2.0 / (rays @ torch.tensor(n, dtype=torch.float64))

    wall = plane([0.0, 0.0, -1.0])[None]
    tilted = plane([math.sin(angle), 0.0, -math.cos(angle)])[None]
    assert float(normal_loss_from_depth(wall, wall, K)) == pytest.approx(0.0, abs=1e-12)
    assert float(normal_loss_from_depth(tilted, wall, K)) == pytest.approx(0.5 * (1 - math.cos(angle)), rel=1e-6)


def test_sky_loss_and_combination():
    logits = torch.zeros(1, 1, 8, 8)
    sky = torch.ones(1, 1, 8, 8)
    sky[..., :4] = float("nan")  # unknown labels are skipped
    assert float(sky_loss([logits, logits[..., :4, :4]], sky)) == pytest.approx(math.log(2) * 1.5, rel=1e-6)
    gt = blocky_depth()
    terms = mvsa_loss([gt * math.exp(0.1)], gt, K)
    assert float(terms["ms_loss"]) == pytest.approx(0.1, rel=1e-9)
    assert float(terms["loss"]) == pytest.approx(
        float(terms["ms_loss"] + terms["grad_loss"] + terms["normals_loss"]), rel=1e-12
    )
    # gradients flow to the prediction
    pred = (gt * 1.2).requires_grad_(True)
    mvsa_loss([pred], gt, K)["loss"].backward()
    assert torch.isfinite(pred.grad).all() and pred.grad.abs().sum() > 0


# ----------------------------------------------------------------------------- metrics


def test_metrics_known_answers():
    gt = torch.full((2, 10, 10), 2.0)
    pred = gt.clone()
    pred[:, :5] = 2.04  # 2 % off: inside tau = 1.03
    pred[:, 5:] = 2.2  # 10 % off: outside
    assert float(abs_rel(pred, gt)) == pytest.approx(0.06, rel=1e-5)
    assert float(sq_rel(pred, gt)) == pytest.approx((0.04**2 + 0.2**2) / 2 / 2, rel=1e-4)
    assert float(rmse(pred, gt)) == pytest.approx(math.sqrt((0.04**2 + 0.2**2) / 2), rel=1e-5)
    assert float(inlier_ratio(pred, gt)) == pytest.approx(0.5)
    # symmetric: too small by the same factor counts the same
    assert float(inlier_ratio(gt / 1.02, gt)) == 1.0 and float(inlier_ratio(gt / 1.04, gt)) == 0.0


def test_metrics_masks_and_per_image():
    gt = torch.full((2, 4, 4), 1.0)
    pred = gt.clone()
    pred[0] = 1.5  # image 0 all wrong by 50 %
    pred[1, 0, 0] = 3.0  # image 1: one pixel wrong by 200 %
    gt_holes = gt.clone()
    gt_holes[1, 1:] = 0.0  # image 1 keeps 4 valid pixels
    pooled = float(abs_rel(pred, gt_holes))
    assert pooled == pytest.approx((16 * 0.5 + 2.0) / 20)
    assert float(abs_rel(pred, gt_holes, per_image=True)) == pytest.approx((0.5 + 2.0 / 4) / 2)
    mask = torch.zeros_like(gt, dtype=torch.bool)
    mask[1] = True
    assert float(abs_rel(pred, gt, mask)) == pytest.approx(2.0 / 16)
    nan_pred = pred.clone()
    nan_pred[0] = float("nan")
    report = depth_metrics(nan_pred, gt)
    assert report["count"] == 16 and report["abs_rel"] == pytest.approx(2.0 / 16)
    assert np.isnan(depth_metrics(pred, torch.zeros_like(gt))["abs_rel"])
    with pytest.raises(ValueError, match="same shape"):
        abs_rel(pred, gt[0])
