"""Collection planning, configuration and the manifest (no simulator)."""

from __future__ import annotations

import hashlib
import json
import os
import socket
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

import tmsp_gym.collect as collect
import tmsp_gym.collect_manifest as collect_manifest
from agents.factories import CandidateSlotsFactory, LeadInFactory
from scripts.collect_dataset import parse_args, policies_for
from tests.script_output import last_line
from tests.test_storage import make_scenes
from tmsp.storage import write_shard
from tmsp.validate import validate_dataset
from tmsp_gym.camera import CameraJitter
from tmsp_gym.collect import PRESETS, CollectConfig, plan_shards, write_manifest
from tmsp_gym.sim import DatasetEnvs


def test_paper_preset_has_the_papers_sizes(tmp_path):
    cfg = CollectConfig(out=str(tmp_path), **PRESETS["paper"])
    k = len(cfg.candidates)
    assert [n * k for n in cfg.split_scenes] == [11915, 1000, 1000]
    assert cfg.num_scenes * k == 13915


def test_shards_cover_every_scene_once_and_never_cross_a_split(tmp_path):
    cfg = CollectConfig(out=str(tmp_path), split_scenes=(45, 7, 8), scenes_per_shard=10)
    jobs = plan_shards(cfg)
    covered = [i for j in jobs for i in range(j.first, j.first + j.count)]
    assert covered == list(range(60))
    bounds = {"train": range(0, 45), "val": range(45, 52), "test": range(52, 60)}
    for j in jobs:
        assert j.first in bounds[j.split] and j.first + j.count - 1 in bounds[j.split]
        assert j.path.endswith(f"{j.split}-{j.first:07d}-{j.first + j.count - 1:07d}.h5")


def test_machine_shards_partition_the_jobs(tmp_path):
    base = dict(out=str(tmp_path), split_scenes=(30, 5, 5), scenes_per_shard=4)
    everything = {j.path for j in plan_shards(CollectConfig(**base))}
    parts = [
        {j.path for j in plan_shards(CollectConfig(**base))[i::3]} for i in range(3)
    ]
    assert set().union(*parts) == everything and sum(len(p) for p in parts) == len(everything)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(split_scenes=(0, 0, 0)), "split_scenes"),
        (dict(candidates=()), "candidates"),
        (dict(workers=0), "workers"),
        (dict(shard_index=3, num_shards=3), "shard"),
        (dict(env_ids=()), "env_ids"),
        (dict(lead_in=""), "lead_in None or one"),
        (dict(splits=("train", "holdout")), "splits must be a non-empty subset"),
    ],
)
def test_bad_config_is_a_clear_error(tmp_path, kwargs, message):
    with pytest.raises(ValueError, match=message):
        CollectConfig(out=str(tmp_path), **kwargs)


def test_cli_parses_scenes_shard_and_candidates(tmp_path):
    cfg = parse_args(["--out", str(tmp_path), "--scenes", "50", "--shard", "1/4", "--candidates", "expert", "noise"])
    assert cfg.split_scenes == (40, 5, 5) and (cfg.shard_index, cfg.num_shards) == (1, 4)
    assert cfg.candidates == ("expert", "noise")
    with pytest.raises(SystemExit):
        parse_args(["--out", str(tmp_path), "--shard", "one"])


def test_cli_parses_camera_jitter_and_the_manifest_records_it(tmp_path, capsys):
    assert parse_args(["--out", str(tmp_path)]).camera_jitter is None  # the fixed camera by default
    cfg = parse_args(["--out", str(tmp_path), "--camera-jitter", "15:20,15:20,0.10:0.13"])
    assert cfg.camera_jitter == CameraJitter(yaw_deg=(15, 20), pitch_deg=(15, 20), shift_m=(0.10, 0.13))
    recorded = write_manifest(cfg)["config"]["camera_jitter"]
    assert json.loads(json.dumps(recorded)) == dict(yaw_deg=[15, 20], pitch_deg=[15, 20], shift_m=[0.10, 0.13])
    with pytest.raises(SystemExit) as exited:
        parse_args(["--out", str(tmp_path), "--camera-jitter", "15,15"])
    assert exited.value.code == 2
    assert "--camera-jitter: camera jitter must be YAW,PITCH,SHIFT" in capsys.readouterr().err


