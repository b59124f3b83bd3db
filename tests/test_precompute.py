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

from mvsa.atomic_io import TMP_MARK, atomic_save_npy, atomic_write_json
from mvsa_splat.precompute import maps_folder as pio
from mvsa_splat.precompute.maps_folder import MapsFolder
from mvsa_splat.precompute.confidence import ConsistencyThresholds, consistency_confidence, consistency_counts
from mvsa_splat.precompute.feature_cache import FeatureCache
from mvsa_splat.precompute.run import SelectionError, model_resolution, parse_frames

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


def test_weights_free_models_keep_the_captures_own_size():
    from mvsa_splat.precompute.run import size_multiple

    assert size_multiple("mvsa") == 32 and size_multiple("planesweep") == size_multiple("classical") == 8
    assert model_resolution((320, 240), "320x240", None, True, size_multiple("classical")) == (240, 320)
    assert model_resolution((320, 240), "320x240", None, True) == (224, 288)  # the network's stride: resampled
    h, w = model_resolution((1920, 1080), "320x240", None, True, 8)
    assert h % 8 == 0 and w % 8 == 0 and h * w <= 320 * 240 and abs(w / h - 16 / 9) < 0.02


def test_default_budget_per_model():
    from types import SimpleNamespace

    from mvsa_splat.precompute.run import PrecomputeConfig, budget_pixels, budget_text

    small, large = SimpleNamespace(width=160, height=120), SimpleNamespace(width=1920, height=1080)
    mvsa_cfg = PrecomputeConfig(data=Path("x"))
    sweep = PrecomputeConfig(data=Path("x"), model="planesweep")
    assert budget_text(mvsa_cfg) == "640x480" and budget_pixels(mvsa_cfg, small) is None
    assert budget_text(sweep) == "320x240"
    assert budget_pixels(sweep, small) == 160 * 120 and budget_pixels(sweep, large) == 320 * 240
    explicit = PrecomputeConfig(data=Path("x"), model="planesweep", resolution="640x480")
    assert budget_pixels(explicit, small) is None  # an explicit size is used as given


def test_parse_frames():
    stems = [f"f{i:02d}" for i in range(10)]
    assert parse_frames("all", stems) == list(range(10))
    assert parse_frames("2:5", stems) == [2, 3, 4]
    assert parse_frames("::4", stems) == [0, 4, 8]
    assert parse_frames("every:3", stems) == [0, 3, 6, 9]
    assert parse_frames("7,f01,-1", stems) == [1, 7, 9]
    with pytest.raises(SelectionError, match="nor an image stem"):
        parse_frames("nope", stems)
    for bad in ("every:0", "every:x"):  # the stride parser `mesh --views` shares, naming our flag
        with pytest.raises(SelectionError, match=r"--frames .*K >= 1"):
            parse_frames(bad, stems)


