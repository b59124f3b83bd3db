"""`mvsa_splat mesh` maps nerfstudio's dataparser frame back to the capture's own frame and units."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from mvsa_splat.captures import load_capture

from mvsa_splat.captures.synthetic.synth import synthesize_capture
from mvsa_splat.captures.dataparser import dataparser_map
from mvsa_splat.meshing.extract import MeshConfig, MeshError, capture_from_ns, run, views_stride


@pytest.fixture(scope="module")
def scaled_capture(tmp_path_factory):
    root = tmp_path_factory.mktemp("scaled") / "room"
    synthesize_capture(root, scene="room", views=6, width=48, height=36, scale=37.0, seed=3, points=300)
    return root


def _variant(scaled_capture, tmp_path, variant: str):
    """The x37 capture as is, with an applied_transform/applied_scale recorded in transforms.json
    (poses already transformed and scaled), or with a colmap/sparse/0 folder and no
    applied_transform (nerfstudio then assumes its legacy COLMAP transform)."""
    if variant == "plain":
        return scaled_capture
    data = tmp_path / variant
    shutil.copytree(scaled_capture, data)
    if variant == "applied":
        meta = json.loads((data / "transforms.json").read_text())
        meta["applied_transform"] = [[0, 0, 1, 0.5], [1, 0, 0, -2.0], [0, 1, 0, 1.0]]
        meta["applied_scale"] = 3.0
        (data / "transforms.json").write_text(json.dumps(meta))
    else:
        shutil.copytree(data / "sparse" / "0", data / "colmap" / "sparse" / "0")
    return data


def _dataparser_outputs(data):
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    parser = NerfstudioDataParserConfig(data=data, eval_mode="all").setup()
    outputs = parser.get_dataparser_outputs("train")
    # the dataparser really moved and scaled the poses, so the tests exercise the map
    assert abs(float(outputs.dataparser_scale) - 1.0) > 1e-3
    return outputs


@pytest.mark.parametrize("variant", ["plain", "applied", "colmap"])
def test_nerfstudio_cameras_map_back_to_capture_poses(scaled_capture, tmp_path, variant):
    data = _variant(scaled_capture, tmp_path, variant)
    capture = load_capture(data)
    outputs = _dataparser_outputs(data)
    transform, scale = dataparser_map(capture, outputs)
    by_name = {f.image_path.name: f for f in capture.frames}
    for i, path in enumerate(outputs.image_filenames):
        expected = by_name[path.name].world_T_cam
        got = capture_from_ns(outputs.cameras.camera_to_worlds[i].numpy(), transform, scale)
        np.testing.assert_allclose(got, expected, atol=1e-4 * 37)


@pytest.mark.parametrize("variant", ["plain", "applied", "colmap"])
def test_dataparser_map_puts_capture_cameras_where_nerfstudio_does(scaled_capture, tmp_path, variant):
    """p_ns = s (R p + t) on each camera centre and optical axis of the capture (the poses in its
    file) gives nerfstudio's camera; s turns capture lengths (x37 units) into nerfstudio's."""
    data = _variant(scaled_capture, tmp_path, variant)
    capture = load_capture(data)
    assert capture.metadata["applied_transform_assumed"] == (variant == "colmap")
    outputs = _dataparser_outputs(data)
    transform, scale = dataparser_map(capture, outputs)
    R, t = transform[:, :3], transform[:, 3]
    by_name = {f.image_path.name: f for f in capture.frames}
    ns_c2w = outputs.cameras.camera_to_worlds.double().numpy()  # [N, 3, 4] OpenGL, float32 in nerfstudio
    centres_ns = []
    for i, path in enumerate(outputs.image_filenames):
        world_T_cam = by_name[path.name].world_T_cam
        # nerfstudio's poses are float32 in a unit-sized scene: 1e-5 is ~100 float32 ulps
        np.testing.assert_allclose(scale * (R @ world_T_cam[:3, 3] + t), ns_c2w[i, :, 3], atol=1e-5)
        # OpenCV looks along +z, nerfstudio's OpenGL camera along -z
        np.testing.assert_allclose(R @ world_T_cam[:3, 2], -ns_c2w[i, :, 2], atol=1e-5)
        centres_ns.append(ns_c2w[i, :, 3])
    # a length in the capture (the baseline of the first two cameras) times s is nerfstudio's
    first, second = (by_name[p.name].world_T_cam[:3, 3] for p in outputs.image_filenames[:2])
    np.testing.assert_allclose(scale * np.linalg.norm(first - second), np.linalg.norm(centres_ns[0] - centres_ns[1]), rtol=1e-4)
    if variant == "applied":
        assert scale == pytest.approx(float(outputs.dataparser_scale) / 3.0)


def test_capture_from_ns_inverts_a_known_dataparser_map():
    rng = np.random.default_rng(0)
    angle = 0.7
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    t = rng.normal(size=3)
    scale = 0.25
    world_T_cam = np.eye(4)
    world_T_cam[:3, :3] = R.T
    world_T_cam[:3, 3] = [1.0, -2.0, 3.0]
    # what the dataparser does: p_ns = s (R p + t); OpenGL camera axes
    c2w_gl = world_T_cam @ np.diag([1, -1, -1, 1.0])
    c2w_ns = np.eye(4)
    c2w_ns[:3, :3] = R @ c2w_gl[:3, :3]
    c2w_ns[:3, 3] = scale * (R @ c2w_gl[:3, 3] + t)
    back = capture_from_ns(c2w_ns[:3], np.hstack([R, t[:, None]]), scale)
    np.testing.assert_allclose(back, world_T_cam, atol=1e-12)


def test_views_selection_and_bad_arguments(tmp_path):
    assert views_stride("all") == 1 and views_stride("every:4") == 4
    with pytest.raises(MeshError, match="every:K"):
        views_stride("some")
    for bad in ("every:0", "every:x"):
        with pytest.raises(MeshError, match=r"--views .*K >= 1"):
            views_stride(bad)
    with pytest.raises(MeshError, match="exactly one"):
        run(MeshConfig())
    with pytest.raises(MeshError, match="precompute"):
        run(MeshConfig(from_depths=tmp_path / "mvsa"))
    with pytest.raises(MeshError, match="no such config"):
        run(MeshConfig(load_config=tmp_path / "config.yml"))