def test_only_the_named_splits_are_collected_and_the_rest_stay_missing(tmp_path, monkeypatch):
    collected = []
    monkeypatch.setattr(collect, "_run_jobs", lambda todo, cfg, policies, on_shard: collected.extend(todo) or [])
    cfg = parse_args(["--out", str(tmp_path), "--scenes", "50", "--scenes-per-shard", "5", "--splits", "val", "test",
                      "--no-progress"])
    summary = collect.collect(cfg, CandidateSlotsFactory(cfg.candidates))
    assert [j.split for j in collected] == ["val", "test"]  # 5 scenes each: one shard per split
    assert len(summary["manifest"]["missing_shards"]) == 10 and not summary["manifest"]["complete"]


def test_cli_parses_lead_in_and_the_manifest_records_it(tmp_path):
    cfg = parse_args(["--out", str(tmp_path), "--scenes", "3", "--lead-in", "bc"])
    assert cfg.lead_in == "bc"
    assert write_manifest(cfg)["lead_in"] == "bc"
    assert policies_for(cfg)[1] == LeadInFactory("bc")
    with pytest.raises(SystemExit):
        parse_args(["--out", str(tmp_path), "--lead-in", "teleport"])
    spec = parse_args(["--out", str(tmp_path), "--policy", "tests.user_policy:make_policy", "--num-candidates", "3",
                       "--lead-in", "tests.user_policy:make_policy"])
    assert spec.policy == "tests.user_policy:make_policy" and spec.candidates == (spec.policy,) * 3
    manifest = write_manifest(spec)
    assert manifest["policy"] == spec.policy and manifest["lead_in"] == spec.policy
    with pytest.raises(SystemExit):  # the slots are the project's, not a user policy's
        parse_args(["--out", str(tmp_path), "--policy", "tests.user_policy:make_policy", "--candidates", "expert"])


def test_a_lead_in_dataset_is_refused_where_a_reset_must_rebuild_its_scenes(tmp_path):
    (tmp_path / "plain").mkdir()
    manifest = write_manifest(CollectConfig(out=str(tmp_path), lead_in="noisy_expert"))
    with pytest.raises(ValueError, match="'noisy_expert' lead-in chunk"):
        DatasetEnvs(manifest)
    DatasetEnvs(write_manifest(CollectConfig(out=str(tmp_path / "plain"))))  # no lead-in: fine (no env made yet)


@pytest.mark.parametrize("scenes, split", [(1, (1, 0, 0)), (2, (2, 0, 0)), (3, (1, 1, 1)), (25, (21, 2, 2))])
def test_cli_splits_small_scene_counts(tmp_path, scenes, split):
    assert parse_args(["--out", str(tmp_path), "--scenes", str(scenes)]).split_scenes == split


def test_cli_refuses_no_scenes_and_names_bc_slots(tmp_path, capsys):
    with pytest.raises(SystemExit):
        parse_args(["--out", str(tmp_path), "--scenes", "0"])
    assert "--scenes must be >= 1, got 0" in capsys.readouterr().err
    cfg = parse_args(["--out", str(tmp_path), "--candidates", "bc", "bc_sample", "--bc-checkpoint", "x"])
    assert cfg.candidates == ("bc", "bc_sample") and cfg.policy_args["bc_checkpoint"] == "x"
    candidates, lead_in = policies_for(cfg)
    assert candidates == CandidateSlotsFactory(("bc", "bc_sample"), "x") and lead_in is None
    with pytest.raises(ValueError, match="bc_sample"):
        parse_args(["--out", str(tmp_path), "--candidates", "bc_greedy"])


def fake_scenes(job: collect.ShardJob, rng: np.random.Generator) -> list:
    scenes = make_scenes(rng, n_scenes=job.count, k=4, frame_size=16)
    for i, scene in enumerate(scenes):
        scene.seed = job.first + i  # unique, as the collector's
    return scenes