def test_maps_folder_round_trip_and_clear_errors(tmp_path):
    """The files MapsFolder writes keep the documented formats, and a map of the wrong shape or
    type is refused naming the file."""
    maps = MapsFolder(tmp_path / "mvsa")
    depth = np.linspace(0.0, 2.0, 12, dtype=np.float64).reshape(3, 4)
    maps.save_depth("a", depth)
    maps.save_normal("a", np.tile(np.array([0.0, 0.0, -1.0]), (3, 4, 1)))
    maps.save_confidence("a", np.full((3, 4), 0.5))
    assert np.load(tmp_path / "mvsa" / "depth" / "a.npy").dtype == np.float32
    assert np.load(tmp_path / "mvsa" / "normal" / "a.npy").dtype == np.float16
    assert np.load(tmp_path / "mvsa" / "confidence" / "a.npy").dtype == np.float32
    np.testing.assert_allclose(maps.load_depth("a"), depth, rtol=1e-7)  # float32 of the float64 input
    assert maps.load_normal("a", (3, 4)).dtype == np.float32 and maps.load_confidence("a", (3, 4))[0, 0] == 0.5
    assert maps.load_normal("b", (3, 4)) is None and maps.stems() == ["a"]
    with pytest.raises(pio.MapFileError, match=r"confidence/a\.npy: confidence must be \[5, 4\]"):
        maps.load_confidence("a", (5, 4))
    np.save(tmp_path / "mvsa" / "depth" / "c.npy", np.zeros((2, 3, 4), np.float32))
    with pytest.raises(pio.MapFileError, match=r"depth/c\.npy: depth must be \[H, W\]"):
        maps.load_depth("c")
    np.save(tmp_path / "mvsa" / "depth" / "d.npy", np.zeros((2, 3), np.int32))
    with pytest.raises(pio.MapFileError, match=r"depth/d\.npy: expected floating-point"):
        maps.load_depth("d")
    (tmp_path / "mvsa" / "depth" / "e.npy").write_bytes(b"not a numpy file")
    with pytest.raises(pio.MapFileError, match=r"depth/e\.npy: not a readable"):
        maps.load_depth("e")
    maps.write_index({"frames": {}})
    maps.clear()
    assert maps.stems() == [] and maps.read_index() is None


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
    atomic_save_npy(path, np.arange(6, dtype=np.float32).reshape(2, 3))
    atomic_write_json(tmp_path / "x.json", {"a": 1})
    assert np.load(path).tolist() == [[0, 1, 2], [3, 4, 5]]
    assert json.loads((tmp_path / "x.json").read_text()) == {"a": 1}
    assert not [p for p in tmp_path.rglob("*") if TMP_MARK in p.name]
    stale = tmp_path / "depth" / f".b.npy{TMP_MARK}123"
    stale.write_bytes(b"partial")
    assert MapsFolder(tmp_path).remove_stale_temporaries() == 1 and not stale.exists()


# ---------------------------------------------------------------------------------------------
# end to end on synthetic captures (plane sweep: no weights)

ROOM = dict(scene="room", views=40, width=160, height=120, seed=0)
FAST = ["--model", "planesweep", "--resolution", "160x120", "--num-sources", "4", "--num-threads", "1",
        "--no-progress"]
SUBSET = ["--frames", "0:10"]  # the sources come from all 40 views


def _synth(root: Path, **overrides) -> Path:
    from mvsa_splat.captures.synthetic.synth import synthesize_capture

    kwargs = dict(ROOM, **overrides)
    synthesize_capture(root, colmap=False, nthreads=1, **kwargs)
    return root


def _precompute(*args: str):
    from mvsa_splat.precompute.run import main

    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> Path:
    return _synth(tmp_path_factory.mktemp("room") / "capture")


@pytest.fixture(scope="module")
def room_run(room):
    """Frames 0..3 first, then 0..9: the second run must resume."""
    first = _precompute("--data", room, *FAST, "--frames", "0:4")
    second = _precompute("--data", room, *FAST, *SUBSET)
    return room / "mvsa", first, second


def _maps(output: Path, stem: str) -> dict[str, np.ndarray]:
    return {kind: np.load(MapsFolder(output).path(kind, stem)) for kind in ("depth", "normal", "confidence")}


def test_planesweep_room_depth_normals_confidence(room, room_run):
    output, _, _ = room_run
    index = json.loads((output / pio.INDEX_NAME).read_text())
    stems = list(index["frames"])
    assert len(stems) == 10 and all(e["status"] == "done" for e in index["frames"].values())
    gt_depth = room / "ground_truth" / "depth"
    gt_normals = room / "ground_truth" / "normals"
    conf_err, unconf_err, angles = [], [], []
    for stem in stems:
        maps = _maps(output, stem)
        depth, normal, confidence = maps["depth"], maps["normal"], maps["confidence"]
        assert depth.shape == (120, 160) and depth.dtype == np.float32
        assert normal.shape == (120, 160, 3) and normal.dtype == np.float16
        assert confidence.shape == (120, 160) and confidence.dtype == np.float32
        assert confidence.min() >= 0 and confidence.max() <= 1
        assert (confidence[depth == 0] == 0).all()
        true_depth = np.load(gt_depth / f"{stem}.npy")
        true_normal = np.load(gt_normals / f"{stem}.npy").astype(np.float32)
        valid = (depth > 0) & (true_depth > 0)
        rel = np.abs(depth - true_depth) / np.where(true_depth > 0, true_depth, 1)
        confident = valid & (confidence >= 0.5)
        conf_err.append(rel[confident])
        unconf_err.append(rel[valid & (confidence < 0.5)])
        n = normal.astype(np.float32)
        ok = confident & (np.linalg.norm(true_normal, axis=-1) > 0.5) & (np.linalg.norm(n, axis=-1) > 0.5)
        angles.append(np.degrees(np.arccos(np.clip((n * true_normal).sum(-1)[ok], -1, 1))))
        # facing the camera: n . ray <= 0
        K = np.array(index["frames"][stem]["K"])
        v, u = np.mgrid[:120, :160] + 0.5
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
        assert ((n * rays).sum(-1)[np.linalg.norm(n, axis=-1) > 0.5] <= 1e-3).all()
    conf_err, unconf_err, angles = (np.concatenate(a) for a in (conf_err, unconf_err, angles))
    assert conf_err.size > 0.3 * 10 * 120 * 160  # a useful share of the pixels is confident
    assert np.median(conf_err) <= 0.05
    assert np.median(angles) <= 15.0
    assert np.median(conf_err) < np.median(unconf_err)


