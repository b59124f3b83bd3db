"""Issue 16: every bad input a user can give ends in one clear error naming the file/option, before
anything is deleted; finished maps are never lost (hashed before and after); maps that do not belong
to the capture are refused by the training datamanager; two precomputes never share a folder."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from bad_inputs_common import (FAST, HEIGHT, WIDTH, capture, finished, finite_maps, hashes, map_hashes,  # noqa: F401
                               npy_stems, one_line, precompute, run_cli, synth, truncate)

# ------------------------------------------------------------------------------ precompute options


@pytest.mark.parametrize("extra, named", [
    (["--num-sources", "0", "--overwrite"], "--num-sources"),
    (["--confidence-reproj-px", "-1"], "--confidence-reproj-px"),
    (["--batch-size", "0", "--overwrite"], "--batch-size"),
    (["--cache-mb", "-5"], "--cache-mb"),
    (["--preview-width", "0"], "--preview-width"),
    (["--sky-threshold", "2"], "--sky-threshold"),
    (["--device", "tpu", "--overwrite"], "--device"),
    (["--frames", "nope", "--overwrite"], "--frames"),
])
def test_bad_options_fail_before_anything_is_touched(capture, extra, named):
    before = map_hashes(capture)
    code, out = precompute("--data", capture, *FAST, *extra)
    assert code == 2 and named in out and one_line(out), out
    if named not in ("--device", "--frames"):
        assert "must be in" in out  # the allowed range is in the message
    assert map_hashes(capture) == before  # 8 finished maps still there, byte for byte


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_without_a_gpu_overwrite_keeps_every_map(capture):
    before = map_hashes(capture)
    code, out = precompute("--data", capture, *FAST, "--device", "cuda", "--overwrite")
    assert code == 2 and "--device cuda: no CUDA device" in out and one_line(out)
    assert map_hashes(capture) == before and len(npy_stems(capture)) == 8


def test_overwrite_replaces_frame_by_frame_and_keeps_the_others(capture):
    """--overwrite --frames 0:2 recomputes two frames; the six others keep their files, the index
    lists only what these settings made, and the lock is released."""
    before = map_hashes(capture)
    code, out = precompute("--data", capture, *FAST, "--overwrite", "--frames", "0:2")
    assert code == 0 and "depth: 2 computed, 0 already done" in out, out
    after = map_hashes(capture)
    assert set(before) == set(after)  # no file deleted
    stems = npy_stems(capture)
    for stem in stems[2:]:
        assert after[f"depth/{stem}.npy"] == before[f"depth/{stem}.npy"]
    assert not (capture / "mvsa" / ".lock").exists()


def test_resume_redoes_only_the_bad_frames(capture):
    stems = npy_stems(capture)
    maps = capture / "mvsa"
    truncate(maps / "depth" / f"{stems[1]}.npy")
    np.save(maps / "normal" / f"{stems[2]}.npy", np.zeros((50, 60, 3), np.float16))
    confidence = np.load(maps / "confidence" / f"{stems[3]}.npy")
    confidence[0, 0] = np.nan
    np.save(maps / "confidence" / f"{stems[3]}.npy", confidence)
    before = map_hashes(capture)
    code, out = precompute("--data", capture, *FAST)
    assert code == 0 and "depth: 2 computed, 6 already done" in out and "confidence: 3 computed" in out, out
    after = map_hashes(capture)
    for stem in stems[4:]:
        assert after[f"depth/{stem}.npy"] == before[f"depth/{stem}.npy"]
    assert finite_maps(capture)


def test_a_full_disk_is_refused_before_writing_and_named_while_writing(capture, tmp_path):
    from mvsa.atomic_io import WriteError, atomic_save_npy

    small = tmp_path / "small"
    small.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(small)], capture_output=True).returncode:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    try:
        code, out = precompute("--data", capture, *FAST, "--output", small / "mvsa")
        assert code == 2 and "MiB are free" in out and "--output" in out, out
        with pytest.raises(WriteError, match=r"big\.npy: the disk is full"):
            atomic_save_npy(small / "big.npy", np.zeros(200_000, np.float32))
        assert not [p for p in small.rglob("*") if p.is_file()]  # no temporary left
    finally:
        subprocess.run(["umount", str(small)], check=False)


def test_an_unwritable_output_is_named(capture, tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    if subprocess.run(["chattr", "+i", str(locked)], capture_output=True).returncode:
        pytest.skip("chattr +i is not available here")
    try:
        code, out = precompute("--data", capture, *FAST, "--output", locked / "mvsa")
        assert code == 2 and str(locked / "mvsa") in out and "permission denied" in out and one_line(out), out
    finally:
        subprocess.run(["chattr", "-i", str(locked)], check=False)


# ------------------------------------------------------------------------------ one writer


def _start_precompute(capture: Path, *extra) -> subprocess.Popen:
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    return subprocess.Popen([sys.executable, "-m", "mvsa_splat", "precompute", "--data", str(capture), *FAST, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)


def test_two_writers_the_second_exits_and_leaves_the_first_alone(capture):
    """Writer A (a real process) is frozen while it holds the lock; writer B (a real process) exits
    with rc 2 naming A's pid and removes none of A's files; A then finishes with valid maps."""
    lock = capture / "mvsa" / ".lock"
    first = _start_precompute(capture, "--overwrite")
    try:
        deadline = time.time() + 120
        while not lock.exists() and first.poll() is None and time.time() < deadline:
            time.sleep(0.05)
        assert lock.exists(), first.communicate()[0]
        os.kill(first.pid, signal.SIGSTOP)
        holder = json.loads(lock.read_text())
        assert holder["pid"] == first.pid and holder["host"]
        during = hashes(capture / "mvsa")  # A's temporaries included
        second = _start_precompute(capture)
        out, _ = second.communicate(timeout=300)
        assert second.returncode == 2 and f"pid {first.pid}" in out and "another precompute" in out, out
        assert hashes(capture / "mvsa") == during
    finally:
        os.kill(first.pid, signal.SIGCONT)
    out, _ = first.communicate(timeout=300)
    assert first.returncode == 0, out
    assert not lock.exists() and finite_maps(capture)


def test_a_dead_writers_lock_and_temporaries_are_taken_over_but_a_live_ones_temporary_stays(capture):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    maps = capture / "mvsa"
    (maps / ".lock").write_text(json.dumps({"pid": dead_pid, "host": os.uname().nodename, "started": 0}))
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        live_tmp = maps / "depth" / f".x.tmp-{sleeper.pid}-0.npy"
        dead_tmp = maps / "depth" / f".y.tmp-{dead_pid}-0.npy"
        live_tmp.write_bytes(b"being written")
        dead_tmp.write_bytes(b"left by a killed run")
        code, out = precompute("--data", capture, *FAST)
        assert code == 0, out
        assert live_tmp.exists() and not dead_tmp.exists() and not (maps / ".lock").exists()
    finally:
        sleeper.kill()
        sleeper.wait()


# ------------------------------------------------------------------------------ captures (both readers)


def _edit_transforms(capture: Path, edit) -> Path:
    path = capture / "transforms.json"
    meta = json.loads(path.read_text())
    result = edit(meta)
    path.write_text(json.dumps(meta if result is None else result))
    return path


def _scale_rotation(meta):
    meta["frames"][0]["transform_matrix"] = (np.array(meta["frames"][0]["transform_matrix"]) *
                                             np.array([2, 2, 2, 1])[None]).tolist()


BROKEN_TRANSFORMS = {
    "fl_x is text": (lambda m: m.update(fl_x="abc"), "'fl_x' is 'abc', not a number"),
    "top-level list": (lambda m: m["frames"], "top level is a JSON list"),
    "frames not a list": (lambda m: m.update(frames={"a": 1}), "'frames' must be a list"),
    "zero frames": (lambda m: m.update(frames=[]), "has no frames"),
    "duplicate file_path": (lambda m: m["frames"].append(dict(m["frames"][0])), "same file_path as frame 0"),
    "equirectangular": (lambda m: m.update(camera_model="EQUIRECTANGULAR"), "EQUIRECTANGULAR"),
    "scaled rotation": (_scale_rotation, "not rigid"),
    "NaN pose": (lambda m: m["frames"][1]["transform_matrix"][0].__setitem__(3, float("nan")), "NaN"),
    "matrix of text": (lambda m: m["frames"][1].update(transform_matrix="eye"), "list of numbers"),
}


@pytest.mark.parametrize("case", sorted(BROKEN_TRANSFORMS))
def test_broken_transforms_are_named_by_the_shared_validator_and_by_precompute(capture, case):
    from mvsa_splat.captures import CaptureError
    from mvsa_splat.captures.validate import validate_capture

    edit, expected = BROKEN_TRANSFORMS[case]
    path = _edit_transforms(capture, edit)
    with pytest.raises(CaptureError, match="transforms.json") as info:
        validate_capture(capture)
    assert expected in str(info.value)
    before = map_hashes(capture)
    code, out = precompute("--data", capture, *FAST, "--overwrite")
    assert code == 2 and str(path) in out and one_line(out), out
    assert map_hashes(capture) == before


def test_invalid_json_and_bad_images_are_named(capture):
    from mvsa_splat.captures import CaptureError
    from mvsa_splat.captures.validate import validate_capture

    images = sorted((capture / "images").glob("*"))
    truncate(images[0], 0.6)
    with pytest.raises(CaptureError, match=rf"{images[0].name}: the image cannot be decoded .*truncated"):
        validate_capture(capture)
    images[0].unlink()
    with pytest.raises(CaptureError, match=rf"image .*{images[0].name} not found"):
        validate_capture(capture)
    from PIL import Image

    Image.new("RGB", (60, 50)).save(images[0])
    with pytest.raises(CaptureError, match=r"is 60x50 on disk but the capture says 96x72"):
        validate_capture(capture)
    (capture / "transforms.json").write_text('{"frames": [')
    with pytest.raises(CaptureError, match=r"transforms.json: not valid JSON"):
        validate_capture(capture)


def test_broken_colmap_cameras_are_named(capture):
    from mvsa_splat.captures import CaptureError, read_colmap

    cameras = capture / "sparse" / "0" / "cameras.txt"
    lines = cameras.read_text().splitlines()
    body = [i for i, line in enumerate(lines) if line and not line.startswith("#")]
    parts = lines[body[0]].split()
    parts[4] = "0"  # fx = 0
    lines[body[0]] = " ".join(parts)
    cameras.write_text("\n".join(lines) + "\n")
    with pytest.raises(CaptureError, match=r"non-finite or non-positive parameters"):
        read_colmap(capture)
    cameras.write_text("1 PINHOLE 96 seventy-two 1 2 3\n")
    with pytest.raises(CaptureError, match=r"cameras.txt, images.txt: cannot be parsed"):
        read_colmap(capture)


# ------------------------------------------------------------------------------ training: maps that belong


def _datamanager(data: Path):
    import copy

    from mvsa_splat.splat.method_configs import mvsa_splatfacto

    config = copy.deepcopy(mvsa_splatfacto.config.pipeline.datamanager)
    config.data = data
    config.cache_images = "cpu"
    config.dataparser.train_split_fraction = 1.0
    return config.setup(device="cpu", test_mode="val")


def _problem(data: Path):
    from mvsa_splat.splat.datamanager import MAPS_COVERAGE_KEY

    dm = _datamanager(data)
    return dm, dm.train_dataset.metadata[MAPS_COVERAGE_KEY].problem()


def test_training_uses_finished_maps_that_belong(capture):
    dm, problem = _problem(capture)
    assert problem is None
    assert "mvsa_depth" in dm.cached_train[0]


def test_training_refuses_a_killed_precomputes_maps_naming_the_frames_and_the_command(capture):
    from mvsa_splat.precompute.run import main

    stems = npy_stems(capture)
    (capture / "mvsa" / "confidence" / f"{stems[2]}.npy").unlink()  # read as 1 before issue 16
    truncate(capture / "mvsa" / "depth" / f"{stems[5]}.npy")
    dm, problem = _problem(capture)
    message = str(problem)
    assert f"{stems[2]}, {stems[5]}" in message and "truncated" in message
    assert "mvsa_depth" not in dm.cached_train[0]  # nothing attached: plain training only
    command = message.split("recompute only those with `")[1].split("`")[0]
    args = shlex.split(command)
    assert args[:2] == ["mvsa_splat", "precompute"] and f"{stems[2]},{stems[5]}" in args
    code, out = run_cli(main, args[2:] + ["--no-progress", "--num-threads", "1"])
    assert code == 0 and "depth: 1 computed" in out, out  # only the truncated depth; confidence of both
    assert _problem(capture)[1] is None


def test_training_refuses_maps_of_another_capture_with_the_same_names(capture, tmp_path):
    import shutil

    other = synth(tmp_path / "other", seed=5)
    shutil.rmtree(capture / "mvsa")
    code, out = precompute("--data", other, *FAST)
    assert code == 0, out
    shutil.copytree(other / "mvsa", capture / "mvsa")
    _, problem = _problem(capture)
    assert "made for another capture" in str(problem) and "--overwrite" in str(problem)


def test_training_refuses_maps_of_the_wrong_size_naming_the_depth_file(capture):
    stems = npy_stems(capture)
    maps = capture / "mvsa"
    np.save(maps / "depth" / f"{stems[0]}.npy", np.ones((50, 60), np.float32))
    _, problem = _problem(capture)
    assert f"depth/{stems[0]}.npy: depth is 60x50 but the image is 96x72" in str(problem)


def test_training_refuses_maps_without_an_index(capture):
    (capture / "mvsa" / "mvsa_index.json").unlink()
    _, problem = _problem(capture)
    assert "mvsa_index.json not found" in str(problem)


def test_ns_train_prints_one_line_naming_the_file(capture):
    """The real ns-train entry: our datamanager's error is one line, no nerfstudio traceback."""
    _edit_transforms(capture, lambda m: m["frames"][1]["transform_matrix"][0].__setitem__(3, float("nan")))
    ns_train = Path(sys.executable).with_name("ns-train")
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    result = subprocess.run([str(ns_train), "mvsa-splatfacto", "--data", str(capture), "--vis", "tensorboard",
                             "--output-dir", str(capture / "outputs")],
                            capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode != 0
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    assert "mvsa-splatfacto:" in result.stderr and "transforms.json frame" in result.stderr and "NaN" in result.stderr


# ------------------------------------------------------------------------------ predict and checkpoints


@pytest.fixture(scope="module")
def model():
    import mvsa

    return mvsa.build_model("dot", resolution=(64, 64))


def _cameras():
    K = torch.tensor([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]])
    src = torch.eye(4).repeat(2, 1, 1)
    src[0, 0, 3], src[1, 0, 3] = 0.1, -0.1
    return K, torch.eye(4), src


