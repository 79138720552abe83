"""The filters' decision log on fake envs and predictors: exactly what is written, when, and where not."""

from __future__ import annotations

import json

import numpy as np
import pytest

import tmsp.storage
from tests.fakes import (
    FakeAdapter,
    FakeBatchedAdapter,
    FakeBatchedEnv,
    FakeChunkEnv,
    FakePredictor,
    ScriptedProposer,
    chunk,
    fake_frame,
)
from tmsp.storage import SampleRecord, SceneRecord, read_shard, shard_labels, write_shard
from tmsp.validate import validate_dataset
from tmsp_gym import decision_log
from tmsp_gym.batched_filter import TMSPBatchedSafetyFilter
from tmsp_gym.decision_log import MARKER, DecisionLog, LogFolderError, write_log_manifest
from tmsp_gym.filter import TMSPSafetyFilter
from tmsp_gym.filter_core import FilterConfig


def make(log_dir, threshold=0.9, mode="reject", proposer=None, seed=3, **options):
    config = FilterConfig(chunk_len=8, settle_steps=2, log_dir=str(log_dir), **options)
    f = TMSPSafetyFilter(FakeChunkEnv(), FakePredictor(), threshold, mode, config=config, proposer=proposer,
                         adapter=FakeAdapter())
    f.reset(seed=seed)
    return f


def logged(root) -> list[SceneRecord]:
    return [scene for path in sorted(root.glob("*.h5")) for scene in read_shard(path)]


def samples(root) -> list[tuple[str, bool, float, int]]:
    return [(s.mode, s.label, s.p_success, s.candidate) for scene in logged(root) for s in scene.samples]


def test_executed_and_audited_decisions_are_logged_with_the_records_p_and_outcome(tmp_path):
    f = make(tmp_path / "log", audit=True)
    records = [f.step(chunk(p))[4]["tmsp"] for p in (0.95, 0.7, 0.2)]
    assert [r["executed"] for r in records] == [True, False, False]
    assert [r["audit"]["would_succeed"] for r in records] == [[None], [True], [False]]
    f.close()
    assert samples(tmp_path / "log") == [("executed", True, records[0]["p_success"], 0),
                                         ("audited", True, records[1]["p_success"], 0),
                                         ("audited", False, records[2]["p_success"], 0)]
    assert [records[0]["chunk_success"], *[r["audit"]["would_succeed"][0] for r in records[1:]]] == [True, True, False]
    scenes = logged(tmp_path / "log")
    for scene, p in zip(scenes, (0.95, 0.7, 0.2)):
        assert (scene.env_id, scene.family, scene.instruction, scene.episode_seed) == (
            "FakeChunkEnv", "FakeChunkEnv", "do the thing", 3)
        np.testing.assert_array_equal(scene.frame, fake_frame())
        np.testing.assert_array_equal(scene.start_frame, fake_frame())
        np.testing.assert_array_equal(scene.samples[0].actions, chunk(p))
        np.testing.assert_array_equal(scene.samples[0].planned, FakeAdapter().trajectory(chunk(p)))
        np.testing.assert_array_equal(scene.intrinsics, np.zeros((3, 3)))  # the fake adapter has no camera
    assert [s.seed for s in scenes] == [0, 1, 2]  # decision ids of run 0
    report = validate_dataset(tmp_path / "log")
    assert report["ok"], report["problems"]
    manifest = json.loads((tmp_path / "log" / "manifest.json").read_text())
    assert manifest["splits"]["train"] == dict(scenes=3, samples=3, success=2, failure=1)
    assert manifest["per_mode"] == {"audited": {"failure": 1, "success": 1}, "executed": {"success": 1}}
    assert manifest["splits"]["val"] == {} and manifest["splits"]["test"] == {}


def test_rejections_without_audit_have_no_label_and_are_not_written(tmp_path):
    f = make(tmp_path / "log")
    f.step(chunk(0.2))
    f.step(chunk(0.3))
    f.step(chunk(0.95))
    f.close()
    assert samples(tmp_path / "log") == [("executed", True, pytest.approx(0.95), 0)]
    g = make(tmp_path / "none")
    g.step(chunk(0.2))
    g.close()
    assert list((tmp_path / "none").glob("*.h5")) == [] and not (tmp_path / "none" / "manifest.json").exists()