def write_fake_shard(job: collect.ShardJob, rng: np.random.Generator) -> None:
    write_shard(job.path, fake_scenes(job, rng), dict(split=job.split, first=job.first, count=job.count))


def test_manifest_records_each_shards_sha256_hashing_each_once(tmp_path, monkeypatch):
    real_sha256, hashed = collect_manifest.file_sha256, []
    monkeypatch.setattr(collect_manifest, "file_sha256", lambda path: hashed.append(Path(path).name) or real_sha256(path))
    cfg = CollectConfig(out=str(tmp_path), split_scenes=(2, 1, 1), scenes_per_shard=1, camera_size=16,
                        candidates=("expert", "noise", "failure", "failure"))
    jobs, rng = plan_shards(cfg), np.random.default_rng(0)
    for job in jobs[:-1]:  # a collection killed before its last shard
        write_fake_shard(job, rng)
    first = write_manifest(cfg)
    assert not first["complete"] and len(first["shard_sha256"]) == 3
    write_fake_shard(jobs[-1], rng)  # the resumed run's shard, then a manifest after it and at the end
    write_manifest(cfg)
    resumed = write_manifest(cfg)
    names = [Path(j.path).name for j in jobs]
    assert resumed["shard_sha256"] == {n: hashlib.sha256((tmp_path / n).read_bytes()).hexdigest() for n in names}
    assert sorted(hashed) == sorted(names)  # each shard hashed once, when first seen complete
    (tmp_path / "manifest.json").unlink()
    assert write_manifest(cfg) == resumed  # the same as one written in one go
    assert validate_dataset(tmp_path)["ok"]


def test_a_shard_changed_on_disk_keeps_its_written_checksum(tmp_path):
    cfg = CollectConfig(out=str(tmp_path), split_scenes=(1, 1, 0), scenes_per_shard=1, camera_size=16,
                        candidates=("expert", "noise", "failure", "failure"))
    rng = np.random.default_rng(1)
    for job in plan_shards(cfg):
        write_fake_shard(job, rng)
    written = write_manifest(cfg)["shard_sha256"]
    val = Path(plan_shards(cfg)[1].path)
    write_fake_shard(plan_shards(cfg)[1], rng)  # replaced by other (valid) contents
    assert write_manifest(cfg)["shard_sha256"] == written  # a resume does not hide the change
    assert [p["message"].split(" (")[0] for p in validate_dataset(tmp_path)["problems"]] == [
        f"{val.name}: SHA-256 differs from the manifest's: the file changed after it was written"]


def test_a_manifest_with_unusable_checksums_is_rehashed(tmp_path):
    cfg = CollectConfig(out=str(tmp_path), split_scenes=(1, 0, 0), camera_size=16)
    write_fake_shard(plan_shards(cfg)[0], np.random.default_rng(2))
    name = Path(plan_shards(cfg)[0].path).name
    want = hashlib.sha256((tmp_path / name).read_bytes()).hexdigest()
    for old in ("{not json", json.dumps([1]), json.dumps(dict(shard_sha256="x")), json.dumps(dict(shard_sha256={name: "x"}))):
        (tmp_path / "manifest.json").write_text(old)
        assert write_manifest(cfg)["shard_sha256"] == {name: want}


# ----- one driver per folder, resumes of the same config, retries ------------------------------
TINY = dict(split_scenes=(2, 1, 0), scenes_per_shard=1, camera_size=16, candidates=("expert", "noise", "failure", "failure"),
            progress=False)


def fake_shard(failures: list[str] | None = None, fail_times: int = 0):
    """A stand-in for ``collect.collect_shard`` returning fake scenes (and writing nothing, as a worker);
    raises its first ``fail_times`` calls (recording each call's shard in ``failures``)."""
    rng = np.random.default_rng(3)

    def collect_shard(job, cfg, candidates, lead_in):
        if failures is not None and len(failures) < fail_times:
            failures.append(Path(job.path).name)
            raise RuntimeError(f"the simulator crashed in {Path(job.path).name}")
        return dict(scenes=fake_scenes(job, rng), without_plan=[], timing=dict(scenes=job.count))

    return collect_shard


