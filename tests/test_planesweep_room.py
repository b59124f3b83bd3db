"""Issue 3 acceptance: the plane sweep recovers the depth of a synthetic `room` capture."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from mvsa.frames import select_sources
from mvsa.planesweep import PlaneSweep
from mvsa_splat.captures import load_capture
from mvsa_splat.captures.synthetic.synth import synthesize_capture


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    root = tmp_path_factory.mktemp("ps_room") / "room"
    synthesize_capture(root, scene="room", views=24, width=320, height=240, seed=1, points=500)
    return load_capture(root)


def _image(frame) -> torch.Tensor:
    return torch.from_numpy(np.asarray(Image.open(frame.image_path).convert("RGB"))).permute(2, 0, 1)


def test_planesweep_recovers_room_depth(room):
    poses = room.world_T_cams()
    errors = []
    for ref in (4, 12, 19):
        sources = select_sources(poses, ref, num_sources=7)
        ref_frame = room.frames[ref]
        pred = PlaneSweep().predict(
            _image(ref_frame),
            torch.stack([_image(room.frames[s]) for s in sources]),
            torch.from_numpy(ref_frame.K).float(),
            torch.from_numpy(ref_frame.world_T_cam).float(),
            torch.from_numpy(poses[sources]).float(),
            src_K=torch.from_numpy(np.stack([room.frames[s].K for s in sources])).float(),
        )
        truth = room.ground_truth.load_depth(ref_frame.stem)
        depth = pred.depth.numpy()
        assert depth.shape == truth.shape
        valid = truth > 0
        errors.append(np.abs(depth[valid] - truth[valid]) / truth[valid])
    median = float(np.median(np.concatenate(errors)))
    print(f"plane sweep on the synthetic room: median abs-rel {100 * median:.2f} %")
    assert median <= 0.03
