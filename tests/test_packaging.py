"""The package as a user meets it: imports, console script, subcommands, nerfstudio registration."""

from __future__ import annotations

import subprocess
import sys

import pytest

from mvsa_splat.cli import SUBCOMMANDS

# The subcommands README's command table documents, written out here: taken from SUBCOMMANDS itself, a
# subcommand dropped from the CLI would also drop out of the test.
DOCUMENTED_SUBCOMMANDS = ("synth", "precompute", "mesh", "compare", "train-mvsa", "eval-depth", "demo")


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=300)


def test_mvsa_imports_neither_nerfstudio_nor_open3d():
    code = (
        "import sys, mvsa, mvsa.checkpoint, mvsa.frames, mvsa.planesweep, mvsa.geometry, mvsa.losses, mvsa.metrics;"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('nerfstudio', 'open3d', 'gsplat', 'mvsa_splat'));"
        "print(','.join(bad))"
    )
    result = _run("-c", code)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == ""


def test_cli_lists_every_subcommand():
    assert sorted(SUBCOMMANDS) == sorted(DOCUMENTED_SUBCOMMANDS)
    result = _run("-m", "mvsa_splat", "--help")
    assert result.returncode == 0, result.stderr
    for name in DOCUMENTED_SUBCOMMANDS:
        assert name in result.stdout


@pytest.mark.parametrize("name", DOCUMENTED_SUBCOMMANDS)
def test_subcommand_help(name):
    result = _run("-m", "mvsa_splat", name, "--help")
    assert result.returncode == 0, result.stderr[-2000:]
    assert "usage" in result.stdout.lower()


def test_unknown_subcommand_is_refused():
    result = _run("-m", "mvsa_splat", "bogus")
    assert result.returncode == 2
    assert "unknown subcommand 'bogus'" in result.stderr


def test_methods_are_registered_with_nerfstudio():
    from importlib.metadata import entry_points

    names = {ep.name for ep in entry_points(group="nerfstudio.method_configs")}
    assert {"mvsa-splatfacto", "mvsa-splatfacto-big"} <= names
    code = "from nerfstudio.configs.method_configs import all_descriptions; print(all_descriptions['mvsa-splatfacto'])"
    result = _run("-c", code)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "MVSA" in result.stdout
