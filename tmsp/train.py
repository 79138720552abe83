"""Training on cached frozen features: seeded, early-stopped on validation, logged per epoch to
CSV and TensorBoard (``tmsp.train_log``).

``train(cfg)`` returns a plain dict (best epoch, validation and test metrics, paths) and writes a
checkpoint (safetensors + JSON) with the decision threshold calibrated on validation, and, every
epoch, a resumable state ``out/last`` from which a killed run continues (``tmsp.train_state``).

Launched by ``torchrun --nproc_per_node N``, it trains data-parallel (``tmsp.distributed``): every
rank draws the same permutation, takes its part of each global batch of ``batch_size`` samples, and
the ranks' gradients are summed into the global batch's, so an epoch makes the same steps as one
process. With dropout 0 the weights then equal a single-process run's to float summation order;
with dropout each rank draws its own masks, so a run matches only runs of the same world size.
Rank 0 alone writes files and shows progress; every rank returns the same results.
"""

from __future__ import annotations

import contextlib
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tmsp.checkpoint import load_checkpoint, save_checkpoint
from tmsp.config import ModelConfig, TrainConfig, config_to_dict
from tmsp.data import load_manifest, manifest_hash
from tmsp.distributed import (
    DistContext,
    barrier,
    broadcast_float,
    broadcast_module,
    context_from_env,
    main_process_first,
    process_group,
    rank_part,
    seed_rank,
    sum_gradients,
)
from tmsp.features import (
    batch_from_features,
    concat_features,
    counterfactual_test,
    load_or_extract,
    with_counterfactuals,
)
from tmsp.holdout import episode_part, needs_holdout, split_samples
from tmsp.metrics import (
    best_accuracy_threshold,
    binary_metrics,
    counterfactual_metrics,
    fit_temperature,
    grouped_metrics,
)
from tmsp.model import TMSPModel
from tmsp.train_log import LOG, EpochLog
from tmsp.train_state import (
    TrainState,
    has_train_state,
    load_train_state,
    remove_train_state,
    save_train_state,
)

log = logging.getLogger(__name__)
LAST = "last"  # the resumable state's folder in out/


def training_camera(root: str | Path, split: str = "train") -> dict[str, list] | None:
    """The camera every scene of ``split`` was rendered with, or None if they differ. Stored with the
    checkpoint, so a model that reads the trajectory in the image can score callers who pass no camera."""
    from tmsp.data import TMSPDataset

    scenes = TMSPDataset(root, split).scenes
    k, e = scenes[0].intrinsics, scenes[0].extrinsics
    if all(np.array_equal(s.intrinsics, k) and np.array_equal(s.extrinsics, e) for s in scenes):
        return dict(intrinsics=np.asarray(k).tolist(), extrinsics=np.asarray(e).tolist())
    return None


def _shared_camera(roots) -> dict[str, list] | None:
    cameras = [training_camera(r) for r in roots]
    return cameras[0] if all(c == cameras[0] for c in cameras) else None


def _default_camera(cfg: TrainConfig) -> dict[str, list] | None:
    """The camera for callers who pass none: the one all training scenes share, else (their cameras
    differ) that of the checkpoint this one was fine-tuned from, else None."""
    shared = _shared_camera((cfg.data,) + cfg.extra_data)
    if shared is None and cfg.init_from is not None:
        return load_checkpoint(cfg.init_from)[1].get("camera")
    return shared


def _split_features(cfg: TrainConfig, split: str) -> dict:
    repeat = cfg.extra_repeat if split == "train" else 1  # validation stays as collected
    extra = [_dataset_features(cfg, d, split) for d in cfg.extra_data]
    parts = [p for p in [_dataset_features(cfg, cfg.data, split)] + extra * repeat if p is not None]
    if not parts:
        raise ValueError(f"no {split} samples in {(cfg.data,) + cfg.extra_data}")
    return concat_features(parts)


def _dataset_features(cfg: TrainConfig, root: str, split: str) -> dict | None:
    """One dataset's cached features of ``split`` (None: it has none); the training split's with
    counterfactual negatives when asked (validation stays as collected: the epoch and the threshold
    are picked on real outcomes). A dataset without a val split (a decision log) gives its train
    split's held-out episodes as val and the others as train (``tmsp.holdout``)."""
    holdout = split in ("train", "val") and needs_holdout(root)
    source = "train" if holdout else split
    if split_samples(root, source) == 0:
        return None
    feats = load_or_extract(root, source, cfg.model.traj_resample)
    if split == "train" and cfg.counterfactual:
        feats = with_counterfactuals(feats, root, split)
    return episode_part(feats, root, held_out=split == "val") if holdout else feats


