"""Checkpoint loading: the official Lightning layout, our own format, bad and malicious files."""

from __future__ import annotations

import importlib
import os
import pickle
import subprocess
import sys
import types
from contextlib import contextmanager
from dataclasses import dataclass, field

import pytest
import torch
from torch import nn

import mvsa
from mvsa.atomic_io import TMP_MARK
from mvsa.checkpoint import (
    CheckpointError,
    CheckpointNotFoundError,
    UnsafeCheckpointError,
    load_model,
    read_checkpoint,
    save_model,
)

# The official hyper_parameters hold a pickled mvsanywhere.options.Options; this stand-in package
# exists only while a checkpoint is written, so loading must work without it.
FAKE_PACKAGE = "mvsanywhere_not_installed"


@dataclass
class DatasetOptions:
    dataset: str = "scannet"
    split: str = "test"


@dataclass
class Options:
    image_height: int = 480
    image_width: int = 640
    feature_volume_type: str = "view_agnostic_mlp_feature_volume"
    datasets: list = field(default_factory=lambda: [DatasetOptions()])


@contextmanager
def fake_official_package():
    package = types.ModuleType(FAKE_PACKAGE)
    options = types.ModuleType(f"{FAKE_PACKAGE}.options")
    for cls in (Options, DatasetOptions):
        cls.__module__ = options.__name__
        setattr(options, cls.__name__, cls)
    sys.modules[package.__name__] = package
    sys.modules[options.__name__] = options
    try:
        yield
    finally:
        del sys.modules[options.__name__], sys.modules[package.__name__]
        for cls in (Options, DatasetOptions):
            cls.__module__ = __name__


def checksums(model_or_state) -> dict[str, tuple[float, float, tuple[int, ...]]]:
    """Per tensor: its sum, the sum of |first 256 values| and its shape (cheap, exact for equal data)."""
    state = model_or_state.state_dict() if isinstance(model_or_state, nn.Module) else model_or_state
    return {
        k: (float(v.float().sum()), float(v.flatten()[:256].float().abs().sum()), tuple(v.shape))
        for k, v in state.items()
        if not k.endswith("pix_coords_13N")
    }


