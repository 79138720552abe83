"""The dataset validator: a valid dataset passes; each kind of damage is reported on the right file."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from tests.script_output import last_line
from tests.test_data import add_checksums, edit_manifest, flip_pixel_byte, make_dataset, sha256
from tests.test_storage import make_scenes
from tmsp.storage import read_shard, write_json_atomic, write_shard
from tmsp.validate import record_checksums, validate_dataset

ROOT = Path(__file__).resolve().parents[1]
TRAIN = "train-0000000-0000002.h5"
VAL = "val-0000000-0000000.h5"


@pytest.fixture(scope="module")
def valid(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("valid")
    make_dataset(root, frame_size=16)
    return root


@pytest.fixture
def copy(valid, tmp_path) -> Path:
    """A fresh copy of the valid dataset, to damage."""
    return Path(shutil.copytree(valid, tmp_path / "ds"))


def problems(root: Path) -> list[str]:
    report = validate_dataset(root)
    assert report["ok"] == (not report["problems"])
    return [p["message"] for p in report["problems"]]


def only(root: Path, where: str, what: str) -> str:
    """The validator reports exactly one problem, on ``where``, containing ``what``; returns it."""
    found = problems(root)
    assert len(found) == 1, found
    assert found[0].startswith(f"{where}: ") and what in found[0], found
    return found[0]


def rewrite_shard(path: Path, change) -> None:
    """Rewrite ``path`` with write_shard after ``change(scenes)`` edits its records."""
    scenes = read_shard(path)
    change(scenes)
    write_shard(path, scenes)


def test_valid_dataset_passes_with_counts(valid):
    report = validate_dataset(valid)
    assert report["ok"], report["problems"]
    assert report["splits"]["train"] == dict(scenes=3, samples=12, success=report["splits"]["train"]["success"],
                                             failure=12 - report["splits"]["train"]["success"])
    assert {s["ok"] for s in report["shards"].values()} == {True} and len(report["shards"]) == 3
    assert report["summary"].startswith(f"{valid}: OK") and "12" in report["summary"]


def test_full_manifest_fields_are_checked(copy):
    """The optional fields collect's write_manifest adds: counts per family/mode, completeness, config."""
    report = validate_dataset(copy)
    edit_manifest(copy, lambda m: m.update(
        format="tmsp-shards", format_version=1, complete=True, missing_shards=[],
        per_family={"pick": {"success": sum(s["success"] for s in report["splits"].values()),
                             "failure": sum(s["failure"] for s in report["splits"].values())}},
        env_kwargs=dict(camera_size=16), config=dict(candidates=["expert"] * 4, split_scenes=[3, 1, 1]),
    ))
    assert problems(copy) == []
    edit_manifest(copy, lambda m: m["per_family"]["pick"].update(success=m["per_family"]["pick"]["success"] + 1))
    only(copy, "manifest.json", "per_family pick/success differs")
    edit_manifest(copy, lambda m: m["per_family"]["pick"].update(success=m["per_family"]["pick"]["success"] - 1))
    edit_manifest(copy, lambda m: m["config"].update(candidates=["expert"] * 5))
    assert sum("wrong number of candidates (expected 5, got 4)" in p for p in problems(copy)) == 3
    edit_manifest(copy, lambda m: m.update(config=dict(split_scenes=[4, 1, 1]), env_kwargs=dict(camera_size=32)))
    found = problems(copy)
    assert "manifest.json: train holds fewer scenes than config.split_scenes asks (expected 4, got 3)" in found
    assert f"{TRAIN}: frames has the wrong shape or dtype (expected (3, 32, 32, 3) uint8, got (3, 16, 16, 3) uint8)" in found


def test_flipped_pixel_byte_is_found_by_its_checksum(copy):
    frames = read_shard(copy / TRAIN)
    checksums = add_checksums(copy)
    report = validate_dataset(copy)
    assert report["ok"] and report["checksums"] == dict(recorded=3, verified=3, shards=3)
    assert "checksums: 3 of 3 shards verified" in report["summary"]
    assert report["shards"][TRAIN]["sha256"] == checksums[TRAIN]
    flip_pixel_byte(copy / TRAIN)
    changed = [s.frame for s in read_shard(copy / TRAIN)]  # still a readable shard: only a pixel differs
    assert sum(int(np.count_nonzero(a.frame != b)) for a, b in zip(frames, changed)) == 1
    message = only(copy, TRAIN, "SHA-256 differs from the manifest's: the file changed after it was written")
    assert message.endswith(f"(expected {checksums[TRAIN][:12]}..., got {sha256(copy / TRAIN)[:12]}...)")
    report = validate_dataset(copy)
    assert report["shards"][TRAIN]["ok"] is False and report["shards"][VAL]["ok"] is True


