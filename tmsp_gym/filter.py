"""TMSPSafetyFilter: screens each proposed trajectory chunk with the success predictor before the
robot moves.

    env = TMSPSafetyFilter(make_env("TMSPPick-v1", cpu_gym_wrapper=True), mode="reject")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(chunk)   # chunk: (T, A) controller actions
    info["tmsp"]   # p_success, threshold, accepted, replans, reason, decision_time_s, ...

One ``step`` is one chunk: it is converted to the planned end-effector trajectory, scored against
the current camera frame and the instruction, and either executed step by step on the wrapped env
(reward summed), followed by ``settle_steps`` holds of its last action, or not executed at all.
The chunk's outcome is the task's success after the last of those steps: execution does not stop
when the env reports success or termination on the way (``tmsp_gym.sim.run_plan``, the rule the
audit and the data labels follow too). In "replan" mode a proposer is asked for new candidates,
up to ``max_replans`` rounds, each round scored in one batch.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from tmsp_gym.accounting import EpisodeStats
from tmsp_gym.adapter import HOOKS_NOTE, ManiSkillAdapter, episode_steps_left, missing_adapter_methods
from tmsp_gym.decision import Decision, best_passing, fallback_decision
from tmsp_gym.decision_log import env_names
from tmsp_gym.filter_core import (
    FilterConfig,
    FilterCore,
    Scene,
    Scored,
    as_filter_config,
    check_frame_size,
    check_mode,
    chunk_actions,
    warn_if_uncalibrated,
)
from tmsp_gym.protocol import SuccessPredictor
from tmsp_gym.sim import run_plan

__all__ = ["TMSPSafetyFilter", "FilterConfig", "chunk_actions"]


def _max_or_nan(p: np.ndarray) -> float:
    finite = p[np.isfinite(p)]
    return float(finite.max()) if len(finite) else float("nan")


def chunk_space(space: gym.Space, chunk_len: int) -> gym.spaces.Box:
    """Box (chunk_len, A) of chunks of a flat Box (A,) action space."""
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"the wrapped env needs a flat Box action space, got {space}")
    return gym.spaces.Box(np.tile(space.low, (chunk_len, 1)), np.tile(space.high, (chunk_len, 1)), dtype=space.dtype)


class TMSPSafetyFilter(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """A gymnasium wrapper whose action is a chunk of the wrapped env's actions, Box (chunk_len, A).

    Chunks of any length 1..chunk_len are accepted. ``info[info_key]`` per step: p_success (of the
    executed candidate, else the best scored), p_candidates, threshold, accepted/executed, chosen
    (candidate index, -1: none), replans, reason, candidate_reasons, predictor_failed,
    decision_time_s, execution_time_s, steps, dropped_steps, chunk_success (False when nothing ran),
    replan_wanted, audit; at episode end also ``episode`` (``EpisodeStats``). Every value has one
    type across steps, so ``gymnasium.vector`` can stack infos. A step that executed nothing returns
    the last observation and the last info of the env (its ``success``, ``elapsed_steps``, ...) with
    ``info[info_key]`` beside them.

    Bad input never runs (``tmsp_gym.filter_core`` lists the checks; ``candidate_reasons`` says why,
    as ``"kind: expected ..., got ..."``): bad_shape (not (1..chunk_len, A), empty included),
    bad_dtype, non_finite, out_of_bounds, no_trajectory (the adapter cannot convert it),
    episode_over (fewer steps left than one action plus the settle steps: reset), bad_frame (not uint8 (H, W, 3) of the predictor's size),
    blank_frame (every pixel the same: the camera failed; warned once in the log), bad_instruction.
    These are refused whatever ``on_predictor_error`` says: fail-open is for the predictor, not for
    inputs. A chunk longer than the episode has left (``tmsp_gym.adapter.episode_steps_left``) is
    cut to the part that can run with its settle steps before the time limit, and that part is
    scored, audited and executed; ``dropped_steps`` counts what was cut (episode_over when not even
    one action and the settle steps fit). Exceptions raised by the env or the adapter propagate (nothing is executed).
    Instructions longer than the text encoder's window are truncated by it, with a warning; words
    outside the predictor's vocabulary are read as it reads them (``tmsp.vocabulary``), and those it
    cannot read are logged once per instruction. Args:
        env: a single ManiSkill env (``CPUGymWrapper`` outermost is best) or any env with ``adapter``.
        predictor: a ``tmsp_gym.protocol.SuccessPredictor``; None loads the shipped checkpoint
            (``tmsp.TMSPPredictor.from_pretrained()``).
        threshold: accept at p >= threshold; None takes the predictor's calibrated ``threshold``.
            Each executed chunk of the episode that failed raises its logit by ``raise_per_failure``
            (``tmsp_gym.decision.raised_threshold``); ``info[info_key]["threshold"]`` is the one applied.
        mode: "reject" (a rejected chunk is not executed and the same observation comes back) or
            "replan" (``proposer`` gives new candidates; the best one above threshold runs).
        config: the other options (``FilterConfig``). With ``log_dir`` every labelled decision is
            written there as dataset shards (``tmsp_gym.decision_log``): the executed chunk (its
            success) and, with ``audit``, each audited rejection (its outcome). Rejections that were
            not audited have no label and are not written. ``close()`` writes what is buffered.
        proposer: a ``ChunkPolicy`` (``propose(obs, feedback)``) or a callable ``(obs, feedback) -> chunk``;
            needed in "replan" mode.
        adapter: the env's hooks (``tmsp_gym.adapter.EnvAdapter``); None: a ``ManiSkillAdapter``
            with the config's sensor, instruction and settle_steps.
    """

    def __init__(
        self,
        env: gym.Env,
        predictor: SuccessPredictor | None = None,
        threshold: float | None = None,
        mode: str = "reject",
        *,
        config: FilterConfig | Mapping[str, Any] | None = None,
        proposer: Any = None,
        adapter: Any = None,
    ):
        config = as_filter_config(config)
        gym.utils.RecordConstructorArgs.__init__(self, threshold=threshold, mode=mode, config=config)
        gym.Wrapper.__init__(self, env)
        check_mode(mode, proposer)
        if adapter is None:
            adapter = ManiSkillAdapter(env, sensor=config.sensor, instruction=config.instruction,
                                       settle_steps=config.settle_steps)
        self._check_adapter(adapter, config.audit)
        self.adapter, self.config, self.mode, self.proposer = adapter, config, mode, proposer
        self.action_space = chunk_space(env.action_space, config.chunk_len)
        self.core = FilterCore(predictor, threshold, config, 1, self.action_space.low, self.action_space.high)
        warn_if_uncalibrated(self.core.predictor, threshold, env)
        self.predictor, self.threshold = self.core.predictor, self.core.threshold
        self.raise_per_failure, self.image_size = self.core.raise_per_failure, self.core.image_size
        check_frame_size(adapter, self.image_size)
        self.info_key = config.info_key
        self._names = env_names(env)  # (env id, task family) in the decision log
        self.stats = EpisodeStats()
        self._last_obs: Any = None
        self._last_info: dict = {}
        self._last_success = False
        self._proposal_time = 0.0
        self._scene: Scene | None = None
        self._steps_left: int | None = None

    # ----- construction checks ---------------------------------------------------------------------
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

    @property
    def episode_threshold(self) -> float:
        """The threshold the next decision applies: ``threshold``, raised per failed execution so far."""
        return float(self.core.thresholds()[0])

    # ----- gymnasium API ---------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset the env and the episode stats; ``info[info_key]`` holds the threshold and mode."""
        obs, info = self.env.reset(seed=seed, options=options)
        self.core.refuse_key_collision(info)
        self.stats = EpisodeStats()
        self.core.new_episodes([0], seed)
        self._remember(obs, info)
        self._last_success = bool(np.asarray(info.get("success", False)).any())
        info[self.info_key] = dict(threshold=self.threshold, mode=self.mode)
        return obs, info

    def step(self, action):
        """Score the (T, A) chunk (and, in replan mode, replanned ones); execute the chosen one or return the last obs."""
        t0 = time.perf_counter()
        self._proposal_time, self._scene = 0.0, None
        hook = getattr(self.adapter, "steps_left", None)  # optional in EnvAdapter
        self._steps_left = hook() if callable(hook) else episode_steps_left(self.env)
        threshold = self.episode_threshold
        decision, cands, rounds = self._decide(action, threshold)
        decision_time = time.perf_counter() - t0 - self._proposal_time  # the policy's own time is not the filter's
        self.stats.decisions += 1
        self.stats.decision_time_s += decision_time
        audits = self._audit_rejected(cands, decision, threshold) if self.config.audit else {}
        record = self._decision_record(decision, cands, rounds, decision_time, audits, threshold)
        if decision.accepted:
            obs, reward, terminated, truncated, info = self._execute(cands.runs[decision.index], record)
        else:
            # Copies: gymnasium users may keep and modify what they were given (the checker tests it).
            obs, info = copy.deepcopy(self._last_obs), copy.deepcopy(self._last_info)
            reward, terminated, truncated = self.config.reject_reward, False, False
            self.stats.rejected += 1
            record.update(execution_time_s=0.0, steps=0, chunk_success=False, replan_wanted=True)
        out_of_rejections = self.core.record_steps(np.array([decision.accepted]), np.array([record["chunk_success"]]))[0]
        truncated = bool(truncated or out_of_rejections)
        info["is_success"] = self._last_success
        if not self.config.record_times:
            record.update(decision_time_s=None, execution_time_s=None, proposal_time_s=None)
        if terminated or truncated:
            record["episode"] = self.stats.to_dict(with_times=self.config.record_times)
        info[self.info_key] = record
        self._log(cands, decision, record)
        return obs, reward, terminated, truncated, info

    def flush_log(self) -> None:
        """Write the decision log's buffer (``FilterConfig.log_dir``; nothing without a log)."""
        self.core.close_log()

    def close(self):
        """Write the decision log's buffer, then close the env."""
        self.flush_log()
        super().close()

    def _log(self, cands: Scored, decision: Decision, record: dict) -> None:
        """Log the executed candidate (its chunk's success) and the audited ones (their outcome)."""
        labels = [(i, bool(outcome), "audited") for i, outcome in enumerate(record["audit"].get("would_succeed", []))
                  if outcome is not None]
        if decision.accepted and decision.index is not None:
            labels.insert(0, (decision.index, bool(record["chunk_success"]), "executed"))
        if labels:  # a labelled candidate was scored (or failed the predictor): this step's scene was fetched
            assert self._scene is not None
            self.core.log_decision(0, self._scene, cands, sorted(labels), self._names)

    def _remember(self, obs: Any, info: dict) -> None:
        """Keep the env's last observation and info (a copy, before the filter adds its keys) for steps that run nothing."""
        self._last_obs, self._last_info = obs, copy.deepcopy(info)

    def _decision_record(self, decision: Decision, cands: Scored, rounds: int, decision_time: float, audits: dict,
                         threshold: float) -> dict:
        p_all = cands.p
        return dict(
            p_success=float(p_all[decision.index]) if decision.accepted else _max_or_nan(p_all),
            p_candidates=[float(p) for p in p_all], threshold=threshold, accepted=decision.accepted,
            executed=decision.accepted, chosen=-1 if decision.index is None else decision.index, replans=rounds,
            reason=decision.reason, candidate_reasons=list(cands.reasons), predictor_failed=bool(cands.failed.any()),
            dropped_steps=0 if decision.index is None else cands.dropped[decision.index],
            decision_time_s=decision_time, proposal_time_s=self._proposal_time, audit=audits,
        )

    # ----- deciding ------------------------------------------------------------------------------
    def _decide(self, first, threshold: float) -> tuple[Decision, Scored, int]:
        cands = self._score([first])
        decision = best_passing(cands.p, threshold)
        if cands.failed[0] and self.config.on_predictor_error == "execute":
            return Decision(0, "predictor_error_fail_open"), cands, 0
        rounds = 0
        if self.mode == "replan":
            while not decision.accepted and rounds < self.config.max_replans:
                rounds += 1
                self.stats.replans += 1
                feedback = dict(round=rounds, p_success=list(cands.p), threshold=threshold, reason=decision.reason)
                new = self._score([self._propose(feedback) for _ in range(self.config.candidates_per_round)])
                round_decision = best_passing(new.p, threshold)
                if round_decision.accepted:
                    assert round_decision.index is not None  # accepted: an index
                    decision = Decision(len(cands.p) + round_decision.index, "accepted_after_replan")
                cands.extend(new)
            if not decision.accepted:
                decision = fallback_decision(cands.p, self.config.fallback)
        return decision, cands, rounds

    def _propose(self, feedback: dict) -> Any:
        t0 = time.perf_counter()
        try:
            if hasattr(self.proposer, "propose"):  # a ChunkPolicy, or a plain callable
                return self.proposer.propose(self._last_obs, feedback)
            return self.proposer(self._last_obs, feedback)
        finally:
            self._proposal_time += time.perf_counter() - t0

    def _score(self, proposals: list) -> Scored:
        """The candidates of one round, scored in one predictor call (p NaN where one cannot be)."""
        cands = self.core.score(proposals, [0] * len(proposals), [self._steps_left],
                                lambda actions, _slot: self.adapter.trajectory(actions), self._scene_inputs)
        self.stats.proposals += len(proposals)
        self.stats.unscorable += sum(r != "scored" for r in cands.reasons)
        self.stats.predictor_errors += int(cands.failed.any())
        return cands

    def _scene_inputs(self) -> Scene:
        """The frame, instruction and camera of this step, fetched once: replanning rounds share them."""
        if self._scene is None:
            self._scene = ([self.adapter.frame()], [self.adapter.instruction()], [self.adapter.camera()])
        return self._scene

    # ----- acting ----------------------------------------------------------------------------------
    def _audit_rejected(self, cands: Scored, decision: Decision, threshold: float) -> dict[str, list]:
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
        """Run the chunk by the success rule (``tmsp_gym.sim.run_plan``) through the wrapped env:
        its actions then the settle steps, whatever the env reports on the way; the chunk's success
        is the last step's ``info["success"]`` and ``terminated`` the last step's. Only truncation
        ends it early, which the cut to the steps left (``FilterCore``) keeps from happening."""
        t0 = time.perf_counter()
        outputs = run_plan(self.env.step, actions, self.config.settle_steps,
                           stop=lambda out: bool(np.asarray(out[3]).any()))
        seconds = time.perf_counter() - t0
        obs, _, terminated, truncated, info = outputs[-1]
        total = sum(float(np.asarray(out[1]).sum()) for out in outputs)
        self.core.refuse_key_collision(info)
        success = bool(np.asarray(info.get("success", False)).any())
        self.stats.record_execution(len(outputs), seconds, success)
        self._remember(obs, info)
        self._last_success = self._last_success or success
        record.update(execution_time_s=seconds, steps=len(outputs), chunk_success=success, replan_wanted=not success)
        return obs, total, bool(np.asarray(terminated).any()), bool(np.asarray(truncated).any()), info
