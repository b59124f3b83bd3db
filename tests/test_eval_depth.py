"""mvsa_splat eval-depth: RMVD metrics over all ground-truth pixels and per confidence threshold."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mvsa_splat.depth_eval import EvalDepthConfig, evaluate, frame_metrics, main
from mvsa_splat.precompute.maps_folder import MapsFolder


def test_frame_metrics_count_missing_predictions_as_misses():
    gt = np.full((4, 10), 2.0, np.float32)
    gt[:, 9] = 0.0  # invalid ground truth: not counted
    pred = gt.copy()
    pred[:, :4] *= 1.01  # inside tau
    pred[:, 4:7] *= 1.2  # outside tau
    pred[:, 7:9] = 0.0  # no prediction
    confidence = np.zeros_like(gt)
    confidence[:, :5] = 0.9
    m = frame_metrics(pred, gt, confidence, (0.5,))
    assert m["all"]["count"] == 36
    assert m["all"]["tau_1.03"] == pytest.approx(16 / 36)
    assert m["all"]["abs_rel"] == pytest.approx((16 * 0.01 + 12 * 0.2 + 8 * 1.0) / 36, rel=1e-5)
    c = m["confidence"]["0.5"]
    assert c["count"] == 20 and c["coverage"] == pytest.approx(20 / 36)
    assert c["tau_1.03"] == pytest.approx(16 / 20)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    from mvsa_splat.captures.synthetic.synth import synthesize_capture

    root = tmp_path_factory.mktemp("evaldepth") / "cap"
    synthesize_capture(root, scene="room", views=3, width=48, height=36, points=50, colmap=False, texture="none")
    return root


def test_eval_depth_cli_writes_json_and_table(capture, capsys):
    folder = MapsFolder.of_capture(capture)
    for index in range(3):
        stem = f"frame_{index:05d}"
        gt = np.load(capture / "ground_truth" / "depth" / f"{stem}.npy")
        pred = gt * (1.0 + 0.1 * index)  # frame 0 exact, frames 1 and 2 off by 10 and 20 %
        folder.save_depth(stem, pred)
        folder.save_confidence(stem, np.full(gt.shape, 1.0 - 0.4 * index, np.float32))
    main(["--data", str(capture)])
    out = capsys.readouterr().out
    assert "| mean |" in out and "3 frames evaluated" in out
    result = json.loads((folder.root / "depth_eval.json").read_text())
    assert result["frames"]["frame_00000"]["all"]["tau_1.03"] == pytest.approx(1.0)
    assert result["frames"]["frame_00001"]["all"]["tau_1.03"] == pytest.approx(0.0)
    assert result["mean"]["all"]["abs_rel"] == pytest.approx((0.0 + 0.1 + 0.2) / 3, rel=1e-4)
    # confidence >= 0.5: frames 0 (1.0) and 1 (0.6) are covered, frame 2 (0.2) is not
    assert result["frames"]["frame_00002"]["confidence"]["0.5"]["coverage"] == 0.0
    assert result["mean"]["confidence"]["0.5"]["coverage"] == pytest.approx(2 / 3)


def test_eval_depth_without_maps_names_the_fix(tmp_path, capture, capsys):
    with pytest.raises(SystemExit) as err:
        main(["--data", str(capture), "--maps", str(tmp_path / "nothing")])
    assert err.value.code == 2
    assert "mvsa_splat precompute" in capsys.readouterr().err


def test_evaluate_reads_nerfstudio_depth_file_path(tmp_path):
    """A nerfstudio capture whose frames carry depth_file_path (16-bit PNG in millimetres)."""
    import cv2

    from mvsa_splat.captures import load_capture
    from mvsa_splat.captures.nerfstudio_reader import write_nerfstudio_capture
    from mvsa_splat.captures.synthetic.synth import synthesize_capture

    root = tmp_path / "ns"
    synthesize_capture(root, scene="objects", views=2, width=40, height=30, points=20, colmap=False)
    (root / "ground_truth.json").unlink()  # only the sensor depth remains
    capture = load_capture(root)
    depth_dir = root / "depth"
    depth_dir.mkdir()
    frames = []
    for frame in capture.frames:
        gt = np.load(root / "ground_truth" / "depth" / f"{frame.stem}.npy")
        cv2.imwrite(str(depth_dir / f"{frame.stem}.png"), np.rint(gt * 1000).astype(np.uint16))
        MapsFolder.of_capture(root).save_depth(frame.stem, gt)
        frames.append(frame.__class__(**{**frame.__dict__, "depth_path": depth_dir / f"{frame.stem}.png"}))
    capture.frames = frames
    write_nerfstudio_capture(capture, ply_file_path="sparse_pc.ply")
    result = evaluate(EvalDepthConfig(data=root))
    assert result["frames_evaluated"] == 2
    assert result["mean"]["all"]["tau_1.03"] > 0.99  # millimetre rounding only
