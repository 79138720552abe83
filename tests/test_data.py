from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from tests.test_storage import make_scenes
from tmsp import validate_shard
from tmsp.data import TMSPDataset, collate_padded
from tmsp.storage import file_sha256, read_shard, write_shard
from tmsp.validate_shard import SHARD_PATTERN

TRAIN = "train-0000000-0000002.h5"  # 3 scenes of 4 samples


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


def edit_manifest(root: Path, change) -> None:
    manifest = json.loads((root / "manifest.json").read_text())
    change(manifest)
    (root / "manifest.json").write_text(json.dumps(manifest))


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def add_checksums(root: Path) -> dict[str, str]:
    """Record every listed shard's SHA-256 in the manifest, as the collector does; returns them."""
    checksums = {n: sha256(root / n) for n in json.loads((root / "manifest.json").read_text())["shards"]}
    edit_manifest(root, lambda m: m.update(shard_sha256=checksums))
    return checksums


def flip_pixel_byte(path: Path, index: int = 100) -> None:
    """Invert one byte of the raw pixel data of ``frames``: the file stays a readable, valid shard."""
    with h5py.File(path, "r") as f:
        assert f["frames"].chunks is None  # contiguous: its bytes lie in one run from get_offset()
        offset = f["frames"].id.get_offset() + index
    with open(path, "r+b") as f:
        f.seek(offset)
        byte = f.read(1)[0]
        f.seek(offset)
        f.write(bytes([byte ^ 0xFF]))


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("built")
    make_dataset(root)
    return root


@pytest.fixture
def data(built, tmp_path) -> Path:
    """A fresh copy of a dataset that reads, to damage."""
    return Path(shutil.copytree(built, tmp_path / "ds"))


def refusal(root: Path, split: str = "train") -> str:
    with pytest.raises(ValueError) as error:
        TMSPDataset(root, split)
    return str(error.value)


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


# ----- names from the manifest -----------------------------------------------------------------
@pytest.mark.parametrize("name", [f"../{TRAIN}", f"/tmp/{TRAIN}", f"sub/{TRAIN}", "train-..h5", "train-a\\b.h5",
                                  f"{TRAIN}.tmp", "train-.h5", "dev-0000000-0000002.h5"])
def test_a_shard_name_that_is_not_a_plain_shard_file_name_is_refused(data, name):
    edit_manifest(data, lambda m: m["shards"].__setitem__(0, name))
    assert refusal(data) == (
        f"{data / 'manifest.json'} is not a manifest this code reads: manifest.json: 'shards' holds a name that "
        f"is not a shard's (expected {SHARD_PATTERN}, got {name}) (scripts/validate_dataset.py --data {data} "
        f"reports every problem)")


def test_a_manifest_nested_too_deeply_is_refused_as_not_json(data):
    (data / "manifest.json").write_text("[" * 200_000 + "]" * 200_000)
    assert refusal(data) == (f"{data / 'manifest.json'} is not a manifest this code reads: manifest.json: not "
                             f"valid JSON (expected a JSON object, got nested too deeply) "
                             f"(scripts/validate_dataset.py --data {data} reports every problem)")


def test_a_shard_that_is_a_symlink_out_of_the_folder_is_refused(data, tmp_path):
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (data / TRAIN).rename(outside / TRAIN)
    (data / TRAIN).symlink_to(outside / TRAIN)
    assert refusal(data) == (f"{data}: shard '{TRAIN}' resolves to {(outside / TRAIN).resolve()}, outside the "
                             f"dataset folder (a symlink out?): a dataset reads only its own files")
    (data / "store").mkdir()  # a symlink to a file inside the folder is read
    (outside / TRAIN).rename(data / "store" / TRAIN)
    (data / TRAIN).unlink()
    (data / TRAIN).symlink_to(data / "store" / TRAIN)
    assert len(TMSPDataset(data, "train")) == 12


# ----- recorded checksums ------------------------------------------------------------------------
def test_a_shard_changed_after_it_was_written_is_refused_naming_both_hashes(data, monkeypatch):
    checksums = add_checksums(data)
    hashed = []
    monkeypatch.setattr(validate_shard, "file_sha256", lambda p: hashed.append(Path(p).name) or file_sha256(p))
    assert len(TMSPDataset(data, "train")) == 12 and hashed == [TRAIN]  # each shard of the split once
    flip_pixel_byte(data / TRAIN)
    assert refusal(data) == (
        f"{data / TRAIN}: SHA-256 differs from the one manifest.json records (expected {checksums[TRAIN]}, got "
        f"{sha256(data / TRAIN)}): the file changed after it was written (a flipped byte, a copy cut short, "
        f"another file in its place); restore it or collect it again")
    assert len(TMSPDataset(data, "val")) == 4  # the split's other shards are unchanged


