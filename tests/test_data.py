from __future__ import annotations

import json

import numpy as np
import pytest

from tests.test_storage import make_scenes
from tmsp.data import TMSPDataset, collate_padded
from tmsp.storage import write_shard


def make_dataset(root, frame_size=16, seed=0, k=4):
    rng = np.random.default_rng(seed)
    counts = {}
    shards = []
    for split, n in (("train", 3), ("val", 1), ("test", 1)):
        scenes = make_scenes(rng, n_scenes=n, k=k, frame_size=frame_size)
        for scene in scenes:  # every scene its own seed, as in a real collection
            scene.seed = 100 + sum(c["scenes"] for c in counts.values()) + scenes.index(scene)
        name = f"{split}-0000000-000000{n - 1}.h5"
        write_shard(root / name, scenes)
        shards.append(name)
        counts[split] = {"samples": k * n, "scenes": n}
    (root / "manifest.json").write_text(json.dumps({"shards": shards, "splits": counts}))


def test_dataset_items_and_collate(tmp_path):
    make_dataset(tmp_path)
    ds = TMSPDataset(tmp_path, "train")
    assert len(ds) == 12
    item = ds[5]
    assert item["image"].dtype == np.uint8 and item["image"].shape == (16, 16, 3)
    assert item["trajectory"].dtype == np.float32 and item["trajectory"].shape[1] == 8
    assert isinstance(item["instruction"], str) and item["label"] in (0.0, 1.0)
    batch = collate_padded([ds[i] for i in range(4)])
    lengths = [len(ds[i]["trajectory"]) for i in range(4)]
    assert batch["trajectory"].shape == (4, max(lengths), 8)
    assert batch["mask"].sum(1).tolist() == lengths
    assert len(TMSPDataset(tmp_path, "test")) == 4


def test_dataset_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="manifest.json"):
        TMSPDataset(tmp_path, "train")
    make_dataset(tmp_path)
    with pytest.raises(ValueError, match="split must be one of"):
        TMSPDataset(tmp_path, "dev")
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["splits"]["train"]["samples"] = 13
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="announces 13"):
        TMSPDataset(tmp_path, "train")