def test_a_replanned_decision_logs_the_executed_candidate_and_the_audited_ones_of_its_scene(tmp_path):
    proposer = ScriptedProposer([chunk(0.6), chunk(0.3), chunk(0.95), chunk(0.1)])
    f = make(tmp_path / "log", mode="replan", proposer=proposer, audit=True, candidates_per_round=2)
    record = f.step(chunk(0.8))[4]["tmsp"]  # round 0: 0.8; round 1: 0.6, 0.3; round 2: 0.95 (runs), 0.1
    assert record["chosen"] == 3 and record["audit"]["would_succeed"] == [True, True, False, None, False]
    f.close()
    scenes = logged(tmp_path / "log")
    assert len(scenes) == 1  # one decision, one frame
    assert samples(tmp_path / "log") == [("audited", True, record["p_candidates"][0], 0),
                                         ("audited", True, record["p_candidates"][1], 1),
                                         ("audited", False, record["p_candidates"][2], 2),
                                         ("executed", True, record["p_candidates"][3], 3),
                                         ("audited", False, record["p_candidates"][4], 4)]


def test_a_shard_is_written_every_log_every_samples_and_close_writes_the_rest(tmp_path):
    f = make(tmp_path / "log", log_every=2)
    f.step(chunk(0.95))
    assert list((tmp_path / "log").glob("*.h5")) == []  # buffered
    f.step(chunk(0.97))
    assert [p.name for p in (tmp_path / "log").glob("*.h5")] == ["train-log-0000-00000.h5"]
    f.step(chunk(0.99))
    report = validate_dataset(tmp_path / "log")  # a kill now loses the third decision only
    assert report["ok"] and report["splits"]["train"]["samples"] == 2
    f.close()
    assert sorted(p.name for p in (tmp_path / "log").glob("*.h5")) == ["train-log-0000-00000.h5",
                                                                       "train-log-0000-00001.h5"]
    assert [s[2] for s in samples(tmp_path / "log")] == pytest.approx([0.95, 0.97, 0.99])
    assert validate_dataset(tmp_path / "log")["splits"]["train"]["samples"] == 3


def test_a_manifest_rewrite_reads_only_the_shards_it_does_not_list(tmp_path, monkeypatch):
    f = make(tmp_path / "log", log_every=1, audit=True)
    for p in (0.95, 0.5, 0.97):
        f.step(chunk(p))
    f.close()
    root = tmp_path / "log"
    kept = json.loads((root / "manifest.json").read_text())
    assert sorted(kept["shard_counts"]) == kept["shards"] and len(kept["shards"]) == 3
    read = []
    monkeypatch.setattr(decision_log, "shard_labels", lambda path: read.append(path.name) or shard_labels(path))
    write_shard(root / "train-log-0000-00003.h5", [SceneRecord(**{**vars(logged(root)[0]), "seed": 7})])
    again = write_log_manifest(root)
    assert read == ["train-log-0000-00003.h5"]  # the listed shards' counts are kept
    (root / "manifest.json").unlink()
    read.clear()
    fresh = write_log_manifest(root)  # no manifest: every shard is read
    assert len(read) == 4
    assert {k: v for k, v in again.items() if k != "git_commit"} == {k: v for k, v in fresh.items() if k != "git_commit"}
    assert fresh["splits"]["train"]["scenes"] == kept["splits"]["train"]["scenes"] + 1
    assert validate_dataset(root)["ok"]


def test_a_write_that_fails_leaves_the_written_shards_and_no_partial_one(tmp_path, monkeypatch):
    f = make(tmp_path / "log", log_every=1)
    f.step(chunk(0.95))

    def killed(*args):
        raise OSError("killed before the rename")

    monkeypatch.setattr(tmsp.storage.os, "replace", killed)
    with pytest.raises(OSError, match="killed"):
        f.step(chunk(0.97))
    monkeypatch.undo()
    assert [p.name for p in (tmp_path / "log").glob("*.h5")] == ["train-log-0000-00000.h5"]
    g = make(tmp_path / "log")  # the next run clears the half-written file and numbers itself after run 0
    assert list((tmp_path / "log").glob("*.tmp")) == [] and g.core.log.run == 1
    g.step(chunk(0.95))
    g.close()
    assert sorted(p.name for p in (tmp_path / "log").glob("*.h5")) == ["train-log-0000-00000.h5",
                                                                       "train-log-0001-00000.h5"]
    report = validate_dataset(tmp_path / "log")
    assert report["ok"], report["problems"]
    assert [s.seed for s in logged(tmp_path / "log")] == [0, 1_000_000_000]


