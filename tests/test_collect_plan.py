"""Collection planning and configuration (no simulator)."""

from __future__ import annotations

import pytest

from scripts.collect_dataset import parse_args
from tmsp_gym.collect import PRESETS, CollectConfig, plan_shards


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
        (dict(candidates=("expert", "teleport")), "candidates"),
        (dict(workers=0), "workers"),
        (dict(shard_index=3, num_shards=3), "shard"),
        (dict(env_ids=()), "env_ids"),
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


@pytest.mark.parametrize("scenes, split", [(1, (1, 0, 0)), (2, (2, 0, 0)), (3, (1, 1, 1)), (25, (21, 2, 2))])
def test_cli_splits_small_scene_counts(tmp_path, scenes, split):
    assert parse_args(["--out", str(tmp_path), "--scenes", str(scenes)]).split_scenes == split


def test_cli_refuses_no_scenes_and_names_bc_slots(tmp_path, capsys):
    with pytest.raises(SystemExit):
        parse_args(["--out", str(tmp_path), "--scenes", "0"])
    assert "--scenes must be >= 1, got 0" in capsys.readouterr().err
    cfg = parse_args(["--out", str(tmp_path), "--candidates", "bc", "bc_sample", "--bc-checkpoint", "x"])
    assert cfg.candidates == ("bc", "bc_sample") and cfg.bc_checkpoint == "x"
    with pytest.raises(ValueError, match="bc_sample"):
        parse_args(["--out", str(tmp_path), "--candidates", "bc_greedy"])
