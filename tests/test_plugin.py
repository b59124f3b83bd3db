"""mvsa-splatfacto as a nerfstudio plugin, on CPU: registration, data path, conversions, training."""

from __future__ import annotations

import copy
import math
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

torch.set_num_threads(2)

VIEWS, WIDTH, HEIGHT = 6, 64, 48


def _synth(root: Path, scale: float = 1.0) -> Path:
    from mvsa_splat.captures.synthetic.synth import synthesize_capture

    synthesize_capture(root, scene="room", views=VIEWS, width=WIDTH, height=HEIGHT, points=400, seed=3,
                       scale=scale, colmap=False)
    return root


@pytest.fixture(scope="module")
def captures(tmp_path_factory) -> dict:
    """Tiny synthetic rooms: unscaled and x37, both with oracle maps (3 % noise, same seed), and
    one without maps."""
    from mvsa_splat.splat.datamanager import write_maps_from_ground_truth

    base = tmp_path_factory.mktemp("captures")
    out = {"plain": _synth(base / "room"), "scaled": _synth(base / "room37", scale=37.0)}
    for key in ("plain", "scaled"):
        write_maps_from_ground_truth(out[key], relative_noise=0.03, normal_noise_deg=3.0, seed=11)
    out["bare"] = _synth(base / "bare")
    return out


def _pipeline(data: Path, **model_overrides):
    from mvsa_splat.splat.method_configs import mvsa_splatfacto

    config = copy.deepcopy(mvsa_splatfacto.config)
    for key, value in model_overrides.items():
        setattr(config.pipeline.model, key, value)
    config.pipeline.__post_init__()
    config.pipeline.datamanager.data = data
    config.pipeline.datamanager.cache_images = "cpu"
    config.pipeline.datamanager.dataparser.train_split_fraction = 0.8  # 5 training views, 1 for evaluation
    torch.manual_seed(0)
    pipeline = config.pipeline.setup(device="cpu", test_mode="val", world_size=1, local_rank=0)
    pipeline.model.step_cb(SimpleNamespace(optimizers={}), 0)
    return pipeline


# ----------------------------------------------------------------------------- registration


def test_entry_points_register_both_methods_with_descriptions():
    from nerfstudio.plugins.registry import discover_methods

    methods, descriptions = discover_methods()
    for name in ("mvsa-splatfacto", "mvsa-splatfacto-big"):
        assert name in methods, "entry points missing: run `pip install -e .`"
        assert methods[name].method_name == name
        assert descriptions[name] and "\n" not in descriptions[name]
    assert methods["mvsa-splatfacto-big"].pipeline.model.cull_alpha_thresh < methods["mvsa-splatfacto"].pipeline.model.cull_alpha_thresh


def test_config_module_does_not_import_nerfstudio_method_configs():
    code = "import sys, mvsa_splat.splat.method_configs; print('nerfstudio.configs.method_configs' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().splitlines()[-1] == "False"


# ----------------------------------------------------------------------------- data


def test_capture_without_maps_gets_one_clear_error(captures):
    from mvsa_splat.splat.datamanager import MissingMVSAMapsError

    with pytest.raises(MissingMVSAMapsError, match=r"run `mvsa_splat precompute --data .*bare`"):
        _pipeline(captures["bare"])


def test_regularise_false_is_plain_splatfacto_without_maps(captures):
    pipeline = _pipeline(captures["bare"], regularise=False)
    assert pipeline.datamanager.config.require_maps is False
    _, loss_dict, metrics = pipeline.get_train_loss_dict(step=0)
    assert set(loss_dict) == {"main_loss", "scale_reg"}
    assert not any(key.startswith("mvsa/") for key in metrics)
    assert "normal" not in pipeline.model.get_outputs(pipeline.datamanager.next_train(1)[0])


def test_seed_colours_and_lpips_are_set_up_on_cpu(captures, monkeypatch, tmp_path):
    from nerfstudio.models.splatfacto import RGB2SH

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "empty_torch_home"))
    with pytest.warns(RuntimeWarning, match="LPIPS skipped") as record:
        pipeline = _pipeline(captures["plain"])
    assert sum("LPIPS skipped" in str(w.message) for w in record) == 1
    model = pipeline.model
    seed_rgb = pipeline.datamanager.train_dataparser_outputs.metadata["points3D_rgb"].float()
    assert model.means.device.type == "cpu"
    assert torch.allclose(model.features_dc, RGB2SH(seed_rgb / 255.0), atol=1e-6)
    camera, batch = pipeline.datamanager.next_eval_image(0)
    model.eval()
    outputs = model.get_outputs_for_camera(camera)
    metrics, images = model.get_image_metrics_and_images(outputs, batch)
    assert "lpips" not in metrics and math.isfinite(metrics["psnr"])
    assert {"img", "depth", "normal"} <= set(images)


def test_maps_arrive_in_nerfstudio_units_and_the_render_frame(captures):
    """Depth x dataparser scale; the MVSA normals agree with the normals of the MVSA depth computed
    with the nerfstudio camera (so both are in the frame the model renders normals in)."""
    from mvsa_splat.splat.losses import normals_from_rendered_depth

    pipeline = _pipeline(captures["plain"])
    dm = pipeline.datamanager
    camera, batch = dm.next_train(0)
    stem = Path(dm.train_dataset.image_filenames[batch["image_idx"]]).stem
    import numpy as np

    on_disk = np.load(Path(captures["plain"]) / "mvsa" / "depth" / f"{stem}.npy")
    scale = dm.train_dataparser_outputs.dataparser_scale
    assert torch.allclose(batch["mvsa_depth"][..., 0], torch.from_numpy(on_disk) * scale, rtol=1e-5)
    K = camera.get_intrinsics_matrices()[0]
    truth = np.load(Path(captures["plain"]) / "ground_truth" / "depth" / f"{stem}.npy") * scale
    from_depth = normals_from_rendered_depth(torch.from_numpy(truth).float(), K).permute(1, 2, 0)
    valid = (from_depth.abs().sum(-1) > 0) & (batch["mvsa_depth"][..., 0] > 0)
    cos = (from_depth[valid] * batch["mvsa_normal"][valid]).sum(-1)
    assert valid.sum() > 0.5 * valid.numel()
    assert cos.median() > math.cos(math.radians(8.0))


