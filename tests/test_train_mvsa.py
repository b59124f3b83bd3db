"""`mvsa_splat train-mvsa` / `mvsa.training`: the acceptance tests of issue 15, on the CPU.

A small synthetic room (true depth) and the tiny architecture at 64x64: one optimiser step trains
every trainable parameter and no frozen one; the loss on a fixed batch halves; a resumed run is
bit-identical to an uninterrupted one; two gloo ranks train the same weights as one process on the
concatenated batch; the checkpoints load with `mvsa.load_model`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import mvsa
from mvsa.training import Scene, TrainConfig, TrainingData, train
from mvsa.training.augment import AugmentConfig
from mvsa.training.checkpoints import latest_checkpoint, load_training_checkpoint
from mvsa.training.hooks import make_trainable, unused_parameter_names
from mvsa.training.loop import build_training_model
from mvsa.training.logs import read_metrics
from mvsa.training.optim import lr_factor
from mvsa.training.sampling import plan_batch

REPO = Path(__file__).resolve().parents[1]
FAST = dict(kind="tiny", resolution="64x64", val_every=0, log_every=1, checkpoint_every=1000,
            tensorboard=False, num_threads=1, lr_decay_steps=1000)


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> Path:
    from mvsa_splat.captures.synthetic.synth import synthesize_capture

    out = tmp_path_factory.mktemp("train_mvsa") / "room"
    synthesize_capture(out, scene="room", views=8, width=80, height=64, seed=3, points=500, colmap=False)
    return out


@pytest.fixture(scope="module")
def scene(room) -> Scene:
    from mvsa_splat.train_mvsa import capture_scene

    return capture_scene(room, hold_out_every=0, depth_unit_scale=1.0)


def _config(tmp_path: Path, name: str, **changes) -> TrainConfig:
    return TrainConfig(output=tmp_path / name, **{**FAST, **changes})


def _initial_state(config: TrainConfig) -> dict[str, torch.Tensor]:
    torch.manual_seed(config.seed)  # what train() does before it builds the model
    model = build_training_model(config)
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


@pytest.mark.parametrize("frozen", [(), ("mono-encoder", "matching-encoder")])
def test_one_step_trains_every_trainable_parameter_and_no_frozen_one(tmp_path, scene, frozen):
    config = _config(tmp_path, "one", max_steps=1, batch_size=1, grad_accumulation=1, num_sources=2, freeze=frozen)
    before = _initial_state(config)
    train(config, [scene], log=lambda _m: None)
    after = load_training_checkpoint(latest_checkpoint(config.output))["state_dict"]
    model = build_training_model(config)
    unused = set(unused_parameter_names(model))
    params = {n for n, _ in model.named_parameters()}
    frozen_prefixes = {"mono-encoder": "encoder.", "matching-encoder": "matching_model."}
    should_freeze = tuple(frozen_prefixes[p] for p in frozen)
    assert unused and unused < params
    unchanged = sorted(n for n in params - unused if not n.startswith(should_freeze) and torch.equal(before[n], after[n]))
    assert not unchanged, f"trainable parameters that did not change: {unchanged[:10]}"
    moved = sorted(n for n in params if (n in unused or n.startswith(should_freeze)) and not torch.equal(before[n], after[n]))
    assert not moved, f"frozen / unused parameters that changed: {moved[:10]}"
    if frozen:  # a frozen batch-normed encoder keeps its statistics too
        stats = [k for k in before if k.startswith("matching_model.") and "running_" in k]
        assert stats and all(torch.equal(before[k], after[k]) for k in stats)
    else:
        assert any(not torch.equal(before[k], after[k]) for k in before if "running_mean" in k)


@pytest.mark.slow
def test_loss_on_a_fixed_batch_halves(tmp_path, scene):
    """Two views, no augmentation, no flip: every micro-batch is the same sample (overfit)."""
    fixed = dataclasses.replace(scene, views=scene.views[3:5], val_views=set())
    config = _config(tmp_path, "overfit", max_steps=40, batch_size=1, grad_accumulation=1, num_sources=1,
                     augment=False, flip_probability=0.0, lr=1e-3, lr_mono_encoder=1e-3, lr_decoder=1e-3)
    train(config, [fixed], log=lambda _m: None)
    rows = [r for r in read_metrics(config.output) if r["kind"] == "train"]
    assert [r["step"] for r in rows] == list(range(1, 41))
    first, last = rows[0], rows[-1]
    assert last["loss"] <= 0.5 * first["loss"], (first, last)
    assert last["ms_loss"] <= 0.5 * first["ms_loss"], (first, last)
    # not only the scale: the depth gradients and normals improve as well
    assert last["grad_loss"] + last["normals_loss"] < 0.85 * (first["grad_loss"] + first["normals_loss"])


def test_resume_is_bit_identical(tmp_path, scene):
    common = dict(batch_size=1, grad_accumulation=2, num_sources=3, checkpoint_every=2, lr=1e-3)
    whole = _config(tmp_path, "whole", max_steps=4, **common)
    train(whole, [scene], log=lambda _m: None)
    part = _config(tmp_path, "part", max_steps=2, **common)
    train(part, [scene], log=lambda _m: None)
    logs: list[str] = []
    train(dataclasses.replace(part, max_steps=4), [scene], log=logs.append)
    assert any("resuming" in line and "step 2" in line for line in logs)
    a = load_training_checkpoint(latest_checkpoint(whole.output))
    b = load_training_checkpoint(latest_checkpoint(part.output))
    assert a["training"]["step"] == b["training"]["step"] == 4
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key
    for pid, state in a["training"]["optimizer"]["state"].items():
        for key, value in state.items():
            assert torch.equal(value, b["training"]["optimizer"]["state"][pid][key]), (pid, key)
    # the same losses were logged for steps 3-4
    la = [r["loss"] for r in read_metrics(whole.output) if r["kind"] == "train"]
    lb = [r["loss"] for r in read_metrics(part.output) if r["kind"] == "train"]
    assert la == lb
    # the run's files load as models; a different setting refuses to resume
    model = mvsa.load_model(part.output / "model.ckpt")
    assert model.kind == "tiny" and model.resolution == (64, 64)
    with pytest.raises(ValueError, match="--overwrite"):
        train(dataclasses.replace(part, max_steps=5, lr=2e-3), [scene], log=lambda _m: None)
    # --init starts a new run from a file's weights
    tuned = dataclasses.replace(part, output=tmp_path / "tuned", init=part.output / "model.ckpt", kind=None, max_steps=0)
    train(tuned, [scene], log=lambda _m: None)
    started = mvsa.load_model(tuned.output / "model.ckpt").state_dict()
    assert all(torch.equal(v, started[k]) for k, v in model.state_dict().items())


def test_validation_is_logged_with_previews(tmp_path, room):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from mvsa_splat.train_mvsa import capture_scene

    held = capture_scene(room, hold_out_every=4, depth_unit_scale=1.0)
    config = _config(tmp_path, "val", max_steps=1, batch_size=1, grad_accumulation=1, num_sources=2, val_every=1,
                     val_frames=2, val_previews=1, tensorboard=True)
    summary = train(config, [held], log=lambda _m: None)
    assert summary["validation_start"]["frames"] == 2 and summary["validation_end"]["frames"] == 2
    rows = [r for r in read_metrics(config.output) if r["kind"] == "val"]
    assert [r["step"] for r in rows] == [0, 1]
    assert all(0 <= r["inlier_1.03_true_range"] <= 1 and r["abs_rel"] > 0 for r in rows)
    events = EventAccumulator(str(config.output / "tensorboard"), size_guidance={"images": 0})
    events.Reload()
    assert "val/abs_rel" in events.Tags()["scalars"] and "train/loss" in events.Tags()["scalars"]
    assert events.Tags()["images"] == ["val/preview_0"]
    image = events.Images("val/preview_0")[0]
    assert (image.width, image.height) == (3 * 64, 64)  # image | true depth | predicted depth


def _run(args: list[str]) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1", OMP_WAIT_POLICY="PASSIVE")
    return subprocess.run([sys.executable, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_two_gloo_ranks_train_what_one_process_trains_on_the_whole_batch(tmp_path, room):
    flags = ["train-mvsa", "--data", str(room), "--kind", "tiny", "--resolution", "64x64", "--max-steps", "2",
             "--grad-accumulation", "2", "--num-sources", "2", "--hold-out-every", "4", "--val-every", "2",
             "--val-frames", "1", "--no-tensorboard", "--num-threads", "1", "--lr-decay-steps", "1000",
             # lr = eps >> |gradient|: AdamW's update becomes ~ the gradient itself (linear in it), so
             # float rounding cannot flip the sign of a near-zero gradient's step (biases before a BN)
             "--adam-eps", "1e4", "--lr", "1e4", "--lr-mono-encoder", "1e4", "--lr-decoder", "1e4", "--weight-decay", "0"]
    two = _run(["-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "mvsa_splat",
                *flags, "--batch-size", "1", "--output", str(tmp_path / "two")])
    assert two.returncode == 0, (two.stdout + two.stderr)[-3000:]
    one = _run(["-m", "mvsa_splat", *flags, "--batch-size", "2", "--output", str(tmp_path / "one")])
    assert one.returncode == 0, (one.stdout + one.stderr)[-3000:]
    a = mvsa.load_model(tmp_path / "one" / "model.ckpt")
    b = mvsa.load_model(tmp_path / "two" / "model.ckpt")
    init = _initial_state(_config(tmp_path, "x", kind="tiny", resolution="64x64"))
    unused = set(unused_parameter_names(a))
    ulp = torch.finfo(torch.float32).eps
    for (name, pa), (_, pb) in zip(a.named_parameters(), b.named_parameters()):
        step = float((pa.detach() - init[name]).abs().max())
        diff = float((pa.detach() - pb.detach()).abs().max())
        assert name not in unused or step == 0, name  # (biases just before a batch norm get no gradient either)
        # to float tolerance: a thousandth of the distance trained, or a few ulp of the weights
        assert diff <= 1e-3 * step + 4 * ulp * float(pa.detach().abs().max()), (name, diff, step)
    summary = json.loads((tmp_path / "two" / "train_summary.json").read_text())
    assert summary["world_size"] == 2 and summary["validation_end"]["frames"] == 1


def test_samples_keep_K_consistent_and_perturb_the_range(scene):
    data = TrainingData([scene], (64, 64), 3, AugmentConfig(), seed=0)
    item = data.items[2]
    s = data.sample(item, 5, num_sources=2)
    assert s["ref_image"].shape == (3, 64, 64) and s["src_images"].shape == (2, 3, 64, 64)
    valid = s["depth"] > 0
    assert s["min_depth"] <= s["depth"][valid].min() and s["max_depth"] >= s["depth"][valid].max()
    assert torch.equal(data.sample(item, 5, num_sources=2)["ref_image"], s["ref_image"])  # a function of the index
    # the crop's K maps the true depth's 3D points where the image is: back-project a pixel with
    # the cropped K, project with the full K, and compare the true depth of both
    view = scene.views[item.ref]
    full = np.load(view.depth_path)
    K, Kf = s["K"].double().numpy(), view.K
    v, u = np.argwhere(valid.numpy())[len(np.argwhere(valid.numpy())) // 2]
    point = np.linalg.inv(K) @ np.array([u + 0.5, v + 0.5, 1.0]) * float(s["depth"][v, u])
    uvw = Kf @ point
    col, row = int(uvw[0] / uvw[2]), int(uvw[1] / uvw[2])
    assert abs(full[row, col] - point[2]) <= 0.02 * point[2]
    # sources per batch vary, every rank agrees on them, and ranks split one global batch
    plans = [plan_batch(0, u, len(data.items), 2, r, 2, 7) for u in range(20) for r in range(2)]
    assert len({p.num_sources for p in plans}) > 3
    whole = plan_batch(0, 4, len(data.items), 4, 0, 1, 7)
    halves = [plan_batch(0, 4, len(data.items), 2, r, 2, 7) for r in range(2)]
    assert halves[0].indices + halves[1].indices == whole.indices
    assert {h.num_sources for h in halves} == {whole.num_sources}


def test_official_schedule_and_tiny_kind():
    assert lr_factor("matching", 69999, 70000) == 1.0 and lr_factor("matching", 70000, 70000) == 0.1
    assert lr_factor("matching", 80000, 70000) == 0.01
    assert lr_factor("decoder", 0, 70000) == 1.0 and abs(lr_factor("decoder", 70000, 70000) - 0.001) < 1e-12
    assert abs(lr_factor("mono_encoder", 35000, 70000) - 0.5005) < 1e-9
    model = mvsa.build_model("tiny", (64, 64))
    make_trainable(model)
    assert sum(p.numel() for p in model.parameters()) < 5e6
    assert model.cost_volume.__class__.__name__ == "ViewAgnosticCostVolume"  # the hero code paths


@pytest.mark.parametrize("case", ["missing", "resolution", "freeze-all"])
def test_cli_errors_are_one_line(tmp_path, room, capsys, case):
    from mvsa_splat.train_mvsa import main

    args = {
        "missing": (["--data", str(tmp_path / "missing")], "does not exist"),
        "resolution": (["--data", str(room), "--resolution", "70x64"], "multiples of 16"),
        "freeze-all": (["--data", str(room), "--freeze", "mono-encoder", "matching-encoder", "cost-volume",
                        "cv-encoder", "decoder"], "nothing to train"),
    }[case]
    with pytest.raises(SystemExit) as exit_info:
        main([*args[0], "--kind", "tiny", "--output", str(tmp_path / "o"), "--no-tensorboard"], prog="train-mvsa")
    out = capsys.readouterr().out.strip().splitlines()
    assert exit_info.value.code == 2 and args[1] in out[-1] and out[-1].startswith("train-mvsa: ")


def test_gradient_checkpointing_gives_the_same_gradients(scene):
    from mvsa.training.data import collate
    from mvsa.training.hooks import enable_gradient_checkpointing
    from mvsa.training.step import TrainForward, batch_loss

    data = TrainingData([scene], (64, 64), 2, AugmentConfig(), seed=0)
    batch = collate([data.sample(data.items[i], i, 2) for i in range(2)])
    grads = []
    for checkpointed in (False, True):
        torch.manual_seed(0)
        model = mvsa.build_model("tiny", (64, 64))
        make_trainable(model)
        if checkpointed:
            assert enable_gradient_checkpointing(model) == 8  # 4 mono + 4 cost-volume ViT blocks
        model.train()
        batch_loss(TrainForward(model, batched_matching=False)(batch, flip=True), batch)["loss"].backward()
        grads.append({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys()
    for name, g in grads[0].items():
        torch.testing.assert_close(grads[1][name], g, rtol=1e-4, atol=1e-6, msg=name)
    assert list(model.state_dict()) == list(mvsa.build_model("tiny", (64, 64)).state_dict())  # names unchanged


def test_nerfstudio_depth_file_path_frames_train(tmp_path, room):
    """A nerfstudio capture whose frames carry 16-bit millimetre PNGs (no ground_truth.json)."""
    import shutil

    from PIL import Image

    from mvsa_splat.train_mvsa import capture_scene

    capture = tmp_path / "sensor"
    shutil.copytree(room, capture, ignore=shutil.ignore_patterns("ground_truth*", "colmap*", "sparse"))
    meta = json.loads((capture / "transforms.json").read_text())
    (capture / "depth").mkdir()
    for frame in meta["frames"]:
        stem = Path(frame["file_path"]).stem
        true = np.load(room / "ground_truth" / "depth" / f"{stem}.npy")
        Image.fromarray(np.round(true * 1000).astype(np.uint16)).save(capture / "depth" / f"{stem}.png")
        frame["depth_file_path"] = f"depth/{stem}.png"
    (capture / "transforms.json").write_text(json.dumps(meta))
    scene = capture_scene(capture, hold_out_every=0, depth_unit_scale=0.001)
    assert all(v.depth_path.suffix == ".png" and not v.invalid_is_sky for v in scene.views)
    data = TrainingData([scene], (64, 64), 2, AugmentConfig(), seed=0)
    s = data.sample(data.items[1], 0, 2, augment=False)
    ref = data.items[1].ref
    truth = TrainingData([capture_scene(room, 0, 1.0)], (64, 64), 2, AugmentConfig()).sample(data.items[1], 0, 2, augment=False)
    valid = truth["depth"] > 0
    assert ref == data.items[1].ref and torch.allclose(s["depth"][valid], truth["depth"][valid], atol=6e-4)
    assert torch.isnan(s["sky"][~valid]).all() and (s["sky"][valid] == 0).all()  # holes are unknown, not sky