def set_normalisation(model: TMSPModel, feats: dict, cfg: ModelConfig) -> None:
    """Per-channel mean/std of the training trajectories, stored in the model's buffers."""
    t = feats["tensors"]
    traj = torch.cat([t["traj"], t["traj_cam"]], dim=-1) if cfg.camera_traj else t["traj"]
    flat = traj.reshape(-1, traj.shape[-1])
    model.traj_mean.copy_(flat.mean(0))
    model.traj_std.copy_(flat.std(0).clamp_min(1e-3))


def init_weights(model: TMSPModel, checkpoint: str | Path) -> None:
    """Copy a checkpoint's weights and normalisation buffers into ``model``, whose config must be the
    checkpoint's (ValueError naming the fields that differ)."""
    source, _ = load_checkpoint(checkpoint)
    mine, theirs = config_to_dict(model.cfg), config_to_dict(source.cfg)
    differ = sorted(k for k in mine if mine[k] != theirs.get(k))
    if differ:
        raise ValueError(f"init_from {checkpoint}: its model config differs in {differ} "
                         f"({[theirs.get(k) for k in differ]} there, {[mine[k] for k in differ]} here)")
    model.load_state_dict(source.state_dict())


def _to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}  # no copy when already there


@torch.no_grad()
def predict_logits(model: TMSPModel, feats: dict, batch_size: int = 256) -> np.ndarray:
    """Logits for every sample of a split's cached features (computed on the model's device)."""
    model.eval()
    device = next(model.parameters()).device
    n = len(feats["tensors"]["label"])
    out = []
    for i in range(0, n, batch_size):
        idx = torch.arange(i, min(n, i + batch_size))
        out.append(model(_to_device(batch_from_features(feats, idx, model.cfg.camera_traj), device)).cpu())
    return torch.cat(out).double().numpy() if out else np.zeros(0)


def predict_features(model: TMSPModel, feats: dict, temperature: float = 1.0) -> np.ndarray:
    """p(success) = sigmoid(logit / temperature) for every sample of a split's cached features."""
    return 1.0 / (1.0 + np.exp(-predict_logits(model, feats) / temperature))


def evaluate_features(model: TMSPModel, feats: dict, threshold: float, temperature: float = 1.0) -> dict[str, Any]:
    """Metrics overall, per task family and per failure mode."""
    p = predict_features(model, feats, temperature)
    y = feats["tensors"]["label"].numpy() > 0.5
    return dict(
        overall=binary_metrics(p, y, threshold),
        per_family=grouped_metrics(p, y, feats["strings"]["family"], threshold),
        per_mode=grouped_metrics(p, y, feats["strings"]["mode"], threshold),
    )


def _epoch(model, feats, opt, loss_fn, cfg: TrainConfig, gen: torch.Generator, ctx: DistContext) -> float:
    model.train()
    n = len(feats["tensors"]["label"])
    perm = torch.randperm(n, generator=gen)  # the same on every rank: same seed, same draws
    params = list(model.parameters())
    total = 0.0
    for i in range(0, n, cfg.batch_size):
        idx = perm[i : i + cfg.batch_size]
        part = rank_part(ctx, idx)
        opt.zero_grad(set_to_none=True)
        loss = torch.zeros((), device=ctx.device)
        if len(part):  # a small last batch may leave a rank nothing
            batch = _to_device(batch_from_features(feats, part, cfg.model.camera_traj), ctx.device)
            loss = _batch_loss(model, batch, loss_fn, len(idx))
            loss.backward()
        batch_loss = sum_gradients(ctx, params, loss)
        nn.utils.clip_grad_norm_(model.parameters(), 1.0)  # on the summed gradient, as in one process
        opt.step()
        total += batch_loss * len(idx)
    return total / n


