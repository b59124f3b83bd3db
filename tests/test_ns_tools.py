"""nerfstudio's own commands on a run trained by ``ns-train mvsa-splatfacto``, without any workaround:
``ns-export gaussian-splat``, ``ns-render``, ``ns-eval`` (the viewer: tests/test_viewer_browser.py);
the checkpoint allow-list they rely on stays minimal and still refuses code; the display outputs."""

from __future__ import annotations

import json
import math
import pickle
import re
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from ns_tiny_run import HEIGHT, WIDTH, free_port, latest_checkpoint, ns_command, tiny_run, tool_env

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    return tiny_run(tmp_path_factory)


@pytest.fixture(scope="module")
def tools(run, tmp_path_factory) -> dict:
    """The three commands, started together (each is mostly nerfstudio's start-up), and what they left."""
    out = tmp_path_factory.mktemp("ns_tools")
    commands = {
        "export": [ns_command("ns-export"), "gaussian-splat", "--load-config", str(run), "--output-dir", str(out / "export")],
        "render": [ns_command("ns-render"), "interpolate", "--load-config", str(run), "--pose-source", "train",
                   "--interpolation-steps", "1", "--output-format", "images", "--output-path", str(out / "frames"),
                   "--rendered-output-names", "rgb", "gaussian_normals"],
        "eval": [ns_command("ns-eval"), "--load-config", str(run), "--output-path", str(out / "eval.json")],
    }
    env = tool_env(out)
    running = {name: subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
               for name, cmd in commands.items()}
    logs = {name: process.communicate(timeout=600)[0] for name, process in running.items()}
    codes = {name: process.returncode for name, process in running.items()}
    return {"out": out, "logs": logs, "codes": codes}


def _finished(tools: dict, name: str) -> str:
    log = tools["logs"][name]
    assert tools["codes"][name] == 0, log[-4000:]
    assert "Unsupported global" not in log
    return log


def _checkpoint_gaussians(run: Path) -> dict:
    """The Gaussians' parameters as the run saved them (our own file: a plain weights-only load)."""
    import mvsa_splat.splat.method_configs  # noqa: F401  (the entry point: registers the allow-list)

    state = torch.load(latest_checkpoint(run), map_location="cpu")["pipeline"]
    return {name: state[f"_model.gauss_params.{name}"] for name in ("means", "opacities")}


def test_ns_export_gaussian_splat_writes_the_models_gaussians(run, tools):
    from plyfile import PlyData

    _finished(tools, "export")
    vertices = PlyData.read(str(tools["out"] / "export" / "splat.ply"))["vertex"]
    gaussians = _checkpoint_gaussians(run)
    # ns-export drops Gaussians gsplat would skip (opacity < 1/255) and non-finite ones; none is non-finite here
    kept = (gaussians["opacities"][:, 0] >= math.log(1 / 254)).numpy()  # logit(1/255)
    means = gaussians["means"].numpy()[kept]
    assert len(vertices) == int(kept.sum()) > 100
    positions = np.stack([vertices["x"], vertices["y"], vertices["z"]], axis=-1)
    np.testing.assert_allclose(positions, means, rtol=0, atol=1e-6)


def test_ns_render_interpolate_writes_the_models_colour_and_normals(tools, pipeline):
    from PIL import Image

    _finished(tools, "render")
    frames = sorted((tools["out"] / "frames").glob("*.jpg")) + sorted((tools["out"] / "frames").glob("*.png"))
    assert len(frames) >= 4, sorted(p.name for p in (tools["out"] / "frames").iterdir())
    frame = np.asarray(Image.open(frames[0]).convert("RGB")).astype(np.float64) / 255.0
    assert frame.shape == (HEIGHT, 2 * WIDTH, 3)  # rgb | gaussian_normals, side by side
    # the path starts at the first training camera: the frame is that view's render (JPEG-compressed)
    with torch.no_grad():
        shown = pipeline.model.get_outputs_for_camera(pipeline.datamanager.train_dataset.cameras[0:1])
    for half, key in ((frame[:, :WIDTH], "rgb"), (frame[:, WIDTH:], "gaussian_normals")):
        assert np.abs(half - shown[key].numpy()).mean() < 0.03, key
    assert np.abs(frame[:, :WIDTH] - frame[:, WIDTH:]).mean() > 0.1


def test_ns_eval_writes_psnr_and_ssim_and_skips_lpips_in_one_line(tools):
    log = _finished(tools, "eval")
    results = json.loads((tools["out"] / "eval.json").read_text())["results"]
    assert math.isfinite(results["psnr"]) and results["psnr"] > 5
    assert 0 < results["ssim"] <= 1
    assert "lpips" not in results
    assert log.count("LPIPS skipped") == 1, log[-3000:]


# ----------------------------------------------------------------------------- the allow-list


