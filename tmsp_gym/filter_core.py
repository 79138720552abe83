"""The safety filters' one core: options, predictor set-up, checking and scoring candidates, the
start frame and the failure memory. ``TMSPSafetyFilter`` (one env) and ``TMSPBatchedSafetyFilter``
(N sub-envs) are thin wrappers over ``FilterCore``; each sub-env is a "slot" (the single filter has one).

A candidate is scored in this order, and the first problem found is its reason (``tmsp_gym.checks``
for the kinds): its shape, dtype and bounds, the episode's steps left (the chunk is cut to what can
run with its ``settle_steps`` before the time limit, and that part is scored), its conversion to a trajectory by the adapter, its slot's frame and
instruction, then the predictor's output. A candidate with a problem is never executed; a predictor
that raises or returns bad output fails closed or open as ``on_predictor_error`` says.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tmsp_gym.checks import chunk_problem, frame_problem, instruction_problem, probability_problem
from tmsp_gym.decision import FALLBACKS, MODES, check_raise_per_failure, check_threshold, raised_threshold
from tmsp_gym.decision_log import DecisionLog, decision_scene, labelled_sample
from tmsp_gym.protocol import Camera, SuccessPredictor

log = logging.getLogger(__name__)
PREDICTOR_ERROR_POLICIES = ("reject", "execute")
Scene = tuple[Sequence[Any], Sequence[Any], Sequence[Camera | None]]  # per slot: frames, instructions, cameras


@dataclass(frozen=True)
class FilterConfig:
    """The options of both safety filters (threshold and mode are constructor arguments)."""

    raise_per_failure: float | None = None  # threshold logit raise per failed execution of the episode; None: predictor's
    chunk_len: int = 256  # longest chunk accepted: the action space is Box (chunk_len, A)
    max_replans: int = 3  # "replan" mode: rounds of new proposals before the fallback
    candidates_per_round: int = 2  # "replan" mode: proposals scored together per round
    fallback: str = "reject"  # no candidate passed after all rounds: "reject" (run nothing) or "best" (run the best)
    reject_reward: float = 0.0  # the reward of a step (of a sub-env) that executed nothing
    max_rejections: int | None = 16  # truncate an episode after this many steps that executed nothing; None: never
    audit: bool = False  # single filter: run each rejected candidate from a snapshot to learn its true outcome
    on_predictor_error: str = "reject"  # predictor raised or returned bad output: "reject" (closed) or "execute" (open)
    info_key: str = "tmsp"  # where the decision record goes in info (refused if the env uses it)
    record_times: bool = True  # wall-clock times in info (False: None, for checkers that compare infos)
    sensor: str = "base_camera"  # the ManiSkill camera scored (default adapters)
    instruction: str | Sequence[str] | Callable | None = None  # default adapters: fixed text(s), env -> str, or task's
    settle_steps: int = 10  # steps an executed chunk's last action is held before success is read
    # Write every labelled decision (executed chunks; audited rejections) to this folder as dataset
    # shards and a manifest (tmsp_gym.decision_log); None: no log. log_split: the split they go in.
    log_dir: str | None = None
    log_every: int = 200  # labelled samples (candidates) buffered before a shard is written (and at close())
    log_split: str = "train"

    def __post_init__(self) -> None:
        if self.raise_per_failure is not None:
            check_raise_per_failure(self.raise_per_failure)
        _check_at_least(self.chunk_len, 1, "chunk_len")
        _check_at_least(self.max_replans, 0, "max_replans")
        _check_at_least(self.candidates_per_round, 1, "candidates_per_round")
        _check_at_least(self.settle_steps, 0, "settle_steps")
        if self.max_rejections is not None:
            _check_at_least(self.max_rejections, 1, "max_rejections")
        _check_choice(self.fallback, FALLBACKS, "fallback")
        _check_choice(self.on_predictor_error, PREDICTOR_ERROR_POLICIES, "on_predictor_error")
        if not math.isfinite(self.reject_reward):
            raise ValueError(f"Expect `reject_reward` finite, got {self.reject_reward}")
        if not isinstance(self.info_key, str) or not self.info_key:
            raise ValueError(f"Expect `info_key` a non-empty string, got {self.info_key!r}")
        _check_at_least(self.log_every, 1, "log_every")
        _check_choice(self.log_split, ("train", "val", "test"), "log_split")


def as_filter_config(config: FilterConfig | Mapping[str, Any] | None) -> FilterConfig:
    """A filter's options: None gives the defaults, a mapping its fields (what a wrapper's spec holds
    once read back from JSON: ``env.spec.to_json()`` writes the config as a dict)."""
    if config is None:
        return FilterConfig()
    if isinstance(config, FilterConfig):
        return config
    if isinstance(config, Mapping):
        return FilterConfig(**config)
    raise TypeError(f"Expect `config` a FilterConfig, a mapping of its fields or None, got {type(config).__name__}")


def _check_at_least(value: Any, low: int, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"Expect `{name}` >= {low} (an integer), got {value!r}")


def _check_choice(value: Any, choices: tuple[str, ...], name: str) -> None:
    if value not in choices:
        raise ValueError(f"Expect `{name}` one of {choices}, got {value!r}")


def check_mode(mode: str, proposer: Any, modes: tuple[str, ...] = MODES) -> None:
    """Refuse an unknown mode, or "replan" without a proposer."""
    _check_choice(mode, modes, "mode")
    if mode == "replan" and proposer is None:
        raise ValueError("mode='replan' needs a proposer (a ChunkPolicy or a callable (obs, feedback) -> chunk)")


def check_frame_size(adapter: Any, image_size: int | None) -> None:
    """Refuse an adapter whose camera (its optional ``frame_size``, (H, W)) is not the predictor's size."""
    size = getattr(adapter, "frame_size", None)
    if image_size is not None and size is not None and tuple(size) != (image_size, image_size):
        raise ValueError(
            f"the camera renders {size[0]}x{size[1]} frames but the predictor reads {image_size}x{image_size}; "
            f"make the env with a {image_size}x{image_size} camera (TMSP* tasks: camera_size={image_size})"
        )


