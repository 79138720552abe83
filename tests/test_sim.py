"""tmsp_gym.sim without the simulator: the success rule's plan and steps, and what a Snapshot restores
(on a fake ManiSkill-like env)."""

from __future__ import annotations

from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import torch

from tests.fakes import FakeChunkEnv
from tmsp_gym.sim import Snapshot, chunk_plan, run_plan


def test_the_plan_is_the_chunk_then_its_last_action_held():
    actions = np.array([[0.1, 0.2], [0.3, 0.4]])
    np.testing.assert_array_equal(chunk_plan(actions, 3), [[0.1, 0.2], [0.3, 0.4]] + [[0.3, 0.4]] * 3)
    np.testing.assert_array_equal(chunk_plan(actions, 0), actions)


def test_run_plan_steps_past_termination_and_stops_only_when_told():
    env = FakeChunkEnv()
    env.reset()
    env.terminate_on_success, env.sticky = True, False
    actions = np.array([[0.9, 0.0], [0.0, 0.0]], np.float32)  # succeeds (and terminates) first, then drops
    outputs = run_plan(env.step, actions, 2)
    assert len(outputs) == 4 and env.steps == 4
    assert [out[2] for out in outputs] == [True, False, False, False]
    assert outputs[-1][4]["success"] is False  # the outcome: the task's success after the last step
    outputs = run_plan(env.step, actions, 2, stop=lambda out: bool(out[2]))
    assert len(outputs) == 1 and env.steps == 5


class FakeController:
    """Fields as ManiSkill's PD controllers have them (a Pose-like target for the pd_ee_* ones)."""

    def __init__(self, with_pose: bool):
        self._target_qpos = torch.zeros(1, 3)
        self._start_qpos = torch.zeros(1, 3)
        self._step = 0
        if with_pose:
            self._target_pose = FakePose(torch.zeros(1, 7))


class FakePose:
    def __init__(self, raw_pose: torch.Tensor):
        self.raw_pose = raw_pose

    @classmethod
    def create(cls, raw_pose: torch.Tensor) -> FakePose:
        return cls(raw_pose)


class FakeRobot:
    def __init__(self):
        self.targets = torch.zeros(1, 4)

    def get_drive_targets(self):
        return self.targets  # the live values, as ManiSkill's CPU articulation reads them

    def get_active_joints(self):
        return ["j0", "j1", "j2", "j3"]

    def set_joint_drive_targets(self, targets, joints):
        assert joints == self.get_active_joints()
        self.targets = targets


class FakeManiSkillEnv(gym.Env):
    """The parts of a ManiSkill BaseEnv a Snapshot reads: a state dict whose tensors are live, a
    step counter, controllers and robot drive targets; step changes all of them in place."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,))
    action_space = gym.spaces.Box(-1.0, 1.0, (1,))

    def __init__(self):
        self.qpos = torch.zeros(1, 3)
        self._elapsed_steps = torch.zeros(1, dtype=torch.int32)
        controller = SimpleNamespace(controllers=dict(arm=FakeController(True), gripper=FakeController(False)))
        self.agent = SimpleNamespace(controller=controller, robot=FakeRobot())

    def get_state_dict(self):
        return dict(articulations=dict(robot=self.qpos))  # the live tensor

    def set_state_dict(self, state):
        self.qpos = state["articulations"]["robot"].clone()

    def reset(self, *, seed=None, options=None):
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.qpos += 1.0
        self._elapsed_steps += 1
        for c in self.agent.controller.controllers.values():
            c._target_qpos[:] += 1.0  # in place, as ManiSkill's mimic gripper controller does
            c._start_qpos = c._start_qpos + 1.0
            c._step += 1
            if hasattr(c, "_target_pose"):
                c._target_pose.raw_pose += 1.0
        self.agent.robot.targets += 1.0
        return np.zeros(1, np.float32), 0.0, False, False, {}


def test_a_snapshot_restores_state_controllers_drive_targets_and_step_counters_however_often():
    base = FakeManiSkillEnv()
    env = gym.wrappers.TimeLimit(base, 50)
    env.reset()
    env.step(np.zeros(1))
    snapshot = Snapshot(env)
    for _ in range(2):  # a restore is unaffected by what ran after it or after the snapshot
        for _ in range(3):
            env.step(np.zeros(1))
        snapshot.restore()
        assert base.qpos.tolist() == [[1.0] * 3] and base._elapsed_steps.tolist() == [1]
        assert env._elapsed_steps == 1  # Gymnasium's TimeLimit counts its own steps
        for c in base.agent.controller.controllers.values():
            assert c._target_qpos.tolist() == [[1.0] * 3] and c._start_qpos.tolist() == [[1.0] * 3] and c._step == 1
        assert base.agent.controller.controllers["arm"]._target_pose.raw_pose.tolist() == [[1.0] * 7]
        assert base.agent.robot.targets.tolist() == [[1.0] * 4]