def test_dataset_without_checksums_is_valid_but_unverified(copy):
    report = validate_dataset(copy)
    assert report["ok"] and report["checksums"] == dict(recorded=0, verified=0, shards=3)
    assert "checksums: 0 of 3 shards recorded, 3 not verified" in report["summary"]
    flip_pixel_byte(copy / TRAIN)
    assert problems(copy) == []  # the limit checksums remove: a pixel byte is no invalid value


def test_partly_recorded_checksums_verify_those_recorded(copy):
    checksums = add_checksums(copy)
    edit_manifest(copy, lambda m: m.update(shard_sha256={VAL: checksums[VAL]}))
    flip_pixel_byte(copy / TRAIN)  # not recorded: unseen
    report = validate_dataset(copy)
    assert report["ok"] and report["checksums"] == dict(recorded=1, verified=1, shards=3)
    assert "checksums: 1 of 3 shards recorded, 2 not verified" in report["summary"]


@pytest.mark.parametrize(("change", "what"), [
    (lambda c: c.update({"test-0000009-0000009.h5": c[VAL]}),
     "'shard_sha256' has checksums of shards not in 'shards' (expected listed shards only, "
     "got ['test-0000009-0000009.h5'])"),
    (lambda c: c.update({VAL: c[VAL][:40]}), "'shard_sha256' holds values that are not SHA-256 hex digests"),
    (lambda c: c.update({VAL: c[VAL].upper()}), "(expected 64 lowercase hex digits, got 1, e.g. val-"),
    (lambda c: c.update({VAL: None}), "got 1, e.g. val-0000000-0000000.h5: None)"),
])
def test_malformed_checksum_entries(copy, change, what):
    checksums = add_checksums(copy)
    change(checksums)
    edit_manifest(copy, lambda m: m.update(shard_sha256=checksums))
    only(copy, "manifest.json", what)


def test_checksums_that_are_not_an_object(copy):
    edit_manifest(copy, lambda m: m.update(shard_sha256=["abc"]))
    only(copy, "manifest.json", "'shard_sha256' is not an object (expected {shard name: sha256 hex}, got list)")
    assert validate_dataset(copy)["checksums"]["recorded"] == 0


