"""Generic perturbations (tmsp_gym.perturb) on plain arrays and a fake end-effector env."""

from __future__ import annotations

import pickle
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch

from tmsp_gym.chunks import ChunkConverter
from tmsp_gym.perturb import (
    ARM_SPACES,
    PERTURBATIONS,
    PerturbConfig,
    Perturbed,
    add_displacement,
    perturb_actions,
)
from tmsp_gym.policy import Chunk

CFG = PerturbConfig()


def fake_env(control_mode: str = "pd_ee_pose"):
    """What ChunkConverter reads of an env with an end-effector controller: the robot's root pose and TCP."""
    pose = SimpleNamespace(p=torch.tensor([[-0.615, 0.0, 0.0]]), q=torch.tensor([[1.0, 0.0, 0.0, 0.0]]))
    tcp = SimpleNamespace(pose=SimpleNamespace(p=torch.tensor([[0.0, 0.0, 0.2]]), q=torch.tensor([[0.0, 1.0, 0.0, 0.0]])))
    base = SimpleNamespace(control_mode=control_mode, single_action_space=gym.spaces.Box(-1, 1, (7,)),
                           agent=SimpleNamespace(robot=SimpleNamespace(pose=pose), tcp=tcp))
    return SimpleNamespace(unwrapped=base)


