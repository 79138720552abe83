"""ManiSkill's motion planner as a third-party expert for stock tasks, on the real simulator."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

pytestmark = pytest.mark.sim


def panda_state(env) -> np.ndarray:
    return env.unwrapped.get_state_dict()["articulations"]["panda"].numpy()


@pytest.mark.parametrize("env_id", ["PickCube-v1", "PushCube-v1"])
def test_motion_planner_chunk_succeeds_and_fk_matches(sim_env_factory, env_id):
    from agents.motion_planning import MotionPlanningExpert
    from tmsp_gym.sim import Snapshot, run_chunk

    env = sim_env_factory(env_id, control_mode="pd_joint_pos")
    env.reset(seed=1)
    snap = Snapshot(env)
    before = panda_state(env)
    chunk = MotionPlanningExpert(env).propose()
    # Proposing leaves the env where it was.
    np.testing.assert_allclose(before, panda_state(env), rtol=0, atol=1e-6)
    assert chunk.control_mode == "pd_joint_pos" and chunk.actions.shape[1] == 8
    assert chunk.mode == "expert" and chunk.info == {"planner": "mani_skill.motionplanning", "error": "expert"}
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


@pytest.fixture(scope="module")
def pick_env(sim_env_factory):
    return sim_env_factory("PickCube-v1", control_mode="pd_joint_pos")


@pytest.mark.parametrize("error, recorded", [("noisy_goal", {"shift", "yaw"}), ("grasp_offset", {"shift", "yaw"}),
                                             ("truncated", {"kept"})])
def test_each_error_changes_the_plan_and_is_named(pick_env, error, recorded):
    from agents.motion_planning import MotionPlanningExpert

    pick_env.reset(seed=1)
    before = pick_env.unwrapped.get_state_dict()
    planner = MotionPlanningExpert(pick_env, np.random.default_rng(0), {"expert": 1.0, error: 1.0})
    clean, wrong = planner.propose(error="expert"), planner.propose(error=error)
    assert wrong.mode == error and wrong.info["error"] == error and set(wrong.info) == {"planner", "error", *recorded}
    if error == "truncated":
        assert len(wrong) == wrong.info["kept"] < len(clean)
        # The same plan, cut (two plans from one state differ by the planner's numerics, ~1e-5 rad).
        np.testing.assert_allclose(wrong.actions, clean.actions[: len(wrong)], rtol=0, atol=1e-4)
    else:  # the plan reaches where the planner believed things were: it differs from the clean one
        assert np.linalg.norm(wrong.info["shift"]) > 0.005
        n = min(len(clean), len(wrong))
        assert np.abs(wrong.ee_trajectory[:n, :3] - clean.ee_trajectory[:n, :3]).max() > 0.005
    # The misperception is the planner's only: the scene is as it was.
    after = pick_env.unwrapped.get_state_dict()
    for name in ("cube", "goal_site"):
        np.testing.assert_allclose(after["actors"][name].numpy(), before["actors"][name].numpy(), rtol=0, atol=1e-6)


def test_an_error_the_task_lacks_is_a_clear_error(sim_env_factory):
    from agents.motion_planning import MotionPlanningExpert

    env = sim_env_factory("LiftPegUpright-v1", control_mode="pd_joint_pos")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"'noisy_goal' does not apply to lift_peg_upright"):
        MotionPlanningExpert(env, np.random.default_rng(0), {"expert": 1.0}).propose(error="noisy_goal")


def test_the_factory_pickles_and_builds_a_planner_for_its_cells(sim_env_factory):
    from agents.factories import PLANNER_ERROR_WEIGHTS, MotionPlannerFactory, project_policy
    from agents.motion_planning import MotionPlanningExpert
    from tmsp_gym.adapter import episode_steps_left
    from tmsp_gym.make import get_instruction

    factory = pickle.loads(pickle.dumps(project_policy("motion_planner")))
    assert factory == MotionPlannerFactory()
    env = sim_env_factory("PushCube-v1", cpu_gym_wrapper=True, **factory.env_kwargs)
    env.reset(seed=3)
    assert episode_steps_left(env) == factory.env_kwargs["max_episode_steps"]
    assert get_instruction(env)  # the stock task's built-in paraphrases
    policy = factory(env, np.random.default_rng(3))
    assert isinstance(policy, MotionPlanningExpert) and policy.weights == PLANNER_ERROR_WEIGHTS
    chunks = [policy.propose() for _ in range(3)]
    again = factory(env, np.random.default_rng(3))
    assert [c.mode for c in chunks] == [again.propose().mode for _ in range(3)]  # drawn from the rng only
