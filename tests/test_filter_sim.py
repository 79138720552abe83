"""The safety filter on the real simulator with the shipped predictor."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def predictor():
    from tmsp import TMSPPredictor

    return TMSPPredictor.from_pretrained()


@pytest.fixture(scope="module")
def env(tmsp_gym_module):
    e = tmsp_gym_module.make_env("TMSPPick-v1", cpu_gym_wrapper=True)
    yield e
    e.close()


def state_of(env):
    return {k: v.clone() for k, v in env.unwrapped.get_state_dict()["actors"].items()}


def test_audit_restores_the_state_and_knows_the_outcome(env, predictor):
    from agents.expert import ScriptedExpert
    from agents.failures import FailureInjector
    from tmsp_gym.filter import FilterConfig, TMSPSafetyFilter

    f = TMSPSafetyFilter(env, predictor, threshold=1.0, config=FilterConfig(audit=True))  # rejects everything
    obs0, _ = f.reset(seed=5)
    before = state_of(env)
    _, _, _, _, info = f.step(ScriptedExpert(env).propose())
    rec = info["tmsp"]
    assert not rec["executed"] and rec["audit"]["would_succeed"] == [True]  # a false rejection
    assert 0.0 <= rec["p_success"] <= 1.0 and rec["decision_time_s"] > 0
    after = state_of(env)
    assert all(np.array_equal(before[k].numpy(), after[k].numpy()) for k in before)
    wrong = FailureInjector(env, np.random.default_rng(0)).propose(mode="wrong_object")
    _, _, _, _, info = f.step(wrong)
    assert info["tmsp"]["audit"]["would_succeed"] == [False]  # a true rejection
    assert (f.stats.false_rejections, f.stats.true_rejections) == (1, 1)


def test_accepted_expert_chunk_executes_and_succeeds(env, predictor):
    from agents.expert import ScriptedExpert
    from tmsp_gym.filter import TMSPSafetyFilter

    f = TMSPSafetyFilter(env, predictor, threshold=0.0)
    f.reset(seed=5)
    proposal = ScriptedExpert(env).propose()
    a = f.adapter
    expected = predictor.predict_proba(
        a.frame()[None], [a.instruction()], [a.trajectory(proposal.actions)], cameras=[a.camera()]
    )[0]
    _, reward, terminated, truncated, info = f.step(proposal)
    rec = info["tmsp"]
    assert rec["executed"] and rec["steps"] == len(proposal) + 10  # every action and settle step, success or not
    assert rec["chunk_success"] and info["is_success"] and info["success"]
    assert rec["p_success"] == pytest.approx(expected, abs=1e-6)  # the frame before execution was scored
    # The filter's planned trajectory for pd_ee_pose is the policy's own plan.
    np.testing.assert_allclose(a.trajectory(proposal.actions), proposal.ee_trajectory, atol=1e-5)


def test_a_failed_execution_in_the_simulator_raises_the_shipped_threshold(env, predictor):
    from agents.failures import FailureInjector
    from tmsp_gym.decision import raised_threshold
    from tmsp_gym.filter import TMSPSafetyFilter

    probe = TMSPSafetyFilter(env, predictor)
    probe.reset(seed=5)
    wrong = FailureInjector(env, np.random.default_rng(0)).propose(mode="wrong_object")
    a = probe.adapter
    p = predictor.predict_proba(a.frame()[None], [a.instruction()], [a.trajectory(wrong.actions)],
                                cameras=[a.camera()])[0]
    threshold = p / 2  # passes this chunk, so the simulator runs it; the shipped raise (test_predictor pins it)
    f = TMSPSafetyFilter(env, predictor, threshold=threshold)
    assert f.raise_per_failure == predictor.raise_per_failure > 0
    f.reset(seed=5)
    _, _, _, _, info = f.step(wrong)
    assert info["tmsp"]["executed"] and not info["tmsp"]["chunk_success"]  # the simulator says: failed
    _, _, _, _, info = f.step(wrong)
    assert info["tmsp"]["threshold"] == pytest.approx(raised_threshold(threshold, 1, predictor.raise_per_failure))
    assert f.stats.wasted_executions >= 1


def test_filtered_env_passes_gymnasium_check_env(env, predictor):
    from gymnasium.utils.env_checker import check_env

    from tmsp_gym.filter import FilterConfig, TMSPSafetyFilter

    # Close check skipped: ManiSkill's TimeLimit lacks RecordConstructorArgs (FACTS.md), not the filter.
    f = TMSPSafetyFilter(env, predictor, config=FilterConfig(record_times=False, chunk_len=16))
    check_env(f, skip_render_check=True, skip_close_check=True)


def test_unsupported_controller_is_refused_at_construction(tmsp_gym_module, predictor):
    from tmsp_gym.filter import TMSPSafetyFilter

    e = tmsp_gym_module.make_env("TMSPPick-v1", control_mode="pd_ee_delta_pos")
    try:
        with pytest.raises(ValueError, match="supported: "):
            TMSPSafetyFilter(e, predictor)
    finally:
        e.close()


def test_filtered_envs_run_in_a_sync_vector_env(tmsp_gym_module, predictor):
    import gymnasium as gym

    from agents.expert import ScriptedExpert
    from tmsp_gym.filter import FilterConfig, TMSPSafetyFilter
    from tmsp_gym.flatten import pad_chunk

    def make():
        return TMSPSafetyFilter(tmsp_gym_module.make_env("TMSPPick-v1", cpu_gym_wrapper=True), predictor,
                                threshold=0.0, config=FilterConfig(chunk_len=128))

    envs = gym.vector.SyncVectorEnv([make, make])
    try:
        envs.reset(seed=[11, 12])
        chunks = np.stack([pad_chunk(ScriptedExpert(e).propose().actions, 128) for e in envs.envs])
        _, _, _, _, info = envs.step(chunks)
        assert info["tmsp"]["executed"].tolist() == [True, True]
        assert info["is_success"].tolist() == [True, True]
    finally:
        envs.close()


def test_bad_sensor_or_instruction_is_refused_naming_the_real_cameras(env, predictor):
    from tmsp_gym.adapter import ManiSkillAdapter
    from tmsp_gym.checks import frame_problem
    from tmsp_gym.filter import FilterConfig, TMSPSafetyFilter

    with pytest.raises(ValueError, match=r"env has no camera 'hand_camera'; its cameras: \['base_camera'\] \(set FilterConfig\(sensor="):
        TMSPSafetyFilter(env, predictor, config=FilterConfig(sensor="hand_camera"))
    with pytest.raises(ValueError, match=r"instruction= must be a non-empty string.*got ' '"):
        TMSPSafetyFilter(env, predictor, config=FilterConfig(instruction=" "))
    adapter = ManiSkillAdapter(env)
    env.reset(seed=5)
    # The real camera passes the checks the filter makes at construction and at every step.
    assert adapter.frame_size == (predictor.image_size, predictor.image_size)
    assert frame_problem(adapter.frame(), predictor.image_size) is None


def test_an_env_without_cameras_is_refused_at_construction(tmsp_gym_module, predictor):
    from tmsp_gym.envs import TMSPPickEnv
    from tmsp_gym.filter import TMSPSafetyFilter
    from tmsp_gym.make import CPU_DEFAULTS

    class NoCameraPick(TMSPPickEnv):
        @property
        def _default_sensor_configs(self):
            return []

    e = NoCameraPick(**CPU_DEFAULTS)
    try:
        with pytest.raises(ValueError, match=r"NoCameraPick has no cameras; the safety filter scores each chunk "
                                             r"against an RGB camera frame: .*CameraConfig.*'base_camera'"):
            TMSPSafetyFilter(e, predictor)
    finally:
        e.close()


def test_a_chunk_longer_than_the_episode_has_left_runs_only_what_fits(env, predictor):
    from agents.expert import ScriptedExpert
    from tmsp_gym.filter import TMSPSafetyFilter

    f = TMSPSafetyFilter(env, predictor, threshold=0.0)
    f.reset(seed=5)
    assert f.adapter.steps_left() == 200  # TMSPPick-v1's time limit, read through ManiSkill's wrapper
    proposal = ScriptedExpert(env).propose()
    env.unwrapped._elapsed_steps[:] = 185  # 15 steps left: 5 actions and the 10 settle steps
    a = f.adapter
    fits = np.asarray(proposal.actions, np.float32)[:5]
    expected = predictor.predict_proba(a.frame()[None], [a.instruction()], [a.trajectory(fits)], cameras=[a.camera()])[0]
    _, _, _, truncated, info = f.step(proposal)
    rec = info["tmsp"]
    assert rec["executed"] and rec["steps"] == 5 + 10 and rec["dropped_steps"] == len(proposal) - 5 and truncated
    assert rec["p_success"] == pytest.approx(expected, abs=1e-6)  # the part that runs is what was scored
    _, _, _, _, info = f.step(proposal)
    assert not info["tmsp"]["executed"] and info["tmsp"]["candidate_reasons"][0].startswith("episode_over")


def test_a_rejected_step_keeps_maniskills_info(env, predictor):
    from agents.expert import ScriptedExpert
    from tmsp_gym.filter import TMSPSafetyFilter

    f = TMSPSafetyFilter(env, predictor, threshold=0.0)
    f.reset(seed=5)
    _, _, _, _, ran = f.step(ScriptedExpert(env).propose())
    assert ran["tmsp"]["executed"] and "elapsed_steps" in ran and "success" in ran
    _, _, _, _, info = f.step(np.full((4, env.action_space.shape[0]), np.nan, np.float32))  # not scored: nothing runs
    assert not info["tmsp"]["executed"] and info["tmsp"]["candidate_reasons"][0].startswith("non_finite")
    assert set(ran) == set(info) and int(info["elapsed_steps"]) == int(ran["elapsed_steps"])
    assert bool(info["success"]) == bool(ran["success"]) and info["is_success"] == ran["is_success"]