def test_truncated_shard(copy):
    data = (copy / TRAIN).read_bytes()
    (copy / TRAIN).write_bytes(data[: len(data) // 2])
    message = only(copy, TRAIN, "not a readable HDF5 shard")
    assert "truncated" in message
    report = validate_dataset(copy)
    assert report["shards"][TRAIN]["ok"] is False and report["shards"][VAL]["ok"] is True


def test_flipped_header_bytes(copy):
    with open(copy / VAL, "r+b") as f:
        f.write(b"\xff" * 8)  # the HDF5 signature
    only(copy, VAL, "not a readable HDF5 shard")


def test_flipped_trajectory_bytes_show_as_nan(copy):
    with h5py.File(copy / TRAIN, "r") as f:
        offset = f["executed"].id.get_offset()  # where its raw data lies in the file
    with open(copy / TRAIN, "r+b") as f:
        f.seek(offset + 4 * 10)
        f.write(b"\xff\xff\xff\xff")  # one float32: NaN
    assert only(copy, TRAIN, "executed holds NaN or inf").endswith("(expected finite values, got 1 non-finite)")


def test_incomplete_shard(copy):
    with h5py.File(copy / TRAIN, "a") as f:
        del f.attrs["complete"]
    assert problems(copy) == [f"{TRAIN}: incomplete: no 'complete' mark (written partly?)"]


def test_shard_lacking_a_dataset(copy):
    with h5py.File(copy / VAL, "a") as f:
        del f["mode"]
    only(copy, VAL, "lacks datasets (expected all of write_shard's datasets, got missing ['mode'])")


def test_listed_shard_missing_on_disk(copy):
    (copy / VAL).unlink()
    assert problems(copy) == [f"{VAL}: listed in manifest.json but missing on disk"]
    assert validate_dataset(copy)["shards"][VAL]["ok"] is False


def test_a_shard_that_is_a_symlink_out_of_the_folder_is_reported_and_not_read(copy, tmp_path):
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (copy / TRAIN).rename(outside / TRAIN)
    (copy / TRAIN).symlink_to(outside / TRAIN)
    assert problems(copy) == [f"{TRAIN}: resolves outside the dataset folder (a symlink out?) "
                              f"(expected a file in {copy}, got {(outside / TRAIN).resolve()})"]
    assert "scenes" not in validate_dataset(copy)["shards"][TRAIN]  # never read


def test_stray_shard_and_tmp_file(copy):
    shutil.copy(copy / VAL, copy / "val-0000001-0000001.h5")
    (copy / f"{TRAIN}.tmp").write_bytes(b"partial")
    assert problems(copy) == [
        "val-0000001-0000001.h5: on disk but not listed in manifest.json",
        f"{TRAIN}.tmp: leftover temporary file of an interrupted write",
    ]


def test_shard_listed_as_missing_but_present(copy):
    edit_manifest(copy, lambda m: m.update(missing_shards=[VAL], shards=[n for n in m["shards"] if n != VAL],
                                           splits={**m["splits"], "val": {"samples": 0, "scenes": 0}}))
    assert f"{VAL}: on disk but listed in manifest.json as missing (stale manifest?)" in problems(copy)
    assert any(p.startswith("manifest.json: collection is incomplete") for p in problems(copy))
    # What a killed collection leaves (a shard finished after the last manifest write, the .tmp of the
    # shard it was writing) is not a problem for an incomplete dataset; a resume sorts both out.
    (copy / f"{TRAIN}.tmp").write_bytes(b"partial")
    assert validate_dataset(copy, allow_incomplete=True)["ok"]


def test_wrong_frame_shape(copy):
    def change(scenes):
        for s in scenes:
            s.frame = s.frame[:, :15]

    rewrite_shard(copy / TRAIN, change)
    only(copy, TRAIN, "frames has the wrong shape or dtype (expected (3, 16, 16, 3) uint8, got (3, 16, 15, 3) uint8)")


def test_wrong_frame_dtype(copy):
    with h5py.File(copy / VAL, "a") as f:
        frames = f["frames"][()]
        del f["frames"]
        f["frames"] = frames.astype(np.float32)
    only(copy, VAL, "frames has the wrong shape or dtype (expected (1, 16, 16, 3) uint8, got (1, 16, 16, 3) float32)")


def test_nan_trajectory(copy):
    def change(scenes):
        scenes[1].samples[2].planned[3, 0] = np.nan

    rewrite_shard(copy / TRAIN, change)
    only(copy, TRAIN, "planned holds NaN or inf (expected finite values, got 1 non-finite)")


@pytest.mark.parametrize(("key", "bad", "what"), [
    ("planned", np.zeros((5, 7), np.float32), "planned has the wrong shape or dtype (expected (*, 8) float32, got (5, 7) float32)"),
    ("executed", np.zeros((5, 8), np.float64), "executed has the wrong shape or dtype (expected (*, 8) float32, got (5, 8) float64)"),
    ("label", np.array([0, 2, 1, 0]), "label holds values other than 0 and 1"),
    ("actions_offsets", np.array([0, 3, 8]), "actions_offsets has the wrong shape or dtype (expected (5,) int, got (3,) int64)"),
    ("actions", np.zeros((5, 6), np.float32), "actions has the wrong shape or dtype (expected (*, 7) float32"),
    ("scene_index", np.array([0, 0, 1, 1]), "scene_index is not sorted scene numbers (expected non-decreasing in "
     "[0, 1), got range [0, 1])"),
    ("scene_index", np.array([0, 0, 0, -1]), "scene_index is not sorted scene numbers (expected non-decreasing in "
     "[0, 1), got range [-1, 0])"),
])
def test_wrong_arrays(copy, key, bad, what):
    with h5py.File(copy / VAL, "a") as f:
        del f[key]
        f[key] = bad
    assert any(p.startswith(f"{VAL}: {what}") for p in problems(copy)), problems(copy)


def test_offsets_out_of_order(copy):
    with h5py.File(copy / VAL, "a") as f:
        offsets = f["planned_offsets"][()]
        offsets[2] = offsets[1]  # a sample of T = 0
        f["planned_offsets"][...] = offsets
    assert any(p.startswith(f"{VAL}: planned_offsets do not cut planned") for p in problems(copy))


def test_integer_labels_are_accepted(copy):
    with h5py.File(copy / VAL, "a") as f:
        labels = f["label"][()]
        del f["label"]
        f["label"] = labels.astype(np.int8)
    assert problems(copy) == []


@pytest.mark.parametrize(("split", "key"), [("train", "samples"), ("val", "scenes"), ("test", "success")])
def test_manifest_counts_differ(copy, split, key):
    report = validate_dataset(copy)
    counted = report["splits"][split][key]
    edit_manifest(copy, lambda m: m["splits"][split].update({key: counted + 1}))
    assert problems(copy) == [
        f"manifest.json: splits.{split}.{key} differs from the shards' count (expected {counted + 1}, got {counted})"
    ]


def test_manifest_shape(copy):
    edit_manifest(copy, lambda m: m.update(shards="train.h5"))
    only(copy, "manifest.json", "'shards' is not a list of file names (expected a list of str, got str)")
    edit_manifest(copy, lambda m: m.update(shards=[TRAIN, TRAIN, "dev-0-0.h5"], splits={"dev": {}}))
    found = problems(copy)
    assert any("'shards' repeats shards" in p for p in found)
    assert any("'shards' holds a name that is not a shard's" in p and "dev-0-0.h5" in p for p in found)
    assert any("'splits' names an unknown split" in p for p in found)
    (copy / "manifest.json").write_text("{not json")
    only(copy, "manifest.json", "not valid JSON")
    (copy / "manifest.json").write_text("[" * 200_000 + "]" * 200_000)
    assert problems(copy) == ["manifest.json: not valid JSON (expected a JSON object, got nested too deeply)"]
    (copy / "manifest.json").unlink()
    only(copy, "manifest.json", "missing")


def test_shard_contents_disagree_with_its_name(copy):
    rng = np.random.default_rng(5)
    write_shard(copy / VAL, make_scenes(rng, n_scenes=2, k=4, frame_size=16), {"split": "val", "first": 0, "count": 2})
    found = problems(copy)
    assert f"{VAL}: scene count differs from the name's range (expected 1, got 2)" in found
    assert f"{VAL}: meta.count disagrees with the file name (expected 1, got 2)" in found
    assert "manifest.json: splits.val.samples differs from the shards' count (expected 4, got 8)" in found


def test_repeated_scene_seed(copy):
    (copy / "test-0000000-0000000.h5").write_bytes((copy / VAL).read_bytes())  # a scene in two splits
    assert only(copy, "test-0000000-0000000.h5", "1 scene seeds already used by another shard").endswith(
        f"(expected unique seeds, got seed 103 also in {VAL})")


def test_other_shard_names_tmsp_dataset_reads_are_accepted(copy):
    (copy / VAL).rename(copy / "val-policy-rollouts.h5")
    edit_manifest(copy, lambda m: m.update(shards=[n if n != VAL else "val-policy-rollouts.h5" for n in m["shards"]]))
    assert problems(copy) == []


def test_not_a_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a folder"):
        validate_dataset(tmp_path / "nope")


def script(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "validate_dataset.py"), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)


def test_script_exit_codes_and_json(copy, tmp_path):
    ok = script("--data", str(copy), "--json", str(tmp_path / "ok.json"))
    assert ok.returncode == 0, ok.stderr
    report = json.loads((tmp_path / "ok.json").read_text())
    assert last_line(ok.stdout) == report["summary"] and report["summary"].startswith(f"{copy}: OK")
    assert report["ok"] is True
    (copy / VAL).unlink()
    bad = script("--data", str(copy))
    assert bad.returncode == 1, bad.stderr
    lines = bad.stdout.strip().splitlines()
    assert lines[0] == f"{VAL}: listed in manifest.json but missing on disk"
    assert "INVALID, 1 problem in 1 file;" in lines[-1]
    usage = script("--help")
    assert usage.returncode == 0 and "--allow-incomplete" in usage.stdout
    assert "--record-checksums" in usage.stdout and "trusts the files as they are now" in " ".join(usage.stdout.split())
    assert script("--data", str(tmp_path / "nope")).returncode == 2


def untimed(summary: str) -> str:
    """A validation summary without its wall time (two runs take their own)."""
    return re.sub(r", [0-9.]+ s$", "", summary)


def test_record_checksums_then_a_flipped_byte_is_found(copy):
    before = json.loads((copy / "manifest.json").read_text())
    done = script("--data", str(copy), "--record-checksums")
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"recorded 3 shard checksums in {copy}/manifest.json" in done.stdout
    assert "checksums: 3 of 3 shards verified" in done.stdout  # the summary tells what was recorded
    after = json.loads((copy / "manifest.json").read_text())
    assert after.pop("shard_sha256") == {n: sha256(copy / n) for n in before["shards"]} and after == before
    assert not list(copy.glob("*.tmp"))
    assert "checksums: 3 of 3 shards verified" in validate_dataset(copy)["summary"]
    assert untimed(last_line(done.stdout)) == untimed(validate_dataset(copy)["summary"])  # the summary, after the recorded line
    flip_pixel_byte(copy / VAL, index=7)
    found = script("--data", str(copy))
    assert found.returncode == 1
    assert found.stdout.startswith(f"{VAL}: SHA-256 differs from the manifest's: the file changed after it was written")
    assert record_checksums(copy)["checksums_recorded"] == 0  # nor can recording again hide it


def test_record_checksums_refuses_a_dataset_with_problems(copy):
    (copy / VAL).unlink()
    manifest = (copy / "manifest.json").read_bytes()
    refused = script("--data", str(copy), "--record-checksums")
    assert refused.returncode == 1
    lines = refused.stdout.strip().splitlines()
    assert lines[0] == f"{VAL}: listed in manifest.json but missing on disk"
    assert lines[-2] == "checksums not recorded: the dataset has problems; manifest.json is unchanged"
    assert (copy / "manifest.json").read_bytes() == manifest
    assert script("--data", str(copy), "--record-checksums", "--allow-incomplete").returncode == 2


@pytest.mark.parametrize(("key", "bad", "what"), [
    ("start_frames", np.zeros((1, 8, 8, 3), np.uint8), "start_frames has the wrong shape or dtype (expected (1, 16, 16, 3) uint8"),
    ("episode_seed", np.zeros(2, np.int64), "episode_seed has the wrong shape or dtype (expected (1,) int, got (2,) int64)"),
    ("p_success", np.zeros(4, np.float32), "p_success has the wrong shape or dtype (expected (4,) float64, got (4,) float32)"),
    ("p_success", np.array([0.5, np.nan, 1.5, 0.0]), "p_success holds values outside [0, 1] (expected NaN or [0, 1], got 1.5)"),
])
def test_the_decision_logs_optional_arrays_are_checked_where_present(copy, key, bad, what):
    with h5py.File(copy / VAL, "a") as f:
        f[key] = bad
    only(copy, VAL, what)
    with h5py.File(copy / VAL, "a") as f:  # a p of NaN (a candidate the predictor could not score) is valid
        del f[key]
        f["p_success"] = np.array([0.5, np.nan, 1.0, 0.0])
    assert problems(copy) == []


def start_of_a_collection(root: Path) -> None:
    """What a collector leaves when killed before its first manifest, written by the collector's own
    code: its lock file (a dead holder's, as a SIGKILL leaves it), its config, and the first
    manifest's temporary file cut short."""
    from tmsp_gym.collect import LOCK_NAME
    from tmsp_gym.fanout import driver_lock

    root.mkdir()
    with driver_lock(root / LOCK_NAME):
        write_json_atomic(root / "collect_config.json", {"seed": 7})
        (root / "manifest.json.tmp").write_text('{"format": "tmsp-')
        kept = (root / LOCK_NAME).read_text()
    (root / LOCK_NAME).write_text(kept)  # a SIGKILL leaves the lock


def test_a_collection_before_its_first_manifest_is_valid_and_incomplete(tmp_path):
    """With allow_incomplete (a collection running or killed), the start-up is valid: nothing is
    complete and nothing is wrong, as at any later moment of a collection; resuming continues it.
    Without it, the missing manifest is the problem (there is no dataset to train on)."""
    root = tmp_path / "ds"
    start_of_a_collection(root)
    report = validate_dataset(root, allow_incomplete=True)
    assert report["ok"] and report["problems"] == [] and report["shards"] == {} and report["splits"] == {}
    assert report["summary"].startswith(f"{root}: OK; no manifest yet: nothing complete; 0/0 shards read, 0 samples")
    only(root, "manifest.json", "missing")
    for name in list(root.iterdir()):
        name.unlink()
    assert validate_dataset(root, allow_incomplete=True)["ok"]  # killed before its first write


@pytest.mark.parametrize("stray", [TRAIN, f"{TRAIN}.tmp", "notes.txt"])
def test_a_folder_without_manifest_holding_what_a_collector_never_leaves_there_is_invalid(tmp_path, stray):
    """A collector writes its manifest before its first shard, so a shard (or its .tmp) beside no
    manifest, or a file no collector writes, is not a collection starting: the manifest is missing."""
    root = tmp_path / "ds"
    start_of_a_collection(root)
    (root / stray).write_bytes(b"x")
    report = validate_dataset(root, allow_incomplete=True)
    assert not report["ok"] and [p["message"] for p in report["problems"]] == [
        "manifest.json: missing (expected a manifest written by collect_dataset.py, got no such file)"]


def test_the_start_up_names_are_those_the_collector_writes():
    from tmsp.validate import BEFORE_FIRST_MANIFEST
    from tmsp_gym.collect import LOCK_NAME

    assert {LOCK_NAME, "collect_config.json"} <= BEFORE_FIRST_MANIFEST
