"""agents.factories: the project's policies by name, its candidate slots and lead-ins (no simulator)."""

from __future__ import annotations

import pickle

import pytest

from agents.factories import (
    BCFactory,
    CandidateSlotsFactory,
    LeadInFactory,
    MotionPlannerFactory,
    expert,
    lead_in_factory,
    noisy_expert,
    policy_factory,
    project_policy,
)
from tests import user_policy


def test_project_policies_by_name():
    assert project_policy("expert") is expert and project_policy("noisy_expert") is noisy_expert
    assert project_policy("bc", "ckpt") == BCFactory("ckpt")
    assert project_policy("motion_planner") == MotionPlannerFactory()
    with pytest.raises(ValueError, match=r"project policies are \('noisy_expert', 'bc', 'expert', 'motion_planner'\), "
                                         r"got 'teleport'"):
        project_policy("teleport")


@pytest.mark.parametrize("name", ["noisy_expert", "bc", "expert"])
def test_the_projects_own_policies_act_in_the_tmsp_tasks(name):
    factory = project_policy(name)
    assert factory.env_ids == ("TMSPPick-v1", "TMSPPlace-v1", "TMSPPush-v1")
    assert not hasattr(factory, "env_kwargs")


def test_the_motion_planner_acts_in_the_stock_tasks_with_room_for_its_plans():
    assert MotionPlannerFactory.env_ids == ("PickCube-v1", "StackCube-v1", "PushCube-v1", "PullCube-v1",
                                            "LiftPegUpright-v1")
    # Three of the longest plans (256 steps, the filter's longest chunk), each with 10 settle steps.
    assert MotionPlannerFactory.env_kwargs == dict(control_mode="pd_joint_pos", max_episode_steps=798)


def test_a_name_is_a_project_policy_and_a_spec_a_users():
    assert policy_factory("expert") is expert
    assert policy_factory("tests.user_policy:make_policy") is user_policy.make_policy
    assert lead_in_factory("bc", "x") == LeadInFactory("bc", "x")
    assert lead_in_factory("tests.user_policy:make_policy") is user_policy.make_policy


def test_unknown_slots_and_lead_ins_are_clear_errors():
    with pytest.raises(ValueError, match="candidate slots must be from"):
        CandidateSlotsFactory(("expert", "teleport"))
    with pytest.raises(ValueError, match="candidate slots must be from"):
        CandidateSlotsFactory(())
    with pytest.raises(ValueError, match=r"lead-ins are \('noisy_expert', 'bc'\), got 'teleport'"):
        LeadInFactory("teleport")


@pytest.mark.parametrize("factory", [expert, noisy_expert, BCFactory("x"), MotionPlannerFactory(),
                                     CandidateSlotsFactory(("bc", "noise")), LeadInFactory("bc"), user_policy.make_policy])
def test_factories_pickle_for_the_collectors_workers(factory):
    assert pickle.loads(pickle.dumps(factory)) == factory
