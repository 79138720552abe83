"""TMSPBatchedSafetyFilter: the safety filter for ManiSkill's batched envs (num_envs = N > 1).

Action (N, T, A): one chunk per sub-env. All N chunks are scored in one predictor call and each
sub-env gets its own accept mask. A batched simulator steps every sub-env together, so a sub-env
whose chunk is rejected (or which terminated part-way) holds its robot where it is (see
``ChunkConverter.hold_actions``) while the accepted chunks run; its reward is ``reject_reward``.
Reject mode only: replanning needs a proposer that can re-sample for a subset of sub-envs.

Bad input is handled as in ``TMSPSafetyFilter``, per sub-env: a chunk, frame or instruction the
checks of ``tmsp_gym.checks`` refuse, or a chunk the adapter cannot convert, is not scored and not
executed (its reason is ``"unscorable: <kind>: ..."``); a predictor that raises or returns anything
but finite probabilities in [0, 1] fails closed (default) or open, per ``on_predictor_error``. A
batch whose shape is not (num_envs, 1..chunk_len, A) is a ValueError: there is no sub-env to blame.
A chunk longer than its sub-env has left before the time limit is cut to what can run (that part is
scored and executed; ``dropped_steps`` counts the rest), as in ``TMSPSafetyFilter``; a sub-env with
no steps left is not scored (``"unscorable: episode_over: ..."``).
"""

from __future__ import annotations

import copy
import logging
import time
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch

from tmsp_gym.adapter import check_camera, episode_steps_left_per_env
from tmsp_gym.checks import chunk_problem, frame_problem, instruction_problem, probability_problem
from tmsp_gym.decision import check_raise_per_failure, check_threshold, decide_batch, raised_threshold
from tmsp_gym.filter import PREDICTOR_ERROR_POLICIES, episode_start_frame
from tmsp_gym.sim import sensor_cameras, sensor_frames

log = logging.getLogger(__name__)


