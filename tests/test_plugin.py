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


def test_regularise_true_without_maps_fails_before_training_naming_the_command(captures, tmp_path):
    """The datamanager attaches maps where they exist; the model refuses at set-up (before any
    step) when it regularises and a training view has none, naming the folder and the command."""
    import shutil

    from mvsa_splat.splat.datamanager import MissingMVSAMapsError

    with pytest.raises(MissingMVSAMapsError, match=r"5 of 5 training views .* in .*bare/mvsa .*run `mvsa_splat precompute --data .*bare`"):
        _pipeline(captures["bare"])
    partial = tmp_path / "partial"
    shutil.copytree(captures["plain"], partial)
    for path in sorted((partial / "mvsa" / "depth").glob("*.npy"))[:2]:  # at least one is a training view
        path.unlink()
    with pytest.raises(MissingMVSAMapsError, match=r"^[12] of 5 training views .*--pipeline.model.regularise False"):
        _pipeline(partial)


def test_a_batch_without_maps_fails_at_the_first_step_when_no_datamanager_said(captures):
    """A datamanager that does not record which views have maps: the first batch without them stops
    training with the same kind of error instead of a KeyError."""
    from mvsa_splat.splat.datamanager import MAP_KEYS, MissingMVSAMapsError

    pipeline = _pipeline(captures["plain"])
    camera, batch = pipeline.datamanager.next_train(0)
    bare_batch = {key: value for key, value in batch.items() if key not in MAP_KEYS}
    outputs = pipeline.model.get_outputs(camera)
    with pytest.raises(MissingMVSAMapsError, match=r"mvsa_splat precompute --data CAPTURE"):
        pipeline.model.get_loss_dict(outputs, bare_batch)


def test_regularise_false_trains_plain_splatfacto_without_maps(captures):
    pipeline = _pipeline(captures["bare"], regularise=False)
    model = pipeline.model
    params = [p for group in model.get_gaussian_param_groups().values() for p in group]
    optimiser = torch.optim.Adam(params, lr=1e-2)
    before = model.means.detach().clone()
    for step in range(3):
        model.step_cb(SimpleNamespace(optimizers={}), step)
        _, loss_dict, metrics = pipeline.get_train_loss_dict(step=step)
        assert set(loss_dict) == {"main_loss", "scale_reg"}
        assert not any(key.startswith("mvsa/") for key in metrics)
        optimiser.zero_grad()
        sum(loss_dict.values()).backward()
        optimiser.step()
    assert not torch.equal(before, model.means.detach())
    camera, batch = pipeline.datamanager.next_train(3)
    assert "mvsa_depth" not in batch and "normal" not in model.get_outputs(camera)
    with pytest.raises(TypeError, match="takes a nerfstudio Cameras, got Tensor"):
        model.get_outputs(camera.camera_to_worlds)


def test_loss_terms_are_computed_once_whichever_of_metrics_and_losses_comes_first(captures):
    """nerfstudio calls get_metrics_dict, then get_loss_dict(metrics_dict); the other order must give
    the same numbers, each order computing the terms once, and a later render's metrics carry no
    terms of an earlier one."""
    pipeline = _pipeline(captures["plain"])
    model = pipeline.model
    camera, batch = pipeline.datamanager.next_train(0)
    calls = []
    compute = model.regulariser_terms
    model.regulariser_terms = lambda *args, **kwargs: calls.append(1) or compute(*args, **kwargs)

    def render():
        torch.manual_seed(1)  # the same random background for both renders
        return model.get_outputs(camera)

    outputs = render()
    metrics_first = model.get_metrics_dict(outputs, batch)
    losses_second = model.get_loss_dict(outputs, batch, metrics_first)
    assert len(calls) == 1
    outputs = render()
    losses_first = model.get_loss_dict(outputs, batch)
    metrics_second = model.get_metrics_dict(outputs, batch)
    assert len(calls) == 2
    terms = ("depth", "normal", "depth_normal", "flatten", "opacity")
    for name in terms:
        loss, metric = losses_second[f"{name}_loss"], metrics_first[f"mvsa/{name}"]
        assert loss.requires_grad and not metric.requires_grad
        # one process, the same inputs: equal up to a threaded reduction's order
        assert torch.allclose(losses_first[f"{name}_loss"], loss, rtol=1e-6, atol=0), name
        assert torch.allclose(metrics_second[f"mvsa/{name}"], metric, rtol=1e-6, atol=0), name
        assert torch.allclose(metric * model._term_weight(name), loss.detach(), rtol=1e-6, atol=0), name
    assert metrics_first["psnr"].item() == pytest.approx(metrics_second["psnr"].item(), rel=1e-6)  # same renders
    assert not any(key.startswith("mvsa/") for key in model.get_metrics_dict(render(), batch))
    assert len(calls) == 2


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