def test_a_shard_that_raises_once_is_retried_and_the_manifest_is_complete(tmp_path, monkeypatch):
    failures: list[str] = []
    monkeypatch.setattr(collect, "collect_shard", fake_shard(failures, fail_times=1))
    summary = collect.collect(CollectConfig(out=str(tmp_path), **TINY), CandidateSlotsFactory(TINY["candidates"]))
    assert failures == ["train-0000000-0000000.h5"]  # the first shard failed once, then was collected
    assert summary["shards_collected"] == 3 and summary["manifest"]["complete"]
    assert summary["samples_collected"] == 12 and summary["timing"] == dict(scenes=3)
    assert validate_dataset(tmp_path)["ok"]
    assert not (tmp_path / collect.LOCK_NAME).exists()


@pytest.mark.parametrize("fail_times, done", [(2, True), (3, False)])
def test_a_shard_is_collected_again_up_to_retries_times(tmp_path, monkeypatch, fail_times, done):
    failures: list[str] = []
    monkeypatch.setattr(collect, "collect_shard", fake_shard(failures, fail_times=fail_times))
    cfg = CollectConfig(out=str(tmp_path), retries=2, **TINY)
    if done:
        assert collect.collect(cfg, CandidateSlotsFactory(cfg.candidates))["manifest"]["complete"]
    else:
        with pytest.raises(RuntimeError, match="crashed in train-0000000-0000000.h5"):
            collect.collect(cfg, CandidateSlotsFactory(cfg.candidates))
    assert failures == ["train-0000000-0000000.h5"] * fail_times  # 1 try + 2 retries at most


def test_without_retries_a_failed_shard_ends_the_run_with_a_valid_partial_dataset(tmp_path, monkeypatch):
    failures: list[str] = []
    monkeypatch.setattr(collect, "collect_shard", fake_shard(failures, fail_times=1))
    with pytest.raises(RuntimeError, match="crashed in train-0000000"):
        collect.collect(CollectConfig(out=str(tmp_path), retries=0, **TINY), CandidateSlotsFactory(TINY["candidates"]))
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert not manifest["complete"] and len(manifest["missing_shards"]) == 3
    assert not (tmp_path / collect.LOCK_NAME).exists()  # released on the way out
    monkeypatch.setattr(collect, "collect_shard", fake_shard())
    resumed = collect.collect(CollectConfig(out=str(tmp_path), **TINY), CandidateSlotsFactory(TINY["candidates"]))
    assert resumed["manifest"]["complete"]


def test_a_second_driver_on_the_folder_is_refused(tmp_path, monkeypatch):
    from tmsp_gym.fanout import LockHeldError, driver_lock

    monkeypatch.setattr(collect, "collect_shard", fake_shard())
    cfg = CollectConfig(out=str(tmp_path), **TINY)
    with driver_lock(tmp_path / collect.LOCK_NAME):  # the first driver, still running, writing a shard
        (tmp_path / "train-0000000-0000000.h5.tmp").write_bytes(b"half a shard")
        before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
        with pytest.raises(LockHeldError, match=f"pid {os.getpid()} on {socket.gethostname()}"):
            collect.collect(cfg, CandidateSlotsFactory(cfg.candidates))
        # Nothing written, nothing removed: the first driver's .tmp and lock are as they were.
        assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    assert collect.collect(cfg, CandidateSlotsFactory(cfg.candidates))["manifest"]["complete"]
    assert not list(tmp_path.glob("*.tmp"))  # the next driver redoes a dead one's shard