def _scaled(pose):
    pose = pose.clone()
    pose[..., :3, :3] *= 0.5
    return pose


PREDICT_CASES = {
    "no baseline": (lambda K, r, s: (K, r, torch.eye(4).repeat(2, 1, 1)), "src_world_T_cam: every source camera"),
    "scaled rotation": (lambda K, r, s: (K, r, _scaled(s)), "src_world_T_cam is not a rigid"),
    "scaled reference": (lambda K, r, s: (K, _scaled(r), s), "ref_world_T_cam is not a rigid"),
    "NaN pose": (lambda K, r, s: (K, r, s.index_put((torch.tensor(0), torch.tensor(0), torch.tensor(3)),
                                                    torch.tensor(float("nan")))), "src_world_T_cam contains NaN"),
    "fx = 0": (lambda K, r, s: (K * torch.tensor([[0.0, 1, 1], [1, 1, 1], [1, 1, 1]]), r, s), "K: focal lengths"),
    "fx < 0": (lambda K, r, s: (K * torch.tensor([[-1.0, 1, 1], [1, 1, 1], [1, 1, 1]]), r, s), "K: focal lengths"),
    "K inf": (lambda K, r, s: (K * torch.tensor([[1, 1, float("inf")], [1, 1, 1], [1, 1, 1]]), r, s), "K contains"),
    "batched K, unbatched image": (lambda K, r, s: (K[None].repeat(2, 1, 1), r, s), r"K has shape \(2, 3, 3\) but ref_image is unbatched"),
}


