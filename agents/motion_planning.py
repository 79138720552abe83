"""ManiSkill's own motion-planning solutions as a third-party expert for the stock tasks, with the
errors a real planner suffers.

The solutions drive the env themselves from ``env.reset(seed)``. To make them propose a chunk from
the current state, they run against a recorder whose ``reset`` restores a snapshot of that state
and whose ``step`` records each action; afterwards the snapshot is restored, so proposing leaves
the env as it was. The planned trajectory is the forward kinematics of the joint targets.

A planner's errors come from what it perceives: for "noisy_goal" and "grasp_offset" the recorder
displaces the goal or the manipulated object before the solution reads the scene, so the recorded
plan reaches for where the planner believed things were; replayed on the true state, it misses by
that much. "truncated" cuts the recorded plan short. Magnitudes are drawn from ranges, so some
erroneous plans still succeed: the simulator decides, never the error's name.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import sapien
from transforms3d.euler import euler2quat
from transforms3d.quaternions import qmult

from tmsp_gym.filter_core import FilterConfig
from tmsp_gym.kinematics import TCPKinematics, pd_joint_pos_to_trajectory
from tmsp_gym.policy import Chunk, NoProposalError
from tmsp_gym.sim import Snapshot

PLANNER = "mani_skill.motionplanning"
PLANNER_ERRORS = ("noisy_goal", "grasp_offset", "truncated")
GOAL_SCALE = (0.5, 2.0)  # a noisy goal is displaced by this many times the task's goal tolerance
KEEP = (0.5, 0.95)  # a truncated plan keeps this fraction of its steps
MAX_PLAN_STEPS = FilterConfig.chunk_len  # a longer plan is cut here: the safety filter's longest chunk


@dataclass(frozen=True)
class StockTask:
    """What a stock task's solution reads, and how far its planner's errors reach.

    ``target`` is the env attribute of the object grasped or pushed, ``goal`` the actor whose position
    is the goal (None where the goal is an orientation), within ``goal_tolerance`` metres of which the
    task still succeeds. A grasp offset believes the target ``grasp_shift`` metres (a range) off its
    centre, turned up to ``grasp_yaw`` radians about the vertical.
    """

    solution: str  # module of mani_skill.examples.motionplanning.panda.solutions
    target: str
    goal: str | None
    goal_tolerance: float = 0.0
    grasp_shift: tuple[float, float] = (0.01, 0.03)
    grasp_yaw: float = float(np.deg2rad(30.0))
    goal_is_object: bool = False  # the goal is a movable object: a displaced one is kept clear of the target


# The tolerances are the tasks' own (PickCube's goal_thresh, the push tasks' goal_radius) but for
# StackCube: past a cube's half size the top cube tips off. Pushing is forgiving sideways and a
# peg is long (turning it moves the grasp point 0.10 m along its axis), hence their grasp ranges.
STOCK_TASKS = {
    "PickCube-v1": StockTask("pick_cube", "cube", "goal_site", 0.025),
    "StackCube-v1": StockTask("stack_cube", "cubeA", "cubeB", 0.02, goal_is_object=True),
    "PushCube-v1": StockTask("push_cube", "obj", "goal_region", 0.1, grasp_shift=(0.03, 0.06)),
    "PullCube-v1": StockTask("pull_cube", "obj", "goal_region", 0.1, grasp_shift=(0.03, 0.06)),
    "LiftPegUpright-v1": StockTask("lift_peg_upright", "peg", None, grasp_shift=(0.005, 0.02),
                                   grasp_yaw=float(np.deg2rad(10.0))),
}


def errors_for(task: StockTask) -> tuple[str, ...]:
    """The planner errors that apply to ``task`` (a goal that is an orientation is not displaced)."""
    return tuple(e for e in PLANNER_ERRORS if e != "noisy_goal" or task.goal is not None)


def _random_direction(rng: np.random.Generator) -> np.ndarray:
    angle = rng.uniform(-np.pi, np.pi)
    return np.array([np.cos(angle), np.sin(angle), 0.0])


def _move(actor: Any, shift: np.ndarray, yaw: float = 0.0) -> None:
    """Put ``actor`` ``shift`` (xyz) from where it is, turned ``yaw`` about the vertical."""
    pose = actor.pose.sp
    actor.set_pose(sapien.Pose(pose.p + shift, qmult(euler2quat(0.0, 0.0, yaw), pose.q)))


def _away_from(shift: np.ndarray, moved: Any, other: Any) -> np.ndarray:
    """``shift`` flipped if it brings ``moved`` closer to ``other`` (two objects must not overlap)."""
    apart = (moved.pose.sp.p - other.pose.sp.p)[:2]
    return -shift if float(np.dot(shift[:2], apart)) < 0.0 else shift


class _Recorder(gym.Wrapper):
    """The env as the solution sees it: ``reset`` restores the snapshot and applies ``perceive`` (the
    planner's misperception, if any), ``step`` records each action."""

    def __init__(self, env: gym.Env, snapshot: Snapshot, perceive: Callable[[], None] | None = None):
        super().__init__(env)
        self.snapshot, self.perceive = snapshot, perceive
        self.actions: list[np.ndarray] = []

    def reset(self, *, seed=None, options=None):
        self.snapshot.restore()
        if self.perceive is not None:
            self.perceive()
        return self.env.unwrapped.get_obs(), {}

    def step(self, action):
        self.actions.append(np.asarray(action, dtype=np.float32).reshape(-1))
        return self.env.unwrapped.step(action)


class MotionPlanningExpert:
    """Proposes the chunk ManiSkill's motion planner would execute (``pd_joint_pos``).

    With ``error_weights`` (relative weights of "expert", the clean plan, and of ``PLANNER_ERRORS``)
    each proposal draws its error from ``rng``; errors that do not apply to the task are dropped.
    Without, every plan is clean. Each chunk's ``mode`` names its error ("expert": none) and its
    ``info`` the drawn magnitudes.
    """

    control_mode = "pd_joint_pos"

    def __init__(self, env: gym.Env, rng: np.random.Generator | None = None,
                 error_weights: Mapping[str, float] | None = None):
        env_id = env.unwrapped.spec.id if env.unwrapped.spec else None
        if env_id not in STOCK_TASKS:
            raise ValueError(f"no motion-planning solution for {env_id!r}; available: {sorted(STOCK_TASKS)}")
        base: Any = env.unwrapped  # a ManiSkill BaseEnv
        if base.control_mode != self.control_mode:
            raise ValueError(f"the motion planner needs control_mode='pd_joint_pos', env has {base.control_mode!r}")
        self.task = STOCK_TASKS[env_id]
        self.weights = self._check_weights(error_weights or {"expert": 1.0})
        if rng is None and set(self.weights) != {"expert"}:
            raise ValueError("planner errors are drawn per proposal: give an rng with error_weights")
        module = importlib.import_module(f"mani_skill.examples.motionplanning.panda.solutions.{self.task.solution}")
        self.solve = module.solve
        self.env, self.rng = env, rng
        self.kinematics = TCPKinematics(env)

    def _check_weights(self, weights: Mapping[str, float]) -> dict[str, float]:
        """The weights of the modes that apply to this task; raises on unknown modes or no weight."""
        unknown = set(weights) - {"expert", *PLANNER_ERRORS}
        if unknown or any(w < 0 for w in weights.values()):
            raise ValueError(f"error weights are >= 0 for 'expert' and {PLANNER_ERRORS}, got {dict(weights)}")
        kept = {m: float(w) for m, w in weights.items() if m == "expert" or m in errors_for(self.task)}
        if sum(kept.values()) <= 0:
            raise ValueError(f"no positive weight among the modes of this task: {dict(weights)}")
        return kept

    def draw_error(self) -> str:
        """A mode ("expert" or a planner error) drawn by the weights."""
        if self.rng is None:
            return "expert"
        names = sorted(self.weights)
        p = np.array([self.weights[n] for n in names])
        return names[int(self.rng.choice(len(names), p=p / p.sum()))]

    def propose(self, obs: Any = None, feedback: dict[str, Any] | None = None, error: str | None = None) -> Chunk:
        """Plan from the current state with ``error`` (drawn if None), restore the state, return the plan.

        A plan longer than ``MAX_PLAN_STEPS`` is cut there (``info["cut_to"]``). Raises ValueError for
        an error that does not apply to the task or without an rng, NoProposalError if the planner
        finds no plan.
        """
        error = error if error is not None else self.draw_error()
        info: dict[str, Any] = {"planner": PLANNER, "error": error}
        if error == "expert":
            actions = self._plan(None)
        else:
            actions = self._plan_with_error(error, self._rng_for(error), info)
        if len(actions) > MAX_PLAN_STEPS:
            info["cut_to"], actions = MAX_PLAN_STEPS, actions[:MAX_PLAN_STEPS]
        return Chunk(actions, pd_joint_pos_to_trajectory(self.kinematics, actions), self.control_mode, error, info)

    def _rng_for(self, error: str) -> np.random.Generator:
        """The generator ``error``'s magnitudes are drawn from; raises if the error does not apply or none."""
        if error not in errors_for(self.task):
            raise ValueError(f"error {error!r} does not apply to {self.task.solution}; it has {errors_for(self.task)}")
        if self.rng is None:
            raise ValueError(f"error {error!r} draws its magnitude from an rng: give the planner one")
        return self.rng

    def _plan_with_error(self, error: str, rng: np.random.Generator, info: dict[str, Any]) -> np.ndarray:
        """The plan as ``error`` corrupts it, its magnitudes recorded in ``info``."""
        if error == "truncated":
            actions = self._plan(None)
            info["kept"] = keep = max(2, int(len(actions) * rng.uniform(*KEEP)))
            return actions[:keep]
        return self._plan(self._misperception(error, rng, info))

    def _plan(self, perceive: Callable[[], None] | None) -> np.ndarray:
        """(T, 8) actions the solution records from the current state as perceived; the state is restored."""
        snapshot = Snapshot(self.env)
        recorder = _Recorder(self.env, snapshot, perceive)
        try:
            result = self.solve(recorder, seed=None, debug=False, vis=False)
        finally:
            snapshot.restore()
        if result == -1 or not recorder.actions:
            raise NoProposalError("the motion planner found no plan from this state")
        return np.stack(recorder.actions)

    def _misperception(self, error: str, rng: np.random.Generator, info: dict[str, Any]) -> Callable[[], None]:
        """Draw the displacement of ``error`` (recorded in ``info``); return what applies it to the scene."""
        base: Any = self.env.unwrapped
        task, direction = self.task, _random_direction(rng)
        if error == "noisy_goal":
            assert task.goal is not None  # errors_for drops noisy_goal where there is none
            moved, other, yaw = getattr(base, task.goal), getattr(base, task.target), 0.0
            shift = direction * task.goal_tolerance * rng.uniform(*GOAL_SCALE)
        else:
            moved, other = getattr(base, task.target), getattr(base, task.goal) if task.goal else None
            yaw = float(rng.uniform(-task.grasp_yaw, task.grasp_yaw))
            shift = direction * rng.uniform(*task.grasp_shift)
        if task.goal_is_object:
            shift = _away_from(shift, moved, other)
        info.update(shift=[round(float(v), 4) for v in shift[:2]], yaw=round(yaw, 4))
        return lambda: _move(moved, shift, yaw)
