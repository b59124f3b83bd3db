"""Atomic writes: complete file or none, the old file survives a failed rewrite, suffix kept."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest

from mvsa.atomic_io import (
    TMP_MARK,
    atomic_path,
    atomic_save_npy,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    temporary_path,
)


class WriterCrashed(RuntimeError):
    pass


def _leftovers(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if TMP_MARK in p.name]


def test_write_that_raises_midway_leaves_no_file_and_no_temporary(tmp_path):
    target = tmp_path / "out" / "mesh.ply"
    with pytest.raises(WriterCrashed):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"ply\nformat ascii 1.0\n")  # half of a file, then the writer dies
            raise WriterCrashed("disk full")
    assert not target.exists()
    assert target.parent.is_dir() and list(target.parent.iterdir()) == []


def test_old_file_survives_a_failed_rewrite(tmp_path):
    target = atomic_write_text(tmp_path / "report.md", "# old report\n")
    with pytest.raises(WriterCrashed):
        with atomic_path(target) as tmp, open(tmp, "w") as handle:
            handle.write("# new rep")
            handle.flush()
            raise WriterCrashed
    assert target.read_text() == "# old report\n"
    assert _leftovers(tmp_path) == []


def test_array_that_cannot_be_saved_keeps_the_old_array(tmp_path):
    target = atomic_save_npy(tmp_path / "depth.npy", np.arange(4, dtype=np.float32))
    with pytest.raises(ValueError):  # object arrays need pickle, which atomic_save_npy refuses
        atomic_save_npy(target, np.array([{"a": 1}, None], dtype=object))
    assert np.load(target).tolist() == [0.0, 1.0, 2.0, 3.0]
    assert _leftovers(tmp_path) == []


def test_writer_that_creates_nothing_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="did not create"):
        with atomic_path(tmp_path / "x.png"):
            pass
    assert list(tmp_path.iterdir()) == []


def test_temporary_is_hidden_beside_the_target_with_its_suffix(tmp_path):
    seen: list[Path] = []
    for name in ["mesh.ply", "plot.png", "depth.npy", "cameras.bin", "noext"]:
        with atomic_path(tmp_path / "sub" / name) as tmp:
            seen.append(tmp)
            assert tmp.parent == tmp_path / "sub" and tmp.name.startswith(".")
            assert TMP_MARK in tmp.name and tmp.name.endswith(Path(name).suffix)
            if Path(name).suffix:
                assert tmp.suffix == Path(name).suffix
            tmp.write_text(name)
        assert (tmp_path / "sub" / name).read_text() == name
    assert len({p.name for p in seen}) == len(seen)
    assert temporary_path(tmp_path / "a.npy") != temporary_path(tmp_path / "a.npy")
    assert _leftovers(tmp_path) == []
    assert sorted(tmp_path.glob(f"sub/.*{TMP_MARK}*")) == []


def test_suffix_dispatching_writer_gets_the_format_it_expects(tmp_path):
    from PIL import Image  # PIL picks the encoder from the extension of the temporary

    image = (np.arange(12 * 16 * 3) % 251).astype(np.uint8).reshape(12, 16, 3)
    target = tmp_path / "render.png"
    with atomic_path(target) as tmp:
        Image.fromarray(image).save(tmp)
    with Image.open(target) as loaded:
        assert loaded.format == "PNG"
        np.testing.assert_array_equal(np.asarray(loaded), image)


def test_helpers_round_trip(tmp_path):
    assert atomic_write_bytes(tmp_path / "a.bin", b"\x00\x01").read_bytes() == b"\x00\x01"
    assert atomic_write_text(tmp_path / "t.txt", "é\n", fsync=False).read_text(encoding="utf-8") == "é\n"
    normals = np.random.default_rng(0).normal(size=(3, 5, 3)).astype(np.float16)
    loaded = np.load(atomic_save_npy(tmp_path / "maps" / "n.npy", normals))
    assert loaded.dtype == np.float16 and np.array_equal(loaded, normals)
    transposed = np.arange(6, dtype=np.float32).reshape(2, 3).T  # not C-contiguous
    assert np.array_equal(np.load(atomic_save_npy(tmp_path / "t.npy", transposed)), transposed)

    obj = {"b": [1, 2], "a": {"c": 0.5}}
    pretty = atomic_write_json(tmp_path / "p.json", obj)
    assert pretty.read_text() == json.dumps(obj, indent=1) + "\n"
    compact = atomic_write_json(tmp_path / "c.json", obj, compact=True)
    assert compact.read_text() == '{"b":[1,2],"a":{"c":0.5}}\n'
    wide = atomic_write_json(tmp_path / "w.json", {"p": tmp_path}, indent=2, default=str)
    assert json.loads(wide.read_text()) == {"p": str(tmp_path)} and wide.read_text().startswith('{\n  "p"')
    assert _leftovers(tmp_path) == []


def test_concurrent_writers_of_one_file_never_leave_a_mixture(tmp_path):
    target = tmp_path / "index.json"
    payloads = [{"writer": i, "data": [i] * 2000} for i in range(8)]
    errors: list[BaseException] = []

    def write(payload: dict) -> None:
        try:
            for _ in range(5):
                atomic_write_json(target, payload, fsync=False)
        except BaseException as error:  # pragma: no cover - reported below
            errors.append(error)

    threads = [threading.Thread(target=write, args=(p,)) for p in payloads]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    assert json.loads(target.read_text()) in payloads
    assert _leftovers(tmp_path) == []