def test_the_cli_reports_a_held_lock_as_an_error(tmp_path, capsys):
    from scripts.collect_dataset import main
    from tmsp.cli import run_main
    from tmsp_gym.fanout import driver_lock

    with driver_lock(tmp_path / collect.LOCK_NAME):
        assert run_main(main, ["--out", str(tmp_path), "--scenes", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {tmp_path} is being written by another driver: pid {os.getpid()}")


def test_resuming_with_another_config_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(collect, "collect_shard", fake_shard())
    cfg = CollectConfig(out=str(tmp_path), **{**TINY, "split_scenes": (3, 1, 0)}, splits=("val",))
    collect.collect(cfg, CandidateSlotsFactory(cfg.candidates))  # the val shard only
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    for changed, message in [(dict(seed=1), "seed: 0 there, 1 here"),
                             (dict(settle_steps=5), "settle_steps: 10 there, 5 here"),
                             (dict(split_scenes=(3, 2, 0)), "split_scenes: [3, 1, 0] there, [3, 2, 0] here"),
                             (dict(env_ids=("TMSPPick-v1",)),
                              "env_ids: ['TMSPPick-v1', 'TMSPPlace-v1', 'TMSPPush-v1'] there, ['TMSPPick-v1'] here"),
                             (dict(candidates=("expert", "expert", "failure", "failure")),
                              "candidates: ['expert', 'noise', 'failure', 'failure'] there, "
                              "['expert', 'expert', 'failure', 'failure'] here")]:
        other = CollectConfig(**{**asdict(cfg), **changed})
        with pytest.raises(ValueError) as refused:
            collect.collect(other, CandidateSlotsFactory(other.candidates))
        assert f"collected with another config ({message}): resuming would mix two datasets" in str(refused.value)
        assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # refused before writing
    # How a run goes is not what it collects: other workers, retries, splits and shard of n resume
    # (shard 0 of 3 is train-0 and the val shard already there: one shard to collect, in this process).
    same = CollectConfig(**{**asdict(cfg), "workers": 2, "retries": 0, "splits": ("train", "val"),
                            "shard_index": 0, "num_shards": 3})
    summary = collect.collect(same, CandidateSlotsFactory(cfg.candidates))
    assert (summary["shards_collected"], summary["shards_skipped"]) == (1, 1)


def test_a_manifest_without_a_config_is_refused_on_resume(tmp_path):
    (tmp_path / "manifest.json").write_text(json.dumps(dict(format="tmsp-shards")))
    cfg = CollectConfig(out=str(tmp_path), **TINY)
    with pytest.raises(ValueError, match="records no collection config"):
        collect.check_resumable(cfg)


@pytest.mark.parametrize("kwargs, message", [
    (dict(backend="dask"), "backend must be one of"),
    (dict(address="auto"), "an address needs backend ray"),
    (dict(retries=-1), "retries >= 0"),
])
def test_bad_run_options_are_a_clear_error(tmp_path, kwargs, message):
    with pytest.raises(ValueError, match=message):
        CollectConfig(out=str(tmp_path), **kwargs)


def test_cli_parses_backend_address_and_retries(tmp_path):
    cfg = parse_args(["--out", str(tmp_path), "--backend", "ray", "--address", "auto", "--retries", "1", "--workers", "3"])
    assert (cfg.backend, cfg.address, cfg.retries, cfg.workers) == ("ray", "auto", 1, 3)
    assert parse_args(["--out", str(tmp_path)]).backend == "local"


def test_the_cli_ends_with_one_summary_line(tmp_path, monkeypatch, capsys):
    from scripts.collect_dataset import main

    monkeypatch.setattr(collect, "collect_shard", fake_shard())
    assert main(["--out", str(tmp_path), "--scenes", "10", "--scenes-per-shard", "4", "--camera-size", "16",
                 "--no-progress"]) == 0
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    n = {s: manifest["splits"][s]["samples"] for s in ("train", "val", "test")}
    assert n == dict(train=32, val=4, test=4)  # 10 scenes split 8/1/1, 4 candidates each
    assert last_line(capsys.readouterr().out) == (  # 18 of the fake labels (drawn with seed 3) are successes
        "collected 40 samples in 4 shards (0 already done); success 0.45; "
        f"dataset: train {n['train']}, val {n['val']}, test {n['test']}; complete=True")