def test_a_shard_without_a_recorded_checksum_is_read_unverified(data):
    """The limit: without a recorded SHA-256 a flipped pixel byte is read as it is."""
    before = read_shard(data / TRAIN)
    flip_pixel_byte(data / TRAIN)
    ds = TMSPDataset(data, "train")
    assert sum(int(np.count_nonzero(a.frame != b.frame)) for a, b in zip(before, ds.scenes)) == 1


def test_a_malformed_recorded_checksum_is_refused(data):
    edit_manifest(data, lambda m: m.update(shard_sha256={TRAIN: "abc"}))
    assert refusal(data) == (
        f"{data / 'manifest.json'} is not a manifest this code reads: manifest.json: 'shard_sha256' holds values "
        f"that are not SHA-256 hex digests (expected 64 lowercase hex digits, got 1, e.g. {TRAIN}: 'abc') "
        f"(scripts/validate_dataset.py --data {data} reports every problem)")


# ----- what the reader slices by -----------------------------------------------------------------
def replace_array(path: Path, key: str, change) -> None:
    """Replace ``path``'s dataset ``key`` by ``change(its values)``, strings kept strings."""
    with h5py.File(path, "a") as f:
        values, dtype = f[key][()], f[key].dtype
        del f[key]
        f.create_dataset(key, data=change(values.copy()), dtype=dtype)


def shifted(values: np.ndarray, i: int, by: int) -> np.ndarray:
    values[i] += by
    return values


# {rows}: the rows of TRAIN's flat arrays, {last}: its second-to-last offset
LAYOUT_CASES = [
    ("planned_offsets", lambda a: shifted(a, -1, 5),
     "planned_offsets do not cut planned ({rows} rows) into 12 samples of T >= 1 (expected 0 = offsets[0] < ... < "
     "offsets[-1] = {rows}, got 13 offsets from [0] to [{rows_5}])"),
    ("planned_offsets", lambda a: shifted(a, 1, int(a[2] - a[1]) + 1),
     "planned_offsets do not cut planned ({rows} rows) into 12 samples of T >= 1 (expected 0 = offsets[0] < ... < "
     "offsets[-1] = {rows}, got 13 offsets from [0] to [{rows}])"),
    ("actions_offsets", lambda a: a[:-1],
     "actions_offsets do not cut actions ({rows} rows) into 12 samples of T >= 1 (expected 0 = offsets[0] < ... < "
     "offsets[-1] = {rows}, got 12 offsets from [0] to [{last}])"),
    ("executed_offsets", lambda a: shifted(a, 1, -1) if a[1] > 1 else shifted(a, 1, 1),
     "executed lengths differ from planned's (executed_offsets != planned_offsets)"),
    ("scene_index", lambda a: shifted(a, -1, 1), "scene_index is not sorted scene numbers (expected non-decreasing in "
     "[0, 3), got range [0, 3])"),
    ("scene_index", lambda a: shifted(a, 0, -1), "scene_index is not sorted scene numbers (expected non-decreasing in "
     "[0, 3), got range [-1, 2])"),
    ("scene_index", lambda a: a[::-1], "scene_index is not sorted scene numbers (expected non-decreasing in "
     "[0, 3), got range [0, 2])"),
    ("instruction", lambda a: a[:2], "instruction holds 2 rows, expected one per scene (3)"),
    ("extrinsics", lambda a: np.concatenate([a, a[:1]]), "extrinsics holds 4 rows, expected one per scene (3)"),
    ("mode", lambda a: a[:11], "mode holds 11 rows, expected one per sample (12)"),
    ("candidate", lambda a: a[0], "not a readable shard (Attempt to take len() of scalar dataset)"),
]


@pytest.mark.parametrize(("key", "change", "what"), LAYOUT_CASES)
def test_offsets_scene_numbers_and_row_counts_are_checked_before_anything_is_sliced(data, key, change, what):
    path = data / TRAIN
    with h5py.File(path, "r") as f:
        rows = len(f["planned"])
        last = f["actions_offsets"][-2]
    replace_array(path, key, change)
    want = f"{path}: " + what.format(rows=rows, rows_5=rows + 5, last=last)
    assert refusal(data) == want
    with pytest.raises(ValueError) as error:
        read_shard(path)
    assert str(error.value) == want
