"""The state a training run needs to continue after a kill: one safetensors file, never unpickled.

``OUT/last/state.safetensors`` holds the tensors (model weights, the best epoch's weights, the
optimizer's moments, the global and the shuffling RNG states) and, in its metadata, one JSON
document with the rest (epoch, best so far, whether early stopping fired, optimizer
hyper-parameters, scheduler state, the train config, the datasets' manifest hashes): the tensors
and the JSON are one file, so one rename writes them as a pair. It is written to a temporary name,
synced, renamed, and its folder synced, so a kill or a power cut at any moment leaves the previous
epoch's state or this epoch's, never a mix. The best weights travel in the state because ``OUT/best`` is written at a
different moment of the epoch: a resume rewrites it from the state, so the two always agree.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from tmsp.storage import replace_synced

STATE_VERSION = 1
STATE_FILE = "state.safetensors"
META_KEY = "tmsp_train_state"
# TrainConfig fields a resumed run may change: where the run lives, how it reports, how many CPU
# threads it uses (threads can change float summation order, so results then agree to ~1e-7, not
# bit for bit), and the resume switch itself. Everything else, ``epochs`` included (the cosine
# schedule's length), must equal the interrupted run's.
MAY_DIFFER = ("out", "progress", "num_threads", "resume")
_MODEL, _BEST, _OPTIM, _RNG = "model/", "best/", "optim/", "rng/"


@dataclass
class TrainState:
    """Where training stands after a completed epoch (``epoch`` -1: nothing done yet)."""

    config: dict[str, Any]  # config_to_dict(TrainConfig)
    data_sha256: list[str]  # manifest hashes of the primary dataset, then each extra one
    epoch: int = -1
    best_loss: float = float("inf")  # the best selection score (TrainConfig.select_by), lower is better
    best_epoch: int = -1
    stopped: bool = False  # early stopping fired after ``epoch``
    best_weights: dict[str, torch.Tensor] = field(default_factory=dict, repr=False)

    def next_epoch(self, epochs: int) -> int | None:
        """The epoch to run next, or None when training is over (early stop or last epoch done)."""
        return None if self.stopped or self.epoch + 1 >= epochs else self.epoch + 1


def config_differences(saved: dict[str, Any], current: dict[str, Any], defaults: dict[str, Any] | None = None) -> list[str]:
    """``field (saved X, now Y)`` for every config field, nested ``model.*`` too, that differs
    (fields in ``MAY_DIFFER`` aside); both sides compared as JSON, so tuples equal lists. A field
    the saved config lacks reads as its value in ``defaults`` (a field added to the config since the
    state was saved, left at its default, is no difference)."""
    saved, current = _flatten(json.loads(json.dumps(saved))), _flatten(json.loads(json.dumps(current)))
    saved = {**_flatten(json.loads(json.dumps(defaults or {}))), **saved}
    keys = sorted((set(saved) | set(current)) - set(MAY_DIFFER))
    return [f"{k} (saved {saved.get(k, '<absent>')!r}, now {current.get(k, '<absent>')!r})"
            for k in keys if saved.get(k, "<absent>") != current.get(k, "<absent>")]


def _default_config() -> dict[str, Any]:
    """Every TrainConfig field (model fields nested) at its default value."""
    from tmsp.config import TrainConfig, config_to_dict

    return config_to_dict(TrainConfig(data="", out=""))


def save_train_state(folder: str | Path, state: TrainState, model: torch.nn.Module, opt: torch.optim.Optimizer,
                     sched: torch.optim.lr_scheduler.LRScheduler, gen: torch.Generator) -> Path:
    """Write ``folder/state.safetensors`` atomically (temporary file, synced, renamed, folder synced)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    optim_tensors, optim_json = _flatten_optimizer(opt)
    tensors = {
        **{_MODEL + k: v for k, v in model.state_dict().items()},
        **{_BEST + k: v for k, v in state.best_weights.items()},
        **optim_tensors,
        _RNG + "torch": torch.get_rng_state(),
        _RNG + "generator": gen.get_state(),
    }
    meta = dict(
        format_version=STATE_VERSION, epoch=state.epoch, best_loss=state.best_loss, best_epoch=state.best_epoch,
        stopped=state.stopped, config=state.config, data_sha256=state.data_sha256, optimizer=optim_json,
        scheduler=sched.state_dict(),
    )
    path, tmp = folder / STATE_FILE, folder / (STATE_FILE + ".tmp")
    save_file({k: v.detach().contiguous() for k, v in tensors.items()}, str(tmp), metadata={META_KEY: json.dumps(meta)})
    replace_synced(tmp, path)
    return path