def _batch_loss(model, batch: dict[str, torch.Tensor], loss_fn, n_global: int) -> torch.Tensor:
    """This rank's part of the global batch's mean BCE: the ranks' sum is the global mean."""
    return loss_fn(model(batch), batch["label"]) * (len(batch["label"]) / n_global)


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Train, early-stopped on validation loss; calibrate on validation; evaluate on test (None
    where the primary dataset has no test split).

    Every epoch also saves ``out/last`` (see ``tmsp.train_state``). With ``cfg.resume`` and a saved
    state, training continues after the state's epoch and ``log.csv`` keeps the rows of completed
    epochs, so a killed-then-resumed run ends as an uninterrupted one would. The saved config must
    equal ``cfg`` except ``out``, ``progress``, ``num_threads`` and ``resume`` (ValueError naming
    the fields otherwise), and the datasets' manifests must be unchanged.

    Under torchrun (``WORLD_SIZE`` > 1) it trains data-parallel, as the module docstring says;
    ``cfg.batch_size`` is the global batch and must be divisible by the world size (ValueError), and
    ``cfg.num_threads`` is per process.
    """
    ctx = context_from_env()
    if cfg.batch_size % ctx.world_size:
        raise ValueError(f"batch_size ({cfg.batch_size}) must be divisible by the number of processes "
                         f"(WORLD_SIZE={ctx.world_size}): each takes an equal part of every full batch")
    with process_group(ctx):
        return _train(cfg, ctx)


def _train(cfg: TrainConfig, ctx: DistContext) -> dict[str, Any]:
    torch.set_num_threads(cfg.num_threads)
    out = Path(cfg.out)
    if ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
    with main_process_first(ctx):  # rank 0 extracts and caches what is missing; the others read its cache
        feats, test_extra = _load_features(cfg)
    # Seed after feature extraction: building the encoders draws from torch's global RNG.
    torch.manual_seed(cfg.seed)
    model = TMSPModel(cfg.model)
    if cfg.init_from is not None:
        init_weights(model, cfg.init_from)
    else:
        set_normalisation(model, feats["train"], cfg.model)
    model.to(ctx.device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs)
    gen = torch.Generator().manual_seed(cfg.seed)
    state = _start_or_resume(cfg, ctx, model, opt, sched, gen)
    broadcast_module(ctx, model)  # the ranks agree by construction; as DDP does, make sure they start as rank 0
    _fit(cfg, ctx, model, feats, opt, sched, gen, state)
    barrier(ctx)  # rank 0 has written out/best ...
    model, _ = load_checkpoint(out / "best")
    barrier(ctx)  # ... and every rank has read it before rank 0 rewrites it with its metadata
    results = dict(best_epoch=state.best_epoch, **_calibrate_and_test(model, feats, test_extra))
    if ctx.is_main:
        save_checkpoint(out / "best", model, _metadata(cfg, state, results))
    return dict(checkpoint=str(out / "best"), log=str(out / LOG), variant=cfg.variant, seed=cfg.seed, **results)


def _load_features(cfg: TrainConfig) -> tuple[dict[str, dict], dict[str, dict]]:
    """The train, val and test features, and each extra dataset's test features."""
    feats = {s: _split_features(cfg, s) for s in ("train", "val")}
    test = _dataset_features(cfg, cfg.data, "test")  # None: the primary has no test split (no test metrics)
    if test is not None:
        feats["test"] = test
        if cfg.counterfactual:  # reported beside the test metrics: how often the words alone are read
            feats["test_counterfactual"] = counterfactual_test(test, cfg.data)
    extra = {d: _dataset_features(cfg, d, "test") for d in cfg.extra_data}
    return feats, {d: f for d, f in extra.items() if f is not None}


def _fit(cfg: TrainConfig, ctx: DistContext, model: TMSPModel, feats: dict, opt, sched, gen: torch.Generator,
         state: TrainState) -> None:
    """The epochs left of ``state``: train, validate, keep the best (out/best), save out/last, log."""
    out = Path(cfg.out)
    loss_fn = nn.BCEWithLogitsLoss()
    bar = _progress(cfg, done=state.epoch + 1, enabled=ctx.is_main)
    with EpochLog(out, completed=state.epoch + 1) if ctx.is_main else contextlib.nullcontext() as epoch_log:
        while (epoch := state.next_epoch(cfg.epochs)) is not None:
            t0 = time.perf_counter()
            seed_rank(ctx, cfg.seed, epoch)
            train_loss = _epoch(model, feats["train"], opt, loss_fn, cfg, gen, ctx)
            sched.step()
            logits_val = predict_logits(model, feats["val"])
            y_val = feats["val"]["tensors"]["label"].numpy()
            val_loss = float(loss_fn(torch.from_numpy(logits_val).float(), torch.from_numpy(y_val)))
            m = binary_metrics(1.0 / (1.0 + np.exp(-logits_val)), y_val > 0.5)
            # lower is better; rank 0's decides: all keep one best epoch, stop together
            score = broadcast_float(ctx, val_loss if cfg.select_by == "loss" else -m["auroc"])
            if epoch_log is not None:
                epoch_log.write(epoch, train_loss=train_loss, val_loss=val_loss, val_accuracy=m["accuracy"],
                                val_auroc=m["auroc"], seconds=time.perf_counter() - t0)
                bar.update(1)
                bar.set_postfix(train=f"{train_loss:.3f}", val=f"{val_loss:.3f}", acc=f"{m['accuracy']:.3f}")
            if score < state.best_loss:
                state.best_loss, state.best_epoch = score, epoch
                state.best_weights = {k: v.detach().clone() for k, v in model.state_dict().items()}
                if ctx.is_main:
                    save_checkpoint(out / "best", model, dict(epoch=epoch))
            state.epoch, state.stopped = epoch, epoch - state.best_epoch >= cfg.patience
            if ctx.is_main:
                save_train_state(out / LAST, state, model, opt, sched, gen)
    bar.close()


