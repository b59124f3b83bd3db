"""Shared test fixtures: the ../shared/ directory, the parity weight recipe and parity-filled models.

The parity models (201.7 M parameters each) are built once per session on the meta device and
filled with ``../shared/parity/fill_weights.py`` without a second copy of the weights.
Tests that need ../shared/ fail (not skip) when it is missing.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

# Before torch loads libgomp, and inherited by the ns-train / precompute subprocesses the tests
# start: spinning OpenMP workers made CPU training ~20x slower on a shared 2-core machine. `make
# test` exports it too; this covers a plain `pytest`. (The package itself no longer sets it.)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import pytest
import torch

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
PARITY = SHARED / "parity"
# training-only buffers of the official model that ours does not have (resolution dependent)
TRAINING_ONLY_PREFIXES = ("compute_normals.", "mv_depth_loss.")


def _require(path: Path) -> Path:
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: the shared parity data must sit beside the repository")
    return path


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return _require(SHARED)


@pytest.fixture(scope="session")
def parity_dir() -> Path:
    return _require(PARITY)


@pytest.fixture(scope="session")
def fill_weights(parity_dir):
    """The parity recipe's reference implementation, imported from ../shared (never copied)."""
    path = _require(parity_dir / "fill_weights.py")
    spec = importlib.util.spec_from_file_location("mvsa_parity_fill_weights", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def manifest_rows(parity_dir: Path, kind: str, fill_weights) -> list[tuple]:
    return fill_weights.read_manifest(_require(parity_dir / f"{kind}_state_dict.tsv"))


def fill_parity_weights(model: torch.nn.Module, kind: str, parity_dir: Path, fill_weights) -> torch.nn.Module:
    """Load the recipe's weights into ``model`` (built with init="empty") by assignment."""
    filled = fill_weights.fill_state_dict(manifest_rows(parity_dir, kind, fill_weights))
    own = model.state_dict()
    extra = [k for k in filled if k not in own and not k.startswith(TRAINING_ONLY_PREFIXES)]
    assert not extra, f"recipe keys missing from our model: {extra[:5]}"
    missing, unexpected = model.load_state_dict({k: v for k, v in filled.items() if k in own}, strict=False, assign=True)
    assert not unexpected
    # what the recipe leaves out are the buffers the model computes itself
    params = dict(model.named_parameters())
    assert not [k for k in missing if k in params], missing
    return model.eval()


def _parity_model(kind: str, parity_dir: Path, fill_weights):
    import mvsa

    torch.set_num_threads(min(2, torch.get_num_threads()))
    model = mvsa.build_model(kind, (480, 640), init="empty")
    return fill_parity_weights(model, kind, parity_dir, fill_weights)


@pytest.fixture(scope="session")
def hero_model(parity_dir, fill_weights):
    """The hero model at 480x640 with the parity recipe's synthetic weights (built once)."""
    return _parity_model("hero", parity_dir, fill_weights)


@pytest.fixture(scope="session")
def dot_model(parity_dir, fill_weights, hero_model):
    """The dot model at 480x640 with the parity recipe's synthetic weights (built once).

    The recipe gives every key the two models share the same values, so the dot model shares
    the hero model's weight storage (no second 0.8 GB); it has no weights of its own.
    """
    import mvsa

    rows = manifest_rows(parity_dir, "dot", fill_weights)
    hero_state = hero_model.state_dict()
    model = mvsa.build_model("dot", (480, 640), init="empty")
    own = model.state_dict()
    assert all(r[0] in hero_state or r[0].startswith(TRAINING_ONLY_PREFIXES) for r in rows)
    model.load_state_dict({k: v for k, v in hero_state.items() if k in own}, strict=True, assign=True)
    # spot check against the recipe itself
    probe = [r for r in rows if r[0] in ("depth_decoder.sky_convs.3.4.weight", "matching_model.net.8.bias")]
    for key, value in fill_weights.fill_state_dict(probe).items():
        assert torch.equal(model.state_dict()[key], value), key
    return model.eval()


@pytest.fixture(scope="session")
def hero_fixture(parity_dir) -> dict[str, np.ndarray]:
    """Arrays of ../shared/parity/hero_A.npz (official inputs, intermediates and outputs)."""
    with np.load(_require(parity_dir / "hero_A.npz")) as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(scope="session")
def dot_fixture(parity_dir, hero_fixture) -> dict[str, np.ndarray]:
    """dot_A.npz, completed with the inputs and encoder outputs it shares bit for bit with hero_A."""
    with np.load(_require(parity_dir / "dot_A.npz")) as data:
        out = {k: data[k] for k in data.files}
    for key, value in hero_fixture.items():
        if key.startswith(("image_", "src_image_", "matching_", "mono_feats_")):
            out.setdefault(key, value)
    return out