def test_oracle_outliers_are_blobs_of_wrong_depth_with_low_confidence(captures, tmp_path):
    """outlier_fraction of the valid pixels, in blobs (not single pixels), get a gross depth error
    (x [0.7, 0.9] or [1.1, 1.4]) and a confidence in [0, 0.2]; the rest keep confidence 1."""
    import numpy as np

    from mvsa_splat.captures.synthetic.map_errors import outlier_blobs
    from mvsa_splat.precompute.maps_folder import MapsFolder
    from mvsa_splat.splat.datamanager import write_maps_from_ground_truth

    root = captures["plain"]
    maps = MapsFolder(write_maps_from_ground_truth(root, 0.03, 3.0, seed=4, output=tmp_path / "oracle", outlier_fraction=0.03))
    assert maps.read_index()["outlier_fraction"] == 0.03
    wrong_all, valid_all, neighboured = [], [], []
    for stem in maps.stems():
        truth = np.load(root / "ground_truth" / "depth" / f"{stem}.npy")  # [H, W]
        depth, confidence = maps.load_depth(stem), maps.load_confidence(stem, truth.shape)
        valid = truth > 0
        wrong = valid & (confidence < 0.5)
        ratio = depth[valid] / truth[valid]
        assert np.all((confidence[wrong] >= 0.0) & (confidence[wrong] <= 0.2))
        assert np.all(confidence[valid & ~wrong] == 1.0) and np.all(confidence[~valid] == 0.0)
        gross = np.abs(depth[wrong] / truth[wrong] - 1.0)
        assert np.all((gross >= 0.1 - 1e-5) & (gross <= 0.4 + 1e-5))
        assert np.median(np.abs(ratio[~wrong[valid]] - 1.0)) < 0.05
        padded = np.pad(wrong, 1)
        four = padded[:-2, 1:-1] | padded[2:, 1:-1] | padded[1:-1, :-2] | padded[1:-1, 2:]
        neighboured.append(four[wrong])
        wrong_all.append(wrong.sum())
        valid_all.append(valid.sum())
    fraction = sum(wrong_all) / sum(valid_all)
    assert 0.015 < fraction < 0.045, fraction  # ~40 blobs in these tiny views: a loose bound
    assert np.concatenate(neighboured).mean() > 0.9  # blobs, not salt-and-pepper
    # many blobs (~1400, std of the fraction ~0.001): the fraction of the valid pixels is met closely
    valid = np.zeros((960, 1280), bool)
    valid[:, :640] = True
    mask, factor = outlier_blobs(valid, 0.03, np.random.default_rng(0))
    assert not mask[~valid].any() and np.all(factor[~mask] == 1.0)
    assert abs(mask[valid].mean() - 0.03) < 0.004
    with pytest.raises(ValueError, match="outlier_fraction"):
        write_maps_from_ground_truth(root, output=tmp_path / "bad", outlier_fraction=1.5)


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
    assert set(train1) == {"depth", "normal", "depth_normal", "flatten", "opacity"}
    for name in train1:
        assert train37[name].item() == pytest.approx(train1[name].item(), rel=2e-3), name
        assert eval37[name].item() == pytest.approx(eval1[name].item(), rel=2e-3), name
    assert train1["depth"].item() > 0


