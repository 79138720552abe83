"""The batched filter's ManiSkill path on the CPU sim (num_envs=1 there: ManiSkill's CPU backend runs
one env per process; N >= 2 is tested with fakes in test_batched_filter.py)."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.sim


@pytest.mark.parametrize("mode", ["pd_ee_delta_pose", "pd_ee_pose", "pd_joint_pos", "pd_joint_delta_pos"])
def test_hold_actions_keep_the_robot_still(sim_env_factory, mode):
    from tmsp_gym.chunks import ChunkConverter

    env = sim_env_factory("TMSPPick-v1", control_mode=mode)
    env.reset(seed=1)
    convert = ChunkConverter(env)
    start = env.unwrapped.agent.tcp.pose.p[0].cpu().numpy().copy()
    for _ in range(10):
        env.unwrapped.step(convert.hold_actions(env)[0])
    moved = np.linalg.norm(env.unwrapped.agent.tcp.pose.p[0].cpu().numpy() - start)
    assert moved < 0.005


def test_batched_filter_scores_and_runs_on_the_real_env(sim_env_factory):
    from agents.expert import ScriptedExpert
    from tmsp import TMSPPredictor
    from tmsp_gym.batched_filter import TMSPBatchedSafetyFilter
    from tmsp_gym.filter_core import FilterConfig

    env = sim_env_factory("TMSPPick-v1")
    predictor = TMSPPredictor.from_pretrained()
    f = TMSPBatchedSafetyFilter(env, predictor, threshold=0.0, config=FilterConfig(settle_steps=0))
    f.reset(seed=5)
    proposal = ScriptedExpert(env).propose()
    _, reward, terminated, _, info = f.step(proposal.actions[None])
    rec = info["tmsp"]
    assert rec["accepted"].tolist() == [True] and 0.0 <= rec["p_success"][0] <= 1.0
    assert rec["steps"][0] == len(proposal) and rec["chunk_success"].tolist() == [True]  # not stopped by success
    assert terminated.tolist() == [True]  # ManiSkill terminates on success: read at the chunk's last step
    assert bool(env.unwrapped.evaluate()["success"][0])


def test_batched_filter_cuts_a_chunk_at_the_real_time_limit(sim_env_factory):
    from agents.expert import ScriptedExpert
    from tests.fakes import FakePredictor
    from tmsp_gym.batched_filter import TMSPBatchedSafetyFilter
    from tmsp_gym.chunks import ChunkConverter
    from tmsp_gym.filter_core import FilterConfig

    env = sim_env_factory("TMSPPick-v1")
    f = TMSPBatchedSafetyFilter(env, FakePredictor(), threshold=0.0, config=FilterConfig(settle_steps=0))
    f.reset(seed=5)
    proposal = ScriptedExpert(env).propose()
    hold = ChunkConverter(env).hold_actions(env)
    for _ in range(int(f.adapter.steps_left()[0]) - 5):  # leave 5 steps before the 200-step limit
        env.step(hold)
    assert f.adapter.steps_left().tolist() == [5]
    _, _, _, truncated, info = f.step(proposal.actions[None])
    rec = info["tmsp"]
    assert rec["steps"].tolist() == [5] and rec["dropped_steps"].tolist() == [len(proposal) - 5]
    assert truncated.tolist() == [True] and f.adapter.steps_left().tolist() == [0]


def test_batched_filter_runs_under_maniskill_vector_env(sim_env_factory):
    import torch
    from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

    from agents.expert import ScriptedExpert
    from tests.fakes import FakePredictor
    from tmsp_gym.batched_filter import TMSPBatchedSafetyFilter

    env = sim_env_factory("TMSPPick-v1")
    f = TMSPBatchedSafetyFilter(env, FakePredictor(), threshold=0.0)
    vec = ManiSkillVectorEnv(f, auto_reset=True, ignore_terminations=True)
    assert vec.single_action_space.shape == (256, env.unwrapped.single_action_space.shape[0])
    assert vec.action_space.shape == (1, *vec.single_action_space.shape)
    vec.reset(seed=5)
    proposal = ScriptedExpert(env).propose()
    _, reward, _, truncated, info = vec.step(torch.as_tensor(proposal.actions[None]))
    device = env.unwrapped.device
    assert isinstance(reward, torch.Tensor) and reward.device == device and truncated.device == device
    assert info["tmsp"]["accepted"].tolist() == [True] and info["success"].tolist() == [True]
    steps = int(info["elapsed_steps"][0])
    bad = np.full((1, 4, proposal.actions.shape[1]), np.nan, np.float32)  # not scored: nothing runs
    _, reward, _, _, info = vec.step(torch.as_tensor(bad))
    assert info["tmsp"]["candidate_reasons"].tolist()[0].startswith("non_finite") and reward.tolist() == [0.0]
    assert info["success"].tolist() == [True] and int(info["elapsed_steps"][0]) == steps  # the last env info
