"""Stable-baselines3 through the filter on the real simulator: checker, a brief PPO run, callback."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.sim


def test_sb3_check_env_and_a_brief_ppo_run(tmp_path):
    from stable_baselines3.common.env_checker import check_env

    from agents.sb3 import PPOConfig, make_filtered_env, train_ppo
    from tmsp import TMSPPredictor

    predictor = TMSPPredictor.from_pretrained()
    cfg = PPOConfig(total_timesteps=16, n_steps=8, batch_size=8, chunk_len=4, log_dir=str(tmp_path))
    env = make_filtered_env(cfg, predictor)
    try:
        check_env(env, warn=True)
    finally:
        env.close()
    result = train_ppo(cfg, predictor)
    assert result["timesteps"] >= 16 and result["filter"]["decisions"] >= 16
    assert 0 <= result["filter"]["accepted"] <= result["filter"]["decisions"]
    progress = (tmp_path / "progress.csv").read_text().splitlines()
    assert "tmsp/accept_rate" in progress[0] and len(progress) >= 3  # the callback logged each rollout
    assert (tmp_path / "monitor.monitor.csv").is_file()
    assert len(list(tmp_path.glob("events.out.tfevents.*"))) == 1  # TensorBoard, next to the CSV