def has_train_state(folder: str | Path) -> bool:
    """Whether ``folder`` holds a resumable training state file."""
    return (Path(folder) / STATE_FILE).is_file()


def remove_train_state(folder: str | Path) -> None:
    """Delete the training state file of ``folder``, if there is one."""
    (Path(folder) / STATE_FILE).unlink(missing_ok=True)


def load_train_state(folder: str | Path, current: TrainState, model: torch.nn.Module, opt: torch.optim.Optimizer,
                     sched: torch.optim.lr_scheduler.LRScheduler, gen: torch.Generator) -> TrainState:
    """The saved state, restored into model, optimizer, scheduler, generator and the global torch RNG.

    ``current`` is the fresh state of the run that resumes: ValueError, touching nothing, when its
    config differs (naming the fields) or its datasets' manifests changed since the state was saved.
    The returned state carries ``current``'s config (its ``out`` or ``num_threads`` may be new)."""
    path = Path(folder) / STATE_FILE
    tensors, meta = _read(path)
    version = meta.get("format_version")
    if version != STATE_VERSION:
        raise ValueError(f"{path}: train state format {version!r} is not supported (expected {STATE_VERSION})")
    differences = config_differences(meta["config"], current.config, _default_config())
    if differences:
        raise ValueError(f"{path} was saved by a run with another train config; differing fields: "
                         f"{'; '.join(differences)}. Resume with the same config, or start over with "
                         f"resume=False (--no-resume) or another out folder")
    if meta["data_sha256"] != current.data_sha256:
        raise ValueError(f"{path}: the datasets changed since it was saved (manifest sha256 expected "
                         f"{meta['data_sha256']}, got {current.data_sha256}); start over with resume=False (--no-resume)")
    weights = _with_prefix(tensors, _MODEL)
    expected = model.state_dict()
    if weights.keys() != expected.keys() or any(weights[k].shape != expected[k].shape for k in weights):
        raise ValueError(f"{path}: its model weights do not fit this model (expected {len(expected)} tensors "
                         f"of the current config's shapes, got {len(weights)})")
    model.load_state_dict(weights)
    opt.load_state_dict(_unflatten_optimizer(tensors, meta["optimizer"], opt))
    sched.load_state_dict(meta["scheduler"])
    gen.set_state(tensors[_RNG + "generator"])
    torch.set_rng_state(tensors[_RNG + "torch"])
    return TrainState(
        config=current.config, data_sha256=current.data_sha256, epoch=meta["epoch"], best_loss=meta["best_loss"],
        best_epoch=meta["best_epoch"], stopped=meta["stopped"], best_weights=_with_prefix(tensors, _BEST),
    )


def _read(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = json.loads((f.metadata() or {})[META_KEY])
            return {k: f.get_tensor(k) for k in f.keys()}, meta
    except (SafetensorError, OSError, KeyError, json.JSONDecodeError) as error:
        raise ValueError(f"{path} is not a readable train state ({type(error).__name__}: {error}); "
                         f"start over with resume=False (--no-resume)") from error


def _flatten_optimizer(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """torch.optim state as tensors ``optim/<param>/<name>`` plus JSON (param groups, non-tensor values)."""
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, entries in sd["state"].items():
        for name, value in entries.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{_OPTIM}{pid}/{name}"] = value
            else:
                scalars.setdefault(str(pid), {})[name] = value
    return tensors, dict(param_groups=sd["param_groups"], scalars=scalars)


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], saved: dict[str, Any],
                         opt: torch.optim.Optimizer) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for key, value in _with_prefix(tensors, _OPTIM).items():
        pid, name = key.split("/", 1)
        state.setdefault(int(pid), {})[name] = value
    for pid, entries in saved["scalars"].items():
        state.setdefault(int(pid), {}).update(entries)
    groups = []
    for group, template in zip(saved["param_groups"], opt.param_groups):  # JSON made tuples (betas) lists
        groups.append({k: tuple(v) if isinstance(template.get(k), tuple) else v for k, v in group.items()})
    return dict(state=state, param_groups=groups)


def _with_prefix(tensors: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out
