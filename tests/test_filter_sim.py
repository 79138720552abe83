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


# A chunk run after a restore repeats the original state's run closely, not bit for bit: PhysX keeps
# contact state that no snapshot reaches (every joint, velocity, drive target and controller field
# reads back equal). Largest differences over the run (TMSPPick-v1, seed 5, the expert's chunk, 38
# steps): run after an audit, joints 7.9e-4 rad, positions 7.1e-4 m, orientations 0.072 rad (the
# grasped ball, spinning); the audit's own run, from a restore, 7.2e-7 rad, 1.7e-7 m, 3.2e-3 rad. Two
# runs of the original state are equal bit for bit (reset with a rebuilt scene). An audit that left
# the arm where its run ended is off by 0.25 rad. The bounds: the measured, with room.
QPOS_ATOL, POSITION_ATOL, ANGLE_ATOL = 3e-3, 3e-3, 0.2


class StepRecorder:
    """Records the robot's joints and every actor's pose (position, quaternion) after each step of
    the base env: audits step it directly, the filter through the wrappers."""

    def __init__(self, env, monkeypatch):
        self.base, self.steps = env.unwrapped, []
        step = self.base.step

        def recording_step(action):
            out = step(action)
            actors = self.base.get_state_dict()["actors"]
            self.steps.append((self.base.agent.robot.get_qpos()[0].clone().numpy(),
                               {name: state[0, :7].clone().numpy() for name, state in actors.items()}))
            return out

        monkeypatch.setattr(self.base, "step", recording_step)

    def take(self) -> list:
        steps, self.steps = self.steps, []
        return steps


def assert_same_run(run, reference) -> None:
    """Equal step counts; joints, actor positions and orientations (as an angle) within the bounds."""
    assert len(run) == len(reference) > 0
    qpos = max(np.abs(a[0] - b[0]).max() for a, b in zip(run, reference))
    position = max(np.abs(a[1][k][:3] - b[1][k][:3]).max() for a, b in zip(run, reference) for k in b[1])
    angle = max(2 * np.arccos(min(1.0, abs(float(a[1][k][3:] @ b[1][k][3:])))) for a, b in zip(run, reference)
                for k in b[1])
    assert qpos <= QPOS_ATOL and position <= POSITION_ATOL and angle <= ANGLE_ATOL, (qpos, position, angle)


def state_of(env):
    return {k: v.clone() for k, v in env.unwrapped.get_state_dict()["actors"].items()}


def test_a_chunk_runs_after_an_audit_as_it_runs_without_one_and_as_the_audit_ran_it(env, predictor, monkeypatch):
    from agents.expert import ScriptedExpert
    from agents.failures import FailureInjector
    from tmsp_gym.filter import FilterConfig, TMSPSafetyFilter
    from tmsp_gym.sim import run_plan

    recorder = StepRecorder(env, monkeypatch)
    f = TMSPSafetyFilter(env, predictor, threshold=1.0, config=FilterConfig(audit=True))  # rejects everything
    reset = dict(seed=5, options={"reconfigure": True})  # a rebuilt scene: two runs of it are equal bit for bit
    f.reset(**reset)
    before = state_of(env)
    proposal = ScriptedExpert(env).propose()
    recorder.take()
    _, _, _, _, info = f.step(proposal)
    rec = info["tmsp"]
    assert not rec["executed"] and rec["audit"]["would_succeed"] == [True]  # a false rejection
    assert 0.0 <= rec["p_success"] <= 1.0 and rec["decision_time_s"] > 0
    assert (f.stats.false_rejections, f.stats.true_rejections) == (1, 0)
    audited = recorder.take()
    after = state_of(env)
    assert all(np.array_equal(before[k].numpy(), after[k].numpy()) for k in before)
    run_plan(env.step, proposal.actions, f.config.settle_steps)  # the filter's rule, after the audit
    after_audit, success_after_audit = recorder.take(), bool(env.unwrapped.evaluate()["success"][0])
    f.reset(**reset)
    run_plan(env.step, proposal.actions, f.config.settle_steps)  # the same chunk, never audited
    plain, success = recorder.take(), bool(env.unwrapped.evaluate()["success"][0])
    assert success_after_audit == success is True and len(plain) == len(proposal) + f.config.settle_steps
    assert_same_run(after_audit, plain)
    assert_same_run(audited, plain)  # the audit ran what executing it from the original state runs
    f.reset(seed=5)
    wrong = FailureInjector(env, np.random.default_rng(0)).propose(mode="wrong_object")
    _, _, _, _, info = f.step(wrong)
    assert info["tmsp"]["audit"]["would_succeed"] == [False]  # a true rejection
    assert (f.stats.false_rejections, f.stats.true_rejections) == (0, 1)  # a new episode's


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


def test_a_failed_execution_in_the_simulator_raises_the_threshold(env, predictor):
    from agents.failures import FailureInjector
    from tmsp_gym.decision import raised_threshold
    from tmsp_gym.filter import FilterConfig, TMSPSafetyFilter

    probe = TMSPSafetyFilter(env, predictor)
    probe.reset(seed=5)
    wrong = FailureInjector(env, np.random.default_rng(0)).propose(mode="wrong_object")
    a = probe.adapter
    p = predictor.predict_proba(a.frame()[None], [a.instruction()], [a.trajectory(wrong.actions)],
                                cameras=[a.camera()])[0]
    threshold = p / 2  # passes this chunk, so the simulator runs it
    f = TMSPSafetyFilter(env, predictor, threshold=threshold, config=FilterConfig(raise_per_failure=1.0))
    assert f.raise_per_failure == 1.0 != predictor.raise_per_failure  # the config's, over the checkpoint's
    f.reset(seed=5)
    _, _, _, _, info = f.step(wrong)
    assert info["tmsp"]["executed"] and not info["tmsp"]["chunk_success"]  # the simulator says: failed
    _, _, _, _, info = f.step(wrong)
    assert info["tmsp"]["threshold"] == pytest.approx(raised_threshold(threshold, 1, 1.0))
    assert info["tmsp"]["threshold"] > threshold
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
        with pytest.raises(ValueError, match=r"control mode 'pd_ee_delta_pos' is not supported by the safety filter; "
                                             r"supported: \['pd_ee_delta_pose', 'pd_ee_pose', 'pd_joint_pos', "
                                             r"'pd_joint_delta_pos'\]"):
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