def test_depth_scale_follows_the_poses_also_with_applied_scale(captures, tmp_path):
    """Capture units -> nerfstudio units is the factor between the capture's camera baselines and
    nerfstudio's, also when transforms.json carries an `applied_scale` (which nerfstudio folds
    into dataparser_scale but not into the poses)."""
    import json
    import shutil

    import numpy as np

    copy_root = tmp_path / "applied"
    shutil.copytree(captures["plain"], copy_root)
    meta = json.loads((copy_root / "transforms.json").read_text())
    meta["applied_scale"] = 2.5
    (copy_root / "transforms.json").write_text(json.dumps(meta))
    for root in (captures["plain"], copy_root):
        dm = _pipeline(root).datamanager
        poses = np.array([f["transform_matrix"] for f in meta["frames"]])[:, :3, 3]
        names = [Path(f["file_path"]).stem for f in meta["frames"]]
        order = [names.index(Path(p).stem) for p in dm.train_dataset.image_filenames]
        ns_centres = dm.train_dataset.cameras.camera_to_worlds[:, :3, 3].double().numpy()
        ratio = np.linalg.norm(ns_centres[1:] - ns_centres[:1], axis=1) / np.linalg.norm(poses[order][1:] - poses[order][:1], axis=1)
        assert np.allclose(ratio, dm.depth_scale, rtol=1e-4)
    assert dm.train_dataparser_outputs.dataparser_scale == pytest.approx(2.5 * dm.depth_scale)


def test_scaled_capture_gives_the_same_losses(captures):
    """A capture with every length x37 (and its maps x37) gives the same batches, renders and
    regulariser values: the maps are converted with the dataparser's scale."""
    results = {}
    for key in ("plain", "scaled"):
        pipeline = _pipeline(captures[key])
        camera, batch = pipeline.datamanager.next_train(0)
        model = pipeline.model
        train_terms = model.regulariser_terms(model.get_outputs(camera), batch, all_terms=True)  # 1/4 res
        model.eval()
        with torch.no_grad():
            eval_terms = model.regulariser_terms(model.get_outputs(camera), batch, all_terms=True)  # full res
        results[key] = (batch["image_idx"], batch["mvsa_depth"], train_terms, eval_terms)
    (idx1, depth1, train1, eval1), (idx37, depth37, train37, eval37) = results["plain"], results["scaled"]
    assert idx1 == idx37
    assert torch.allclose(depth1, depth37, rtol=1e-4, atol=1e-6)
    assert set(train1) == {"depth", "normal", "depth_normal", "flatten"}
    for name in train1:
        assert train37[name].item() == pytest.approx(train1[name].item(), rel=2e-3), name
        assert eval37[name].item() == pytest.approx(eval1[name].item(), rel=2e-3), name
    assert train1["depth"].item() > 0


def test_a_training_step_logs_each_term_and_moves_gaussians(captures):
    pipeline = _pipeline(captures["plain"])
    model = pipeline.model
    before = model.means.detach().clone()
    _, loss_dict, metrics = pipeline.get_train_loss_dict(step=0)
    for name in ("depth", "normal", "depth_normal", "flatten"):
        assert f"{name}_loss" in loss_dict and f"mvsa/{name}" in metrics
        assert not metrics[f"mvsa/{name}"].requires_grad
    total = sum(loss_dict.values())
    total.backward()
    assert model.means.grad is not None and model.means.grad.abs().sum() > 0
    assert model.quats.grad.abs().sum() > 0  # the normal terms reach the rotations
    assert torch.equal(before, model.means.detach())


# ----------------------------------------------------------------------------- ns-train


def test_ns_train_runs_on_cpu_and_saves_a_checkpoint(captures, tmp_path):
    """The acceptance command itself, as a user runs it (entry points, tyro flags, trainer, writer).
    Mostly nerfstudio's start-up (~20-60 s on 2 shared cores); the 30 iterations take a few seconds."""
    ns_train = Path(sys.executable).parent / "ns-train"
    assert ns_train.is_file(), f"{ns_train} missing: install nerfstudio in the venv"
    command = [
        str(ns_train), "mvsa-splatfacto", "--data", str(captures["plain"]), "--max-num-iterations", "30",
        "--vis", "tensorboard", "--machine.device-type", "cpu", "--output-dir", str(tmp_path / "outputs"),
        "--experiment-name", "tiny", "--timestamp", "run",
    ]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, (result.stdout[-3000:], result.stderr[-3000:])
    run = tmp_path / "outputs" / "tiny" / "mvsa-splatfacto" / "run"
    checkpoints = sorted((run / "nerfstudio_models").glob("step-*.ckpt"))
    assert checkpoints and checkpoints[-1].name == "step-000000029.ckpt"
    assert (run / "config.yml").is_file()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    for name in ("depth", "normal", "depth_normal", "flatten"):
        assert f"Train Loss Dict/{name}_loss" in tags and f"Train Metrics Dict/mvsa/{name}" in tags
