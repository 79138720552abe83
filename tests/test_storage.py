from __future__ import annotations

import hashlib
import json

import h5py
import numpy as np
import pytest

from tmsp import storage
from tmsp.storage import (
    SampleRecord,
    SceneRecord,
    check_shard,
    file_sha256,
    read_shard,
    write_json_atomic,
    write_shard,
)


def make_scenes(rng: np.random.Generator, n_scenes=3, k=4, frame_size=16) -> list[SceneRecord]:
    scenes = []
    for i in range(n_scenes):
        scene = SceneRecord(
            seed=100 + i,
            env_id="TMSPPick-v1",
            family="pick",
            instruction=f"pick up the red cube number {i} — ünïcode ok",
            frame=rng.integers(0, 256, size=(frame_size, frame_size, 3), dtype=np.uint8),
            intrinsics=rng.normal(size=(3, 3)).astype(np.float32),
            extrinsics=rng.normal(size=(3, 4)).astype(np.float32),
        )
        for c in range(k):
            t = int(rng.integers(2, 30))
            scene.samples.append(
                SampleRecord(
                    planned=rng.normal(size=(t, 8)).astype(np.float32),
                    executed=rng.normal(size=(t, 8)).astype(np.float32),
                    actions=rng.normal(size=(t, 7)).astype(np.float32),
                    label=bool(rng.random() < 0.5),
                    mode=["expert", "noise", "truncated"][c % 3],
                    candidate=c,
                )
            )
        scenes.append(scene)
    return scenes


def test_round_trip_is_exact(tmp_path):
    scenes = make_scenes(np.random.default_rng(0))
    path = write_shard(tmp_path / "s.h5", scenes, {"split": "train"})
    assert not (tmp_path / "s.h5.tmp").exists()
    back = read_shard(path)
    assert len(back) == len(scenes)
    for a, b in zip(scenes, back):
        assert (a.seed, a.env_id, a.family, a.instruction) == (b.seed, b.env_id, b.family, b.instruction)
        np.testing.assert_array_equal(a.frame, b.frame)
        np.testing.assert_array_equal(a.intrinsics, b.intrinsics)
        np.testing.assert_array_equal(a.extrinsics, b.extrinsics)
        assert len(a.samples) == len(b.samples)
        for x, y in zip(a.samples, b.samples):
            for key in ("planned", "executed", "actions"):
                np.testing.assert_array_equal(getattr(x, key), getattr(y, key))
            assert (x.label, x.mode, x.candidate) == (y.label, y.mode, y.candidate)
    assert check_shard(path) == 12


def test_incomplete_shard_is_refused(tmp_path):
    path = write_shard(tmp_path / "s.h5", make_scenes(np.random.default_rng(1)))
    with h5py.File(path, "a") as f:
        del f.attrs["complete"]
    with pytest.raises(ValueError, match="incomplete"):
        read_shard(path)


def test_truncated_file_is_refused(tmp_path):
    path = write_shard(tmp_path / "s.h5", make_scenes(np.random.default_rng(2)))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    with pytest.raises(ValueError, match="not a readable shard"):
        check_shard(path)


def test_newer_format_is_refused(tmp_path):
    path = write_shard(tmp_path / "s.h5", make_scenes(np.random.default_rng(3)))
    with h5py.File(path, "a") as f:
        f.attrs["format_version"] = 99
    with pytest.raises(ValueError, match="newer"):
        check_shard(path)


def test_empty_shard_is_refused(tmp_path):
    with pytest.raises(ValueError, match="at least one scene"):
        write_shard(tmp_path / "s.h5", [])


def test_json_is_written_atomically(tmp_path):
    path = write_json_atomic(tmp_path / "m.json", {"a": 1})
    assert path.read_text().strip().startswith("{") and not (tmp_path / "m.json.tmp").exists()


@pytest.mark.parametrize("size", [0, 1, 7, 1000])
def test_file_sha256_streams_blocks_to_the_whole_files_hash(tmp_path, monkeypatch, size):
    monkeypatch.setattr(storage, "HASH_BLOCK", 7)  # many blocks, and a partial last one
    data = np.random.default_rng(size).integers(0, 256, size=size, dtype=np.uint8).tobytes()
    (tmp_path / "f").write_bytes(data)
    assert file_sha256(tmp_path / "f") == hashlib.sha256(data).hexdigest()


def test_json_is_synced_as_a_file_and_then_its_folder_before_and_after_the_rename(tmp_path, monkeypatch):
    import os
    import stat

    from tmsp.storage import write_json_atomic

    synced = []

    def record(fd):
        mode = os.fstat(fd).st_mode
        synced.append(("folder" if stat.S_ISDIR(mode) else "file", (tmp_path / "out.json").exists()))

    monkeypatch.setattr("tmsp.storage.os.fsync", record)
    write_json_atomic(tmp_path / "out.json", {"b": 1, "a": [2]})
    assert synced == [("file", False), ("folder", True)]  # the data before the rename, the rename after
    assert json.loads((tmp_path / "out.json").read_text()) == {"a": [2], "b": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]