def chunk_actions(proposal: Any) -> np.ndarray:
    """Actions of a proposal: anything with ``.actions`` (a ``Chunk``) or anything array-like."""
    return np.asarray(getattr(proposal, "actions", proposal))


def episode_start_frame(start: tuple[np.ndarray, Camera | None], frame: np.ndarray, camera: Camera | None) -> np.ndarray:
    """The frame a predictor reads the destination in: the episode's first (``start`` = (frame,
    camera)) while the camera has not moved since, else ``frame`` (a moved camera's pixels no longer
    match). A destination does not move; after a failed chunk the arm, over the table, may hide it."""
    start_frame, start_camera = start
    if (start_camera is None) != (camera is None):
        return frame
    if camera is not None and start_camera is not None:
        if not all(np.allclose(a, b) for a, b in zip(start_camera, camera)):
            return frame
    return start_frame


@dataclass
class Scored:
    """Candidates of one decision: what each would run (None: unscorable), how many of its actions
    were cut because its episode ends first, its planned trajectory (None: unscorable), its
    probability (NaN: not scored), its reason ("scored" or the problem) and whether the predictor failed on it."""

    runs: list[np.ndarray | None] = field(default_factory=list)
    dropped: list[int] = field(default_factory=list)
    trajectories: list[np.ndarray | None] = field(default_factory=list)
    p: np.ndarray = field(default_factory=lambda: np.zeros(0))
    reasons: list[str] = field(default_factory=list)
    failed: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))

    def extend(self, other: Scored) -> None:
        """Append another round's candidates."""
        self.runs += other.runs
        self.dropped += other.dropped
        self.trajectories += other.trajectories
        self.p = np.concatenate([self.p, other.p])
        self.reasons += other.reasons
        self.failed = np.concatenate([self.failed, other.failed])


def load_default_predictor() -> SuccessPredictor:
    """The shipped checkpoint (``tmsp.TMSPPredictor.from_pretrained()``)."""
    from tmsp import TMSPPredictor  # heavy (torch models): only when no predictor is given

    return TMSPPredictor.from_pretrained()


def warn_if_uncalibrated(predictor: SuccessPredictor, threshold: float | None, env: Any) -> None:
    """Warn when the predictor's own operating point is used in a task it was not chosen on: the
    false-rejection bound of its ``threshold_source`` (its ``tasks``) does not cover that task."""
    spec = getattr(getattr(env, "unwrapped", env), "spec", None)
    source = (getattr(predictor, "metadata", None) or {}).get("threshold_source") or {}
    tasks = source.get("tasks")
    if threshold is None and spec is not None and tasks and spec.id not in tasks:
        log.warning("the predictor's operating point was chosen on %s, not %s: its false-rejection bound "
                    "(alpha %s) does not hold here; choose one for this task (docs/BENCHMARKS.md)",
                    ", ".join(tasks), spec.id, source.get("alpha"))


