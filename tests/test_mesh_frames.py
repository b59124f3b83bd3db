"""`mvsa_splat mesh` maps nerfstudio's dataparser frame back to the capture's own frame and units."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from mvsa_splat.captures import load_capture

from mvsa_splat.captures.synthetic.synth import synthesize_capture
from mvsa_splat.meshing.extract import MeshConfig, MeshError, capture_from_ns, file_frame_map, parse_every, run


@pytest.fixture(scope="module")
def scaled_capture(tmp_path_factory):
    root = tmp_path_factory.mktemp("scaled") / "room"
    synthesize_capture(root, scene="room", views=6, width=48, height=36, scale=37.0, seed=3, points=300)
    return root


@pytest.mark.parametrize("applied", [False, True])
def test_nerfstudio_cameras_map_back_to_capture_poses(scaled_capture, tmp_path, applied):
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    data = scaled_capture
    if applied:
        # a capture whose transforms.json records that its poses were already transformed and scaled
        data = tmp_path / "applied"
        shutil.copytree(scaled_capture, data)
        meta = json.loads((data / "transforms.json").read_text())
        meta["applied_transform"] = [[0, 0, 1, 0.5], [1, 0, 0, -2.0], [0, 1, 0, 1.0]]
        meta["applied_scale"] = 3.0
        (data / "transforms.json").write_text(json.dumps(meta))
    capture = load_capture(data)
    parser = NerfstudioDataParserConfig(data=data, eval_mode="all").setup()
    outputs = parser.get_dataparser_outputs("train")
    # the dataparser really moved and scaled the poses, so the test exercises the inverse
    assert abs(float(outputs.dataparser_scale) - 1.0) > 1e-3
    transform, scale = file_frame_map(data, outputs.dataparser_transform.numpy(), float(outputs.dataparser_scale))
    by_name = {f.image_path.name: f for f in capture.frames}
    for i, path in enumerate(outputs.image_filenames):
        expected = by_name[path.name].world_T_cam
        got = capture_from_ns(outputs.cameras.camera_to_worlds[i].numpy(), transform, scale)
        np.testing.assert_allclose(got, expected, atol=1e-4 * 37)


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
    assert parse_every("all") == 1 and parse_every("every:4") == 4
    with pytest.raises(MeshError, match="every:K"):
        parse_every("some")
    with pytest.raises(MeshError, match="exactly one"):
        run(MeshConfig())
    with pytest.raises(MeshError, match="precompute"):
        run(MeshConfig(from_depths=tmp_path / "mvsa"))
    with pytest.raises(MeshError, match="no such config"):
        run(MeshConfig(load_config=tmp_path / "config.yml"))