def test_index_records_settings_sources_ranges_and_conventions(room, room_run):
    output, _, _ = room_run
    index = json.loads((output / pio.INDEX_NAME).read_text())
    assert index["model"]["kind"] == "planesweep" and index["model"]["checkpoint"] is None
    # the plane sweep runs at the 160x120 capture's own size (weights-free: sides multiples of 8, no resampling)
    assert index["resolution"]["model_hw"] == [120, 160] and index["resolution"]["keep_aspect"] is True
    assert index["resolution"]["rule"].startswith("H a multiple of 8,")
    assert "OpenCV" in index["conventions"]["camera_frame"] and "facing the camera" in index["conventions"]["normal"]
    assert "capture units" in index["units"] and index["settings_hash"]
    assert index["run"]["finished"] is True
    entry = index["frames"]["frame_00005"]
    assert len(entry["sources"]) == 4 and "frame_00005" not in entry["sources"]
    assert len(entry["depth_ranges"]) == 2  # heuristic pass + one refinement
    (lo1, hi1), (lo2, hi2) = entry["depth_ranges"]
    assert lo1 <= lo2 < hi2 <= hi1
    from mvsa_splat.captures import load_capture

    np.testing.assert_allclose(entry["K"], load_capture(room).frames[5].K)  # pinhole: the capture's own K
    assert entry["undistorted"] is False
    assert {"predict_s", "confidence_s"} <= set(entry["timings"])
    assert not (output / pio.SHARD_DIR).exists() or not list((output / pio.SHARD_DIR).glob("*.json"))
    import cv2

    preview = cv2.imread(str(MapsFolder(output).path("preview", "frame_00005")))
    assert preview.shape[0] == 120 and preview.shape[1] == 4 * 160  # four panels, at most 256 wide each


def test_resume_skips_finished_frames(room, room_run):
    output, first, second = room_run
    assert (first.depth_computed, first.depth_skipped) == (4, 0)
    assert (second.depth_computed, second.depth_skipped) == (6, 4)
    # frames whose sources were not all computed the first time get their confidence redone
    assert second.confidence_computed + second.confidence_skipped == 10 and second.confidence_skipped >= 1
    before = {p: p.stat().st_mtime_ns for p in output.rglob("*.npy")}
    third = _precompute("--data", room, *FAST, *SUBSET)
    assert (third.depth_computed, third.depth_skipped) == (0, 10)
    assert (third.confidence_computed, third.confidence_skipped) == (0, 10)
    assert {p: p.stat().st_mtime_ns for p in output.rglob("*.npy")} == before


def test_changed_setting_is_refused(room, room_run, capsys):
    output, _, _ = room_run
    before = (output / pio.INDEX_NAME).read_text()
    with pytest.raises(SystemExit) as exit_info:
        _precompute("--data", room, *FAST, *SUBSET, "--confidence-rel-depth", "0.05")
    assert exit_info.value.code == 2
    message = capsys.readouterr().out
    assert "confidence_rel_depth: 0.03 -> 0.05" in message and "--overwrite" in message
    assert (output / pio.INDEX_NAME).read_text() == before