@pytest.mark.parametrize("case", sorted(PREDICT_CASES))
def test_predict_refuses_degenerate_cameras_naming_the_argument(model, case):
    from mvsa.config import MVSAInputError

    image, sources = torch.rand(3, 48, 64), torch.rand(2, 3, 48, 64)
    K, ref, src = PREDICT_CASES[case][0](*_cameras())
    with pytest.raises(MVSAInputError, match=PREDICT_CASES[case][1]):
        model.predict(image, sources, K, ref, src)


def test_predict_still_works_on_good_cameras(model):
    pred = model.predict(torch.rand(3, 48, 64), torch.rand(2, 3, 48, 64), *_cameras())
    assert pred.depth.shape == (48, 64) and torch.isfinite(pred.depth).all()


def _fake_checkpoint(path: Path, dtype=torch.float32, nan: bool = False) -> Path:
    from mvsa.checkpoint import REQUIRED_PREFIXES

    state = {f"{prefix}weight": torch.ones(4, dtype=dtype) for prefix in REQUIRED_PREFIXES}
    if nan:
        state["encoder.weight"][1] = float("nan")
    torch.save({"state_dict": state}, path)
    return path


def test_checkpoints_fp16_converted_nan_refused_truncated_called_incomplete(tmp_path):
    from mvsa.checkpoint import CheckpointError, read_checkpoint

    with pytest.warns(RuntimeWarning, match=r"converted 4 float16 tensors to float32"):
        state, _ = read_checkpoint(_fake_checkpoint(tmp_path / "half.ckpt", torch.float16))
    assert all(v.dtype == torch.float32 for v in state.values())
    with pytest.raises(CheckpointError, match=r"nan\.ckpt holds NaN or infinite weights in \['encoder\.weight'\]"):
        read_checkpoint(_fake_checkpoint(tmp_path / "nan.ckpt", nan=True))
    truncated = _fake_checkpoint(tmp_path / "part.ckpt")
    truncate(truncated, 0.5)
    with pytest.raises(CheckpointError, match=r"part\.ckpt is incomplete: .*download or copy the checkpoint again"):
        read_checkpoint(truncated)


