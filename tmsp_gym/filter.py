"""TMSPSafetyFilter: screens each proposed trajectory chunk with the success predictor before the
robot moves.

    env = TMSPSafetyFilter(make_env("TMSPPick-v1", cpu_gym_wrapper=True), mode="reject")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(chunk)   # chunk: (T, A) controller actions
    info["tmsp"]   # p_success, threshold, accepted, replans, reason, decision_time_s, ...

One ``step`` is one chunk: it is converted to the planned end-effector trajectory, scored against
the current camera frame and the instruction, and either executed step by step on the wrapped env
(reward summed, stopping at termination) or not executed at all. In "replan" mode a proposer is
asked for new candidates, up to ``max_replans`` rounds, each round scored in one batch.
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import gymnasium as gym
import numpy as np

from tmsp_gym.accounting import EpisodeStats
from tmsp_gym.adapter import HOOKS_NOTE, ManiSkillAdapter, episode_steps_left, missing_adapter_methods
from tmsp_gym.checks import chunk_problem, frame_problem, instruction_problem, probability_problem
from tmsp_gym.decision import (
    FALLBACKS,
    MODES,
    Decision,
    best_passing,
    check_raise_per_failure,
    check_threshold,
    fallback_decision,
    raised_threshold,
)

__all__ = ["TMSPSafetyFilter", "chunk_problem", "chunk_actions", "PREDICTOR_ERROR_POLICIES"]
log = logging.getLogger(__name__)
PREDICTOR_ERROR_POLICIES = ("reject", "execute")


def _max_or_nan(p: np.ndarray) -> float:
    finite = p[np.isfinite(p)]
    return float(finite.max()) if len(finite) else float("nan")


def chunk_actions(proposal: Any) -> np.ndarray:
    """Actions of a proposal: an ``agents.base.Chunk`` or anything array-like."""
    return np.asarray(getattr(proposal, "actions", proposal))


@dataclass
class _Candidates:
    """The candidates of one step: what each would run (None: unscorable), how many of its actions
    were dropped because the episode ends first, its probability (NaN: not scored) and reason."""

    runs: list[np.ndarray | None] = field(default_factory=list)
    dropped: list[int] = field(default_factory=list)
    p: np.ndarray = field(default_factory=lambda: np.zeros(0))
    reasons: list[str] = field(default_factory=list)

    def extend(self, other: _Candidates) -> None:
        self.runs += other.runs
        self.dropped += other.dropped
        self.p = np.concatenate([self.p, other.p])
        self.reasons += other.reasons


def episode_start_frame(start: tuple[np.ndarray, Any], frame: np.ndarray, camera: Any) -> np.ndarray:
    """The frame a predictor reads the destination in: the episode's first (``start`` = (frame,
    camera)) while the camera has not moved since, else ``frame`` (a moved camera's pixels no longer
    match). A destination does not move; after a failed chunk the arm, over the table, may hide it."""
    start_frame, start_camera = start
    if (start_camera is None) != (camera is None):
        return frame
    if camera is not None and not all(np.allclose(a, b) for a, b in zip(start_camera, camera)):
        return frame
    return start_frame


class TMSPSafetyFilter(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """A gymnasium wrapper whose action is a chunk of the wrapped env's actions, Box (chunk_len, A).

    Chunks of any length 1..chunk_len are accepted. ``info[info_key]`` per step: p_success (of the
    executed candidate, else the best scored), p_candidates, threshold, accepted/executed, chosen
    (candidate index, -1: none), replans, reason, candidate_reasons, predictor_failed,
    decision_time_s, execution_time_s, steps, dropped_steps, chunk_success (False when nothing ran),
    replan_wanted, audit; at episode end also ``episode`` (``EpisodeStats``). Every value has one
    type across steps, so ``gymnasium.vector`` can stack infos.

    Bad input never runs. A candidate the filter cannot score is not executed, and
    ``candidate_reasons`` says why, as ``"kind: expected ..., got ..."`` (``tmsp_gym.checks``):
    bad_shape (not (1..chunk_len, A), empty included), bad_dtype (not real numbers), non_finite,
    out_of_bounds (outside the env's action space), no_trajectory (the adapter cannot convert it),
    episode_over (no steps left: reset), bad_frame (the camera frame is not uint8 (H, W, 3) of the
    predictor's size), blank_frame (every pixel the same: the camera failed; fail closed, warned once
    in the log), bad_instruction (not a non-empty string). These are refused whatever
    ``on_predictor_error`` says: fail-open is for the predictor, not for inputs. A chunk longer than
    the episode has left (the env's time limit, ``tmsp_gym.adapter.episode_steps_left``) is cut to
    the part that can run, and that part is what is scored, audited and executed (the robot could
    not run the rest before the episode is truncated); ``dropped_steps`` counts what was cut.
    Exceptions raised by the env or the adapter itself propagate (nothing is executed). Instructions
    longer than the text encoder's window are truncated by it, with a warning; unknown words are
    scored (the tokenizer splits them into word pieces). Args:
        env: a single ManiSkill env (``CPUGymWrapper`` outermost is best) or any env with ``adapter``.
        predictor: anything with ``predict_proba(images, instructions, trajectories, cameras=)``;
            None loads the shipped checkpoint (``tmsp.TMSPPredictor.from_pretrained()``).
        threshold: accept at p >= threshold; None takes the predictor's calibrated ``threshold``.
        raise_per_failure: each executed chunk of the episode that failed raises the threshold's
            logit by this much for the rest of the episode (``tmsp_gym.decision.raised_threshold``);
            None takes the predictor's ``raise_per_failure`` (0 if it has none: the threshold
            stays). ``info[info_key]["threshold"]`` is the one applied.
        mode: "reject" (a rejected chunk is not executed and the same observation comes back) or
            "replan" (``proposer`` gives new candidates; the best one above threshold runs).
        proposer: an ``agents.base.ChunkPolicy`` (``propose(obs, feedback)``) or a callable
            ``(obs, feedback) -> chunk``; needed in "replan" mode.
        max_replans / candidates_per_round: replanning rounds, and proposals scored per round.
        fallback: when no candidate passes after all rounds, "reject" (execute nothing) or "best"
            (execute the best-scoring candidate seen).
        reject_reward: the reward of a step that executed nothing.
        max_rejections: an episode is truncated after this many steps that executed nothing
            (so a policy that is always rejected still ends its episodes); None: never.
        audit: measurement only; every candidate not executed is also run from a snapshot to learn
            its true outcome (the state is restored), so each rejection is known true or false.
        on_predictor_error: "reject" (fail closed, default) or "execute" (fail open) when the
            predictor raises or returns anything but (n,) finite probabilities in [0, 1]; counted
            either way, in ``predictor_failed`` and the episode's ``predictor_errors``.
        info_key: where the decision record goes in ``info`` (refused if the env uses it).
        record_times: put wall-clock decision/execution times in ``info`` (False: None there,
            for checkers that require equal infos for equal seeds, like gymnasium's ``check_env``;
            ``stats`` keeps the times either way).
        sensor, instruction, settle_steps: for the default ``ManiSkillAdapter``; ``adapter``
            replaces it (see ``tmsp_gym.adapter.EnvAdapter``).
    """

    def __init__(
        self,
        env: gym.Env,
        predictor: Any = None,
        threshold: float | None = None,
        mode: str = "reject",
        *,
        raise_per_failure: float | None = None,
        chunk_len: int = 256,
        proposer: Any = None,
        max_replans: int = 3,
        candidates_per_round: int = 2,
        fallback: str = "reject",
        reject_reward: float = 0.0,
        max_rejections: int | None = 16,
        audit: bool = False,
        on_predictor_error: str = "reject",
        info_key: str = "tmsp",
        record_times: bool = True,
        sensor: str = "base_camera",
        instruction: str | Callable | None = None,
        settle_steps: int = 10,
        adapter: Any = None,
    ):
        gym.utils.RecordConstructorArgs.__init__(
            self, threshold=threshold, mode=mode, raise_per_failure=raise_per_failure, chunk_len=chunk_len,
            max_replans=max_replans,
            candidates_per_round=candidates_per_round, fallback=fallback, reject_reward=reject_reward,
            max_rejections=max_rejections, audit=audit, on_predictor_error=on_predictor_error,
            info_key=info_key, record_times=record_times, sensor=sensor, settle_steps=settle_steps,
        )
        gym.Wrapper.__init__(self, env)
        self._check_options(mode, fallback, on_predictor_error, chunk_len, max_replans, candidates_per_round, proposer)
        if adapter is None:
            adapter = ManiSkillAdapter(env, sensor=sensor, instruction=instruction, settle_steps=settle_steps)
        self._check_adapter(adapter, audit)
        self.adapter = adapter
        if predictor is None:
            from tmsp import TMSPPredictor

            predictor = TMSPPredictor.from_pretrained()
        self.predictor = predictor
        self.image_size = getattr(predictor, "image_size", None)  # the frame side it reads; None: any
        self._check_frame_size(adapter, self.image_size)
        self.threshold = check_threshold(threshold if threshold is not None else getattr(predictor, "threshold", 0.5))
        self.raise_per_failure = check_raise_per_failure(
            raise_per_failure if raise_per_failure is not None else getattr(predictor, "raise_per_failure", 0.0))
        self.mode, self.proposer, self.fallback = mode, proposer, fallback
        self.max_replans, self.candidates_per_round = max_replans, candidates_per_round
        self.reject_reward, self.max_rejections, self.audit = float(reject_reward), max_rejections, audit
        self.on_predictor_error, self.info_key, self.settle_steps = on_predictor_error, info_key, int(settle_steps)
        self.record_times = record_times
        self.action_space = self._chunk_space(env.action_space, chunk_len)
        self.stats = EpisodeStats()
        self._last_obs: Any = None
        self._last_success = False
        self._proposal_time = 0.0
        self._scene: tuple | None = None
        self._start: tuple | None = None  # (frame, camera) of the episode's first scored step
        self._steps_left: int | None = None
        self._warned: set[str] = set()

    # ----- construction checks ---------------------------------------------------------------------
    @staticmethod
    def _check_options(mode, fallback, on_error, chunk_len, max_replans, per_round, proposer) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
        if on_error not in PREDICTOR_ERROR_POLICIES:
            raise ValueError(f"on_predictor_error must be one of {PREDICTOR_ERROR_POLICIES}, got {on_error!r}")
        if chunk_len < 1 or max_replans < 0 or per_round < 1:
            raise ValueError(
                f"chunk_len and candidates_per_round must be >= 1 and max_replans >= 0, got {chunk_len}, "
                f"{per_round}, {max_replans}"
            )
        if mode == "replan" and proposer is None:
            raise ValueError("mode='replan' needs a proposer (a ChunkPolicy or a callable (obs, feedback) -> chunk)")

    @staticmethod
    def _check_adapter(adapter, audit: bool) -> None:
        missing = missing_adapter_methods(adapter)
        if missing:
            raise TypeError(
                f"adapter {type(adapter).__name__} lacks the tmsp_gym.adapter.EnvAdapter methods {missing}; "
                f"an adapter needs {HOOKS_NOTE}"
            )
        if audit and not (getattr(adapter, "can_audit", False) and callable(getattr(adapter, "audit", None))):
            raise ValueError(f"audit=True needs an adapter that can audit; {type(adapter).__name__} cannot")

    @staticmethod
    def _check_frame_size(adapter, image_size: int | None) -> None:
        size = getattr(adapter, "frame_size", None)
        if image_size is not None and size is not None and tuple(size) != (image_size, image_size):
            raise ValueError(
                f"the camera renders {size[0]}x{size[1]} frames but the predictor reads {image_size}x{image_size}; "
                f"make the env with a {image_size}x{image_size} camera (TMSP* tasks: camera_size={image_size})"
            )

    @staticmethod
    def _chunk_space(space: gym.Space, chunk_len: int) -> gym.spaces.Box:
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"the wrapped env needs a flat Box action space, got {space}")
        low = np.tile(space.low, (chunk_len, 1))
        high = np.tile(space.high, (chunk_len, 1))
        return gym.spaces.Box(low, high, dtype=space.dtype)

    @property
    def episode_threshold(self) -> float:
        """The threshold the next decision applies: ``threshold``, raised per failed execution so far."""
        return raised_threshold(self.threshold, self.stats.wasted_executions, self.raise_per_failure)

    # ----- gymnasium API ---------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset the env and the episode stats; ``info[info_key]`` holds the threshold and mode."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._refuse_key_collision(info)
        self.stats = EpisodeStats()
        self._start = None
        self._last_obs, self._last_success = obs, bool(np.asarray(info.get("success", False)).any())
        info[self.info_key] = dict(threshold=self.threshold, mode=self.mode)
        return obs, info

    def step(self, action):
        """Score the (T, A) chunk (and, in replan mode, replanned ones); execute the chosen one or return the last obs."""
        t0 = time.perf_counter()
        self._proposal_time, self._scene = 0.0, None
        hook = getattr(self.adapter, "steps_left", None)
        self._steps_left = hook() if callable(hook) else episode_steps_left(self.env)
        threshold = self.episode_threshold
        decision, cands, rounds, predictor_failed = self._decide(action, threshold)
        decision_time = time.perf_counter() - t0 - self._proposal_time  # the policy's own time is not the filter's
        self.stats.decisions += 1
        self.stats.decision_time_s += decision_time
        audits = self._audit_rejected(cands, decision, threshold) if self.audit else {}
        record = self._decision_record(decision, cands, rounds, predictor_failed, decision_time, audits, threshold)
        if decision.accepted:
            obs, reward, terminated, truncated, info = self._execute(cands.runs[decision.index], record)
        else:
            # A copy: gymnasium users may keep and modify what they were given (the checker tests it).
            obs, reward, terminated, info = copy.deepcopy(self._last_obs), self.reject_reward, False, {}
            self.stats.rejected += 1
            truncated = self.max_rejections is not None and self.stats.rejected >= self.max_rejections
            record.update(execution_time_s=0.0, steps=0, chunk_success=False, replan_wanted=True)
        self._refuse_key_collision(info)
        info["is_success"] = self._last_success
        if not self.record_times:
            record.update(decision_time_s=None, execution_time_s=None, proposal_time_s=None)
        if terminated or truncated:
            record["episode"] = self.stats.to_dict(with_times=self.record_times)
        info[self.info_key] = record
        return obs, reward, terminated, truncated, info

    def _decision_record(self, decision, cands: _Candidates, rounds, predictor_failed, decision_time, audits,
                         threshold: float) -> dict:
        p_all = cands.p
        return dict(
            p_success=float(p_all[decision.index]) if decision.accepted else _max_or_nan(p_all),
            p_candidates=[float(p) for p in p_all], threshold=threshold, accepted=decision.accepted,
            executed=decision.accepted, chosen=-1 if decision.index is None else decision.index, replans=rounds,
            reason=decision.reason, candidate_reasons=list(cands.reasons), predictor_failed=predictor_failed,
            dropped_steps=cands.dropped[decision.index] if decision.accepted else 0,
            decision_time_s=decision_time, proposal_time_s=self._proposal_time, audit=audits,
        )

    # ----- deciding ------------------------------------------------------------------------------
    def _decide(self, first, threshold: float) -> tuple[Decision, _Candidates, int, bool]:
        cands, predictor_failed = self._score([first])
        decision = best_passing(cands.p, threshold)
        if predictor_failed and self.on_predictor_error == "execute" and cands.reasons[0] == "predictor_error":
            return Decision(0, "predictor_error_fail_open"), cands, 0, True
        rounds = 0
        if self.mode == "replan":
            while not decision.accepted and rounds < self.max_replans:
                rounds += 1
                self.stats.replans += 1
                feedback = dict(round=rounds, p_success=list(cands.p), threshold=threshold, reason=decision.reason)
                new, failed = self._score([self._propose(feedback) for _ in range(self.candidates_per_round)])
                predictor_failed |= failed
                round_decision = best_passing(new.p, threshold)
                if round_decision.accepted:
                    assert round_decision.index is not None  # accepted: an index
                    decision = Decision(len(cands.p) + round_decision.index, "accepted_after_replan")
                cands.extend(new)
            if not decision.accepted:
                decision = fallback_decision(cands.p, self.fallback)
        return decision, cands, rounds, predictor_failed

    def _propose(self, feedback: dict) -> Any:
        t0 = time.perf_counter()
        try:
            if hasattr(self.proposer, "propose"):
                return self.proposer.propose(self._last_obs, feedback)
            return self.proposer(self._last_obs, feedback)
        finally:
            self._proposal_time += time.perf_counter() - t0

    def _score(self, proposals: list) -> tuple[_Candidates, bool]:
        """The candidates (p NaN where a proposal cannot be scored), and whether the predictor failed."""
        cands = _Candidates(p=np.full(len(proposals), np.nan))
        trajectories = []
        for proposal in proposals:
            problem, run, dropped, traj = self._runnable(proposal)
            cands.reasons.append(problem or "scored")
            cands.runs.append(run)
            cands.dropped.append(dropped)
            trajectories.append(traj)
        valid = [i for i, r in enumerate(cands.reasons) if r == "scored"]
        scene_problem = self._scene_problem() if valid else None
        if scene_problem:  # the frame or instruction is bad: nothing can be scored
            for i in valid:
                cands.reasons[i] = scene_problem
            valid = []
        self.stats.proposals += len(proposals)
        self.stats.unscorable += sum(r != "scored" for r in cands.reasons)
        if not valid:
            return cands, False
        if self._start is None:  # the episode's first frame that passed the checks, kept even if the predictor fails
            frame, _, camera = self._scene_inputs()
            self._start = (np.array(frame), camera)  # a copy: the renderer may reuse its buffer
        try:
            cands.p[valid] = self._predict([cast(np.ndarray, trajectories[i]) for i in valid])  # scored: has one
        except Exception as error:  # fail closed or open, as configured; never execute silently
            log.warning("predictor failed (%s: %s); on_predictor_error=%s", type(error).__name__, error, self.on_predictor_error)
            self.stats.predictor_errors += 1
            for i in valid:
                cands.reasons[i] = "predictor_error"
            cands.p[:] = np.nan
            return cands, True
        return cands, False

    def _runnable(self, proposal) -> tuple[str | None, np.ndarray | None, int, np.ndarray | None]:
        """(problem, the float32 actions that would run, how many were cut, their planned trajectory):
        the chunk cut to the steps the episode has left; a problem and Nones when it cannot be scored."""
        space = cast(gym.spaces.Box, self.action_space)  # set by _chunk_space
        try:
            actions = chunk_actions(proposal)
        except (TypeError, ValueError) as error:  # ragged lists, objects numpy cannot read
            return f"bad_shape: expected a {space.shape[1]}-column array, got {error}", None, 0, None
        problem = chunk_problem(actions, space.low, space.high)
        if problem:
            return problem, None, 0, None
        if self._steps_left is not None and self._steps_left < 1:
            return "episode_over: the episode has no steps left (truncated); call reset()", None, 0, None
        run = actions[: self._steps_left].astype(np.float32)
        try:
            traj = self.adapter.trajectory(run)
        except ValueError as error:
            return f"no_trajectory: {error}", None, 0, None
        return None, run, len(actions) - len(run), traj

    def _scene_inputs(self) -> tuple[np.ndarray, str, Any]:
        """The frame, instruction and camera of this step, fetched once: replanning rounds share them
        (rendering is most of a decision's time)."""
        if self._scene is None:
            self._scene = (self.adapter.frame(), self.adapter.instruction(), self.adapter.camera())
        return self._scene

    def _scene_problem(self) -> str | None:
        """Why this step's frame or instruction cannot be scored (warned once per kind), or None."""
        frame, instruction, _ = self._scene_inputs()
        problem = frame_problem(frame, self.image_size) or instruction_problem(instruction)
        kind = problem.split(":")[0] if problem else None
        if kind and kind not in self._warned:
            self._warned.add(kind)
            log.warning("safety filter: %s; its candidates are not scored nor executed (warned once)", problem)
        return problem

    def _predict(self, trajectories: list[np.ndarray]) -> np.ndarray:
        frame, instruction, camera = self._scene_inputs()
        n = len(trajectories)
        cameras = [camera] * n if camera is not None else None
        extra = {}
        if getattr(self.predictor, "reads_start_frames", False) and self._start is not None:
            extra["start_images"] = np.stack([episode_start_frame(self._start, frame, camera)] * n)
        p = np.asarray(self.predictor.predict_proba(np.stack([frame] * n), [instruction] * n, trajectories, cameras=cameras,
                                                    **extra))
        problem = probability_problem(p, n)
        if problem:
            raise FloatingPointError(f"predictor output: {problem}")
        return p.astype(np.float64)

    # ----- acting ----------------------------------------------------------------------------------
    def _audit_rejected(self, cands: _Candidates, decision: Decision, threshold: float) -> dict[str, list]:
        """True outcome of each rejected candidate (below threshold or unscorable by the predictor).
        The executed one and those that passed but lost to a better one are not rejections: None."""
        outcomes: list[bool | None] = []
        for i, run in enumerate(cands.runs):
            passed = np.isfinite(cands.p[i]) and cands.p[i] >= threshold
            runnable = cands.reasons[i] in ("scored", "predictor_error")
            if i == decision.index or passed or not runnable:
                outcomes.append(None)
                continue
            would_succeed = bool(self.adapter.audit(run))
            self.stats.record_audit(would_succeed)
            outcomes.append(would_succeed)
        return dict(would_succeed=outcomes)

    def _execute(self, actions: np.ndarray, record: dict):
        t0 = time.perf_counter()
        total, steps = 0.0, 0
        steps_to_run = list(actions) + [actions[-1]] * self.settle_steps
        info: dict[str, Any]
        obs, terminated, truncated, info = self._last_obs, False, False, {}
        for a in steps_to_run:
            obs, reward, terminated, truncated, info = self.env.step(a)
            total += float(np.asarray(reward).sum())
            steps += 1
            if np.asarray(terminated).any() or np.asarray(truncated).any():
                break
        seconds = time.perf_counter() - t0
        success = bool(np.asarray(info.get("success", False)).any())
        self.stats.record_execution(steps, seconds, success)
        self._last_obs, self._last_success = obs, self._last_success or success
        record.update(execution_time_s=seconds, steps=steps, chunk_success=success, replan_wanted=not success)
        return obs, total, bool(np.asarray(terminated).any()), bool(np.asarray(truncated).any()), info

    def _refuse_key_collision(self, info: dict) -> None:
        if self.info_key in info:
            raise KeyError(f"info already has a {self.info_key!r} entry from the wrapped env; pass another info_key=")
