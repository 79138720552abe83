"""Stable-baselines3 behind the safety filter: PPO over the flattened chunk space.

The filter is an ordinary gymnasium env to SB3: ``FlattenChunkActions(TMSPSafetyFilter(...))``
inside ``Monitor``; ``FilterStatsCallback`` logs what the filter did (accept rate, p_success) next
to SB3's own episode statistics.
"""

from __future__ import annotations

import importlib.util
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback


@dataclass
class PPOConfig:
    """Settings of the PPO-through-the-filter demo: env, controller, chunk length, rollout sizes, rewards."""
    env_id: str = "TMSPPick-v1"  # task
    control_mode: str = "pd_ee_delta_pose"  # the env's controller: bounded [-1, 1] actions suit a Gaussian policy
    chunk_len: int = 8  # actions per chunk
    # Chunks to train on (a demo: it shows the loop works, it does not solve the task).
    total_timesteps: int = field(default=256, metadata={"flag": "timesteps"})
    n_steps: int = 64  # PPO rollout length
    batch_size: int = 32  # PPO minibatch size
    reject_reward: float = -0.05  # the reward of a rejected chunk
    max_rejections: int = 8  # truncate an episode after this many steps that executed nothing
    seed: int = 0  # training seed
    log_dir: str | None = None  # Monitor CSV, SB3 CSV and (if tensorboard is installed) TensorBoard logs go here

    def __post_init__(self) -> None:
        if self.total_timesteps < 1 or self.n_steps < 2 or self.chunk_len < 1:
            raise ValueError(f"total_timesteps >= 1, n_steps >= 2, chunk_len >= 1; got {asdict(self)}")


class FilterStatsCallback(BaseCallback):
    """Records the filter's decisions of each rollout: accept rate, mean p_success, rejections."""

    def __init__(self, info_key: str = "tmsp"):
        super().__init__()
        self.info_key = info_key
        self.accepted: list[bool] = []
        self.p: list[float] = []
        self.totals = dict(decisions=0, accepted=0)

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", []):
            record = info.get(self.info_key)
            if record is None:
                continue
            self.accepted.append(bool(record["accepted"]))
            if np.isfinite(record["p_success"]):
                self.p.append(record["p_success"])
        return True

    def _on_rollout_end(self) -> None:
        if self.accepted:
            self.logger.record("tmsp/accept_rate", float(np.mean(self.accepted)))
            self.logger.record("tmsp/p_success_mean", float(np.mean(self.p)) if self.p else float("nan"))
            self.totals["decisions"] += len(self.accepted)
            self.totals["accepted"] += int(np.sum(self.accepted))
        self.accepted, self.p = [], []


class TqdmCallback(BaseCallback):
    """A plain tqdm bar over training timesteps (SB3's own ``progress_bar=True`` needs ``rich``)."""

    def _on_training_start(self) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=self.locals["total_timesteps"] - self.model.num_timesteps, desc="ppo", unit="chunk")

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


def _has_tensorboard() -> bool:
    return importlib.util.find_spec("tensorboard") is not None


def make_filtered_env(cfg: PPOConfig, predictor=None):
    """The env wrapped for SB3: safety filter, flattened chunk actions, then a ``Monitor``."""
    from stable_baselines3.common.monitor import Monitor

    from tmsp_gym import make_env
    from tmsp_gym.filter import FilterConfig, TMSPSafetyFilter
    from tmsp_gym.flatten import FlattenChunkActions

    env = make_env(cfg.env_id, control_mode=cfg.control_mode, cpu_gym_wrapper=True)
    filtered = TMSPSafetyFilter(env, predictor, config=FilterConfig(
        chunk_len=cfg.chunk_len, reject_reward=cfg.reject_reward, max_rejections=cfg.max_rejections, settle_steps=0))
    monitor_file = f"{cfg.log_dir}/monitor" if cfg.log_dir else None
    return Monitor(FlattenChunkActions(filtered), filename=monitor_file, info_keywords=("is_success",))


def train_ppo(cfg: PPOConfig, predictor=None, progress: bool = False) -> dict[str, Any]:
    """Train PPO briefly through the filter; returns counts of what happened."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure

    env = make_filtered_env(cfg, predictor)
    try:
        model = PPO("MlpPolicy", env, n_steps=cfg.n_steps, batch_size=cfg.batch_size, seed=cfg.seed, verbose=0,
                    device="cpu", tensorboard_log=cfg.log_dir if cfg.log_dir and _has_tensorboard() else None)
        if cfg.log_dir:  # a custom logger replaces the one tensorboard_log= would make: give it both formats
            model.set_logger(configure(cfg.log_dir, ["csv", "tensorboard"] if model.tensorboard_log else ["csv"]))
        callback = FilterStatsCallback()
        model.learn(total_timesteps=cfg.total_timesteps, callback=[callback, TqdmCallback()] if progress else callback)
        return dict(config=asdict(cfg), timesteps=int(model.num_timesteps), episodes=len(env.get_episode_rewards()),
                    episode_rewards=[float(r) for r in env.get_episode_rewards()], filter=callback.totals, model=model)
    finally:
        env.close()