# ------------------------------------------------------------------------------ mesh, compare, demo


def test_mesh_from_depths_names_a_corrupt_map_and_index(capture):
    from mvsa_splat.meshing.extract import main

    stems = npy_stems(capture)
    bad = capture / "mvsa" / "depth" / f"{stems[0]}.npy"
    bad.write_bytes(b"\x93NUMPY garbage")
    code, out = run_cli(main, ["--from-depths", capture / "mvsa"])
    assert code != 0 and str(bad) in out and one_line(out), out
    (capture / "mvsa" / "mvsa_index.json").write_text("[1, 2]")
    code, out = run_cli(main, ["--from-depths", capture / "mvsa"])
    assert code != 0 and "mvsa_index.json: not an mvsa index" in out and one_line(out), out


def test_mesh_from_depths_blames_a_depth_of_another_aspect_not_the_confidence(capture):
    from mvsa_splat.meshing.extract import main

    bad = capture / "mvsa" / "depth" / f"{npy_stems(capture)[0]}.npy"
    np.save(bad, np.ones((50, 60), np.float32))
    code, out = run_cli(main, ["--from-depths", capture / "mvsa"])
    assert code != 0 and one_line(out), out
    assert str(bad) in out and "aspect" in out and "confidence" not in out, out


@pytest.mark.parametrize("flag, value, says", [
    ("--voxel-size", "0", "--voxel-size 0.0: must be > 0"),
    ("--max-depth", "-1", "--max-depth -1.0: must be > 0"),
    ("--prior-min-confidence", "1.5", "--prior-min-confidence 1.5: must be in [0, 1]"),
    ("--spread-keep-views", "9", "--spread-keep-views 9: must be in [0, --consistency-neighbours 8]"),
])
def test_mesh_refuses_out_of_range_settings_before_any_work(capture, flag, value, says):
    from mvsa_splat.meshing.extract import main

    code, out = run_cli(main, ["--from-depths", capture / "mvsa", flag, value])
    assert code != 0 and says in out and one_line(out), out


