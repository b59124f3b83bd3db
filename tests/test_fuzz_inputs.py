"""Seeded, time-bounded fuzzing of what users hand us: transforms.json, COLMAP text, .npy map headers
and PLY headers are mutated at random; every run must end in a correct result or one of our named
errors (the message naming the file), never another exception, and no finished map may be lost.

FUZZ_SECONDS (default 12) bounds the whole loop; FUZZ_SEED (default 16) picks the mutations, and a
failure prints the seed and the case number so that it can be replayed."""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from bad_inputs_common import FAST, HEIGHT, WIDTH, finished, hashes, map_hashes, one_line, precompute  # noqa: F401

SEED = int(os.environ.get("FUZZ_SEED", "16"))
SECONDS = float(os.environ.get("FUZZ_SECONDS", "12"))
ODD_VALUES = ["abc", "", None, [], {}, [1, 2], {"a": 1}, float("nan"), float("inf"), -1, 0, 1e308, True, 3.5,
              [[1, 0], [0, 1]], "NaN"]


# ------------------------------------------------------------------------------ mutations


def _json_paths(node, path=()):
    """Every (path, value) inside a JSON document."""
    yield path, node
    if isinstance(node, dict):
        for key, value in node.items():
            yield from _json_paths(value, path + (key,))
    elif isinstance(node, list):
        for index, value in enumerate(node[:3]):  # the first frames are enough
            yield from _json_paths(value, path + (index,))


def _set(root, path, value):
    node = root
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value


def mutate_json(text: str, rng) -> tuple[str, str]:
    doc = json.loads(text)
    paths = [p for p, _ in _json_paths(doc) if p]
    op = rng.integers(0, 5)
    path = paths[rng.integers(len(paths))]
    if op == 0:
        node = doc
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]
        return json.dumps(doc), f"delete {path}"
    if op == 1:
        value = ODD_VALUES[rng.integers(len(ODD_VALUES))]
        _set(doc, path, value)
        return json.dumps(doc), f"set {path} = {value!r}"
    if op == 2 and doc.get("frames"):
        doc["frames"].insert(int(rng.integers(len(doc["frames"]))), dict(doc["frames"][0]))
        return json.dumps(doc), "duplicate frame 0"
    if op == 3:
        cut = int(rng.integers(1, len(text)))
        return text[:cut], f"truncate at {cut}"
    position = int(rng.integers(len(text)))
    return text[:position] + chr(int(rng.integers(32, 127))) + text[position + 1:], f"replace char {position}"


def mutate_text(text: str, rng) -> tuple[str, str]:
    """COLMAP text: a token replaced, dropped or duplicated, a line dropped, or the file cut."""
    lines = text.splitlines()
    body = [i for i, line in enumerate(lines) if line.strip() and not line.startswith("#")]
    if not body:
        return text + "garbage\n", "append garbage"
    index = body[int(rng.integers(len(body)))]
    tokens = lines[index].split()
    op = rng.integers(0, 5)
    if op == 0 and tokens:
        k = int(rng.integers(len(tokens)))
        tokens[k] = str(ODD_VALUES[rng.integers(len(ODD_VALUES))]).replace(" ", "")
        what = f"line {index} token {k} -> {tokens[k]!r}"
    elif op == 1 and tokens:
        k = int(rng.integers(len(tokens)))
        del tokens[k]
        what = f"line {index} drop token {k}"
    elif op == 2:
        tokens = tokens + tokens[-2:]
        what = f"line {index} extra tokens"
    elif op == 3:
        del lines[index]
        return "\n".join(lines) + "\n", f"drop line {index}"
    else:
        cut = int(rng.integers(1, len(text)))
        return text[:cut], f"truncate at {cut}"
    lines[index] = " ".join(tokens)
    return "\n".join(lines) + "\n", what


