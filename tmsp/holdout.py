"""A validation split for a dataset that has none (a filter's decision log writes every sample to
train): whole episodes of its train split are held out, chosen by a hash of (env id, episode seed),
so the choice depends on the episode alone and stays the same as the log grows. Held out is the
episode whose SHA-256 of ``"ENV_ID/SEED"`` is 0 modulo ``HOLDOUT_EVERY`` (about one in ten). A
collected dataset's scenes have no episode seed: each scene is its own episode, keyed by its seed.
Episodes reset without a seed share the key seed -1, so they are held out together or not at all.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch

from tmsp.data import load_manifest
from tmsp.features import select_samples
from tmsp.storage import shard_episodes

HOLDOUT_EVERY = 10


def is_held_out(env_id: str, episode_seed: int) -> bool:
    """Whether the episode (env id, reset seed) goes to validation."""
    digest = hashlib.sha256(f"{env_id}/{int(episode_seed)}".encode()).digest()
    return int.from_bytes(digest[:8], "big") % HOLDOUT_EVERY == 0


def split_samples(root: str | Path, split: str) -> int:
    """Samples the manifest of ``root`` announces for ``split`` (0 when it lists none)."""
    return int((load_manifest(root)["splits"].get(split) or {}).get("samples", 0))


def needs_holdout(root: str | Path) -> bool:
    """Whether ``root`` has training samples and no validation split (then episodes are held out)."""
    return split_samples(root, "val") == 0 and split_samples(root, "train") > 0


def held_out_scenes(root: str | Path, split: str = "train") -> np.ndarray:
    """(scenes,) bool: which scenes of ``split`` (in feature order: shards, then scenes) are held out."""
    manifest = load_manifest(root)
    return np.array([is_held_out(env_id, seed) for name in manifest["shards"] if name.startswith(split + "-")
                     for env_id, seed in shard_episodes(Path(root) / name)], dtype=bool)


def episode_part(feats: dict, root: str | Path, held_out: bool) -> dict:
    """The samples of a train split's features whose episode is (``held_out``) or is not held out;
    ValueError when that part is empty (too few episodes to hold one out, or to keep one)."""
    mask = torch.from_numpy(held_out_scenes(root))[feats["tensors"]["scene"]]
    idx = torch.nonzero(mask if held_out else ~mask).reshape(-1)
    if len(idx) == 0:
        part = "validation" if held_out else "training"
        raise ValueError(f"{root} has no val split and none of its episodes falls in the {part} part of the "
                         f"per-episode hold-out (tmsp.holdout: one episode in {HOLDOUT_EVERY}); log more "
                         f"episodes, or give a dataset with a val split")
    return select_samples(feats, idx)