def test_compare_checks_the_report_folder_before_comparing(capture, tmp_path):
    from mvsa_splat.meshing.compare import main

    report = tmp_path / "report.txt"
    report.write_text("not a folder")
    broken = tmp_path / "broken.ply"
    broken.write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    # the broken mesh would fail the comparison: the error is the report's, so it was checked first
    code, out = run_cli(main, ["--reference", capture / "ground_truth" / "mesh.ply", "--meshes", broken,
                               "--report", report])
    assert code != 0 and f"--report {report}: exists and is not a folder" in out and one_line(out), out
    assert report.read_text() == "not a folder"


@pytest.mark.parametrize("extra, named", [(["--views", "1"], "--views"), (["--iterations", "0"], "--iterations"),
                                          (["--checkpoint", "/nonexistent.ckpt"], "--checkpoint")])
def test_demo_options_are_checked_before_any_step(tmp_path, extra, named):
    from mvsa_splat.demo import main

    code, out = run_cli(main, ["--output", tmp_path / "demo", *extra])
    assert code == 2 and named in out and one_line(out), out
    assert not (tmp_path / "demo").exists()


def test_synth_names_bad_options_and_keeps_an_existing_capture(capture, tmp_path):
    from mvsa_splat.captures.synthetic.cli import main

    code, out = run_cli(main, [tmp_path / "new", "--views", "0"])
    assert code == 2 and "views >= 1" in out and one_line(out), out
    before = hashes(capture)
    code, out = run_cli(main, [capture, "--views", "2", "--width", "32", "--height", "24"])
    assert code == 2 and "already holds a capture" in out and "--overwrite" in out and one_line(out), out
    assert hashes(capture) == before