def mutate_header(data: bytes, rng, header_end: int) -> tuple[bytes, str]:
    """A byte of the header changed, a header field rewritten, or the file cut."""
    op = rng.integers(0, 3)
    if op == 0:
        k = int(rng.integers(header_end))
        return data[:k] + bytes([int(rng.integers(256))]) + data[k + 1:], f"byte {k}"
    if op == 1:
        cut = int(rng.integers(1, len(data)))
        return data[:cut], f"truncate at {cut}"
    header = data[:header_end].decode("latin1")
    digits = [i for i, c in enumerate(header) if c.isdigit()]
    if not digits:
        return data[: header_end // 2], "half header"
    k = digits[int(rng.integers(len(digits)))]
    new = str(int(rng.integers(0, 10 ** int(rng.integers(1, 6)))))
    return (header[:k] + new + header[k + 1:]).encode("latin1") + data[header_end:], f"number at {k} -> {new}"


# ------------------------------------------------------------------------------ checks per target


def _check_capture(scratch: Path, what: str, with_precompute: bool) -> None:
    from mvsa_splat.captures import CaptureError
    from mvsa_splat.captures.validate import validate_capture

    try:
        capture = validate_capture(scratch)
    except CaptureError as err:
        assert ("transforms.json" in str(err) or "sparse" in str(err) or "images" in str(err)
                or str(scratch) in str(err)), f"{what}: {err}"
    else:  # a correct result: what every consumer relies on
        assert capture.frames, what
        for frame in capture.frames:
            assert np.isfinite(frame.world_T_cam).all() and frame.K[0, 0] > 0 and frame.K[1, 1] > 0, what
    if with_precompute:
        # a run on a capture that still reads the same resumes (rc 0, only the index rewritten); any
        # other ends in rc 2 before writing: either way every finished map stays as it was
        before = {k: v for k, v in map_hashes(scratch).items() if k != "mvsa_index.json"}
        code, out = precompute("--data", scratch, *FAST)
        assert code in (0, 2) and one_line(out), f"{what}: rc {code}\n{out[-2000:]}"
        assert {k: v for k, v in map_hashes(scratch).items() if k != "mvsa_index.json"} == before, f"{what}: maps changed"
        index = json.loads((scratch / "mvsa" / "mvsa_index.json").read_text())
        assert sum(e["status"] == "done" for e in index["frames"].values()) == len(before) // 4, what


def _check_map(scratch: Path, stem: str, what: str) -> None:
    from mvsa_splat.precompute.maps_folder import MapFileError, MapsFolder

    maps = MapsFolder(scratch / "mvsa")
    problem = maps.frame_problem(stem, "done", (HEIGHT, WIDTH))
    try:
        depth, normal, confidence = maps.load_frame(stem, (HEIGHT, WIDTH))
    except MapFileError as err:
        assert problem is not None and stem in str(err), f"{what}: {err}"
    else:
        assert problem is None, f"{what}: loaded although {problem}"
        assert depth.shape == (HEIGHT, WIDTH) and normal.shape == (HEIGHT, WIDTH, 3), what
        assert np.isfinite(depth).all() and np.isfinite(confidence).all(), what


def _check_mesh(path: Path, what: str) -> None:
    from mvsa_splat.meshing.compare import load_mesh
    from mvsa_splat.meshing.metrics import MeshFileError

    try:
        mesh = load_mesh(path)
    except MeshFileError as err:
        assert str(path) in str(err), f"{what}: {err}"
    else:
        assert len(mesh.triangles) > 0 and np.isfinite(np.asarray(mesh.vertices)).all(), what


def _ascii_mesh(path: Path) -> Path:
    """A small ASCII PLY (a quad of two triangles), so header mutations stay meaningful."""
    path.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
                    "element face 2\nproperty list uchar int vertex_indices\nend_header\n"
                    "0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n3 0 2 3\n")
    return path


# ------------------------------------------------------------------------------ the fuzz loop


def test_fuzzed_inputs_end_in_named_errors_or_correct_results(finished, tmp_path):
    original = hashes(finished)
    scratch = tmp_path / "scratch"
    shutil.copytree(finished, scratch)
    stem = sorted(p.stem for p in (scratch / "mvsa" / "depth").glob("*.npy"))[0]
    targets = {
        "transforms": scratch / "transforms.json",
        "cameras": scratch / "sparse" / "0" / "cameras.txt",
        "images": scratch / "sparse" / "0" / "images.txt",
        "depth": scratch / "mvsa" / "depth" / f"{stem}.npy",
        "normal": scratch / "mvsa" / "normal" / f"{stem}.npy",
        "ply": _ascii_mesh(tmp_path / "quad.ply"),
    }
    pristine = {name: path.read_bytes() for name, path in targets.items()}
    rng = np.random.default_rng(SEED)
    deadline = time.monotonic() + SECONDS
    done = {name: 0 for name in targets}
    case = 0
    while time.monotonic() < deadline and case < 2000:
        name = list(targets)[case % len(targets)]
        path, data = targets[name], pristine[name]
        if name == "transforms":
            text, what = mutate_json(data.decode(), rng)
            path.write_text(text)  # preferred over the COLMAP model whenever it exists, as ns-train does
        elif name in ("cameras", "images"):
            (scratch / "transforms.json").rename(scratch / "transforms.off")  # COLMAP is read without it
            text, what = mutate_text(data.decode(), rng)
            path.write_text(text)
        elif name == "ply":
            mutated, what = mutate_header(data, rng, data.index(b"end_header") + 10)
            path.write_bytes(mutated)
        else:
            mutated, what = mutate_header(data, rng, min(len(data), 128))
            path.write_bytes(mutated)
        what = f"FUZZ_SEED={SEED} case {case} ({name}: {what})"
        try:
            if name in ("transforms", "cameras", "images"):
                _check_capture(scratch, what, with_precompute=name == "transforms" and done[name] % 4 == 0)
            elif name == "ply":
                _check_mesh(path, what)
            else:
                _check_map(scratch, stem, what)
        except AssertionError:
            raise
        except Exception as err:  # noqa: BLE001 - the point: nothing else may escape
            pytest.fail(f"{what}: {type(err).__name__}: {err}")
        finally:
            path.write_bytes(data)
            if (scratch / "transforms.off").exists():
                (scratch / "transforms.off").rename(scratch / "transforms.json")
        done[name] += 1
        case += 1
    assert all(count >= 3 for count in done.values()), done  # every target was fuzzed
    assert hashes(finished) == original  # the finished capture and its maps: nothing lost
    print(f"fuzz: {case} cases in {SECONDS:.0f} s (seed {SEED}): {done}")
