"""Numerical parity with the official MVSAnywhere code (../shared/parity/{hero,dot}_A.npz).

Both models are filled with the parity recipe's synthetic weights and fed the recorded case A
(1 reference + 7 sources, 640x480) exactly as the official code was (normalised images, matching
K, both pose directions). Every recorded intermediate must agree to a relative error
(max |ours - official| / max |official|) of 1e-4; the depth ranges and planes to 1e-6 relative,
and the lowest-cost depths as plane *indices*.

Why not bit equality: the recordings come from one CPU (AVX2). On another family (AVX-512, ARM,
CUDA) ``torch.exp``'s vectorised kernel rounds the last bit differently (measured: 64/64 planes
differ, by at most 3.0e-7 relative), and the official code itself reproduces its own recording
only to ~1e-5 there. 1e-6 is still far below the spacing of neighbouring planes (a factor of
(max / min) ** (1 / 63), >= 4 % for these ranges), so a plane off by one index fails; and the
lowest cost is a plane depth, so it is compared as the index of its nearest plane.
Pass 2 runs with the recorded pass-2 range injected (our cascade's own range differs from it by
~1e-6 through ``torch.quantile`` rounding; that is checked separately). The public ``predict``
path (uint8 images recovered exactly from the recorded ones, K at image resolution,
camera-to-world poses only) is checked against pass 1.

Each model runs once per module (pass 1, injected pass 2, one ``predict``; ~1 min for both
models on 2 cores) and every test below checks part of those runs.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from mvsa.depth_range import refine_depth_range
from mvsa.inputs import MVSAInputs

TOL = 1e-4
PLANE_RTOL = 1e-6  # last-bit differences of exp across CPU families; << the plane spacing
FLIP_FRACTION = 1e-3  # argmax flips allowed in lowest_cost (near-tied planes)
MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32).reshape(3, 1, 1)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32).reshape(3, 1, 1)


def rel_err(ours, ref) -> float:
    a = ours.detach().double().cpu().numpy() if isinstance(ours, torch.Tensor) else np.asarray(ours, np.float64)
    b = np.asarray(ref, dtype=np.float64)
    assert a.shape == b.shape, (a.shape, b.shape)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-30))


def recovered_uint8(normalised: np.ndarray) -> torch.Tensor:
    """The recorded images were ((u8 / 255) - mean) / std; invert exactly (README)."""
    u8 = np.rint((normalised * STD + MEAN) * 255)
    assert np.abs((normalised * STD + MEAN) * 255 - u8).max() < 1e-3
    return torch.from_numpy(np.clip(u8, 0, 255).astype(np.uint8))


def nearest_plane(depths: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """Index of the nearest plane (in log depth) of each depth [B, H, W]; planes [B, D]."""
    log_d = np.log(np.asarray(depths, np.float64))[..., None]  # [B, H, W, 1]
    log_p = np.log(np.asarray(planes, np.float64))[:, None, None, :]  # [B, 1, 1, D]
    return np.abs(log_d - log_p).argmin(-1)


def assert_planes_close(ours, ref, what: str) -> None:
    ours = ours.detach().double().cpu().numpy() if isinstance(ours, torch.Tensor) else np.asarray(ours, np.float64)
    ref = np.asarray(ref, np.float64)
    assert ours.shape == ref.shape, (what, ours.shape, ref.shape)
    np.testing.assert_allclose(ours, ref, rtol=PLANE_RTOL, atol=0, err_msg=what)


def official_inputs(fx) -> MVSAInputs:
    """Exactly what the official code was fed (the stored normalised images, K and poses)."""
    T = lambda k: torch.from_numpy(fx[k])  # noqa: E731
    return MVSAInputs(
        T("image_b3hw"), T("src_image_bm3hw"), T("invK_matching_b44"), T("src_K_matching_bm44"),
        T("world_T_cam_b44"), T("cam_T_world_b44"), T("src_world_T_cam_bm44"), T("src_cam_T_world_bm44"),
    )


def _run_case(model, fx) -> dict:
    inputs = official_inputs(fx)
    with torch.inference_mode():
        p1 = model(inputs, return_intermediates=True)  # pass 1: the pose heuristic
        injected = model(  # pass 2 with the recorded range; the encoders are not run again
            inputs,
            torch.from_numpy(fx["min_depth_pass2"]),
            torch.from_numpy(fx["max_depth_pass2"]),
            mono_feats=p1["mono_feats"],
            ref_matching_feats=p1["ref_matching_feats"],
            src_matching_feats=p1["src_matching_feats"],
            return_intermediates=True,
        )
    # the public API: uint8 images, K at image resolution, camera-to-world poses only
    ref_u8 = recovered_uint8(fx["image_b3hw"])  # [1, 3, H, W]
    src_u8 = recovered_uint8(fx["src_image_bm3hw"])  # [1, M, 3, H, W]
    api = (ref_u8, src_u8, torch.from_numpy(fx["K_b44"][:, :3, :3]), torch.from_numpy(fx["world_T_cam_b44"]),
           torch.from_numpy(fx["src_world_T_cam_bm44"]))
    pred = model.predict(
        *api, num_refinements=0, mono_feats=p1["mono_feats"], ref_matching_feats=p1["ref_matching_feats"],
        src_matching_feats=p1["src_matching_feats"],
    )
    return {"pass1": p1, "injected": injected, "pred": pred, "api_inputs": model.prepare_inputs(*api)}


@pytest.fixture(scope="module", params=["hero", "dot"])
def case(request):
    kind = request.param
    model = request.getfixturevalue(f"{kind}_model")
    fx = request.getfixturevalue(f"{kind}_fixture")
    stats = json.loads((request.getfixturevalue("parity_dir") / f"{kind}_A_stats.json").read_text())
    return {"kind": kind, "fx": fx, "stats": stats, **_run_case(model, fx)}


def _stats_close(t: torch.Tensor, ref: dict, tol: float = 1e-5) -> None:
    x = t.detach().double()
    assert list(x.shape) == ref["shape"]
    assert abs(float(x.abs().sum()) - ref["abs_sum"]) <= tol * ref["abs_sum"]
    assert abs(float(x.std()) - ref["std"]) <= tol * ref["std"] + 1e-7
    assert abs(float(x.mean()) - ref["mean"]) <= tol * max(ref["std"], abs(ref["mean"]))


def test_predict_prepares_inputs_as_the_official_dataset(case):
    """uint8 -> ImageNet-normalised images, K -> matching K (x0.25, no half-pixel shift), poses."""
    fx, inputs = case["fx"], case["api_inputs"]
    np.testing.assert_array_equal(inputs.ref_image.numpy(), fx["image_b3hw"])
    np.testing.assert_array_equal(inputs.src_images.numpy(), fx["src_image_bm3hw"])
    np.testing.assert_array_equal(inputs.src_K_matching.numpy(), fx["src_K_matching_bm44"])
    np.testing.assert_allclose(inputs.ref_invK_matching.numpy(), fx["invK_matching_b44"], rtol=1e-6, atol=1e-9)
    # the recording inverted the float64 poses; ours only has their float32 copy
    np.testing.assert_allclose(inputs.ref_cam_T_world.numpy(), fx["cam_T_world_b44"], atol=2e-7)
    np.testing.assert_allclose(inputs.src_cam_T_world.numpy(), fx["src_cam_T_world_bm44"], atol=2e-7)


def test_predict_matches_the_official_first_pass(case):
    fx, pred = case["fx"], case["pred"]
    assert len(pred.outputs) == 1 and tuple(pred.depth.shape) == (1, 480, 640)
    assert rel_err(pred.depth_ranges[0][0], fx["min_depth_pass1"].reshape(1)) <= 1e-6
    assert rel_err(pred.depth_ranges[0][1], fx["max_depth_pass1"].reshape(1)) <= 1e-6
    assert rel_err(pred.depth[:, None], fx["depth_pred_s0_pass1_b1hw"]) <= TOL
    assert rel_err(pred.sky[:, None], fx["sky_pred_s0_pass1_b1hw"]) <= TOL


def test_matching_and_mono_features(case):
    fx, stats, p1 = case["fx"], case["stats"], case["pass1"]
    assert rel_err(p1["ref_matching_feats"], fx["matching_cur_feats_bchw"]) <= TOL
    frames = [p1["ref_matching_feats"][0]] + list(p1["src_matching_feats"][0])
    for feats, ref in zip(frames, stats["matching_feats_per_frame"], strict=True):
        _stats_close(feats[None], ref)
    mono = p1["mono_feats"]
    assert len(mono) == 6
    assert rel_err(mono[0][0], fx["mono_feats_0_tokens_bnc"]) <= TOL
    assert rel_err(mono[5][0], fx["mono_feats_5_tokens_bnc"]) <= TOL
    assert rel_err(torch.stack([cls for _, cls in mono]), fx["mono_feats_cls_lbc"]) <= TOL
    assert rel_err(torch.stack([tok[:, ::16] for tok, _ in mono]), fx["mono_feats_tokens_sub_lbnc"]) <= TOL
    for (tokens, _), ref in zip(mono, stats["mono_layers"], strict=True):
        _stats_close(tokens, ref)


def test_depth_ranges_and_planes(case):
    fx, p1 = case["fx"], case["pass1"]
    # pass 1: the pose heuristic (to the last bits of exp/log on this CPU)
    assert_planes_close(p1["min_depth"], fx["min_depth_pass1"], "pass-1 min depth")
    assert_planes_close(p1["max_depth"], fx["max_depth_pass1"], "pass-1 max depth")
    assert_planes_close(p1["depth_planes_bd"], fx["depth_planes_pass1_bd"], "pass-1 planes")
    # pass 2: the cascade rule on our pass-1 depth (equal to float rounding of the quantiles)
    lo, hi = refine_depth_range(p1["depth_pred_s0_b1hw"], p1["min_depth"], p1["max_depth"])
    assert rel_err(lo, fx["min_depth_pass2"]) <= 1e-5 and rel_err(hi, fx["max_depth_pass2"]) <= 1e-5
    # ... and on the recorded pass-1 depth
    lo, hi = refine_depth_range(
        torch.from_numpy(fx["depth_pred_s0_pass1_b1hw"]), torch.from_numpy(fx["min_depth_pass1"]),
        torch.from_numpy(fx["max_depth_pass1"]),
    )
    assert rel_err(lo, fx["min_depth_pass2"]) <= 1e-6 and rel_err(hi, fx["max_depth_pass2"]) <= 1e-6
    # with the recorded pass-2 range, the planes follow from it
    assert_planes_close(case["injected"]["depth_planes_bd"], fx["depth_planes_pass2_bd"], "pass-2 planes")


def test_plane_tolerance_catches_an_index_shift(case):
    """The 1e-6 tolerance is not loose enough to accept planes shifted by one index."""
    planes = case["fx"]["depth_planes_pass1_bd"].astype(np.float64)
    shifted = np.concatenate([planes[:, 1:], planes[:, -1:] * planes[:, -1:] / planes[:, -2:-1]], axis=1)
    with pytest.raises(AssertionError):
        assert_planes_close(shifted, planes, "shifted planes")
    lowest = case["fx"]["lowest_cost_pass1_bhw"]
    index = nearest_plane(lowest, planes)
    below_top = index < planes.shape[1] - 1
    one_up = nearest_plane(lowest * planes[0, 1] / planes[0, 0], planes)
    assert below_top.any() and (one_up[below_top] == index[below_top] + 1).all()


def test_cost_volume_lowest_cost_and_mask(case):
    fx, p1, inj = case["fx"], case["pass1"], case["injected"]
    assert rel_err(p1["cost_volume_bdhw"], fx["cost_volume_pass1_bdhw"]) <= TOL
    for out, name in ((p1, "pass1"), (inj, "pass2")):
        # the lowest cost is a plane's depth: compare which plane (values differ in the last bits)
        planes = out["depth_planes_bd"].double().numpy()
        lowest = nearest_plane(out["lowest_cost_bhw"].numpy(), planes)
        ref = nearest_plane(fx[f"lowest_cost_{name}_bhw"], fx[f"depth_planes_{name}_bd"])
        assert lowest.shape == ref.shape
        assert (lowest != ref).mean() <= FLIP_FRACTION, f"{name}: {(lowest != ref).sum()} argmax flips"
        if case["kind"] == "hero":
            mask = out["overall_mask_bhw"].numpy()
            assert (mask != fx[f"overall_mask_{name}_bhw"]).mean() <= FLIP_FRACTION
        else:
            assert out["overall_mask_bhw"] is None  # the official dot volume returns no mask
    if case["kind"] == "dot":
        # with random weights the dot volume's argmax already tracks the true depth (README)
        true = fx["synthetic_scene_depth_matching_hw"]
        rel = np.abs(p1["lowest_cost_bhw"][0].numpy() - true) / true
        assert (rel < 0.1).mean() > 0.75 and np.median(rel) < 0.05


def test_cost_volume_vit_tokens(case):
    fx, stats = case["fx"], case["stats"]
    for out, name, ref_stats in ((case["pass1"], "pass1", stats["cv_net_layers"][0]),
                                 (case["injected"], "pass2", stats["cv_net_layers"][1])):
        cv = out["cv_feats"]
        assert len(cv) == 4
        assert rel_err(torch.stack([cls for _, cls in cv]), fx[f"cv_feats_cls_{name}_lbc"]) <= TOL
        assert rel_err(torch.stack([tok[:, ::16] for tok, _ in cv]), fx[f"cv_feats_tokens_sub_{name}_lbnc"]) <= TOL
        if name == "pass1":
            for (tokens, _), ref in zip(cv, ref_stats, strict=True):
                _stats_close(tokens, ref, tol=1e-4)


@pytest.mark.parametrize("scale", [0, 1, 2, 3])
def test_depth_and_sky_outputs(case, scale):
    fx = case["fx"]
    for out, name in ((case["pass1"], "pass1"), (case["injected"], "pass2")):
        for head in ("depth", "sky"):
            key = f"{head}_pred_s{scale}_b1hw"
            err = rel_err(out[key], fx[f"{head}_pred_s{scale}_{name}_b1hw"])
            assert err <= TOL, f"{name} {key}: {err:.2e}"