def test_a_training_step_logs_each_term_and_moves_gaussians(captures):
    """One iteration as nerfstudio's Trainer runs it (its callbacks, the loss dict, backward, the
    method's own Adam optimisers): every term is logged, and Adam's first step moves each mean
    coordinate that has a gradient by its learning rate against the gradient's sign."""
    import functools

    from nerfstudio.engine.callbacks import TrainingCallbackAttributes, TrainingCallbackLocation
    from nerfstudio.engine.optimizers import Optimizers

    from mvsa_splat.splat.method_configs import mvsa_splatfacto

    pipeline = _pipeline(captures["plain"])
    model = pipeline.model
    optimizers = Optimizers(copy.deepcopy(mvsa_splatfacto.config.optimizers), pipeline.get_param_groups())
    attributes = TrainingCallbackAttributes(optimizers=optimizers, grad_scaler=None, pipeline=pipeline, trainer=None)
    callbacks = pipeline.get_training_callbacks(attributes)
    before = {name: p.detach().clone() for name, p in model.gauss_params.items()}
    for callback in callbacks:
        callback.run_callback_at_location(0, TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
    optimizers.zero_grad_all()
    _, loss_dict, metrics = pipeline.get_train_loss_dict(step=0)
    for name in ("depth", "normal", "depth_normal", "flatten", "opacity"):
        assert float(loss_dict[f"{name}_loss"].detach()) > 0 and float(metrics[f"mvsa/{name}"]) > 0, name
        assert loss_dict[f"{name}_loss"].requires_grad and not metrics[f"mvsa/{name}"].requires_grad
    functools.reduce(torch.add, loss_dict.values()).backward()
    grad = model.means.grad.detach().clone()
    lr = optimizers.optimizers["means"].param_groups[0]["lr"]
    optimizers.optimizer_step_all()
    step = model.means.detach() - before["means"]  # [N, 3]
    for callback in callbacks:  # the strategy's bookkeeping; no densification at step 0
        callback.run_callback_at_location(0, TrainingCallbackLocation.AFTER_TRAIN_ITERATION)
    has_grad = grad.abs() > 1e-12
    assert has_grad.any(dim=-1).float().mean() > 0.1  # this view sees a good part of the Gaussians
    # Adam's first step is lr * g / (|g| + 1e-15) = lr * sign(g); float32 means of order 1 round it by ~1e-7
    torch.testing.assert_close(step[has_grad], -lr * grad[has_grad].sign(), rtol=0, atol=1e-6)
    assert (step[grad == 0] == 0).all()
    for name in ("quats", "scales", "opacities", "features_dc"):
        assert not torch.equal(model.gauss_params[name].detach(), before[name]), name


def test_the_normal_terms_alone_reach_the_rotations_and_flatten_only_the_scales(captures, monkeypatch):
    """Back-propagated without the RGB loss (which reaches every parameter): the normal terms move
    the rotations through the rendered Gaussian normals, not only through how a rotation shapes
    each footprint (the same render with those normals detached is the control); the flatten term
    has exactly its analytic gradient on the scales and none anywhere else."""
    from mvsa_splat.splat import losses

    pipeline = _pipeline(captures["plain"])
    model = pipeline.model
    with torch.no_grad():  # the seeds are spheres: give each Gaussian a unique shortest axis
        model.scales.add_(0.1 * torch.randn(model.scales.shape, generator=torch.Generator().manual_seed(5)))
    camera, batch = pipeline.datamanager.next_train(0)
    params = {name: model.gauss_params[name] for name in ("means", "quats", "scales", "opacities", "features_dc", "features_rest")}

    def training_terms():  # as VanillaPipeline.get_train_loss_dict, for this one camera
        outputs = model(camera)
        metrics = model.get_metrics_dict(outputs, batch)
        return model.get_loss_dict(outputs, batch, metrics), metrics

    def grads(loss: torch.Tensor) -> dict:
        found = torch.autograd.grad(loss, list(params.values()), retain_graph=True, allow_unused=True)
        return {name: torch.zeros_like(p) if g is None else g for (name, p), g in zip(params.items(), found)}

    loss_dict, metrics = training_terms()
    normal_terms = grads(loss_dict["normal_loss"] + loss_dict["depth_normal_loss"])
    rotation = normal_terms["quats"]
    assert rotation.norm() > 0
    assert not normal_terms["features_dc"].any() and not normal_terms["features_rest"].any()  # colours do not enter
    assert grads(loss_dict["depth_normal_loss"])["means"].norm() > 0  # it moves the surface

    real, calls = losses.gaussian_normals, []
    monkeypatch.setattr(losses, "gaussian_normals", lambda *a, **k: calls.append(1) or real(*a, **k).detach())
    cut_dict, _ = training_terms()
    assert calls, "the model no longer renders its normals with losses.gaussian_normals: update this control"
    footprint_only = grads(cut_dict["normal_loss"] + cut_dict["depth_normal_loss"])["quats"]
    monkeypatch.undo()
    assert (rotation - footprint_only).norm() > 0.5 * rotation.norm()

    flatten = grads(loss_dict["flatten_loss"])
    assert all(not flatten[name].any() for name in params if name != "scales")
    log_scales = model.scales.detach()  # [N, 3]
    rows, shortest = torch.arange(len(log_scales)), log_scales.argmin(dim=-1)
    weight = float(loss_dict["flatten_loss"] / metrics["mvsa/flatten"])  # the term's weight at this step
    expected = torch.zeros_like(log_scales)  # d/dlog s of mean_i min_k exp(log s_ik)
    expected[rows, shortest] = weight * torch.exp(log_scales[rows, shortest]) / len(log_scales)
    torch.testing.assert_close(flatten["scales"], expected, rtol=1e-5, atol=1e-12)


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
    for name in ("depth", "normal", "depth_normal", "flatten", "opacity"):
        assert f"Train Loss Dict/{name}_loss" in tags and f"Train Metrics Dict/mvsa/{name}" in tags
