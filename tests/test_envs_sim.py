"""The instructed tasks on the real simulator: frames, instructions, experts, failures, checkers."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.sim

TASKS = ["TMSPPick-v1", "TMSPPlace-v1", "TMSPPush-v1"]


@pytest.fixture(scope="module")
def envs(sim_env_factory):
    return {env_id: sim_env_factory(env_id) for env_id in TASKS}


@pytest.mark.parametrize("env_id", TASKS)
def test_reset_gives_instruction_and_real_frame(envs, env_id):
    from tmsp_gym.make import get_instruction
    from tmsp_gym.sim import render_frame

    env = envs[env_id]
    env.reset(seed=3)
    text = get_instruction(env)
    assert isinstance(text, str) and len(text.split()) >= 3
    frame, k, e = render_frame(env)
    assert frame.dtype == np.uint8 and frame.shape == (128, 128, 3)
    assert frame.std() > 20 and len(np.unique(frame)) > 100  # a real rendering, not a blank
    assert k.shape == (3, 3) and e.shape == (3, 4)
    task = env.unwrapped.task_spec()
    assert task.family in env_id.lower() and len(task.distractors) >= 2


@pytest.mark.parametrize("env_id", TASKS)
def test_same_seed_same_scene_and_unseeded_resets_differ(envs, env_id):
    env = envs[env_id]
    env.reset(seed=11)
    a = (env.unwrapped.get_language_instruction(), env.unwrapped.task_spec().target_actor.pose.p.clone())
    env.reset(seed=11)
    b = (env.unwrapped.get_language_instruction(), env.unwrapped.task_spec().target_actor.pose.p.clone())
    assert a[0] == b[0] and np.array_equal(a[1].numpy(), b[1].numpy())
    texts = set()
    for _ in range(4):
        env.reset()
        texts.add(env.unwrapped.get_language_instruction())
    assert len(texts) >= 3


@pytest.mark.parametrize("env_id", TASKS)
def test_expert_succeeds_and_failures_mostly_fail(envs, env_id):
    from agents.failures import MODES_BY_FAMILY, FailureInjector
    from tmsp_gym.sim import Snapshot, run_chunk

    env = envs[env_id]
    expert_ok, failure_ok = [], []
    for seed in range(3):
        env.reset(seed=seed)
        snap = Snapshot(env)
        injector = FailureInjector(env, np.random.default_rng(seed))
        family = env.unwrapped.task_spec().family
        for mode in ("expert",) + tuple(m for m in MODES_BY_FAMILY[family] if m != "noise"):
            snap.restore()
            chunk = injector.propose(mode=mode)
            assert chunk.actions.shape[1] == 7 and chunk.ee_trajectory.shape == (len(chunk), 8)
            _, success = run_chunk(env, chunk.actions, settle_steps=10)
            (expert_ok if mode == "expert" else failure_ok).append(success)
    assert np.mean(expert_ok) >= 2 / 3
    assert np.mean(failure_ok) <= 1 / 3  # labels decide; a short truncation or small offset can still succeed


def test_snapshot_restores_bit_exactly(envs):
    from agents.expert import ScriptedExpert
    from tmsp_gym.sim import Snapshot, run_chunk
    from tmsp_gym.trajectory import read_tcp_state

    env = envs["TMSPPick-v1"]
    env.reset(seed=5)
    snap = Snapshot(env)
    chunk = ScriptedExpert(env).propose()
    runs = []
    for _ in range(2):
        snap.restore()
        executed, success = run_chunk(env, chunk.actions, 5)
        runs.append((executed, success, read_tcp_state(env)))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1]
    np.testing.assert_array_equal(runs[0][2], runs[1][2])


def test_planned_trajectory_matches_reached_tcp(envs):
    """pd_ee_pose targets are reached with at most a step of lag (2 cm at 0.4 m/s)."""
    from agents.expert import ScriptedExpert
    from tmsp_gym.sim import run_chunk

    env = envs["TMSPPick-v1"]
    env.reset(seed=6)
    chunk = ScriptedExpert(env).propose()
    executed, _ = run_chunk(env, chunk.actions, 0)
    err = np.linalg.norm(executed[:, :3] - chunk.ee_trajectory[:, :3], axis=1)
    assert np.median(err) < 0.03 and err[-1] < 0.02
    dots = np.abs(np.sum(executed[-5:, 3:7] * chunk.ee_trajectory[-5:, 3:7], axis=1))
    assert dots.min() > 0.99


@pytest.mark.parametrize("env_id", TASKS)
def test_gymnasium_and_sb3_checkers_pass(env_id, tmsp_gym_module):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = tmsp_gym_module.make_env(env_id, cpu_gym_wrapper=True)
    try:
        # Skipped: the display render check (no screen) and the close check (ManiSkill's TimeLimit
        # wrapper does not record constructor args).
        check_env(env, skip_render_check=True, skip_close_check=True)
        sb3_check_env(env, warn=True)
    finally:
        env.close()


def test_builtin_task_instruction_is_fixed_per_episode(sim_env_factory):
    from tmsp_gym.make import get_instruction

    env = sim_env_factory("PickCube-v1")
    env.reset(seed=4)
    first = get_instruction(env)
    env.unwrapped.step(env.action_space.sample())
    assert get_instruction(env) == first
    texts = set()
    for s in range(12):
        env.reset(seed=s)
        texts.add(get_instruction(env))
    assert len(texts) >= 2


def test_bad_construction_arguments(tmsp_gym_module):
    with pytest.raises(ValueError, match="num_objects"):
        tmsp_gym_module.make_env("TMSPPick-v1", num_objects=(3, 9))
    with pytest.raises(ValueError, match="camera_size"):
        tmsp_gym_module.make_env("TMSPPick-v1", camera_size=8)
