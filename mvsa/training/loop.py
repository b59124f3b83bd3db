"""The training loop: model set-up, micro-batches, AdamW steps, validation, checkpoints, resume.

``train(config, scenes)`` runs on every torchrun rank (or alone). Rank ``r`` builds its share of
each micro-batch (:mod:`mvsa.training.sampling`), DDP averages the gradients, every rank steps
the same AdamW; rank 0 validates, logs and writes checkpoints. Resuming loads weights, AdamW
state, step and RNG state from the newest checkpoint; the data need nothing else, so the run
continues exactly as if it had not stopped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable, Iterator

import torch
from torch import nn

from mvsa.atomic_io import atomic_write_json
from mvsa.checkpoint import load_model, save_model
from mvsa.config import check_resolution
import mvsa.training.distributed as dist_utils
from mvsa.training.augment import AugmentConfig
from mvsa.training.checkpoints import (
    CHECKPOINT_DIR, checkpoint_path, latest_checkpoint, load_training_checkpoint, prune_checkpoints,
    restore_rng, save_training_checkpoint,
)
from mvsa.training.config import RESUME_KEYS, TrainConfig, TrainingError
from mvsa.training.data import Scene, TrainingData, collate
from mvsa.training.hooks import enable_gradient_checkpointing, make_trainable
from mvsa.training.logs import TrainLogger
from mvsa.training.optim import freeze, parameter_groups, set_learning_rates
from mvsa.training.sampling import plan_batch
from mvsa.training.step import TrainForward, batch_loss
from mvsa.training.validation import evaluate

__all__ = ["TrainingError", "train", "build_training_model", "parse_resolution"]

VAL_KEYS = ("abs_rel", "inlier_1.03", "abs_rel_true_range", "inlier_1.03_true_range")
"""Validation metrics logged (val/<key>): inference path (heuristic range) and true range given."""


def parse_resolution(text: str | None) -> tuple[int, int] | None:
    """'WxH' -> (H, W), checked by ``mvsa.config.check_resolution``."""
    if text is None:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise TrainingError(f"--resolution {text!r}: expected WxH, e.g. 640x480") from None
    return check_resolution((h, w))


def build_training_model(config: TrainConfig) -> nn.Module:
    """The model to train: --init's weights or a random one of --kind, at --resolution."""
    from mvsa.model import build_model

    resolution = parse_resolution(config.resolution)
    if config.init is not None:
        return load_model(config.init, kind=config.kind, resolution=resolution)
    return build_model(config.kind or "hero", resolution)


def _settings(config: TrainConfig, model: nn.Module, world_size: int, scenes: list[Scene]) -> dict[str, Any]:
    raw = dataclasses.asdict(config)
    settings = {k: (str(v) if isinstance(v, Path) else list(v) if isinstance(v, tuple) else v) for k, v in raw.items()}
    settings.update(kind=model.kind, resolution=list(model.resolution), world_size=world_size,
                    data=[[s.name, len(s.views), sorted(s.val_views)] for s in scenes])
    return settings


def _set_modes(model: nn.Module, frozen_prefixes: list[str], batch_norm: str) -> None:
    """Train mode, except frozen parts (and batch norm with --batch-norm frozen): eval."""
    model.train()
    for name, module in model.named_modules():
        frozen = bool(name) and (name + ".").startswith(tuple(frozen_prefixes))
        is_bn = isinstance(module, nn.modules.batchnorm._BatchNorm)
        if frozen or (is_bn and batch_norm == "frozen"):
            module.eval()


def _resume(config: TrainConfig, output: Path, settings: dict, model: nn.Module, optimizer, log) -> int:
    path = latest_checkpoint(output)
    if path is None:
        return 0
    state = load_training_checkpoint(path)
    saved = state["training"]["settings"]
    changed = [k for k in RESUME_KEYS if saved.get(k) != settings.get(k)]
    if changed:
        diffs = ", ".join(f"{k}: {saved.get(k)!r} -> {settings.get(k)!r}" for k in changed)
        raise TrainingError(
            f"{output} holds a run with other settings ({diffs}); "
            "pass the same settings to resume it, or --overwrite to start again"
        )
    model.load_state_dict(state["state_dict"])
    optimizer.load_state_dict(state["training"]["optimizer"])
    restore_rng(state["training"]["rng"])
    log(f"train-mvsa: resuming {path} at step {state['training']['step']}")
    return int(state["training"]["step"])