def test_missing_checkpoint_says_where_to_get_it(room, capsys, monkeypatch):
    monkeypatch.delenv("MVSA_CHECKPOINT", raising=False)
    with pytest.raises(SystemExit) as exit_info:
        _precompute("--data", room, "--output", room / "unused")
    assert exit_info.value.code == 2
    message = capsys.readouterr().out
    for needle in ("mvsanywhere_hero.ckpt", "mvsanywhere_dot.ckpt", "nianticlabs/mvsanywhere", "--checkpoint",
                   "MVSA_CHECKPOINT", "--model planesweep"):
        assert needle in message
    monkeypatch.setenv("MVSA_CHECKPOINT", str(room / "nope.ckpt"))
    with pytest.raises(SystemExit):
        _precompute("--data", room, "--output", room / "unused")
    assert "nope.ckpt does not exist" in capsys.readouterr().out


@pytest.mark.slow
def test_scaled_poses_scale_depths(room, room_run, tmp_path):
    output, _, _ = room_run
    scaled = _synth(tmp_path / "scaled", scale=37.0)
    _precompute("--data", scaled, *FAST, *SUBSET)
    index = json.loads((output / pio.INDEX_NAME).read_text())
    index37 = json.loads((scaled / "mvsa" / pio.INDEX_NAME).read_text())
    for stem, entry in index["frames"].items():
        assert index37["frames"][stem]["sources"] == entry["sources"]  # scale-free selection
        depth = np.load(MapsFolder(output).path("depth", stem))
        depth37 = np.load(MapsFolder(scaled / "mvsa").path("depth", stem))
        both = (depth > 0) & (depth37 > 0)
        ratio = depth37[both] / depth[both] / 37.0
        assert abs(np.median(ratio) - 1) < 0.01
        assert (np.abs(ratio - 1) < 0.01).mean() > 0.95
        conf = np.load(MapsFolder(output).path("confidence", stem))
        conf37 = np.load(MapsFolder(scaled / "mvsa").path("confidence", stem))
        assert (conf == conf37).mean() > 0.95


def _default_sigint() -> None:
    # A job started in the background by a non-interactive shell (`bash .ci/run &`) inherits
    # SIGINT ignored, and Python then never turns Ctrl-C into KeyboardInterrupt: give the child
    # the default disposition so that the interrupt test sees what a user at a terminal sees.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _run_cli(args: list[str], **kwargs) -> subprocess.Popen:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    if os.name == "posix":
        kwargs.setdefault("preexec_fn", _default_sigint)
    return subprocess.Popen([sys.executable, *args], cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **kwargs)


@pytest.mark.slow
def test_two_process_torchrun_matches_one_process(room, room_run, tmp_path):
    """Two gloo ranks, two reference frames per forward: the same files as one process, one frame."""
    output, _, _ = room_run
    out2 = tmp_path / "two"
    proc = _run_cli(["-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "mvsa_splat",
                     "precompute", "--data", str(room), "--output", str(out2), *FAST, *SUBSET,
                     "--batch-size", "2"])
    log, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, log[-3000:]
    index = json.loads((out2 / pio.INDEX_NAME).read_text())
    one = json.loads((output / pio.INDEX_NAME).read_text())
    assert index["run"]["world_size"] == 2 and index["run"]["finished"] is True
    assert {e["rank"] for e in index["frames"].values()} == {0, 1}
    assert not list((out2 / pio.SHARD_DIR).glob("*.json"))
    for stem, entry in one["frames"].items():
        assert index["frames"][stem]["sources"] == entry["sources"]
        assert index["frames"][stem]["confidence_sources"] == entry["confidence_sources"]
        for kind, maps in _maps(output, stem).items():
            other = np.load(MapsFolder(out2).path(kind, stem))
            np.testing.assert_allclose(other.astype(np.float32), maps.astype(np.float32), rtol=1e-4, atol=1e-3)


