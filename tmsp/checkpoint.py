"""Checkpoint I/O: safetensors weights + a JSON file of config and metadata. Never unpickles.

The two files of a checkpoint folder are written as a pair: into a new sibling folder
``.NAME.new`` (with hard links to the folder's other files, which are kept), synced, then swapped
in by two renames: ``NAME`` -> ``.NAME.old``, ``.NAME.new`` -> ``NAME``; ``.NAME.old`` is removed
last. A kill at any moment leaves the old pair or the new one, never weights of one save with
metadata of another: killed before the first rename, ``NAME`` holds the old pair; between the two,
there is no ``NAME`` but ``.NAME.old`` and the complete ``.NAME.new``, which loads read (``pair_folder``)
and the next save puts in place (``finish_interrupted_save``); the next save also removes what a
killed one left.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from tmsp.config import ModelConfig, config_to_dict, model_config_from_dict
from tmsp.model import TMSPModel
from tmsp.storage import fsync_path

CHECKPOINT_VERSION = 1
WEIGHTS, META = "model.safetensors", "config.json"
# A weights file above this is refused before it is read: ~500x the shipped member (1.9 MB), so a
# crafted file cannot make a load exhaust memory.
MAX_WEIGHTS_BYTES = 1 << 30


def save_checkpoint(folder: str | Path, model: TMSPModel, metadata: dict[str, Any]) -> Path:
    """Write ``folder/model.safetensors`` and ``folder/config.json`` as a pair (see the module docstring)."""
    meta = dict(format_version=CHECKPOINT_VERSION, model=config_to_dict(model.cfg), **metadata)
    return save_weights_and_json(folder, model, WEIGHTS, META, meta)


def save_weights_and_json(folder: str | Path, model: torch.nn.Module, weights: str, meta_name: str,
                          meta: dict[str, Any]) -> Path:
    """``folder/weights`` (the model's state dict, safetensors) and ``folder/meta_name`` (JSON),
    written as a pair: a kill leaves the old pair or the new one. The folder's other files stay;
    a symlinked folder is written where it points."""
    target = Path(folder).resolve()
    new = _start_save(target, replaced=(weights, meta_name))
    save_file({k: v.detach().contiguous() for k, v in model.state_dict().items()}, str(new / weights))
    fsync_path(new / weights)
    (new / meta_name).write_text(json.dumps(meta, indent=2, sort_keys=True, default=str))
    fsync_path(new / meta_name)
    _swap_in(new, target)
    return Path(folder)


def _siblings(folder: Path) -> tuple[Path, Path]:
    """Where a save of ``folder`` writes its new pair, and where the old one waits during the swap."""
    return folder.with_name(f".{folder.name}.new"), folder.with_name(f".{folder.name}.old")


def pair_folder(folder: str | Path) -> Path:
    """Where the pair of ``folder`` is read: ``folder``, or, where a save was killed between its two
    renames (no ``folder``, and ``.NAME.old`` left), its complete new pair ``.NAME.new``."""
    folder = Path(folder)
    if folder.exists():
        return folder
    new, old = _siblings(folder.resolve())  # where a save of it writes (it resolves the folder)
    if not old.is_dir():
        return folder
    return new if new.is_dir() else old


def finish_interrupted_save(folder: str | Path) -> None:
    """Put in place the pair a save killed between its two renames left (``pair_folder``); nothing
    where ``folder`` exists or no save was interrupted there."""
    folder = Path(folder).resolve()
    found = pair_folder(folder)
    if found != folder:
        os.rename(found, folder)
        fsync_path(folder.parent)
        shutil.rmtree(_siblings(folder)[1], ignore_errors=True)


def _start_save(folder: Path, replaced: tuple[str, ...]) -> Path:
    """An empty ``.NAME.new`` beside ``folder`` (what a killed save left removed), holding hard links
    to (or, where the file system has none, copies of) ``folder``'s files other than ``replaced``."""
    if folder.exists() and not folder.is_dir():
        raise NotADirectoryError(f"{folder} is a file, not a checkpoint folder")
    if Path.cwd().resolve().is_relative_to(folder):  # the swap would leave this process in a removed folder
        raise ValueError(f"cannot write a checkpoint into {folder}: it holds the working folder; name a folder inside it")
    finish_interrupted_save(folder)
    for stale in _siblings(folder):
        shutil.rmtree(stale, ignore_errors=True)
    new = _siblings(folder)[0]
    new.mkdir(parents=True)
    for entry in sorted(folder.iterdir()) if folder.is_dir() else []:
        if entry.name in replaced:
            continue
        if entry.is_symlink():
            os.symlink(os.readlink(entry), new / entry.name)
        elif entry.is_dir():
            shutil.copytree(entry, new / entry.name, symlinks=True, copy_function=_link_or_copy)
            for sub in [new / entry.name, *(p for p in (new / entry.name).rglob("*") if p.is_dir() and not p.is_symlink())]:
                fsync_path(sub)  # the new folders' entries (the files themselves were on disk already)
        else:
            _link_or_copy(entry, new / entry.name)
    return new


def _link_or_copy(src: str | Path, dst: str | Path) -> None:
    try:
        os.link(src, dst)
    except OSError:  # a file system without hard links
        shutil.copy2(src, dst)


def _swap_in(new: Path, folder: Path) -> None:
    """Rename the complete, synced ``new`` to ``folder``, the old ``folder`` out of the way first."""
    fsync_path(new)
    if folder.exists():
        os.rename(folder, _siblings(folder)[1])
    os.rename(new, folder)
    fsync_path(folder.parent)
    shutil.rmtree(_siblings(folder)[1], ignore_errors=True)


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


def weights_header(weights: Path) -> dict[str, tuple[int, ...]]:
    """The tensor shapes the header of the safetensors file ``weights`` lists, read without its data;
    ValueError for a file over ``MAX_WEIGHTS_BYTES`` or one that is not safetensors."""
    size = weights.stat().st_size
    if size > MAX_WEIGHTS_BYTES:
        raise ValueError(f"{weights} holds {size:,} bytes, more than the {MAX_WEIGHTS_BYTES:,} a checkpoint may hold")
    try:
        with safe_open(str(weights), framework="pt") as f:
            return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as error:
        raise ValueError(f"{weights} is not a readable safetensors file ({error}); truncated or not safetensors?") from error


def read_weights(weights: Path) -> dict[str, torch.Tensor]:
    """The tensors of ``weights`` (its header already checked by ``weights_header``)."""
    try:
        return load_file(str(weights))
    except (SafetensorError, OSError, ValueError) as error:
        raise ValueError(f"{weights} is not a readable safetensors file ({error}); truncated or not safetensors?") from error


def load_checkpoint(folder: str | Path) -> tuple[TMSPModel, dict[str, Any]]:
    """(model in eval mode, metadata). Clear errors for missing, truncated, foreign or mismatched files."""
    folder = pair_folder(folder)
    weights, meta_path = folder / WEIGHTS, folder / META
    for p in (weights, meta_path):
        if not p.is_file():
            raise FileNotFoundError(f"checkpoint file {p} is missing (expected {WEIGHTS} and {META} in {folder})")
    meta = read_versioned_json(meta_path, CHECKPOINT_VERSION, "checkpoint")
    cfg: ModelConfig = model_config_from_dict(meta["model"])
    shapes = weights_header(weights)
    with torch.device("meta"):  # shapes only: a config its weights do not match never allocates its model
        expected = {k: tuple(v.shape) for k, v in TMSPModel(cfg).state_dict().items()}
    missing, unexpected = set(expected) - set(shapes), set(shapes) - set(expected)
    wrong = [k for k in set(expected) & set(shapes) if expected[k] != shapes[k]]
    if missing or unexpected or wrong:
        raise ValueError(
            f"{weights} does not match its config: missing {sorted(missing)[:5]}, unexpected "
            f"{sorted(unexpected)[:5]}, wrong shapes {sorted(wrong)[:5]}"
        )
    model = TMSPModel(cfg)
    model.load_state_dict(read_weights(weights))
    model.eval()
    return model, meta


def state_dicts_equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    """Whether two state dicts have the same keys and exactly equal tensors."""
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
