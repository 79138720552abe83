"""ManiSkill's own motion-planning solutions as a second, independent expert for stock tasks.

The solutions drive the env themselves from ``env.reset(seed)``. To make them propose a chunk from
the current state, they run against a recorder whose ``reset`` restores a snapshot of that state
and whose ``step`` records each action; afterwards the snapshot is restored, so proposing leaves
the env as it was. The planned trajectory is the forward kinematics of the joint targets.
"""

from __future__ import annotations

import importlib
from typing import Any

import gymnasium as gym
import numpy as np

from tmsp_gym.kinematics import TCPKinematics, pd_joint_pos_to_trajectory
from tmsp_gym.policy import Chunk
from tmsp_gym.sim import Snapshot

SOLUTIONS = {
    "PickCube-v1": "pick_cube",
    "StackCube-v1": "stack_cube",
    "PushCube-v1": "push_cube",
    "PullCube-v1": "pull_cube",
    "LiftPegUpright-v1": "lift_peg_upright",
}


class _Recorder(gym.Wrapper):
    def __init__(self, env: gym.Env, snapshot: Snapshot):
        super().__init__(env)
        self.snapshot = snapshot
        self.actions: list[np.ndarray] = []

    def reset(self, *, seed=None, options=None):
        self.snapshot.restore()
        return self.env.unwrapped.get_obs(), {}

    def step(self, action):
        self.actions.append(np.asarray(action, dtype=np.float32).reshape(-1))
        return self.env.unwrapped.step(action)


class MotionPlanningExpert:
    """Proposes the chunk ManiSkill's motion planner would execute (``pd_joint_pos``)."""

    control_mode = "pd_joint_pos"

    def __init__(self, env: gym.Env):
        env_id = env.unwrapped.spec.id if env.unwrapped.spec else None
        if env_id not in SOLUTIONS:
            raise ValueError(f"no motion-planning solution for {env_id!r}; available: {sorted(SOLUTIONS)}")
        base: Any = env.unwrapped  # a ManiSkill BaseEnv
        if base.control_mode != self.control_mode:
            raise ValueError(f"the motion planner needs control_mode='pd_joint_pos', env has {base.control_mode!r}")
        module = importlib.import_module(f"mani_skill.examples.motionplanning.panda.solutions.{SOLUTIONS[env_id]}")
        self.solve = module.solve
        self.env = env
        self.kinematics = TCPKinematics(env)

    def propose(self, obs: Any = None, feedback: dict[str, Any] | None = None) -> Chunk:
        """Run the motion planner from a snapshot, record its actions, restore the state and return them.

        Raises RuntimeError if the planner finds no plan.
        """
        snapshot = Snapshot(self.env)
        recorder = _Recorder(self.env, snapshot)
        try:
            result = self.solve(recorder, seed=None, debug=False, vis=False)
        finally:
            snapshot.restore()
        if result == -1 or not recorder.actions:
            raise RuntimeError("the motion planner found no plan from this state")
        actions = np.stack(recorder.actions)
        return Chunk(actions, pd_joint_pos_to_trajectory(self.kinematics, actions), self.control_mode, "expert",
                     {"planner": "mani_skill.motionplanning"})