@pytest.mark.slow
def test_killed_run_leaves_no_partial_file_and_resumes(room, tmp_path):
    output = tmp_path / "killed"
    proc = _run_cli(["-m", "mvsa_splat", "precompute", "--data", str(room), "--output", str(output), *FAST,
                     "--frames", "0:8"])
    shard = MapsFolder(output).shard_path(0)
    deadline = time.time() + 300
    while proc.poll() is None and time.time() < deadline:
        if shard.exists() and json.loads(shard.read_text())["frames"]:
            break  # the first frame is finished (recorded); the second is in flight
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    recorded = json.loads(shard.read_text())["frames"]
    assert 1 <= len(recorded) < 8
    for kind in ("depth", "normal"):
        for path in (output / kind).glob("*.npy"):
            assert np.load(path).shape[:2] == (120, 160)  # every final name holds a complete file
    summary = _precompute("--data", room, "--output", output, *FAST, "--frames", "0:8")
    assert summary.depth_skipped == len(recorded) and summary.depth_computed == 8 - len(recorded)
    assert not [p for p in output.rglob("*") if TMP_MARK in p.name]
    index = json.loads((output / pio.INDEX_NAME).read_text())
    assert len(index["frames"]) == 8 and all(e["status"] == "done" for e in index["frames"].values())


# ---------------------------------------------------------------------------------------------
# the real network with the parity recipe's synthetic weights