class FilterCore:
    """Scoring and per-slot memory shared by both filters.

    ``low`` / ``high``: (chunk_len, A) bounds of one slot's chunk. Per slot it keeps the failed
    executions of the episode (``failures``, which raise its threshold), the steps that executed
    nothing (``rejections``), the episode's first scored frame (``starts``) and its reset seed
    (``episode_seeds``, -1: none given). With ``config.log_dir``, ``log`` is the ``DecisionLog``.
    """

    def __init__(self, predictor: SuccessPredictor | None, threshold: float | None, config: FilterConfig,
                 num_slots: int, low: np.ndarray, high: np.ndarray):
        self.predictor: SuccessPredictor = predictor if predictor is not None else load_default_predictor()
        self.config = config
        self.threshold = check_threshold(self.predictor.threshold if threshold is None else threshold)
        rise = config.raise_per_failure
        self.raise_per_failure = check_raise_per_failure(self.predictor.raise_per_failure if rise is None else rise)
        self.image_size = self.predictor.image_size
        self.low, self.high = low, high
        self.failures = np.zeros(num_slots, dtype=np.int64)
        self.rejections = np.zeros(num_slots, dtype=np.int64)
        self.starts: list[tuple[np.ndarray, Camera | None] | None] = [None] * num_slots
        self.episode_seeds = np.full(num_slots, -1, dtype=np.int64)
        self.predictor_errors = 0  # failed predictor calls since construction
        self.log = DecisionLog(config.log_dir, config.log_every, config.log_split) if config.log_dir else None
        self._warned: set[str] = set()

    def thresholds(self) -> np.ndarray:
        """(slots,) the threshold each slot's next decision applies: raised per failed execution."""
        return np.array([raised_threshold(self.threshold, int(k), self.raise_per_failure) for k in self.failures])

    def new_episodes(self, slots: Sequence[int] | np.ndarray, seed: Any = None) -> None:
        """Forget the failures, rejections and start frames of the slots whose episode ended or was
        reset; ``seed``: the reset's (an int for all of them, or one per slot; None: -1, unknown)."""
        slots = np.asarray(slots, dtype=np.int64).reshape(-1)
        given = np.asarray(-1 if seed is None else seed, dtype=np.int64).reshape(-1)
        seeds = given if len(given) == len(slots) else np.full(len(slots), given[0] if len(given) == 1 else -1)
        for i, s in zip(slots, seeds):
            self.failures[i], self.rejections[i], self.starts[i], self.episode_seeds[i] = 0, 0, None, s

    def log_decision(self, slot: int, scene: Scene, cands: Scored, labels: Sequence[tuple[int, bool, str]],
                     names: tuple[str, str], first: int = 0) -> None:
        """Add to the log (if any) slot ``slot``'s decision: its scene and each labelled candidate
        (index into ``cands``, outcome, mode "executed" or "audited"), numbered from ``first``."""
        if self.log is None or not labels:
            return
        frames, instructions, cameras = scene
        start = self.starts[slot]
        start_frame = frames[slot] if start is None else episode_start_frame(start, frames[slot], cameras[slot])
        record = decision_scene(*names, int(self.episode_seeds[slot]), frames[slot], start_frame, instructions[slot],
                                cameras[slot])
        for i, outcome, mode in labels:
            trajectory, run = cands.trajectories[i], cands.runs[i]
            if trajectory is not None and run is not None:
                record.samples.append(labelled_sample(trajectory, run, outcome, mode, i - first, cands.p[i]))
        self.log.add(record)

    def close_log(self) -> None:
        """Write the log's buffer (nothing without a log)."""
        if self.log is not None:
            self.log.close()

    def record_steps(self, executed: np.ndarray, success: np.ndarray) -> np.ndarray:
        """Count each slot's step: a failed execution raises its threshold, a step that ran nothing
        is a rejection; returns (slots,) True where ``max_rejections`` truncates the episode."""
        self.failures += executed & ~success
        self.rejections += ~executed
        limit = self.config.max_rejections
        return ~executed & (self.rejections >= limit) if limit is not None else np.zeros_like(executed)

    def refuse_key_collision(self, info: dict) -> None:
        """Raise if the env's info already uses the filter's key."""
        if self.config.info_key in info:
            raise KeyError(f"info already has a {self.config.info_key!r} entry from the wrapped env; "
                           "pass another FilterConfig(info_key=)")

    # ----- scoring -------------------------------------------------------------------------------
    def score(self, proposals: Sequence[Any], slots: Sequence[int], steps_left: Sequence[int | None],
              trajectory: Callable[[np.ndarray, int], np.ndarray], scene: Callable[[], Scene]) -> Scored:
        """Check and score candidate ``proposals[j]`` of slot ``slots[j]`` in one predictor call.
        ``steps_left``: per slot (None: no limit); ``trajectory(actions, slot)`` converts a chunk;
        ``scene()`` gives every slot's frame, instruction and camera (called once, and only if a
        candidate passes the chunk checks: rendering is most of a decision's time)."""
        n = len(proposals)
        out = Scored(p=np.full(n, np.nan), failed=np.zeros(n, bool))
        trajectories = out.trajectories
        for proposal, slot in zip(proposals, slots):
            problem, run, dropped, traj = self._runnable(proposal, steps_left[slot], trajectory, slot)
            out.reasons.append(problem or "scored")
            out.runs.append(run)
            out.dropped.append(dropped)
            trajectories.append(traj)
        valid = [j for j, r in enumerate(out.reasons) if r == "scored"]
        if not valid:
            return out
        inputs = scene()
        frames, instructions, cameras = inputs
        for j in valid:
            problem = self._scene_problem(frames[slots[j]], instructions[slots[j]])
            if problem:
                out.reasons[j] = problem
        valid = [j for j in valid if out.reasons[j] == "scored"]
        if not valid:
            return out
        for j in valid:  # each slot's first frame that passed the checks, kept even if the predictor fails
            if self.starts[slots[j]] is None:  # a copy: the renderer may reuse its buffer
                self.starts[slots[j]] = (np.array(frames[slots[j]]), cameras[slots[j]])
        try:
            out.p[valid] = self._predict([slots[j] for j in valid], [trajectories[j] for j in valid], inputs)
        except Exception as error:  # fail closed or open, as configured; never execute silently
            log.warning("predictor failed (%s: %s); on_predictor_error=%s", type(error).__name__, error,
                        self.config.on_predictor_error)
            self.predictor_errors += 1
            for j in valid:
                out.reasons[j] = "predictor_error"
            out.failed[valid] = True
        return out

    def _runnable(self, proposal: Any, left: int | None, trajectory: Callable[[np.ndarray, int], np.ndarray],
                  slot: int) -> tuple[str | None, np.ndarray | None, int, np.ndarray | None]:
        """(problem, the float32 actions that would run, how many were cut, their planned trajectory):
        the chunk cut so that it and its settle steps fit in the steps its episode has left (its
        outcome is read after them: ``tmsp_gym.sim.run_plan``); a problem and Nones when it cannot be scored."""
        try:
            actions = chunk_actions(proposal)
        except (TypeError, ValueError) as error:  # ragged lists, objects numpy cannot read
            return f"bad_shape: expected a {self.low.shape[1]}-column array, got {error}", None, 0, None
        problem = chunk_problem(actions, self.low, self.high)
        if problem:
            return problem, None, 0, None
        settle = self.config.settle_steps
        if left is not None and left - settle < 1:  # an executed chunk needs its settle steps too
            return (f"episode_over: {left} steps left, fewer steps left than the settle steps ({settle}) plus one "
                    "action; call reset()"), None, 0, None
        run = (actions if left is None else actions[:left - settle]).astype(np.float32)
        try:
            traj = trajectory(run, slot)
        except ValueError as error:
            return f"no_trajectory: {error}", None, 0, None
        return None, run, len(actions) - len(run), traj

    def _scene_problem(self, frame: Any, instruction: Any) -> str | None:
        """Why a slot's frame or instruction cannot be scored (warned once per kind), or None."""
        problem = frame_problem(frame, self.image_size) or instruction_problem(instruction)
        kind = problem.split(":")[0] if problem else None
        if kind and kind not in self._warned:
            self._warned.add(kind)
            log.warning("safety filter: %s; its candidates are not scored nor executed (warned once)", problem)
        return problem

    def _predict(self, slots: list[int], trajectories: list, scene: Scene) -> np.ndarray:
        frames, instructions, cameras = scene
        images = np.stack([frames[s] for s in slots])
        cams = [cameras[s] for s in slots]
        known = [c for c in cams if c is not None]
        starts = None
        if self.predictor.reads_start_frames:
            starts = np.stack([episode_start_frame(self.starts[s], frames[s], cameras[s]) for s in slots])  # type: ignore[arg-type]
        p = np.asarray(self.predictor.predict_proba(
            images, [instructions[s] for s in slots], trajectories,
            cameras=known if len(known) == len(cams) else None, start_images=starts))
        problem = probability_problem(p, len(slots))
        if problem:
            raise FloatingPointError(f"predictor output: {problem}")
        return p.astype(np.float64)