def reach_and_grasp(length: int = 40) -> np.ndarray:
    """(T, 7) pd_ee_pose actions: down to the object over the first half, then the gripper closes."""
    actions = np.zeros((length, 7), np.float32)
    actions[:, 0] = 0.6
    actions[:, 2] = np.linspace(0.2, 0.02, length)
    actions[:, 3] = np.pi
    actions[:, 6] = np.where(np.arange(length) < length // 2, 1.0, -1.0)
    return actions


class CountingPolicy:
    """A base policy that proposes ``actions`` and counts how often it was asked."""

    control_mode = "pd_ee_pose"

    def __init__(self, env, actions):
        self.env, self.actions, self.asked = env, actions, []

    def propose(self, obs=None, feedback=None):
        self.asked.append(feedback)
        converter = ChunkConverter(self.env)
        return Chunk(self.actions, converter(self.env, self.actions), self.control_mode, "expert")


@pytest.mark.parametrize("kind", PERTURBATIONS)
def test_each_perturbation_changes_the_chunk_and_keeps_its_width(kind):
    base = reach_and_grasp()
    out, mode, magnitude = perturb_actions(base, kind, np.random.default_rng(0), ARM_SPACES["pd_ee_pose"], CFG)
    assert out.shape[1] == 7 and 1 <= len(out) <= len(base)
    assert len(out) < len(base) if kind == "truncation" else len(out) == len(base)
    assert not np.array_equal(out, base[: len(out)]) or kind == "truncation"
    assert mode == ("perturb_ee_offset" if kind == "offset" else f"perturb_{kind}") and magnitude
    if kind in ("offset", "noise"):  # the position targets only: orientation and gripper untouched
        np.testing.assert_array_equal(out[:, 3:], base[:, 3:])
    if kind in ("gripper_timing", "truncation"):
        np.testing.assert_array_equal(out[:, :6], base[: len(out), :6])


def test_an_offset_is_ramped_in_and_then_held():
    base = reach_and_grasp()
    out, _, magnitude = perturb_actions(base, "offset", np.random.default_rng(1), ARM_SPACES["pd_ee_pose"], CFG)
    shift = out[:, :3] - base[:, :3]
    offset = np.array(magnitude["offset"])
    assert CFG.ee_offset_m[0] <= np.linalg.norm(offset) <= CFG.ee_offset_m[1] + 1e-4
    np.testing.assert_allclose(shift[0], offset / CFG.ramp_steps, atol=1e-4)  # no jump at the first step
    np.testing.assert_allclose(shift[CFG.ramp_steps - 1 :], np.tile(offset, (len(base) - CFG.ramp_steps + 1, 1)),
                               atol=1e-4)


def test_a_joint_offset_moves_the_arm_joints_only():
    base = np.zeros((30, 8))
    base[:, 7] = 1.0
    out, mode, _ = perturb_actions(base, "offset", np.random.default_rng(2), ARM_SPACES["pd_joint_pos"], CFG)
    assert mode == "perturb_joint_offset"
    norm = np.linalg.norm(out[-1, :7])
    assert CFG.joint_offset_rad[0] <= norm <= CFG.joint_offset_rad[1] and (out[:, 7] == 1.0).all()
    assert np.linalg.norm(out[0, :7]) == pytest.approx(norm / CFG.ramp_steps)


def test_delta_controllers_get_the_displacement_as_increments():
    space = ARM_SPACES["pd_ee_delta_pose"]
    displacement = np.cumsum(np.full((12, 3), 0.001), axis=0)
    out = add_displacement(np.zeros((12, 7)), displacement, space)
    np.testing.assert_allclose(np.cumsum(out[:, :3], axis=0) * space.step_scale, displacement)


def test_gripper_timing_moves_the_close_earlier_or_later():
    base = reach_and_grasp()
    closes_at = {}
    for seed in range(20):
        out, _, magnitude = perturb_actions(base, "gripper_timing", np.random.default_rng(seed),
                                            ARM_SPACES["pd_ee_pose"], CFG)
        shift = magnitude["gripper_earlier_by"]
        assert CFG.gripper_shift_steps[0] <= abs(shift) <= CFG.gripper_shift_steps[1]
        closes_at[shift] = int(np.argmax(out[:, 6] < 0))
    assert all(at == len(base) // 2 - shift for shift, at in closes_at.items())
    assert min(closes_at) < 0 < max(closes_at)  # both directions are drawn


def test_perturbations_repeat_by_seed_and_differ_across_seeds():
    env = fake_env()

    def candidates(seed):
        policy = Perturbed(lambda e, rng: CountingPolicy(e, reach_and_grasp()))(env, np.random.default_rng(seed))
        return [policy.propose(None, None if k == 0 else dict(candidate=k)) for k in range(6)]

    a, b, c = candidates(0), candidates(0), candidates(1)
    assert [x.mode for x in a] == [x.mode for x in b]
    assert all(np.array_equal(x.actions, y.actions) for x, y in zip(a, b))
    assert not all(np.array_equal(x.actions, y.actions) for x, y in zip(a[1:], c[1:]))


def test_the_base_is_asked_once_per_state_and_each_perturbation_has_its_own_trajectory():
    env = fake_env()
    bases = []

    def factory(e, rng):
        bases.append(CountingPolicy(e, reach_and_grasp()))
        return bases[-1]

    policy = Perturbed(factory)(env, np.random.default_rng(3))
    first = policy.propose(None, None)
    assert first.mode == "expert"
    perturbed = [policy.propose(None, dict(candidate=k)) for k in range(1, 9)]
    assert bases[0].asked == [None]  # candidate 0 asked the base; the others reused its chunk
    converter = ChunkConverter(env)
    for chunk in perturbed:
        assert chunk.mode.startswith("perturb_") and chunk.info["base_mode"] == "expert"
        assert chunk.actions.dtype == np.float32
        np.testing.assert_array_equal(chunk.ee_trajectory, converter(env, chunk.actions))
    policy.propose(None, None)  # a new state: the base is asked again
    policy.propose(None, dict(rejected=True))  # feedback of another kind is the base's
    assert bases[0].asked == [None, None, dict(rejected=True)]


def test_both_outcomes_are_drawn_for_every_perturbation():
    """A stand-in success rule: the chunk's end within 2 cm of the base's, the gripper closing
    within 3 steps of the base's close, and at least 90 % of its steps."""
    base = reach_and_grasp()
    rng = np.random.default_rng(4)

    def succeeds(out):
        closes = int(np.argmax(out[:, 6] < 0)) if (out[:, 6] < 0).any() else len(base)
        return (len(out) >= 0.9 * len(base) and np.linalg.norm(out[-1, :3] - base[-1, :3]) < 0.02
                and abs(closes - len(base) // 2) <= 3)

    for kind in PERTURBATIONS:
        outcomes = {succeeds(perturb_actions(base, kind, rng, ARM_SPACES["pd_ee_pose"], CFG)[0]) for _ in range(60)}
        assert outcomes == {True, False}, kind


def test_a_gripper_that_never_moves_draws_another_perturbation():
    env = fake_env()
    still = reach_and_grasp()
    still[:, 6] = 1.0
    policy = Perturbed(lambda e, rng: CountingPolicy(e, still))(env, np.random.default_rng(5))
    policy.propose()
    modes = {policy.propose(None, dict(candidate=k)).mode for k in range(1, 40)}
    assert modes == {"perturb_ee_offset", "perturb_truncation", "perturb_noise"}


class WithOptions:
    env_ids = ("PickCube-v1",)
    env_kwargs = dict(control_mode="pd_joint_pos", max_episode_steps=800)

    def __call__(self, env, rng):
        raise AssertionError("not built here")


def test_the_factory_acts_where_its_base_does_and_pickles():
    wrapped = Perturbed(WithOptions())
    assert wrapped.env_ids == ("PickCube-v1",)
    assert wrapped.env_kwargs == dict(control_mode="pd_joint_pos", max_episode_steps=800)
    assert Perturbed(lambda e, r: None).env_ids is None and Perturbed(lambda e, r: None).env_kwargs == {}
    assert pickle.loads(pickle.dumps(wrapped)).env_ids == ("PickCube-v1",)


def test_a_base_in_another_control_mode_is_refused():
    class JointPolicy(CountingPolicy):
        control_mode = "pd_joint_pos"

    with pytest.raises(ValueError, match="the base policy proposes 'pd_joint_pos' chunks, the env runs 'pd_ee_pose'"):
        Perturbed(lambda e, rng: JointPolicy(e, reach_and_grasp()))(fake_env(), np.random.default_rng(0))


@pytest.mark.parametrize("kwargs, message", [
    (dict(kinds=("offset", "wobble")), "kinds must be one or more of ('offset', 'gripper_timing', 'truncation', "
                                       "'noise'), got ('offset', 'wobble')"),
    (dict(kinds=()), "kinds must be one or more of ('offset', 'gripper_timing', 'truncation', 'noise'), got ()"),
    (dict(ee_offset_m=(0.05, 0.01)), "ee_offset_m must be a range 0 <= low <= high, got (0.05, 0.01)"),
    (dict(keep_fraction=(0.5, 1.5)), "keep_fraction must be within [0, 1], ramp_steps and noise_window >= 1; "
                                     "got (0.5, 1.5), 10, 15"),
    (dict(ramp_steps=0), "keep_fraction must be within [0, 1], ramp_steps and noise_window >= 1; "
                         "got (0.6, 0.98), 0, 15"),
])
def test_config_errors_show_the_value(kwargs, message):
    with pytest.raises(ValueError) as error:
        PerturbConfig(**kwargs)
    assert str(error.value) == message
