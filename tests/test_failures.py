"""Failure modes as edits of the expert's keyframe plan (pure, no simulator)."""

from __future__ import annotations

import numpy as np
import pytest

from agents.expert import Keyframe, interpolate_keyframes, pick_keyframes, place_keyframes, push_keyframes
from agents.failures import (
    FAILURE_MODES,
    MODES_BY_FAMILY,
    early_close,
    midair_release,
    misplacement,
    missed_grasp_high,
    missed_grasp_offset,
    noisy,
)
from tmsp_gym.trajectory import GRIPPER_CLOSED, GRIPPER_OPEN

OBJ = np.array([0.05, -0.02, 0.02])
DEST = np.array([-0.05, 0.1, 0.03])


def pick_plan():
    return pick_keyframes(OBJ, 0.3, lift_to=0.15)


def place_plan():
    return pick_keyframes(OBJ, 0.3, lift_to=0.13) + place_keyframes(DEST, 0.3, 0.13)


def by_phase(plan, phase):
    return [k for k in plan if k.phase == phase]


def rng():
    return np.random.default_rng(0)


def test_expert_pick_closes_at_the_object_and_lifts():
    close = by_phase(pick_plan(), "close")[0]
    assert close.gripper == GRIPPER_CLOSED and close.pos == pytest.approx(tuple(OBJ))
    assert by_phase(pick_plan(), "lift")[0].pos[2] == pytest.approx(0.15)


def test_missed_grasp_offset_moves_the_grasp_sideways_3_to_5_cm():
    plan = missed_grasp_offset(pick_plan(), "pick", rng())
    dxy = np.array(by_phase(plan, "close")[0].pos[:2]) - OBJ[:2]
    assert 0.03 <= np.linalg.norm(dxy) <= 0.05


def test_missed_grasp_high_closes_above_the_object():
    dz = by_phase(missed_grasp_high(pick_plan(), "pick", rng()), "close")[0].pos[2] - OBJ[2]
    assert 0.04 <= dz <= 0.06


def test_early_close_closes_before_reaching():
    plan = early_close(pick_plan(), "pick", rng())
    early = by_phase(plan, "early_close")[0]
    assert early.gripper == GRIPPER_CLOSED and early.pos[2] - OBJ[2] >= 0.03
    assert plan.index(early) < plan.index(by_phase(plan, "descend")[0])


@pytest.mark.parametrize("family, plan_fn", [("pick", pick_plan), ("place", place_plan)])
def test_midair_release_opens_while_carrying_and_stays_open(family, plan_fn):
    plan = midair_release(plan_fn(), family, rng())
    i = plan.index(by_phase(plan, "release_midair")[0])
    assert plan[i].gripper == GRIPPER_OPEN
    assert all(k.gripper == GRIPPER_OPEN for k in plan[i:])
    assert plan[i].pos[2] > OBJ[2] + 0.01  # in the air


def test_misplacement_moves_the_destination_8_to_12_cm():
    plan = misplacement(place_plan(), "place", rng())
    shift = np.array(by_phase(plan, "release")[0].pos[:2]) - DEST[:2]
    assert 0.08 <= np.linalg.norm(shift) <= 0.12
    low = misplacement(pick_plan(), "pick", rng())
    assert by_phase(low, "lift")[0].pos[2] < 0.05


def test_push_offset_moves_contact_and_push_line():
    plan = push_keyframes(OBJ[:2], DEST[:2])
    edited = missed_grasp_offset(plan, "push", rng())
    a, b = by_phase(plan, "push")[0], by_phase(edited, "push")[0]
    assert 0.03 <= np.linalg.norm(np.subtract(a.pos, b.pos)) <= 0.05


def test_noise_changes_every_keyframe():
    plan = pick_plan()
    edited = noisy(plan, "pick", rng())
    assert all(a.pos != b.pos for a, b in zip(plan, edited))


def test_every_family_has_the_common_modes():
    for family, modes in MODES_BY_FAMILY.items():
        assert {"wrong_object", "truncated", "noise", "misplacement", "missed_grasp_offset"} <= set(modes), family
    assert set(MODES_BY_FAMILY["pick"]) == set(FAILURE_MODES)


def test_interpolation_respects_max_step_and_holds():
    start = Keyframe((0.0, 0.0, 0.3), 0.0, GRIPPER_OPEN)
    pos, yaw, grip = interpolate_keyframes(start, pick_plan(), max_step=0.02)
    steps = np.linalg.norm(np.diff(np.vstack([start.pos, pos]), axis=0), axis=1)
    assert steps.max() <= 0.02 + 1e-9
    assert (grip == GRIPPER_CLOSED).sum() >= 6 and len(pos) == len(yaw) == len(grip)