def _calibrate_and_test(model: TMSPModel, feats: dict, test_extra: dict[str, dict]) -> dict[str, Any]:
    """Temperature and threshold fitted on validation; metrics on validation, test and extra tests."""
    y_val = feats["val"]["tensors"]["label"].numpy() > 0.5
    temperature = fit_temperature(predict_logits(model, feats["val"]), y_val)
    threshold = best_accuracy_threshold(predict_features(model, feats["val"], temperature), y_val)
    results: dict[str, Any] = dict(
        threshold=threshold,
        temperature=temperature,
        val=evaluate_features(model, feats["val"], threshold, temperature),
        test=evaluate_features(model, feats["test"], threshold, temperature) if "test" in feats else None,
    )
    if "test_counterfactual" in feats:
        p = predict_features(model, feats["test_counterfactual"], temperature)
        results["test_counterfactual"] = counterfactual_metrics(p, threshold)
    if test_extra:
        results["test_extra"] = {d: evaluate_features(model, f, threshold, temperature) for d, f in test_extra.items()}
    return results


def _metadata(cfg: TrainConfig, state: TrainState, results: dict[str, Any]) -> dict[str, Any]:
    """What the final checkpoint's config.json records beside the model config."""
    return dict(
        threshold=results["threshold"],
        temperature=results["temperature"],
        epoch=state.best_epoch,
        variant=cfg.variant,
        train_config=config_to_dict(cfg),
        init_from=cfg.init_from,
        data_manifest_sha256=manifest_hash(cfg.data),
        data_splits=load_manifest(cfg.data)["splits"],
        extra_data_manifest_sha256=[manifest_hash(d) for d in cfg.extra_data],
        camera=_default_camera(cfg) if cfg.model.camera_traj else None,
        metrics=dict(val=results["val"]["overall"], test=results["test"] and results["test"]["overall"]),
    )


def _start_or_resume(cfg: TrainConfig, ctx: DistContext, model: TMSPModel, opt, sched,
                     gen: torch.Generator) -> TrainState:
    """A fresh state, or (with ``cfg.resume`` and ``out/last`` present) the saved one, restored into
    model, optimizer, scheduler and RNGs once checked to be this config's and these datasets'.
    Every rank restores the same state; rank 0 alone deletes or rewrites files."""
    folder = Path(cfg.out) / LAST
    fresh = TrainState(config=config_to_dict(cfg), data_sha256=[manifest_hash(d) for d in (cfg.data,) + cfg.extra_data])
    if not cfg.resume and ctx.is_main:
        remove_train_state(folder)  # a stale state must not be resumed by a later run of this out folder
    if not cfg.resume or not has_train_state(folder):
        return fresh
    saved = load_train_state(folder, fresh, model, opt, sched, gen)
    if not ctx.is_main:
        return saved
    if saved.best_weights:  # out/best is written apart from out/last: make it the state's best again
        with torch.random.fork_rng(devices=[]):  # building a model draws: keep the restored RNG state
            best = TMSPModel(cfg.model)
        best.load_state_dict(saved.best_weights)
        save_checkpoint(Path(cfg.out) / "best", best, dict(epoch=saved.best_epoch))
    log.info("resuming %s after epoch %d (best epoch %d)", cfg.out, saved.epoch, saved.best_epoch)
    return saved


def _progress(cfg: TrainConfig, done: int = 0, enabled: bool = True):
    from tqdm import tqdm

    return tqdm(total=cfg.epochs, initial=done, unit="epoch", disable=not (cfg.progress and enabled),
                desc=f"train {cfg.variant} s{cfg.seed}")