def _parity_fill_module():
    path = SHARED / "parity" / "fill_weights.py"
    assert path.is_file(), f"{path} is missing: ../shared/ must sit beside the repository"
    import importlib.util

    spec = importlib.util.spec_from_file_location("mvsa_parity_fill_weights", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_hero_with_parity_weights_end_to_end(tmp_path):
    import mvsa
    from mvsa.checkpoint import save_model
    from mvsa_splat.precompute.estimator import file_sha256

    tiny = _synth(tmp_path / "tiny", views=3, width=128, height=96)
    fill = _parity_fill_module()
    model = mvsa.build_model("hero", (96, 128), init="empty")
    state = model.state_dict()
    state.update(fill.fill_state_dict(fill.read_manifest(SHARED / "parity" / "hero_state_dict.tsv")))
    model.load_state_dict(state, strict=True)
    checkpoint = save_model(model, tmp_path / "hero_parity.ckpt")
    del model, state
    try:
        summary = _precompute("--data", tiny, "--checkpoint", checkpoint, "--resolution", "128x96",
                              "--num-sources", "2", "--num-threads", "1", "--no-progress")
        assert (summary.depth_computed, summary.confidence_computed) == (3, 3)
        output = tiny / "mvsa"
        index = json.loads((output / pio.INDEX_NAME).read_text())
        assert index["model"]["kind"] == "hero"
        assert index["model"]["checkpoint"]["name"] == "hero_parity.ckpt"
        assert index["model"]["checkpoint"]["sha256"] == file_sha256(checkpoint)
        assert index["resolution"]["model_hw"] == [96, 128]
        assert summary.cache["hits"] > 0  # each frame's matching features were reused as a source
        for stem, entry in index["frames"].items():
            maps = _maps(output, stem)
            assert maps["depth"].shape == (96, 128) and maps["normal"].shape == (96, 128, 3)
            assert maps["confidence"].shape == (96, 128)
            assert MapsFolder(output).path("preview", stem).is_file()
            assert entry["status"] == "done" and len(entry["sources"]) == 2
            (lo1, hi1), (lo2, hi2) = entry["depth_ranges"]
            assert 0 < lo1 <= lo2 < hi2 <= hi1
            depth = maps["depth"]
            valid = depth > 0  # pixels the (random) sky head calls sky have depth 0
            assert valid.mean() > 0.05 and abs(valid.mean() - entry["valid_fraction"]) < 1e-4
            assert depth[valid].min() >= lo2 * 0.999 and depth[valid].max() <= hi2 * 1.001
            assert np.isfinite(maps["normal"]).all() and np.isfinite(maps["confidence"]).all()
    finally:
        checkpoint.unlink(missing_ok=True)


@pytest.mark.slow
def test_ctrl_c_keeps_finished_frames_and_saves_the_index(room, tmp_path):
    output = tmp_path / "interrupted"
    proc = _run_cli(["-m", "mvsa_splat", "precompute", "--data", str(room), "--output", str(output), *FAST,
                     "--frames", "0:8"])
    shard = MapsFolder(output).shard_path(0)
    deadline = time.time() + 300
    while proc.poll() is None and time.time() < deadline:
        if shard.exists() and json.loads(shard.read_text())["frames"]:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    log, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, log[-2000:]
    assert "rerun the same command to resume" in log
    index = json.loads((output / pio.INDEX_NAME).read_text())
    assert index["run"]["finished"] is False
    assert index["frames"]["frame_00000"]["status"] in ("depth", "done")
    assert 1 <= len(index["frames"]) < 8


def test_distorted_capture_records_the_undistorted_K(room, tmp_path):
    from mvsa_splat.captures import load_capture, undistorted_K

    distorted = tmp_path / "distorted"
    distorted.mkdir()
    (distorted / "images").symlink_to(room / "images")
    meta = json.loads((room / "transforms.json").read_text())
    meta.update(camera_model="OPENCV", k1=0.05, k2=-0.01, p1=0.001, p2=0.0)
    meta.pop("ply_file_path", None)
    (distorted / "transforms.json").write_text(json.dumps(meta))
    _precompute("--data", distorted, *FAST, "--frames", "0:2")
    index = json.loads((distorted / "mvsa" / pio.INDEX_NAME).read_text())
    frame = load_capture(distorted).frames[0]
    entry = index["frames"][frame.stem]
    assert entry["undistorted"] is True
    np.testing.assert_allclose(entry["K"], undistorted_K(frame), rtol=1e-9)
    assert not np.allclose(entry["K"], frame.K)
    assert "undistorted K" in index["conventions"]["K"]
    assert np.load(MapsFolder(distorted / "mvsa").path("depth", frame.stem)).shape == (120, 160)


def _worker_pid(parent: int, rank: int) -> int | None:
    """Pid of torchrun's worker process with RANK=rank (Linux /proc)."""
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            ppid = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid == parent and f"RANK={rank}".encode() in (proc / "environ").read_bytes().split(b"\0"):
                return int(proc.name)
        except (OSError, IndexError, ValueError):
            continue
    return None


@pytest.mark.slow
def test_restart_after_a_killed_rank_redoes_only_unfinished_frames(room, tmp_path):
    output = tmp_path / "ranks"
    args = ["-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "mvsa_splat",
            "precompute", "--data", str(room), "--output", str(output), *FAST, "--frames", "0:8"]
    proc = _run_cli(args)
    shard1 = MapsFolder(output).shard_path(1)
    deadline = time.time() + 300
    while proc.poll() is None and time.time() < deadline:
        if shard1.exists() and json.loads(shard1.read_text())["frames"]:
            break
        time.sleep(0.05)
    victim = _worker_pid(proc.pid, 1)
    assert victim is not None
    os.kill(victim, signal.SIGKILL)
    proc.communicate(timeout=120)
    assert proc.returncode != 0
    finished = {stem: MapsFolder(output).path("depth", stem).stat().st_mtime_ns
                for _, index in MapsFolder(output).read_all_indices() for stem in index["frames"]}
    assert 1 <= len(finished) < 8 and not (output / pio.INDEX_NAME).exists()
    proc = _run_cli(args)
    log, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, log[-3000:]
    index = json.loads((output / pio.INDEX_NAME).read_text())
    assert len(index["frames"]) == 8 and all(e["status"] == "done" for e in index["frames"].values())
    for stem, mtime in finished.items():  # finished frames were not computed again
        assert MapsFolder(output).path("depth", stem).stat().st_mtime_ns == mtime


def test_run_reports_phases_and_empties_the_cache(room, room_run):
    from mvsa_splat.precompute.phases import phase_table

    output, first, second = room_run
    index = json.loads((output / pio.INDEX_NAME).read_text())
    assert "phases" in index["run"]["summary"]  # the last run's (a later test may have rerun the folder)
    phases = second.phases  # what the second run wrote there
    assert {"load images", "predict", "normals", "write maps", "confidence", "preview"} <= set(phases)
    assert all(p["s"] >= 0 and p["cpu_s"] >= 0 for p in phases.values())
    assert sum(p["s"] for p in phases.values()) <= second.seconds["total"]
    table = phase_table(second.phases, second.seconds["total"])
    assert "predict" in table and "other (set-up, ...)" in table
    assert index["settings"]["precision"] == "fp32"  # no network: auto is fp32
    assert index["settings"]["sweep_working_pixels"] == 120 * 160  # the model grid (the capture's own), at the 160x120 cap
    for summary in (first, second):  # every frame left the cache after its last use
        assert summary.cache["entries"] == 0 and summary.cache["bytes"] == 0

