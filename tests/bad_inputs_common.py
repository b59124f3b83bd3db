"""Shared pieces of tests/test_bad_inputs.py and tests/test_fuzz_inputs.py: a tiny synthetic capture
with finished plane-sweep maps, in-process runs of the CLI steps, and file hashes (nothing lost)."""

from __future__ import annotations

import contextlib
import hashlib
import io
import shutil
from pathlib import Path

import numpy as np
import pytest

VIEWS, WIDTH, HEIGHT = 8, 96, 72
FAST = ["--model", "planesweep", "--num-sources", "3", "--num-threads", "1", "--no-progress"]


def synth(root: Path, seed: int = 0, views: int = VIEWS) -> Path:
    from mvsa_splat.captures.synthetic.synth import synthesize_capture

    synthesize_capture(root, scene="room", views=views, width=WIDTH, height=HEIGHT, points=200, seed=seed,
                       colmap=True, nthreads=1)
    return root


def run_cli(main, args: list) -> tuple[int, str]:
    """(exit code, stdout + stderr) of a CLI ``main(argv)`` run in this process."""
    out = io.StringIO()
    code = 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        try:
            main([str(a) for a in args])
        except SystemExit as exit_:
            if isinstance(exit_.code, str):
                print(exit_.code)
                code = 1
            else:
                code = int(exit_.code or 0)
    return code, out.getvalue()


def precompute(*args) -> tuple[int, str]:
    from mvsa_splat.precompute.run import main

    return run_cli(main, list(args))


def hashes(folder: Path) -> dict[str, str]:
    """sha256 of every file under ``folder`` (relative path -> digest)."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(Path(folder).rglob("*")) if p.is_file()}


def map_hashes(capture: Path) -> dict[str, str]:
    """Hashes of the finished maps and the index (previews included)."""
    maps = capture / "mvsa"
    return {k: v for k, v in hashes(maps).items() if not k.startswith(".shards")} if maps.is_dir() else {}


def copy_capture(source: Path, target: Path) -> Path:
    shutil.copytree(source, target)
    return target


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A capture (8 views 96x72, transforms.json + COLMAP text) with finished plane-sweep maps."""
    root = synth(tmp_path_factory.mktemp("bad_inputs") / "capture")
    code, out = precompute("--data", root, *FAST)
    assert code == 0, out
    return root


@pytest.fixture()
def capture(finished, tmp_path) -> Path:
    """A private copy of the finished capture to break."""
    return copy_capture(finished, tmp_path / "capture")


def one_line(text: str) -> bool:
    """No traceback in the output."""
    return "Traceback" not in text


def truncate(path: Path, fraction: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])


def npy_stems(capture: Path) -> list[str]:
    return sorted(p.stem for p in (capture / "mvsa" / "depth").glob("*.npy"))


def finite_maps(capture: Path) -> bool:
    """Every map of the capture loads, finite, at the image size."""
    from mvsa_splat.precompute.maps_folder import MapsFolder

    maps = MapsFolder(capture / "mvsa")
    return all(maps.frame_problem(stem, "done", (HEIGHT, WIDTH)) is None for stem in npy_stems(capture)) and \
        all(np.isfinite(maps.load_depth(s)).all() for s in npy_stems(capture))
