"""A torch Dataset over a collected TMSP dataset folder (``manifest.json`` + HDF5 shards).

Nothing read is trusted: the manifest is checked as the validator checks it (shard names are
plain ``SPLIT-NAME.h5`` file names), a shard that resolves outside the folder (a symlink out) is
refused, a shard whose SHA-256 the manifest records is hashed and compared before it is read, and
every shard's offsets and scene numbers are checked before anything is sliced by them
(``tmsp.storage.check_shard``). A shard without a recorded SHA-256 is read unverified.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from tmsp.storage import SceneRecord, outside_folder, read_shard
from tmsp.validate import load_manifest_checked, recorded_checksums
from tmsp.validate_shard import check_checksum, split_of

SPLITS = ("train", "val", "test")


def manifest_hash(root: str | Path) -> str:
    """SHA-256 of the dataset's manifest.json bytes, to tie a checkpoint or a label file to its data."""
    return hashlib.sha256((Path(root) / "manifest.json").read_bytes()).hexdigest()


def load_manifest(root: str | Path) -> dict[str, Any]:
    """The dataset folder's parsed manifest.json: FileNotFoundError if it is missing, ValueError
    naming the problems if it is malformed (``tmsp.validate.load_manifest_checked``)."""
    path = Path(root) / "manifest.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: is {root} a dataset folder written by collect_dataset.py?")
    manifest, problems = load_manifest_checked(Path(root))
    if manifest is None or problems:
        listed = "; ".join(str(p) for p in problems[:3]) + (f"; and {len(problems) - 3} more" if len(problems) > 3 else "")
        raise ValueError(f"{path} is not a manifest this code reads: {listed} "
                         f"(scripts/validate_dataset.py --data {root} reports every problem)")
    return manifest


def shard_path(root: Path, name: str) -> Path:
    """``root/name`` for a shard name the manifest lists; ValueError where it resolves outside ``root``."""
    target = outside_folder(root, name)
    if target is not None:
        raise ValueError(f"{root}: shard {name!r} resolves to {target}, outside the dataset folder "
                         f"(a symlink out?): a dataset reads only its own files")
    return root / name


def verify_sha256(path: Path, expected: str) -> None:
    """ValueError unless ``path`` hashes to ``expected``, the SHA-256 the manifest records for it."""
    got, changed = check_checksum(path, expected)
    if changed:
        raise ValueError(f"{path}: SHA-256 differs from the one manifest.json records (expected {expected}, "
                         f"got {got}): the file changed after it was written (a flipped byte, a copy cut short, "
                         f"another file in its place); restore it or collect it again")


def read_dataset_shard(root: Path, manifest: dict[str, Any], name: str) -> list[SceneRecord]:
    """The scenes of shard ``name`` of the dataset at ``root``: refused where it resolves outside the
    folder, hashed first where ``manifest`` records its SHA-256, its layout checked as it is read."""
    path = shard_path(root, name)
    expected = recorded_checksums(manifest).get(name)
    if expected is not None:
        verify_sha256(path, expected)
    return read_shard(path)


class TMSPDataset(Dataset):
    """Samples of one split, held in memory (frames are stored once per scene).

    Each item is a dict: ``image`` uint8 (H, W, 3), ``instruction`` str, ``trajectory`` float32 (T, 8)
    (planned), ``executed`` float32 (T, 8), ``label`` float32 scalar (1 = success), ``mode`` str,
    ``family`` str, ``env_id`` str, ``seed`` int, ``intrinsics`` (3, 3), ``extrinsics`` (3, 4), and
    ``start_image``: the episode's start frame a filter's decision log keeps (None in collected data).
    T varies between samples; ``collate_padded`` batches them with a mask.
    """

    def __init__(self, root: str | Path, split: str = "train"):
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        self.root = Path(root)
        self.manifest = load_manifest(root)
        self.scenes: list[SceneRecord] = []
        self.index: list[tuple[int, int]] = []  # (scene, sample) per item
        for name in self.manifest["shards"]:
            if split_of(name) != split:
                continue
            for scene in read_dataset_shard(self.root, self.manifest, name):
                for j in range(len(scene.samples)):
                    self.index.append((len(self.scenes), j))
                self.scenes.append(scene)
        expected = self.manifest["splits"][split].get("samples", 0)
        if len(self.index) != expected:
            raise ValueError(f"{split}: manifest announces {expected} samples, shards hold {len(self.index)}")

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict[str, Any]:
        scene_i, sample_i = self.index[i]
        scene = self.scenes[scene_i]
        s = scene.samples[sample_i]
        return dict(
            image=scene.frame,
            instruction=scene.instruction,
            trajectory=s.planned,
            executed=s.executed,
            label=np.float32(s.label),
            mode=s.mode,
            family=scene.family,
            env_id=scene.env_id,
            seed=scene.seed,
            intrinsics=scene.intrinsics,
            extrinsics=scene.extrinsics,
            start_image=scene.start_frame,
        )

    def labels(self) -> np.ndarray:
        """(N,) bool success labels of the split, in dataset order."""
        return np.array([self.scenes[a].samples[b].label for a, b in self.index], dtype=bool)


def collate_padded(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Batch items: images (B, H, W, 3) uint8, trajectories zero-padded to (B, T_max, 8) with a
    bool mask (B, T_max), labels (B,), strings as lists."""
    t_max = max(len(it["trajectory"]) for it in items)
    traj = torch.zeros(len(items), t_max, 8)
    mask = torch.zeros(len(items), t_max, dtype=torch.bool)
    for b, it in enumerate(items):
        n = len(it["trajectory"])
        traj[b, :n] = torch.from_numpy(np.asarray(it["trajectory"]))
        mask[b, :n] = True
    return dict(
        image=torch.from_numpy(np.stack([it["image"] for it in items])),
        instruction=[it["instruction"] for it in items],
        trajectory=traj,
        mask=mask,
        label=torch.tensor([it["label"] for it in items]),
        mode=[it["mode"] for it in items],
        family=[it["family"] for it in items],
    )