def _micro_batches(data: TrainingData, config: TrainConfig, info, first: int, pool) -> Iterator[tuple[Any, dict]]:
    """(plan, collated batch) of micro-steps first, first + 1, ...; built a step ahead in ``pool``."""

    def build(u: int):
        plan = plan_batch(config.seed, u, len(data.items), config.batch_size, info.rank, info.world_size,
                          config.num_sources, config.min_sources, config.flip_probability)
        samples = [data.sample(data.items[i], f, plan.num_sources, augment=config.augment)
                   for i, f in zip(plan.items, plan.indices)]
        return plan, collate(samples)

    u = first
    pending = pool.submit(build, u) if pool else None
    while True:
        if pool:
            result = pending.result()
            pending = pool.submit(build, u + 1)
        else:
            result = build(u)
        yield result
        u += 1


def train(config: TrainConfig, scenes: list[Scene], log: Callable[[str], None] = print) -> dict[str, Any]:
    """Train (or resume) and return the run summary (also written to OUTPUT/train_summary.json)."""
    if config.batch_size < 1 or config.grad_accumulation < 1 or config.max_steps < 0:
        raise TrainingError("--batch-size and --grad-accumulation must be >= 1 and --max-steps >= 0")
    if not 1 <= config.min_sources <= config.num_sources:
        raise TrainingError(f"need 1 <= --min-sources <= --num-sources, got {config.min_sources} and {config.num_sources}")
    info = dist_utils.setup(config.device)
    say = log if info.is_main else (lambda _msg: None)
    if config.num_threads:
        torch.set_num_threads(config.num_threads)
    output = Path(config.output)
    if config.overwrite and info.is_main:
        for name in (CHECKPOINT_DIR, "tensorboard"):
            shutil.rmtree(output / name, ignore_errors=True)
        for name in ("metrics.jsonl", "train_summary.json", "model.ckpt"):
            (output / name).unlink(missing_ok=True)
    dist_utils.barrier(info)
    output.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(config.seed)  # the same initial weights on every rank (DDP also broadcasts them)
    model = build_training_model(config).to(info.device)
    unused = make_trainable(model)
    frozen = freeze(model, config.freeze)
    if config.gradient_checkpointing:
        enable_gradient_checkpointing(model)
    data = TrainingData(scenes, model.resolution, config.num_sources, AugmentConfig(), config.seed)
    val_items = data.validation_items()
    forward = TrainForward(model, batched_matching=config.batch_norm == "frozen")
    optimizer = torch.optim.AdamW(
        parameter_groups(model, {"matching": config.lr, "mono_encoder": config.lr_mono_encoder, "decoder": config.lr_decoder},
                         config.weight_decay),
        lr=config.lr, weight_decay=config.weight_decay, eps=config.adam_eps,
    )
    settings = _settings(config, model, info.world_size, scenes)
    start = _resume(config, output, settings, model, optimizer, say)
    ddp = dist_utils.wrap(forward, info)
    _set_modes(model, frozen, config.batch_norm)
    cuda = info.device.startswith("cuda")
    bf16 = config.precision == "bf16" or (config.precision == "auto" and cuda)
    autocast = (lambda: torch.autocast(torch.device(info.device).type, dtype=torch.bfloat16)) if bf16 else contextlib.nullcontext
    logger = TrainLogger(output, enabled=info.is_main, tensorboard=config.tensorboard)
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    say(f"train-mvsa: {model.kind} {model.resolution[1]}x{model.resolution[0]}, {trainable / 1e6:.2f} M trainable parameters "
        f"({len(unused)} unused by the architecture, frozen: {', '.join(config.freeze) or 'nothing'}); "
        f"{len(data.items)} training / {len(val_items)} held-out frames in {len(scenes)} scenes; "
        f"{info.world_size} rank(s) x batch {config.batch_size} x accumulation {config.grad_accumulation}; "
        f"{'bf16' if bf16 else 'fp32'} on {info.device}")

    def validate(step: int) -> dict[str, Any] | None:
        if not (val_items and config.val_every > 0 and info.is_main):
            return None
        result = evaluate(model, data, val_items, config.val_frames, config.val_previews, device=info.device)
        known = evaluate(model, data, val_items, config.val_frames, device=info.device, depth_range="true")
        result.update({"abs_rel_true_range": known["abs_rel"], "inlier_1.03_true_range": known["inlier_1.03"]})
        logger.scalars(step, "val", {k: result[k] for k in VAL_KEYS})
        logger.images(step, result["previews"])
        say(f"train-mvsa: step {step} validation on {result['frames']} frames: abs-rel {result['abs_rel']:.4f}, "
            f"tau<1.03 {result['inlier_1.03']:.3f} (true range given: {known['abs_rel']:.4f}, {known['inlier_1.03']:.3f})")
        return result

    first_val = validate(0) if start == 0 else None
    dist_utils.barrier(info)
    last_val, skipped, tick = first_val, 0, time.perf_counter()
    pool = ThreadPoolExecutor(1) if config.loader_threads > 0 else None
    batches = _micro_batches(data, config, info, start * config.grad_accumulation, pool)
    started, final = time.perf_counter(), config.max_steps
    try:
        for step in range(start, config.max_steps):
            lrs = set_learning_rates(optimizer, step, config.lr_decay_steps)
            sums: dict[str, float] = {}
            for k in range(config.grad_accumulation):
                plan, batch = next(batches)
                batch = {key: v.to(info.device, non_blocking=True) for key, v in batch.items()}
                last = k == config.grad_accumulation - 1
                sync = ddp.no_sync() if info.distributed and not last else contextlib.nullcontext()
                with sync:
                    with autocast():
                        outputs = ddp(batch, plan.flip)
                    terms = batch_loss(outputs, batch)
                    (terms["loss"] / config.grad_accumulation).backward()
                for key, value in terms.items():
                    sums[key] = sums.get(key, 0.0) + float(value.detach()) / config.grad_accumulation
            finite = dist_utils.mean_over_ranks({"finite": float(math.isfinite(sums["loss"]))}, info)["finite"] == 1.0
            if finite:
                optimizer.step()
            else:  # one bad batch must not poison the weights; every rank skips it together
                skipped += 1
                say(f"train-mvsa: step {step + 1}: non-finite loss, step skipped ({skipped} so far)")
            optimizer.zero_grad(set_to_none=True)
            done = step + 1
            if config.time_budget_minutes is not None:
                spent = time.perf_counter() - started > 60 * config.time_budget_minutes
                if dist_utils.mean_over_ranks({"stop": float(spent)}, info)["stop"] > 0:  # rank 0's clock decides for all
                    final = done
            if done % config.log_every == 0 or done == final:
                means = dist_utils.mean_over_ranks(sums, info)
                elapsed = time.perf_counter() - tick
                logger.scalars(done, "train", {**means, **{f"lr/{k}": v for k, v in lrs.items()}})
                say(f"train-mvsa: step {done}/{final} loss {means['loss']:.4f} "
                    f"(ms {means['ms_loss']:.4f}, grad {means['grad_loss']:.4f}, normals {means['normals_loss']:.4f}, "
                    f"sky {means.get('sky_loss', 0.0):.4f}) {elapsed / config.log_every:.2f} s/step")
                tick = time.perf_counter()
            if config.val_every > 0 and (done % config.val_every == 0 or done == final):
                last_val = validate(done)
                dist_utils.barrier(info)
            if done % max(config.checkpoint_every, 1) == 0 or done == final:
                if info.is_main:
                    save_training_checkpoint(checkpoint_path(output, done), model, optimizer, done, settings)
                    prune_checkpoints(output, config.keep_checkpoints)
                dist_utils.barrier(info)
            if done == final:
                break
    finally:
        if pool:
            pool.shutdown(wait=True, cancel_futures=True)
        logger.close()
    summary = {
        "steps": final, "resumed_from": start, "seconds": round(time.perf_counter() - started, 1),
        "skipped_steps": skipped, "kind": model.kind,
        "resolution_hw": list(model.resolution), "world_size": info.world_size,
        "validation_start": None if first_val is None else {k: first_val[k] for k in (*VAL_KEYS, "frames")},
        "validation_end": None if last_val is None else {k: last_val[k] for k in (*VAL_KEYS, "frames")},
        "model": str(output / "model.ckpt"),
    }
    if info.is_main:
        save_model(model, output / "model.ckpt")
        atomic_write_json(output / "train_summary.json", summary)
    dist_utils.barrier(info)
    dist_utils.teardown(info)
    return summary

