"""`mvsa_splat precompute`: resolution rule, selection, cache, confidence, files, resume, sharding."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from mvsa_splat import precompute_io as pio
from mvsa_splat.confidence import ConsistencyThresholds, consistency_confidence, consistency_counts
from mvsa_splat.feature_cache import FeatureCache
from mvsa_splat.precompute import SelectionError, model_resolution, parse_frames

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


# ---------------------------------------------------------------------------------------------
# pure pieces


@pytest.mark.parametrize(
    "image_wh, budget, expected_hw",
    [
        ((640, 480), "640x480", (480, 640)),  # 4:3 in a 4:3 budget: unchanged
        ((1920, 1080), "640x480", (416, 736)),  # 16:9 keeps its aspect (1.769 vs 1.778)
        ((1080, 1920), "640x480", (736, 416)),  # portrait
        ((160, 120), "160x120", (96, 128)),  # small budget: exact 4:3 below it rather than squashed
    ],
)
def test_model_resolution_keeps_aspect_within_budget(image_wh, budget, expected_hw):
    h, w = model_resolution(image_wh, budget, None, keep_aspect=True)
    assert (h, w) == expected_hw
    bw, bh = (int(v) for v in budget.split("x"))
    assert h % 32 == 0 and w % 32 == 0 and h * w <= bw * bh


def test_model_resolution_options():
    assert model_resolution((1920, 1080), "640x480", None, keep_aspect=False) == (480, 640)
    assert model_resolution((1920, 1080), "640x480", 100_000, keep_aspect=True) == (224, 384)
    with pytest.raises(SelectionError, match="multiples of 32"):
        model_resolution((640, 480), "650x480", None, keep_aspect=False)
    with pytest.raises(SelectionError, match="WIDTHxHEIGHT"):
        model_resolution((640, 480), "640", None, keep_aspect=True)


def test_parse_frames():
    stems = [f"f{i:02d}" for i in range(10)]
    assert parse_frames("all", stems) == list(range(10))
    assert parse_frames("2:5", stems) == [2, 3, 4]
    assert parse_frames("::4", stems) == [0, 4, 8]
    assert parse_frames("every:3", stems) == [0, 3, 6, 9]
    assert parse_frames("7,f01,-1", stems) == [1, 7, 9]
    with pytest.raises(SelectionError, match="nor an image stem"):
        parse_frames("nope", stems)


def test_feature_cache_is_bounded_lru():
    cache = FeatureCache(max_bytes=3 * 400)  # room for three 100-float tensors
    calls = []

    def make(i):
        calls.append(i)
        return torch.full((100,), float(i))

    for i in [0, 1, 2, 0, 3, 0, 1]:
        value = cache.get_or_compute(i, lambda i=i: make(i))
        assert float(value[0]) == i
    # 0,1,2 computed; 0 hit; 3 evicts 1 (LRU); 0 hit; 1 recomputed (evicts 2)
    assert calls == [0, 1, 2, 3, 1]
    assert cache.bytes <= cache.max_bytes and len(cache) == 3
    assert cache.stats()["hits"] == 2
    disabled = FeatureCache(0)
    disabled.get_or_compute("a", lambda: torch.zeros(4))
    disabled.get_or_compute("a", lambda: torch.zeros(4))
    assert disabled.misses == 2 and len(disabled) == 0


def _look_at(centre, target):
    """OpenCV camera-to-world looking from centre to target (y down)."""
    centre, target = np.asarray(centre, float), np.asarray(target, float)
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = centre
    return pose


def _plane_depth(pose, K, height, width, plane_z):
    """True z-depth of the world plane z = plane_z seen by a camera."""
    v, u = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # camera rays, z = 1
    world_dirs = rays @ pose[:3, :3].T
    t = (plane_z - pose[2, 3]) / world_dirs[..., 2]  # ray parameter at the plane (= camera z)
    return t.astype(np.float32)


def test_confidence_counts_agreeing_views():
    height, width = 48, 64
    K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    poses = [_look_at([x, 0.1 * x, 0.0], [0.0, 0.0, 5.0]) for x in (0.0, -0.4, 0.4)]
    depths = [_plane_depth(p, K, height, width, 5.0) for p in poses]
    ref = depths[0].copy()
    ref[:, :16] *= 1.10  # a wrong strip: no source can agree with it
    args = dict(ref_K=torch.tensor(K), ref_world_T_cam=torch.tensor(poses[0]),
                src_depths=[torch.from_numpy(d) for d in depths[1:]],
                src_Ks=[torch.tensor(K)] * 2, src_world_T_cams=[torch.tensor(p) for p in poses[1:]])
    agreeing, considered = consistency_counts(torch.from_numpy(ref), **args)
    conf = consistency_confidence(torch.from_numpy(ref), **args).numpy()
    right = considered[:, 20:].numpy() > 0
    assert right.mean() > 0.8  # most of the right part is seen by the sources
    assert (conf[:, 20:][right] == 1.0).mean() > 0.97  # true depth: all views agree
    assert (conf[:, :16] == 0).all()  # 10 % off: none agrees
    assert (agreeing.numpy()[:, 20:][right] == considered.numpy()[:, 20:][right]).mean() > 0.97
    assert conf[considered.numpy() == 0].max(initial=0.0) == 0.0
    # scale invariance: poses and depths x 37 give the same confidence
    args37 = dict(args, ref_world_T_cam=torch.tensor(_scaled(poses[0], 37)),
                  src_depths=[torch.from_numpy(d * 37) for d in depths[1:]],
                  src_world_T_cams=[torch.tensor(_scaled(p, 37)) for p in poses[1:]])
    conf37 = consistency_confidence(torch.from_numpy(ref * 37), **args37).numpy()
    assert (conf37 == conf).mean() > 0.999
    # a tolerant threshold accepts the 10 % strip
    loose = consistency_confidence(torch.from_numpy(ref), **args,
                                   thresholds=ConsistencyThresholds(rel_depth=0.5, reproj_px=1e3)).numpy()
    assert (loose[:, :16][considered.numpy()[:, :16] > 0] == 1).mean() > 0.9


def _scaled(pose, s):
    out = pose.copy()
    out[:3, 3] *= s
    return out


def test_atomic_writes_leave_no_temporaries(tmp_path):
    path = tmp_path / "depth" / "a.npy"
    pio.atomic_save_npy(path, np.arange(6, dtype=np.float32).reshape(2, 3))
    pio.atomic_write_json(tmp_path / "x.json", {"a": 1})
    assert np.load(path).tolist() == [[0, 1, 2], [3, 4, 5]]
    assert json.loads((tmp_path / "x.json").read_text()) == {"a": 1}
    assert not [p for p in tmp_path.rglob("*") if pio.TMP_MARK in p.name]
    stale = tmp_path / "depth" / f".b.npy{pio.TMP_MARK}123"
    stale.write_bytes(b"partial")
    assert pio.remove_stale_temporaries(tmp_path) == 1 and not stale.exists()