def test_the_batched_filter_logs_each_sub_envs_executed_chunk_as_its_own_decision(tmp_path):
    frames = np.stack([fake_frame(), fake_frame()[::-1], fake_frame()[:, ::-1]])
    config = FilterConfig(chunk_len=6, settle_steps=0, log_dir=str(tmp_path / "log"))
    f = TMSPBatchedSafetyFilter(FakeBatchedEnv(3), FakePredictor(), 0.5, config=config,
                                adapter=FakeBatchedAdapter(3, frames=frames, instructions=["a", "b", "c"]))
    f.reset(seed=[10, 11, 12])
    record = f.step(np.stack([chunk(0.8, 4), chunk(0.2, 4), chunk(0.6, 4)]))[4]["tmsp"]
    assert record["chunk_success"].tolist() == [True, False, True]
    f.close()
    scenes = logged(tmp_path / "log")
    assert [(s.instruction, s.episode_seed) for s in scenes] == [("a", 10), ("c", 12)]
    for scene, i in zip(scenes, (0, 2)):
        np.testing.assert_array_equal(scene.frame, frames[i])
        np.testing.assert_array_equal(scene.start_frame, frames[i])
    assert samples(tmp_path / "log") == [("executed", True, record["p_success"][0], 0),
                                         ("executed", True, record["p_success"][2], 0)]
    assert validate_dataset(tmp_path / "log")["ok"]


def test_a_folder_of_another_kind_is_refused(tmp_path):
    dataset = tmp_path / "dataset"
    dataset.mkdir()
    (dataset / "manifest.json").write_text("{}")
    (dataset / "collect_config.json").write_text("{}")
    with pytest.raises(LogFolderError, match=f"log_dir {dataset} holds a collected dataset"):
        make(dataset)
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(LogFolderError, match=f"log_dir {other} holds other files"):
        DecisionLog(other)
    assert sorted(p.name for p in dataset.iterdir()) == ["collect_config.json", "manifest.json"]  # untouched
    assert [p.name for p in other.iterdir()] == ["notes.txt"]
    mixed = tmp_path / "mixed"
    DecisionLog(mixed)
    (mixed / "train-0000000-0000009.h5").write_text("")
    with pytest.raises(LogFolderError, match=r"also holds \['train-0000000-0000009.h5'\]"):
        DecisionLog(mixed)
    assert (mixed / MARKER).is_file()


@pytest.mark.parametrize("options, message", [
    (dict(log_every=0), "Expect `log_every` >= 1 (an integer), got 0"),
    (dict(log_split="dev"), "Expect `log_split` one of ('train', 'val', 'test'), got 'dev'"),
])
def test_bad_log_options_are_refused(options, message):
    with pytest.raises(ValueError) as refused:
        FilterConfig(log_dir="x", **options)
    assert str(refused.value) == message


def test_shards_without_the_optional_arrays_still_read_and_all_or_none_is_required(tmp_path):
    def scene(**optional):
        sample = SampleRecord(np.zeros((2, 8), np.float32), np.zeros((2, 8), np.float32), np.zeros((2, 2), np.float32),
                              True, "expert", 0, optional.pop("p_success", None))
        return SceneRecord(7, "E", "F", "do", fake_frame(), np.eye(3), np.zeros((3, 4)), [sample], **optional)

    write_shard(tmp_path / "old.h5", [scene()])
    (old,) = read_shard(tmp_path / "old.h5")
    assert (old.start_frame, old.episode_seed, old.samples[0].p_success) == (None, None, None)
    with pytest.raises(ValueError, match="episode_seed: 1 of 2 records"):
        write_shard(tmp_path / "mixed.h5", [scene(episode_seed=1), scene()])
    assert not (tmp_path / "mixed.h5").exists()


def test_writers_open_at_once_claim_their_own_runs(tmp_path):
    first, second = DecisionLog(tmp_path), DecisionLog(tmp_path)  # e.g. two benchmark workers
    assert (first.run, second.run) == (0, 1)
    for log in (second, first):
        log.add(SceneRecord(-1, "E", "F", "do", fake_frame(), np.eye(3), np.zeros((3, 4)), [SampleRecord(
            np.zeros((2, 8), np.float32), np.zeros((2, 8), np.float32), np.zeros((2, 2), np.float32), True, "executed",
            0, 0.5)], start_frame=fake_frame(), episode_seed=4))
        log.close()
    assert sorted(p.name for p in tmp_path.glob("*.h5")) == ["train-log-0000-00000.h5", "train-log-0001-00000.h5"]
    assert validate_dataset(tmp_path)["ok"] and DecisionLog(tmp_path).run == 2


def test_a_writer_claims_its_run_only_while_it_holds_the_folders_lock(tmp_path):
    """Another writer holding the lock (as while it claims a run or writes) makes a new one wait:
    so two writers never read the same run count."""
    import threading

    from tmsp_gym.decision_log import folder_lock

    DecisionLog(tmp_path)  # run 0
    claimed: list[int] = []
    with folder_lock(tmp_path):
        waiting = threading.Thread(target=lambda: claimed.append(DecisionLog(tmp_path).run))
        waiting.start()
        waiting.join(timeout=0.3)
        assert waiting.is_alive() and claimed == []  # blocked on the lock, nothing claimed
        assert json.loads((tmp_path / MARKER).read_text())["runs"] == 1
    waiting.join(timeout=5)
    assert claimed == [1]