class _Planted:
    """Pickles as a call to os.system: what a malicious checkpoint would carry."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        import os

        return os.system, (f"touch {self.marker}",)


def test_a_checkpoint_carrying_code_is_still_refused(run, tmp_path):
    from mvsa_splat.splat.checkpoint_globals import register_checkpoint_globals

    register_checkpoint_globals()
    original = latest_checkpoint(run)
    assert torch.load(original, map_location="cpu")["step"] == 29  # ours loads weights-only
    checkpoint = torch.load(original, map_location="cpu")
    marker = tmp_path / "code_ran"
    checkpoint["planted"] = _Planted(marker)
    evil = tmp_path / "step-000000029.ckpt"
    torch.save(checkpoint, evil)
    with pytest.raises(pickle.UnpicklingError, match="system"):
        torch.load(evil, map_location="cpu")
    assert not marker.exists()


def test_the_allow_list_is_the_float64_scalar_only(tmp_path):
    from mvsa_splat.splat.checkpoint_globals import checkpoint_globals, register_checkpoint_globals

    register_checkpoint_globals()
    names = {f"{g.__module__}.{g.__qualname__}" for g in checkpoint_globals()}
    assert names == {"numpy.core.multiarray.scalar", "numpy.dtype", "numpy.dtypes.Float64DType"}
    path = tmp_path / "scalars.ckpt"
    torch.save({"lr": np.float64(0.5)}, path)
    assert torch.load(path)["lr"] == 0.5
    torch.save({"lr": np.float32(0.5)}, path)  # a dtype nerfstudio does not write stays refused
    with pytest.raises(pickle.UnpicklingError, match="Float32DType"):
        torch.load(path)


def test_no_unrestricted_weights_only_false_in_the_code():
    """weights_only=False appears only beside our restricted unpickler (mvsa.safe_pickle)."""
    offenders = []
    for path in sorted((ROOT / "mvsa").rglob("*.py")) + sorted((ROOT / "mvsa_splat").rglob("*.py")) + sorted(
            (ROOT / "benchmarks").rglob("*.py")):
        text = path.read_text(encoding="utf-8")
        for match in re.finditer(r"weights_only\s*=\s*False", text):
            call = text[max(0, match.start() - 300): match.end() + 300]
            if "restricted_pickle_module" not in call:
                offenders.append(f"{path.relative_to(ROOT)}:{text[:match.start()].count(chr(10)) + 1}")
    assert not offenders, offenders


# ----------------------------------------------------------------------------- display outputs and the panel


@pytest.fixture(scope="module")
def pipeline(run):
    from nerfstudio.utils.eval_utils import eval_setup

    _, pipeline, _, _ = eval_setup(run, test_mode="test")
    return pipeline


def test_display_outputs_replace_raw_normals_with_geometry_images(pipeline):
    model = pipeline.model
    camera = pipeline.datamanager.train_dataset.cameras[0:1]
    with torch.no_grad():
        raw = model.get_outputs(camera)
        shown = model.get_outputs_for_camera(camera)
    assert "normal" in raw and "normal" not in shown
    assert {"gaussian_normals", "surface_depth", "depth_normal_consistency"} <= set(shown)
    covered = shown["accumulation"][..., 0] > 1e-3
    np.testing.assert_allclose(shown["gaussian_normals"][covered].numpy(), ((1 - raw["normal"][covered]) / 2).numpy(),
                               atol=1e-6)
    consistency = shown["depth_normal_consistency"]
    assert consistency.shape == (HEIGHT, WIDTH, 1) and 0 <= float(consistency.min()) and float(consistency.max()) <= 1
    assert float(consistency[shown["surface_depth"] > 0].mean()) > 0.5  # a room of planes: mostly agreeing


def test_depth_normal_consistency_is_one_on_a_plane_and_zero_off_it():
    from mvsa_splat.splat.viewer import depth_normal_consistency

    height, width, f = 24, 32, 30.0
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    depth = torch.full((height, width, 1), 2.0)  # a wall straight ahead: n = (0, 0, -1)
    depth[:, :4] = 0  # no surface there
    facing = torch.tensor([0.0, 0.0, -1.0]).expand(height, width, 3)
    tilted = torch.nn.functional.normalize(torch.tensor([1.0, 0.0, -1.0]), dim=0).expand(height, width, 3)
    agree = depth_normal_consistency(depth, facing, K)
    assert torch.allclose(agree[:, 6:], torch.ones(height, width - 6, 1), atol=1e-5) and float(agree[:, :4].abs().max()) == 0
    assert torch.allclose(depth_normal_consistency(depth, tilted, K)[:, 6:], torch.tensor(math.cos(math.pi / 4)), atol=1e-5)


def test_prior_panel_shows_training_views_and_follows_training_at_most_once_a_second(pipeline):
    import viser

    from mvsa_splat.splat import viewer as viewer_module

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        max_res = type("Slider", (), {"value": 512})()
        control_panel = type("Panel", (), {"_max_res": max_res, "max_res": property(lambda self: self._max_res.value)})()
        fake_viewer = type("Viewer", (), {})()
        fake_viewer.viser_server, fake_viewer.control_panel, fake_viewer.pipeline = server, control_panel, pipeline
        fake_viewer.get_model = lambda: pipeline.model
        panel = pipeline.model.viewer_panel
        panel._setup(fake_viewer)
        assert max_res.value == viewer_module.CPU_VIEWER_MAX_RES  # the CPU rasteriser renders here
        assert panel.shown_view == 0 and "data:image/jpeg;base64," in panel._markdown.content

        def shown_soon(index: int) -> bool:  # viser runs the slider's callback on its own thread
            deadline = time.monotonic() + 5
            while panel.shown_view != index and time.monotonic() < deadline:
                time.sleep(0.02)
            return panel.shown_view == index

        panel.after_train_step(3)
        assert shown_soon(3) and "view 3 " in panel._markdown.content
        panel.after_train_step(4)  # within the second: skipped
        assert not shown_soon(4)
        panel._last_refresh -= viewer_module.PANEL_INTERVAL_S
        panel.after_train_step(4)
        assert shown_soon(4)
    finally:
        server.stop()
