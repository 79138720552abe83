"""A policy that is not the project's, as a user would write one: the workflows' ``--policy
tests.user_policy:make_policy`` runs it (tests/test_user_policy_sim.py).

It reads the target object's position from the task (privileged, like a motion planner) and
proposes a straight-line reach above it, a jittered descent and a close of the gripper, in
``pd_ee_pose`` actions, using only tmsp_gym's public API.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from tmsp_gym.envs.base import ROBOT_BASE_XYZ
from tmsp_gym.policy import Chunk
from tmsp_gym.trajectory import GRIPPER_CLOSED, GRIPPER_OPEN, pd_ee_pose_actions, pd_ee_pose_to_trajectory

STEPS = 12


class ReachAndClose:
    """Reach above the target, descend to it with a few centimetres of noise, close the gripper."""

    control_mode = "pd_ee_pose"

    def __init__(self, env, rng: np.random.Generator):
        self.env, self.rng = env, rng

    def propose(self, obs: Any, feedback: dict[str, Any] | None = None) -> Chunk:
        """A new jitter each time it is asked; the mode says whether it was re-asked."""
        base = self.env.unwrapped
        start = base.agent.tcp.pose.p[0].cpu().numpy().astype(np.float64)
        target = base.task_spec().target_actor.pose.p[0].cpu().numpy().astype(np.float64)
        goal = target + np.r_[self.rng.normal(0.0, 0.02, 2), 0.0]
        above = goal + np.array([0.0, 0.0, 0.08])
        t = np.linspace(0.0, 1.0, STEPS // 2)[:, None]
        positions = np.concatenate([start + t * (above - start), above + t * (goal - above)])
        gripper = np.r_[np.full(STEPS - 2, GRIPPER_OPEN), np.full(2, GRIPPER_CLOSED)]
        actions = pd_ee_pose_actions(positions, np.zeros(STEPS), gripper, ROBOT_BASE_XYZ)
        mode = "reach" if feedback is None else "reach_again"
        return Chunk(actions, pd_ee_pose_to_trajectory(actions, ROBOT_BASE_XYZ), self.control_mode, mode)


def make_policy(env, rng: np.random.Generator) -> ReachAndClose:
    """The factory the workflows call: (env, rng) -> ChunkPolicy."""
    return ReachAndClose(env, rng)


NOT_CALLABLE = 3  # for the loader's error tests