@pytest.fixture(scope="module")
def hero_checkpoint(tmp_path_factory):
    """A synthetic-weights hero checkpoint in the official Lightning layout (~0.8 GB)."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "mvsanywhere_hero.ckpt"
    model = mvsa.build_model("hero")
    state = dict(model.state_dict())
    expected = checksums(state)
    # training-only buffers at other sizes, as in the released file (upstream #12/#22)
    state["mv_depth_loss.backproject.pix_coords_13N"] = torch.zeros(1, 3, 76800)
    state["mv_depth_loss.project.eps"] = torch.full((1, 1, 1), 1e-8)
    state["compute_normals.backproject.pix_coords_13N"] = torch.zeros(1, 3, 307200)
    with fake_official_package():
        torch.save(
            {
                "epoch": 3,
                "global_step": 1000,
                "pytorch-lightning_version": "2.1.0",
                "state_dict": state,
                "hparams_name": "opts",
                "hyper_parameters": {"opts": Options()},
            },
            path,
        )
    del model, state
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module(f"{FAKE_PACKAGE}.options")
    yield path, expected
    path.unlink(missing_ok=True)


def test_official_layout_loads_without_the_official_package(hero_checkpoint):
    path, expected = hero_checkpoint
    state, info = read_checkpoint(path)
    assert info.format == "lightning" and info.kind == "hero"
    assert info.resolution == (480, 640)
    assert info.options["image_width"] == 640
    assert info.options["datasets"] == [{"dataset": "scannet", "split": "test"}]
    assert sorted(info.dropped_keys) == [
        "compute_normals.backproject.pix_coords_13N",
        "mv_depth_loss.backproject.pix_coords_13N",
        "mv_depth_loss.project.eps",
    ]
    assert not any(k.startswith(("mv_depth_loss.", "compute_normals.")) for k in state)
    del state

    model = load_model(path)
    assert isinstance(model, mvsa.MVSA) and model.kind == "hero" and not model.training
    assert model.resolution == (480, 640)
    assert all(t.device.type == "cpu" for t in model.state_dict().values())
    assert checksums(model) == expected
    assert FAKE_PACKAGE not in sys.modules  # nothing was imported


def test_own_format_round_trip(hero_checkpoint, tmp_path):
    path, expected = hero_checkpoint
    model = load_model(path)
    own = save_model(model, tmp_path / "weights" / "hero.pt")
    del model
    assert own.exists() and not list(own.parent.glob(f".*{TMP_MARK}*"))  # written atomically, no temp left
    state, info = read_checkpoint(own)
    assert info.format == "mvsa-splat" and info.kind == "hero" and info.resolution == (480, 640)
    del state
    again = load_model(own)
    assert checksums(again) == expected
    own.unlink()


def test_kind_mismatch_is_named(hero_checkpoint):
    path, _ = hero_checkpoint
    with pytest.raises(CheckpointError, match="holds a 'hero' model.*kind='dot'"):
        load_model(path, kind="dot")


def test_bare_state_dicts_prefixes_and_dot_detection(tmp_path):
    keys = ["matching_model.w", "encoder.w", "cost_volume_net.w", "depth_decoder.w"]
    path = tmp_path / "bare.pth"
    torch.save({"model." + k: torch.ones(2) for k in keys}, path)
    state, info = read_checkpoint(path)
    assert info.format == "state_dict" and info.kind == "dot" and sorted(state) == sorted(keys)
    torch.save({"state_dict": {k: torch.ones(2) for k in keys + ["cost_volume.mlp.net.0.weight"]}}, path)
    _, info = read_checkpoint(path)
    assert info.kind == "hero"
    # the right names but not the right weights: a named mismatch, not a torch traceback
    with pytest.raises(CheckpointError, match=r"does not fit the model: missing"):
        load_model(path)


class _Exploit:
    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


@pytest.mark.parametrize(
    "make",
    [
        lambda marker: _Exploit(os.system, f"touch {marker}"),
        lambda marker: _Exploit(subprocess.call, ["touch", str(marker)]),
        lambda marker: _Exploit(exec, f"open({str(marker)!r}, 'w').close()"),
        lambda marker: _Exploit(eval, f"open({str(marker)!r}, 'w')"),
        lambda marker: _Exploit(getattr, "text", "upper"),
        lambda marker: _Exploit(__import__, "os"),
    ],
    ids=["os.system", "subprocess.call", "exec", "eval", "getattr", "__import__"],
)
def test_malicious_pickle_is_refused_without_running(tmp_path, make):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.ckpt"
    keys = ["matching_model.w", "encoder.w", "cost_volume_net.w", "depth_decoder.w"]
    torch.save({"state_dict": {k: torch.ones(1) for k in keys}, "hyper_parameters": {"opts": make(marker)}}, path)
    with pytest.raises(UnsafeCheckpointError, match="refusing"):
        read_checkpoint(path)
    with pytest.raises(CheckpointError):
        load_model(path)
    assert not marker.exists()


def test_unknown_callables_become_inert_records(tmp_path):
    """A class or function from an unknown module is recorded, never imported or called."""
    marker = tmp_path / "called"
    module = types.ModuleType("some_unknown_pkg")

    def side_effect(path):
        open(path, "w").close()

    side_effect.__module__ = module.__name__
    side_effect.__qualname__ = "side_effect"
    module.side_effect = side_effect
    sys.modules[module.__name__] = module
    path = tmp_path / "odd.ckpt"
    keys = ["matching_model.w", "encoder.w", "cost_volume_net.w", "depth_decoder.w"]
    try:
        torch.save({"state_dict": {k: torch.ones(1) for k in keys},
                    "hyper_parameters": {"hook": _Exploit(side_effect, str(marker))}}, path)
    finally:
        del sys.modules[module.__name__]
    _, info = read_checkpoint(path)
    assert not marker.exists()
    assert info.options == {"hook": str(marker)}  # the recorded argument, nothing more


@pytest.mark.filterwarnings("ignore:`torch.jit:FutureWarning")
def test_wrong_files_get_named_errors(tmp_path):
    with pytest.raises(CheckpointNotFoundError, match="does not exist") as missing:
        read_checkpoint(tmp_path / "nope.ckpt")
    assert isinstance(missing.value, FileNotFoundError)
    with pytest.raises(CheckpointError, match="directory"):
        read_checkpoint(tmp_path)

    text = tmp_path / "notes.ckpt"
    text.write_text("hello")
    with pytest.raises(CheckpointError, match="not a torch checkpoint"):
        read_checkpoint(text)

    plain = tmp_path / "plain.pkl"
    plain.write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(CheckpointError, match="plain pickle"):
        read_checkpoint(plain)

    nerfstudio = tmp_path / "step-000030000.ckpt"
    torch.save({"step": 30000, "pipeline": {"_model.field.w": torch.zeros(2)}, "optimizers": {}}, nerfstudio)
    with pytest.raises(CheckpointError, match=r"'pipeline'.*nerfstudio"):
        read_checkpoint(nerfstudio)

    tensor = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), tensor)
    with pytest.raises(CheckpointError, match="pickled Tensor"):
        read_checkpoint(tensor)

    other = tmp_path / "linear.pt"
    torch.save(nn.Linear(2, 3).state_dict(), other)
    with pytest.raises(CheckpointError, match=r"'weight', 'bias'.*matching_model"):
        read_checkpoint(other)

    scripted = tmp_path / "scripted.pt"
    torch.jit.save(torch.jit.script(nn.Linear(2, 2)), scripted)
    with pytest.raises(CheckpointError, match="TorchScript"):
        read_checkpoint(scripted)

    truncated = tmp_path / "truncated.ckpt"
    torch.save({"state_dict": {"matching_model.w": torch.zeros(1000)}}, truncated)
    data = truncated.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated.ckpt"):
        read_checkpoint(truncated)
