"""TMSPBatchedSafetyFilter: the safety filter for ManiSkill's batched envs (num_envs = N), in
ManiSkill's conventions: it takes (N, T, A) chunks as torch tensors (numpy too) and returns reward,
terminated and truncated as (N,) torch tensors on the env's device, so ``ManiSkillVectorEnv`` and
``ManiSkillSB3VectorEnv`` wrap it. ``single_action_space`` is Box (chunk_len, A), ``action_space``
Box (N, chunk_len, A).

All N chunks are checked and scored as in ``TMSPSafetyFilter`` (the same ``FilterCore``: reasons,
fail-closed or -open predictor errors, cutting at the time limit, the start frame, the threshold
raised per failed execution, the ``max_rejections`` truncation), one predictor call per step, and
each sub-env gets its own accept mask. A batched simulator steps every sub-env together, so a
sub-env whose chunk is rejected (or which is done with its chunk and settling) holds
its robot where it is (``ChunkConverter.hold_actions``) while the accepted chunks run; its reward is
``reject_reward``. Reject mode only, and no audit: replanning needs a proposer that can re-sample for
a subset of sub-envs, auditing a snapshot of one sub-env. A batch whose shape is not
(num_envs, 1..chunk_len, A) is a ValueError: there is no sub-env to blame.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch

from tmsp_gym.adapter import check_camera, episode_steps_left_per_env
from tmsp_gym.chunks import ChunkConverter
from tmsp_gym.decision import decide_each
from tmsp_gym.decision_log import env_names
from tmsp_gym.filter import chunk_space
from tmsp_gym.filter_core import (
    FilterConfig,
    FilterCore,
    Scene,
    as_filter_config,
    check_frame_size,
    check_mode,
    warn_if_uncalibrated,
)
from tmsp_gym.protocol import SuccessPredictor
from tmsp_gym.sim import chunk_plan, sensor_cameras, sensor_frames


class ManiSkillBatchedAdapter:
    """Frames, cameras, instructions and trajectories of every sub-env of a batched ManiSkill env."""

    def __init__(self, env, sensor: str = "base_camera", instruction: str | Sequence[str] | Callable | None = None):
        base = env.unwrapped
        check_camera(base, sensor)
        self.env, self.sensor, self.num_envs = env, sensor, int(base.num_envs)
        self._instruction = instruction
        self.converter = ChunkConverter(env)

    @property
    def frame_size(self) -> tuple[int, int]:
        """(H, W) of the camera's frames."""
        config = self.env.unwrapped._sensors[self.sensor].config
        return int(config.height), int(config.width)

    def frames(self) -> np.ndarray:
        """(N, H, W, 3) uint8 frames, one per sub-env."""
        return sensor_frames(self.env, self.sensor)

    def cameras(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per sub-env (intrinsics (3, 3), extrinsics (3, 4))."""
        k, e = sensor_cameras(self.env, self.sensor)
        return [(k[i], e[i]) for i in range(self.num_envs)]

    def instructions(self) -> list[str]:
        """One instruction per sub-env: the given string, list, or callable's (env -> str), else the task env's."""
        if isinstance(self._instruction, str):
            return [self._instruction] * self.num_envs
        if callable(self._instruction):
            return [self._instruction(self.env)] * self.num_envs
        if self._instruction is not None:
            return list(self._instruction)
        from tmsp_gym.make import get_instruction

        return [get_instruction(self.env)] * self.num_envs  # stock tasks: one paraphrase per batch

    def trajectory(self, actions: np.ndarray, env_index: int) -> np.ndarray:
        """Planned (T, 8) TCP trajectory of sub-env ``env_index``'s (T, A) chunk."""
        return self.converter(self.env, actions, env_index)

    def hold_actions(self) -> np.ndarray:
        """(N, A) actions that hold each robot still, for sub-envs whose chunk is rejected."""
        return self.converter.hold_actions(self.env)

    def steps_left(self) -> np.ndarray | None:
        """(N,) steps each sub-env has before its time limit, or None when the env has none."""
        return episode_steps_left_per_env(self.env)


def _as_numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


class TMSPBatchedSafetyFilter(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Reject-mode safety filter over N sub-envs. ``info[info_key]`` holds per-env arrays:
    p_success (N,), accepted / executed (N,), threshold (N,: the one each sub-env's decision
    applied), reason (N,: "accepted", "below_threshold", "unscorable", "predictor_error_fail_open"),
    candidate_reasons (N,: "scored" or the problem, as ``TMSPSafetyFilter``'s), predictor_failed,
    steps, dropped_steps, chunk_success (N,) and decision_time_s. A step where no sub-env runs
    returns the last observation and the last env info with ``info[info_key]`` beside them.
    Arguments as ``TMSPSafetyFilter``'s; ``adapter``: a ``ManiSkillBatchedAdapter``-like object.
    With ``FilterConfig.log_dir`` each sub-env's executed chunk is logged as its own decision
    (``tmsp_gym.decision_log``; rejected chunks have no label here: there is no audit)."""

    def __init__(self, env: gym.Env, predictor: SuccessPredictor | None = None, threshold: float | None = None,
                 mode: str = "reject", *, config: FilterConfig | Mapping[str, Any] | None = None,
                 adapter: Any = None):
        config = as_filter_config(config)
        gym.utils.RecordConstructorArgs.__init__(self, threshold=threshold, mode=mode, config=config)
        gym.Wrapper.__init__(self, env)
        check_mode(mode, None, modes=("reject",))
        if config.audit:
            raise ValueError("Expect `audit` False for the batched filter (it cannot snapshot one sub-env), got True")
        self.config, self.mode, self.info_key = config, mode, config.info_key
        self.adapter = adapter if adapter is not None else ManiSkillBatchedAdapter(env, config.sensor, config.instruction)
        self.num_envs = int(self.adapter.num_envs)
        single = getattr(env.unwrapped, "single_action_space", env.action_space)
        self.single_action_space = chunk_space(single, config.chunk_len)
        low, high = self.single_action_space.low, self.single_action_space.high
        self.action_space = gym.spaces.Box(np.stack([low] * self.num_envs), np.stack([high] * self.num_envs),
                                           dtype=low.dtype)
        self.core = FilterCore(predictor, threshold, config, self.num_envs, low, high)
        warn_if_uncalibrated(self.core.predictor, threshold, env)
        self.predictor, self.threshold, self.raise_per_failure = self.core.predictor, self.core.threshold, \
            self.core.raise_per_failure
        check_frame_size(self.adapter, self.core.image_size)
        self.device = torch.device(getattr(env.unwrapped, "device", "cpu"))
        self._last_obs: Any = None
        self._last_info: dict = {}
        self._step_scene: Scene = ([], [], [])  # the frames, instructions and cameras this step scored
        self._names = env_names(env)  # (env id, task family) in the decision log

    @property
    def failures(self) -> np.ndarray:
        """(N,) failed executions in each sub-env's episode (each raises its threshold)."""
        return self.core.failures

    @property
    def predictor_errors(self) -> int:
        """Failed predictor calls since construction."""
        return self.core.predictor_errors

    def reset(self, *, seed=None, options=None):
        """Reset the wrapped env (``options["env_idx"]``: only those sub-envs, as ManiSkill does)."""
        obs, info = self.env.reset(seed=seed, options=options)
        self.core.refuse_key_collision(info)
        self._last_obs, self._last_info = obs, copy.deepcopy(info)
        env_idx = (options or {}).get("env_idx")
        self.core.new_episodes(np.arange(self.num_envs) if env_idx is None else _as_numpy(env_idx), seed)
        return obs, info

    def close(self):
        """Write the decision log's buffer (``FilterConfig.log_dir``), then close the env."""
        self.core.close_log()
        super().close()

    def step(self, chunks):
        """Score the (N, T, A) chunks, run the accepted ones (then settle) while the rest hold still.

        Returns the last observation, (N,) summed rewards (``reject_reward`` where rejected), (N,)
        terminated / truncated flags (torch, on the env's device) and the info with ``info[info_key]``.
        """
        t0 = time.perf_counter()
        chunks = self._check_batch(_as_numpy(chunks))
        left = self.adapter.steps_left()
        steps_left = [None] * self.num_envs if left is None else [int(k) for k in np.asarray(left).reshape(-1)]
        cands = self.core.score(list(chunks), list(range(self.num_envs)), steps_left, self.adapter.trajectory,
                                self._scene)
        thresholds = self.core.thresholds()
        decisions = decide_each(cands.p, thresholds)
        opened = cands.failed & (self.config.on_predictor_error == "execute")
        accept = np.array([d.accepted for d in decisions]) | opened
        reasons = ["predictor_error_fail_open" if o else d.reason for o, d in zip(opened, decisions)]
        decision_time = time.perf_counter() - t0
        obs, reward, terminated, truncated, info, steps, success = self._execute(cands.runs, accept)
        if success is not None:  # an env without success gives no label
            for i in np.flatnonzero(accept):  # one decision per sub-env, its scene the pre-execution one
                self.core.log_decision(i, self._step_scene, cands, [(i, bool(success[i]), "executed")], self._names, i)
        truncated |= self.core.record_steps(accept, accept if success is None else success)  # no success: no failure
        self.core.new_episodes(np.flatnonzero(terminated | truncated))
        info = dict(info)
        info[self.info_key] = dict(
            p_success=cands.p, accepted=accept, executed=accept, threshold=thresholds, reason=np.array(reasons),
            candidate_reasons=np.array(cands.reasons), predictor_failed=cands.failed, steps=steps,
            dropped_steps=np.where(accept, cands.dropped, 0),
            chunk_success=accept & (False if success is None else success),
            decision_time_s=decision_time if self.config.record_times else None,
        )
        return (obs, torch.as_tensor(reward, dtype=torch.float32, device=self.device),
                torch.as_tensor(terminated, device=self.device), torch.as_tensor(truncated, device=self.device), info)

    def _check_batch(self, chunks: np.ndarray) -> np.ndarray:
        """Refuse a batch that is not (N, 1..chunk_len, A)."""
        n, (max_len, dim) = self.num_envs, self.single_action_space.shape
        if chunks.ndim != 3 or chunks.shape[0] != n or chunks.shape[2] != dim or chunks.shape[1] < 1:
            raise ValueError(f"chunks must be (num_envs={n}, T >= 1, {dim}), got {chunks.shape}")
        if chunks.shape[1] > max_len:
            raise ValueError(f"chunks are longer ({chunks.shape[1]}) than chunk_len={max_len}")
        return chunks

    def _scene(self) -> Scene:
        self._step_scene = cast(Scene, (self.adapter.frames(), self.adapter.instructions(), self.adapter.cameras()))
        return self._step_scene

    def _execute(self, runs: list[np.ndarray | None], accept: np.ndarray):
        """Step every sub-env together: an accepted sub-env runs its chunk by the success rule
        (``tmsp_gym.sim.chunk_plan``: its actions then ``settle_steps`` holds of the last one, not
        stopped by a termination on the way) and its success and terminated flag are read at ITS
        last plan step; the others, and each once done, hold still. Only truncation stops a plan.
        Returns (obs, rewards, terminated, truncated, info, steps, success (N,) or None when the
        env reports no success)."""
        n, settle = self.num_envs, self.config.settle_steps
        plans = [chunk_plan(r, settle) if a and r is not None else None for a, r in zip(accept, runs)]
        running = accept.copy()
        total, steps = np.zeros(n), np.zeros(n, dtype=np.int64)
        terminated_at_end, truncated_any = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        success = np.zeros(n, dtype=bool)
        if not running.any():  # nothing runs: no sim step, the last observation and info come back
            total[:] = self.config.reject_reward
            obs, info = copy.deepcopy(self._last_obs), copy.deepcopy(self._last_info)
            return obs, total, terminated_at_end, truncated_any, info, steps, None
        hold = self.adapter.hold_actions()
        t = 0
        while running.any():
            action = np.array(hold, copy=True)
            for i in np.flatnonzero(running):
                action[i] = cast(np.ndarray, plans[i])[t]
            obs, reward, terminated, truncated, info = self.env.step(torch.as_tensor(action, device=self.device))
            total += np.where(running, _as_numpy(reward).reshape(n), 0.0)
            steps += running
            terminated_now = _as_numpy(terminated).reshape(n).astype(bool)
            truncated_any |= _as_numpy(truncated).reshape(n).astype(bool)
            t += 1
            ends = running & (truncated_any | np.array([p is not None and t >= len(p) for p in plans]))
            if "success" in info:
                success[ends] = _as_numpy(info["success"]).reshape(n).astype(bool)[ends]
            terminated_at_end = np.where(running, terminated_now, terminated_at_end)  # rejected: the last step's
            running &= ~ends
        terminated_at_end |= ~accept & terminated_now
        total[~accept] = self.config.reject_reward
        self.core.refuse_key_collision(info)
        self._last_obs, self._last_info = obs, copy.deepcopy(info)
        return obs, total, terminated_at_end, truncated_any, info, steps, success if "success" in info else None
