"""Checkpoint I/O: safetensors weights + a JSON file of config and metadata. Never unpickles."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from tmsp.config import ModelConfig, config_to_dict, model_config_from_dict
from tmsp.model import TMSPModel

CHECKPOINT_VERSION = 1
WEIGHTS, META = "model.safetensors", "config.json"


def save_checkpoint(folder: str | Path, model: TMSPModel, metadata: dict[str, Any]) -> Path:
    """Write ``folder/model.safetensors`` and ``folder/config.json`` (each atomically)."""
    meta = dict(format_version=CHECKPOINT_VERSION, model=config_to_dict(model.cfg), **metadata)
    return save_weights_and_json(folder, model, WEIGHTS, META, meta)


def save_weights_and_json(folder: str | Path, model: torch.nn.Module, weights: str, meta_name: str,
                          meta: dict[str, Any]) -> Path:
    """``folder/weights`` (the model's state dict, safetensors) and ``folder/meta_name`` (JSON), each
    written under a temporary name and then renamed."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / (weights + ".tmp")
    save_file({k: v.detach().contiguous() for k, v in model.state_dict().items()}, str(tmp))
    os.replace(tmp, folder / weights)
    tmp_meta = folder / (meta_name + ".tmp")
    tmp_meta.write_text(json.dumps(meta, indent=2, sort_keys=True, default=str))
    os.replace(tmp_meta, folder / meta_name)
    return folder


def read_versioned_json(path: Path, max_version: int, what: str) -> dict[str, Any]:
    """A JSON file with an integer ``format_version`` this code can read; ValueError otherwise."""
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path} is not valid JSON: {error}") from error
    except RecursionError:
        raise ValueError(f"{path} is not valid JSON ({what}): nested too deeply") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: the {what} file must hold a JSON object, got {type(meta).__name__}")
    version = meta.get("format_version")
    if not isinstance(version, int) or version > max_version:
        raise ValueError(f"{path}: {what} format {version!r} is not supported (this code reads <= {max_version})")
    return meta


def load_checkpoint(folder: str | Path) -> tuple[TMSPModel, dict[str, Any]]:
    """(model in eval mode, metadata). Clear errors for missing, truncated, foreign or mismatched files."""
    folder = Path(folder)
    weights, meta_path = folder / WEIGHTS, folder / META
    for p in (weights, meta_path):
        if not p.is_file():
            raise FileNotFoundError(f"checkpoint file {p} is missing (expected {WEIGHTS} and {META} in {folder})")
    meta = read_versioned_json(meta_path, CHECKPOINT_VERSION, "checkpoint")
    cfg: ModelConfig = model_config_from_dict(meta["model"])
    try:
        state = load_file(str(weights))
    except (SafetensorError, OSError, ValueError) as error:
        raise ValueError(f"{weights} is not a readable safetensors file ({error}); truncated or not safetensors?") from error
    with torch.device("meta"):  # shapes only: a config its weights do not match never allocates its model
        expected = TMSPModel(cfg).state_dict()
    missing, unexpected = set(expected) - set(state), set(state) - set(expected)
    wrong = [k for k in set(expected) & set(state) if expected[k].shape != state[k].shape]
    if missing or unexpected or wrong:
        raise ValueError(
            f"{weights} does not match its config: missing {sorted(missing)[:5]}, unexpected "
            f"{sorted(unexpected)[:5]}, wrong shapes {sorted(wrong)[:5]}"
        )
    model = TMSPModel(cfg)
    model.load_state_dict(state)
    model.eval()
    return model, meta


def state_dicts_equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    """Whether two state dicts have the same keys and exactly equal tensors."""
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
