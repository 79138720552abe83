"""The per-episode hold-out of datasets without a val split, and fine-tuning a shipped member on a
filter's decision log end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.fakes import FakeAdapter, FakeChunkEnv, FakePredictor, chunk, fake_frame
from tests.script_output import last_line
from tmsp.holdout import HOLDOUT_EVERY, episode_part, held_out_scenes, is_held_out, needs_holdout
from tmsp_gym.filter import TMSPSafetyFilter
from tmsp_gym.filter_core import FilterConfig

ROOT = Path(__file__).resolve().parents[1]
MEMBER = ROOT / "tmsp" / "checkpoints" / "tmsp-default" / "members" / "0"
HELD_OUT_SEEDS = (13, 29)  # of FakeChunkEnv's seeds 0..29, the episodes is_held_out picks


def log_episodes(root: Path, seeds, frame_size: int = 8) -> None:
    """A fake filter over one episode per seed: three executed chunks each, one of them a failure."""
    config = FilterConfig(chunk_len=8, settle_steps=0, log_dir=str(root), log_every=16)
    f = TMSPSafetyFilter(FakeChunkEnv(), FakePredictor(), 0.0, config=config,
                         adapter=FakeAdapter(frame=fake_frame(frame_size)))
    for seed in seeds:
        f.reset(seed=seed)
        for p in (0.3, 0.7, 0.9):  # threshold 0: all run; the first fails, the others succeed
            f.step(chunk(p, length=4))
    f.close()


def test_the_hold_out_is_a_fixed_tenth_of_the_episodes():
    assert tuple(s for s in range(30) if is_held_out("FakeChunkEnv", s)) == HELD_OUT_SEEDS
    share = np.mean([is_held_out("TMSPPick-v1", s) for s in range(5000)])
    assert abs(share - 1 / HOLDOUT_EVERY) < 0.015


def test_held_out_scenes_follow_their_episode(tmp_path):
    log_episodes(tmp_path, range(30))
    assert needs_holdout(tmp_path)
    held = held_out_scenes(tmp_path)
    assert len(held) == 90 and held.sum() == 3 * len(HELD_OUT_SEEDS)
    feats = dict(tensors=dict(scene=torch.arange(90), label=torch.zeros(90), traj=torch.zeros(90, 2)),
                 strings=dict(mode=["executed"] * 90, family=["F"] * 90))
    val = episode_part(feats, tmp_path, held_out=True)
    np.testing.assert_array_equal(val["tensors"]["scene"].numpy(), np.flatnonzero(held))
    assert len(episode_part(feats, tmp_path, held_out=False)["tensors"]["scene"]) == 90 - 6


def test_a_log_without_a_held_out_episode_is_a_clear_error(tmp_path):
    log_episodes(tmp_path, [0, 1])
    feats = dict(tensors=dict(scene=torch.arange(6)), strings=dict(mode=["m"] * 6, family=["f"] * 6))
    with pytest.raises(ValueError, match="none of its episodes falls in the validation part"):
        episode_part(feats, tmp_path, held_out=True)


def test_a_shipped_member_fine_tunes_on_a_decision_log(tmp_path, capsys):
    from scripts.train_tmsp import main

    log_episodes(tmp_path / "log", range(14), frame_size=128)  # seed 13 is the validation episode
    out = tmp_path / "ft"
    assert main(["--init-from", str(MEMBER), "--data", str(tmp_path / "log"), "--out", str(out), "--epochs", "1",
                 "--batch-size", "8", "--threads", "1", "--no-progress"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["test"] is None and results["val"]["overall"]["n"] == 3  # episode 13's three chunks
    meta = json.loads((out / "best" / "config.json").read_text())
    assert meta["init_from"] == str(MEMBER) and meta["metrics"]["test"] is None
    assert last_line(capsys.readouterr().out) == (
        f"{meta['variant']} seed 0: best epoch {results['best_epoch']}, no test split in --data "
        f"(threshold {results['threshold']:.2f}); checkpoint {results['checkpoint']}")
    assert (out / "best" / "model.safetensors").is_file() and (tmp_path / "log" / "features").is_dir()
