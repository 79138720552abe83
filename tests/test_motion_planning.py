"""agents.motion_planning without the simulator: which errors apply where, and the clear errors."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from agents.motion_planning import PLANNER_ERRORS, STOCK_TASKS, MotionPlanningExpert, errors_for


def fake_env(env_id: str, control_mode: str = "pd_joint_pos") -> SimpleNamespace:
    """Just what the planner reads before it touches the simulator."""
    base = SimpleNamespace(spec=SimpleNamespace(id=env_id), control_mode=control_mode)
    return SimpleNamespace(unwrapped=base)


def test_every_stock_task_has_every_error_but_a_goal_that_is_an_orientation():
    assert set(STOCK_TASKS) == {"PickCube-v1", "StackCube-v1", "PushCube-v1", "PullCube-v1", "LiftPegUpright-v1"}
    assert errors_for(STOCK_TASKS["PickCube-v1"]) == PLANNER_ERRORS == ("noisy_goal", "grasp_offset", "truncated")
    assert errors_for(STOCK_TASKS["LiftPegUpright-v1"]) == ("grasp_offset", "truncated")


def test_an_unsupported_task_is_a_clear_error():
    with pytest.raises(ValueError, match=r"no motion-planning solution for 'TMSPPick-v1'; available: \['LiftPegUpright"):
        MotionPlanningExpert(fake_env("TMSPPick-v1"))


def test_the_planner_needs_joint_position_control():
    with pytest.raises(ValueError, match="needs control_mode='pd_joint_pos', env has 'pd_ee_pose'"):
        MotionPlanningExpert(fake_env("PickCube-v1", "pd_ee_pose"))


@pytest.mark.parametrize("weights, message", [
    ({"expert": 1.0, "teleport": 1.0}, "error weights are >= 0 for 'expert' and"),
    ({"expert": -1.0}, "error weights are >= 0"),
    ({"expert": 0.0, "truncated": 0.0}, "no positive weight"),
    ({"noisy_goal": 1.0}, "no positive weight"),  # LiftPegUpright has no goal position to displace
])
def test_bad_error_weights_are_clear_errors(weights, message):
    with pytest.raises(ValueError, match=message):
        MotionPlanningExpert(fake_env("LiftPegUpright-v1"), np.random.default_rng(0), weights)


def test_errors_are_drawn_from_an_rng_only():
    with pytest.raises(ValueError, match="give an rng with error_weights"):
        MotionPlanningExpert(fake_env("PickCube-v1"), None, {"expert": 1.0, "truncated": 1.0})
