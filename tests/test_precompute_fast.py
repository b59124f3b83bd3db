"""The fast paths of the precompute (issue 14) against straightforward references, and what the run reports.

- the plane sweep's fused numba kernel and its one-plane-at-a-time PyTorch path give the scores of the
  textbook formula (grid_sample, window means by avg_pool2d, NCC, mean of the top-k over sources),
  also where plane points fall behind or outside a source;
- the confidence counts equal those of ``mvsa.geometry.geometric_consistency`` per source;
- ``--precision auto`` picks bf16 only with native bf16 or a GPU (the run's phases and cache:
  tests/test_precompute.py, on its room run).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mvsa.camera import camera_rays
from mvsa.geometry import geometric_consistency, look_at, reproject_depth
from mvsa.planesweep import PlaneSweep, PlaneSweepConfig, _fused_kernel
from mvsa_splat.precompute import estimator as est
from mvsa_splat.precompute.confidence import ConsistencyThresholds, consistency_counts
from mvsa_splat.precompute.feature_cache import FeatureCache


def _reference_scores(ref, src, K, KR, Kt, planes, cfg: PlaneSweepConfig) -> torch.Tensor:
    """[D, h, w] mean of the top-k source NCCs, written as plainly as possible (float64)."""
    f64 = torch.float64
    ref, src = ref.to(f64), src.to(f64)  # [1, h, w], [M, 1, h, w]
    h, w = ref.shape[-2:]
    num_src = src.shape[0]
    pad = cfg.patch_size // 2

    def window_mean(x):  # zero-padded window, normalised by the pixels inside the image
        return F.avg_pool2d(x, cfg.patch_size, stride=1, padding=pad, count_include_pad=False)

    mean_r = window_mean(ref[None])[0]
    var_r = window_mean(ref[None] ** 2)[0] - mean_r**2 + cfg.variance_eps
    rays = camera_rays(K.to(f64), h, w)  # [h, w, 3]
    out = []
    for d in planes.tolist():
        p = torch.einsum("mij,hwj->mhwi", KR.to(f64), rays) * d + Kt.to(f64)[:, None, None, :]  # [M, h, w, 3]
        z = p[..., 2]
        in_front = z > 1e-6
        uv = p[..., :2] / torch.where(in_front, z, torch.ones_like(z))[..., None]
        seen = in_front & (uv[..., 0] >= 0) & (uv[..., 0] <= w) & (uv[..., 1] >= 0) & (uv[..., 1] <= h)
        grid = (uv / torch.tensor([w / 2.0, h / 2.0], dtype=f64) - 1).clamp(-2, 2)
        warped = F.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=False)
        mean_s = window_mean(warped)
        var_s = (window_mean(warped**2) - mean_s**2).clamp_min(0) + cfg.variance_eps
        ncc = (window_mean(warped * ref) - mean_s * mean_r) / torch.sqrt(var_s * var_r)
        ncc = torch.where(seen[:, None], ncc, torch.full_like(ncc, -1.0))[:, 0]  # [M, h, w]
        k = min(cfg.top_k, num_src)
        if 1 <= cfg.min_seen < k:  # the best k among the sources that see the point, at least min_seen
            best = torch.where(seen, ncc, torch.full_like(ncc, -math.inf)).topk(k, dim=0).values
            count = torch.isfinite(best).sum(0)
            total = torch.where(torch.isfinite(best), best, torch.zeros_like(best)).sum(0)
            out.append((total - (cfg.min_seen - count).clamp_min(0)) / count.clamp_min(cfg.min_seen))
            continue
        out.append(ncc.topk(k, dim=0).values.mean(0))
    return torch.stack(out).float()


def _scene(seed: int = 0):
    """A textured reference and 3 sources: one beside it, one tilted and partly out of view, one in front
    of it (the nearest planes lie behind that camera)."""
    gen = torch.Generator().manual_seed(seed)
    h, w = 24, 32
    K = torch.tensor([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]], dtype=torch.float64)
    ref = F.avg_pool2d(torch.rand(1, 1, h + 2, w + 2, generator=gen), 3, stride=1)[0]  # smooth texture
    src = F.avg_pool2d(torch.rand(3, 1, h + 2, w + 2, generator=gen), 3, stride=1)
    ref_pose = torch.from_numpy(look_at([0, 0, 0], [0, 0, 4], up=(0, -1, 0)))
    src_poses = [look_at(eye, target, up=(0, -1, 0)) for eye, target in
                 (([0.3, 0, 0], [0, 0, 4]), ([-0.5, 0.2, 0.1], [1.5, 0, 4]), ([0.1, 0, 1.0], [0, 0, 4]))]
    src_T_ref = torch.linalg.inv(torch.from_numpy(np.stack(src_poses))) @ ref_pose
    KR = K @ src_T_ref[:, :3, :3]
    Kt = (K @ src_T_ref[:, :3, 3:]).squeeze(-1)
    planes = torch.exp(torch.linspace(np.log(0.5), np.log(8.0), 12, dtype=torch.float64))
    return ref, src, K, KR, Kt, planes


@pytest.mark.parametrize("min_seen", [0, 2])
@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_sweep_scores_match_the_plain_formula(backend, min_seen):
    if backend == "numba" and _fused_kernel() is None:
        pytest.skip("numba is not installed here (the PyTorch path is the fallback)")
    ref, src, K, KR, Kt, planes = _scene()
    cfg = PlaneSweepConfig(num_planes=planes.numel(), backend=backend, min_seen=min_seen)
    sweep = PlaneSweep(cfg)
    scores = sweep._scores(ref[None].float(), src[None].float(), K[None], (KR[None], Kt[None]), planes[None])
    depth, score = PlaneSweep._winner_take_all(scores, planes[None])
    # the scores behind the winner-take-all, recomputed from its output: the best plane's score
    reference = _reference_scores(ref, src, K, KR, Kt, planes, cfg)  # [D, h, w]
    np.testing.assert_allclose(score[0].numpy(), reference.max(0).values.numpy(), atol=2e-4)
    expected_depth, _ = PlaneSweep._winner_take_all(reference[None], planes[None])
    close = (depth - expected_depth).abs() <= 1e-3 * expected_depth
    assert close.float().mean() > 0.99  # a near-tie may pick the neighbouring plane
    # the scene exercises every branch: points behind the third source and outside the second
    from mvsa.planesweep import _plane_warps

    _, _, in_front, inside = _plane_warps(K, KR, Kt, planes, 24, 32)
    assert not in_front.all() and in_front.any() and not inside.any()


def test_numba_and_torch_sweeps_agree_end_to_end():
    if _fused_kernel() is None:
        pytest.skip("numba is not installed here")
    ref, src, K, KR, Kt, planes = _scene(1)
    images = torch.cat([ref[None], src]).expand(-1, 3, -1, -1)  # grey as RGB, [4, 3, h, w]
    poses = [torch.from_numpy(look_at([x, 0, 0], [0, 0, 4], up=(0, -1, 0))) for x in (0.0, 0.3, -0.3, 0.15)]
    args = (images[0], images[1:], K.float(), poses[0].float(), torch.stack(poses[1:]).float())
    fused = PlaneSweep(PlaneSweepConfig(backend="numba")).predict(*args)
    plain = PlaneSweep(PlaneSweepConfig(backend="torch")).predict(*args)
    for a, b in zip(fused.outputs, plain.outputs):
        if torch.equal(a["depth_planes_bd"], b["depth_planes_bd"]):
            np.testing.assert_allclose(a["score_bhw"].numpy(), b["score_bhw"].numpy(), atol=1e-4)
    rel = ((fused.depth - plain.depth).abs() / plain.depth).flatten()
    assert rel.median() < 1e-5 and (rel < 1e-3).float().mean() > 0.99


def test_confidence_counts_match_geometric_consistency():
    rng = np.random.default_rng(0)
    height, width = 30, 40
    K = torch.tensor([[40.0, 0, 20.5], [0, 41.0, 15.0], [0, 0, 1]], dtype=torch.float64)
    ref_pose = torch.from_numpy(look_at([0, 0, 0], [0, 0, 5], up=(0, -1, 0)))
    src_poses = [torch.from_numpy(look_at([x, 0.1 * x, 0.2 * x], [0.3 * x, 0, 5], up=(0, -1, 0)))
                 for x in (0.4, -0.5, 1.5)]
    depth = torch.from_numpy(5 + rng.normal(0, 0.05, (height, width)))
    depth[3:6, 4:9] = 0  # invalid pixels
    src_depths, src_Ks = [], []
    for pose in src_poses:  # the sources' own depth of the same surface, with noise and holes
        uv, z = reproject_depth(depth[None], K, ref_pose, K, pose)
        sd = torch.from_numpy(5 + rng.normal(0, 0.1, (height + 3, width - 2)))
        sd[rng.random(sd.shape) < 0.05] = 0
        src_depths.append(sd)
        src_Ks.append(K * torch.tensor([[1.02], [0.98], [1.0]], dtype=torch.float64))
    thresholds = ConsistencyThresholds(rel_depth=0.03, reproj_px=1.5)
    agreeing, considered = consistency_counts(depth, K, ref_pose, src_depths, src_Ks, src_poses, thresholds)
    want_agree = torch.zeros(height, width, dtype=torch.int32)
    want_considered = torch.zeros(height, width, dtype=torch.int32)
    for sd, sK, pose in zip(src_depths, src_Ks, src_poses):  # the per-source check as mvsa.geometry has it
        uv, z = reproject_depth(depth[None], K, ref_pose, sK, pose)
        sh, sw = sd.shape
        inside = (depth[None] > 0) & (z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] < sw) & (uv[..., 1] >= 0) & (uv[..., 1] < sh)
        consistent, _, _ = geometric_consistency(depth[None], K, ref_pose, sd[None], sK, pose,
                                                 relative_depth_threshold=0.03, pixel_threshold=1.5)
        want_considered += inside[0].int()
        want_agree += (consistent & inside)[0].int()
    assert torch.equal(considered, want_considered) and torch.equal(agreeing, want_agree)
    assert 0 < agreeing.sum() < considered.sum()  # the check decides both ways here


def test_precision_auto(monkeypatch):
    monkeypatch.setattr(est, "cpu_bf16_features", lambda: ["amx_bf16"])
    assert est.resolve_precision("auto", "cpu", "mvsa")[0] == "bf16"
    monkeypatch.setattr(est, "cpu_bf16_features", lambda: [])
    precision, why = est.resolve_precision("auto", "cpu", "mvsa")
    assert precision == "fp32" and "without native bf16" in why
    assert est.resolve_precision("auto", "cuda", "mvsa")[0] == "bf16"
    assert est.resolve_precision("bf16", "cpu", "mvsa")[0] == "bf16"  # as given
    assert est.resolve_precision("auto", "cpu", "planesweep")[0] == "fp32"  # no network


def test_feature_cache_discard():
    cache = FeatureCache(1 << 20)
    cache.put(("image", 0), torch.zeros(1000))
    cache.put(("image", 1), torch.zeros(10))
    cache.discard(("image", 0))
    cache.discard(("image", 7))  # absent: nothing happens
    assert ("image", 0) not in cache and cache.bytes == 40 and len(cache) == 1


@pytest.mark.parametrize("top_k, min_seen", [(3, 3), (2, 2), (3, -1)])
def test_min_seen_outside_its_range_is_refused(top_k, min_seen):
    from mvsa.planesweep import PlaneSweepInputError

    with pytest.raises(PlaneSweepInputError, match=rf"min_seen must be 0 \(off\) or in \[1, top_k = {top_k}\)"):
        PlaneSweep(PlaneSweepConfig(top_k=top_k, min_seen=min_seen))
    PlaneSweep(PlaneSweepConfig(top_k=top_k, min_seen=0))  # off is always allowed