class ManiSkillBatchedAdapter:
    """Frames, cameras, instructions and trajectories of every sub-env of a batched ManiSkill env."""

    def __init__(self, env, sensor: str = "base_camera", instruction: str | list[str] | None = None):
        from tmsp_gym.chunks import ChunkConverter

        base = env.unwrapped
        check_camera(base, sensor)
        self.env, self.sensor, self.num_envs = env, sensor, int(base.num_envs)
        self._instruction = instruction
        self.converter = ChunkConverter(env)

    def frames(self) -> np.ndarray:
        """(N, H, W, 3) uint8 frames, one per sub-env."""
        return sensor_frames(self.env, self.sensor)

    def cameras(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per sub-env (intrinsics (3, 3), extrinsics (3, 4))."""
        k, e = sensor_cameras(self.env, self.sensor)
        return [(k[i], e[i]) for i in range(self.num_envs)]

    def instructions(self) -> list[str]:
        """One instruction per sub-env: the given string or list, else the task env's (one per batch)."""
        if isinstance(self._instruction, str):
            return [self._instruction] * self.num_envs
        if isinstance(self._instruction, list):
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
    return x.cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


class TMSPBatchedSafetyFilter(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Reject-mode safety filter over N sub-envs. ``info[info_key]`` holds per-env arrays:
    p_success (N,), accepted (N,), threshold (N,: the one each sub-env's decision applied), reason
    (N strings), predictor_failed (N,), steps (N,), dropped_steps (N,) and the decision time.
    ``raise_per_failure`` raises a sub-env's threshold per failed execution of its episode, as in
    ``TMSPSafetyFilter`` (None: the predictor's; the count restarts when the sub-env's episode ends
    or it is reset). ``on_predictor_error``: "reject" (fail closed, default) or "execute" (fail
    open: the chunks the failed call was to score run); ``predictor_errors`` counts failed calls."""

    def __init__(self, env: gym.Env, predictor: Any = None, threshold: float | None = None, *,
                 raise_per_failure: float | None = None, chunk_len: int = 256, reject_reward: float = 0.0,
                 on_predictor_error: str = "reject", info_key: str = "tmsp", sensor: str = "base_camera",
                 instruction: str | list[str] | None = None, adapter: Any = None):
        gym.utils.RecordConstructorArgs.__init__(self, threshold=threshold, raise_per_failure=raise_per_failure,
                                                 chunk_len=chunk_len, reject_reward=reject_reward,
                                                 on_predictor_error=on_predictor_error, info_key=info_key,
                                                 sensor=sensor)
        gym.Wrapper.__init__(self, env)
        if on_predictor_error not in PREDICTOR_ERROR_POLICIES:
            raise ValueError(
                f"on_predictor_error must be one of {PREDICTOR_ERROR_POLICIES}, got {on_predictor_error!r}"
            )
        self.on_predictor_error, self.predictor_errors = on_predictor_error, 0
        self.adapter = adapter if adapter is not None else ManiSkillBatchedAdapter(env, sensor, instruction)
        self.num_envs = int(self.adapter.num_envs)
        if predictor is None:
            from tmsp import TMSPPredictor

            predictor = TMSPPredictor.from_pretrained()
        self.predictor = predictor
        self.image_size = getattr(predictor, "image_size", None)
        self.threshold = check_threshold(threshold if threshold is not None else getattr(predictor, "threshold", 0.5))
        self.raise_per_failure = check_raise_per_failure(
            raise_per_failure if raise_per_failure is not None else getattr(predictor, "raise_per_failure", 0.0))
        self.failures = np.zeros(self.num_envs, dtype=np.int64)  # failed executions in each sub-env's episode
        self._starts: list[tuple | None] = [None] * self.num_envs  # (frame, camera) of each episode's first scored step
        self.reject_reward, self.info_key = float(reject_reward), info_key
        single = getattr(env.unwrapped, "single_action_space", env.action_space)
        if not isinstance(single, gym.spaces.Box) or len(single.shape) != 1 or chunk_len < 1:
            raise ValueError(f"need a flat Box per-env action space and chunk_len >= 1, got {single}, {chunk_len}")
        self.single_low, self.single_high = single.low, single.high
        self._last_obs: Any = None
        self.action_space = gym.spaces.Box(
            np.tile(single.low, (self.num_envs, chunk_len, 1)), np.tile(single.high, (self.num_envs, chunk_len, 1)), dtype=single.dtype
        )

    def reset(self, *, seed=None, options=None):
        """Reset the wrapped env and remember its observation for rejected steps."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._last_obs = obs
        env_idx = (options or {}).get("env_idx")  # ManiSkill's partial reset of some sub-envs
        reset_envs = range(self.num_envs) if env_idx is None else _as_numpy(env_idx).astype(np.int64).reshape(-1)
        for i in reset_envs:
            self.failures[i], self._starts[i] = 0, None
        return obs, info

    def step(self, chunks):
        """Score the (N, T, A) chunks, run the accepted ones while the rest hold still.

        Returns the last observation, (N,) summed rewards (``reject_reward`` where rejected), (N,)
        terminated / truncated flags and the info with ``info[info_key]``.
        """
        t0 = time.perf_counter()
        chunks = _as_numpy(chunks)
        lengths = self._run_lengths(chunks)
        p, reasons, failed = self._score(chunks, lengths)
        thresholds = np.array([raised_threshold(self.threshold, int(k), self.raise_per_failure) for k in self.failures])
        accept = decide_batch(p, thresholds) | (failed & (self.on_predictor_error == "execute"))
        decision_time = time.perf_counter() - t0
        lengths = np.where(accept, lengths, 0)
        obs, reward, terminated, truncated, info, steps = self._execute(chunks, lengths)
        self._count_failures(accept, info, terminated | truncated)
        info = dict(info)
        if self.info_key in info:
            raise KeyError(f"info already has a {self.info_key!r} entry from the wrapped env; pass another info_key=")
        verdicts = ["predictor_error_fail_open" if a and f else "accepted" if a else r
                    for a, f, r in zip(accept, failed, reasons)]
        info[self.info_key] = dict(
            p_success=p, accepted=accept, threshold=thresholds, steps=steps, reason=np.array(verdicts),
            predictor_failed=failed, decision_time_s=decision_time,
            dropped_steps=np.where(accept, chunks.shape[1] - lengths, 0),
        )
        return obs, reward, terminated, truncated, info

    def _count_failures(self, accept: np.ndarray, info: dict, episode_over: np.ndarray) -> None:
        """Count the executed chunks after which their sub-env's task is not done (an env that does
        not report ``success`` counts none); an episode that ended starts its next one from zero."""
        success = info.get("success")
        if success is not None:
            self.failures += accept & ~_as_numpy(success).reshape(-1).astype(bool)
        self.failures[episode_over] = 0
        for i in np.flatnonzero(episode_over):
            self._starts[i] = None

    def _run_lengths(self, chunks: np.ndarray) -> np.ndarray:
        """(N,) steps of each chunk that can run: all T, or fewer where the sub-env's time limit comes
        first (0 where the episode is over). Refuses a batch that is not (N, 1..chunk_len, A)."""
        n = self.num_envs
        if chunks.ndim != 3 or chunks.shape[0] != n or chunks.shape[2] != len(self.single_low) or chunks.shape[1] < 1:
            raise ValueError(f"chunks must be (num_envs={n}, T >= 1, {len(self.single_low)}), got {chunks.shape}")
        space = cast(gym.spaces.Box, self.action_space)  # set in __init__
        if chunks.shape[1] > space.shape[1]:
            raise ValueError(f"chunks are longer ({chunks.shape[1]}) than chunk_len={space.shape[1]}")
        hook = getattr(self.adapter, "steps_left", None)
        left = hook() if callable(hook) else None
        if left is None:
            return np.full(n, chunks.shape[1], dtype=np.int64)
        return np.clip(np.asarray(left, dtype=np.int64).reshape(n), 0, chunks.shape[1])

    def _score(self, chunks: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, list[str], np.ndarray]:
        """p (N,) with NaN for a chunk that cannot be scored, a reason per sub-env, and (N,) True
        where the predictor failed on the sub-env's chunk. Sub-env i's chunk is scored on its first
        ``lengths[i]`` steps, the part that would run."""
        n = self.num_envs
        p, reasons, failed = np.full(n, np.nan), ["below_threshold"] * n, np.zeros(n, dtype=bool)
        space = cast(gym.spaces.Box, self.action_space)  # set in __init__
        pending = []  # sub-envs whose chunk passes the checks
        for i in range(n):
            problem = chunk_problem(chunks[i], space.low[i], space.high[i])
            if not problem and lengths[i] < 1:
                problem = "episode_over: the sub-env has no steps left (truncated); reset it"
            if problem:
                reasons[i] = f"unscorable: {problem}"
            else:
                pending.append(i)
        if not pending:
            return p, reasons, failed  # nothing to score: no render
        frames, cameras, instructions = self.adapter.frames(), self.adapter.cameras(), self.adapter.instructions()
        trajectories, valid = [], []
        for i in pending:
            problem, traj = self._check(chunks[i, : lengths[i]], i, frames[i], instructions[i])
            if problem:
                reasons[i] = f"unscorable: {problem}"
                continue
            trajectories.append(traj)
            valid.append(i)
        if not valid:
            return p, reasons, failed
        extra = {}
        if getattr(self.predictor, "reads_start_frames", False):
            starts = []
            for i in valid:
                self._starts[i] = start = self._starts[i] or (np.array(frames[i]), cameras[i])
                starts.append(episode_start_frame(start, frames[i], cameras[i]))
            extra["start_images"] = np.stack(starts)
        try:
            scores = np.asarray(self.predictor.predict_proba(
                np.stack([frames[i] for i in valid]), [instructions[i] for i in valid], trajectories,
                cameras=[cameras[i] for i in valid], **extra))
            problem = probability_problem(scores, len(valid))
            if problem:
                raise FloatingPointError(f"predictor output: {problem}")
            p[valid] = scores
        except Exception as error:  # fail closed or open, as configured; never execute silently
            log.warning("predictor failed (%s: %s); on_predictor_error=%s", type(error).__name__, error, self.on_predictor_error)
            self.predictor_errors += 1
            failed[valid] = True
            for i in valid:
                reasons[i] = f"predictor_error: {type(error).__name__}"
        return p, reasons, failed

    def _check(self, chunk: np.ndarray, i: int, frame, instruction) -> tuple[str | None, np.ndarray | None]:
        """(problem, None) for a sub-env whose frame, instruction or chunk conversion fails, else
        (None, its trajectory)."""
        problem = frame_problem(frame, self.image_size) or instruction_problem(instruction)
        if problem:
            return problem, None
        try:
            return None, self.adapter.trajectory(chunk.astype(np.float32), i)
        except ValueError as error:
            return f"no_trajectory: {error}", None

    def _execute(self, chunks: np.ndarray, lengths: np.ndarray):
        """Step every sub-env together: sub-env i runs its first ``lengths[i]`` actions (0: rejected)
        and holds still after them or once it terminates."""
        n, length = chunks.shape[:2]
        accept = lengths > 0
        running = accept.copy()
        hold = self.adapter.hold_actions()
        total = np.zeros(n)
        steps = np.zeros(n, dtype=np.int64)
        terminated_any = np.zeros(n, dtype=bool)
        truncated_any = np.zeros(n, dtype=bool)
        info: dict[str, Any]
        obs, info = copy.deepcopy(self._last_obs), {}
        if not running.any():  # nothing runs: no sim step, the same observation comes back
            total[:] = self.reject_reward
            return obs, total, terminated_any, truncated_any, info, steps
        for t in range(length):
            action = np.where(running[:, None], chunks[:, t], hold)
            obs, reward, terminated, truncated, info = self.env.step(self._like_env(action))
            total += np.where(running, _as_numpy(reward).reshape(n), 0.0)
            steps += running
            terminated_any |= _as_numpy(terminated).reshape(n).astype(bool)
            truncated_any |= _as_numpy(truncated).reshape(n).astype(bool)
            running &= ~(terminated_any | truncated_any) & (t + 1 < lengths)
            if not running.any():
                break
        total[~accept] = self.reject_reward
        self._last_obs = obs
        return obs, total, terminated_any, truncated_any, info, steps

    def _like_env(self, action: np.ndarray):
        device = getattr(self.env.unwrapped, "device", None)
        return torch.as_tensor(action, device=device) if device is not None else action
