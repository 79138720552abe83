"""ManiSkill's motion planner as a second expert for stock tasks, on the real simulator."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.sim


@pytest.mark.parametrize("env_id", ["PickCube-v1", "PushCube-v1"])
def test_motion_planner_chunk_succeeds_and_fk_matches(sim_env_factory, env_id):
    from agents.motion_planning import MotionPlanningExpert
    from tmsp_gym.sim import Snapshot, run_chunk

    env = sim_env_factory(env_id, control_mode="pd_joint_pos")
    env.reset(seed=1)
    snap = Snapshot(env)
    before = env.unwrapped.get_state_dict()
    chunk = MotionPlanningExpert(env).propose()
    after = env.unwrapped.get_state_dict()
    # Proposing leaves the env where it was.
    np.testing.assert_allclose(
        before["articulations"]["panda"].numpy(), after["articulations"]["panda"].numpy(), rtol=0, atol=1e-6
    )
    assert chunk.control_mode == "pd_joint_pos" and chunk.actions.shape[1] == 8
    snap.restore()
    executed, success = run_chunk(env, chunk.actions, settle_steps=5)
    assert success
    err = np.linalg.norm(executed[:, :3] - chunk.ee_trajectory[:, :3], axis=1)
    assert np.median(err) < 0.015


def test_motion_planner_refuses_other_controllers(sim_env_factory):
    from agents.motion_planning import MotionPlanningExpert

    env = sim_env_factory("PickCube-v1")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="pd_joint_pos"):
        MotionPlanningExpert(env)
