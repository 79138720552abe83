"""TMSPSafetyFilter on a fake env, adapter and predictor: exact counts of what was executed."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from tests.fakes import FakeAdapter, FakeChunkEnv, FakePredictor, ScriptedProposer, chunk
from tmsp_gym.filter import TMSPSafetyFilter
from tmsp_gym.flatten import FlattenChunkActions


def make(mode="reject", predictor=None, **kwargs):
    env = FakeChunkEnv()
    kwargs.setdefault("chunk_len", 8)
    kwargs.setdefault("settle_steps", 2)
    f = TMSPSafetyFilter(env, predictor or FakePredictor(), mode=mode, adapter=FakeAdapter(), **kwargs)
    f.reset(seed=0)
    return f, env


def test_accepted_chunk_runs_step_by_step_with_settle():
    f, env = make()
    obs, reward, terminated, truncated, info = f.step(chunk(0.8, length=5))
    assert env.steps == 5 + 2  # the chunk, then its last action held settle_steps times
    rec = info["tmsp"]
    assert rec["accepted"] and rec["executed"] and rec["reason"] == "accepted"
    assert rec["p_success"] == pytest.approx(0.8) and rec["threshold"] == 0.5 and rec["steps"] == 7
    assert rec["chunk_success"] is True and info["is_success"] is True
    assert reward == pytest.approx(7.0)  # the env's per-step reward, summed
    assert obs[0] == 7 and np.array_equal(info["echo"], chunk(0.8)[-1])


def test_rejected_chunk_is_not_executed_and_the_same_obs_comes_back():
    f, env = make(reject_reward=-0.1)
    obs0, _ = f.reset(seed=0)
    obs, reward, terminated, truncated, info = f.step(chunk(0.3))
    assert env.steps == 0 and np.array_equal(obs, obs0)
    assert reward == -0.1 and not terminated and not truncated
    rec = info["tmsp"]
    assert not rec["accepted"] and rec["reason"] == "below_threshold" and rec["replan_wanted"]
    assert rec["p_success"] == pytest.approx(0.3) and info["is_success"] is False


def test_replan_scores_each_round_in_one_batch_and_runs_the_best_passing():
    proposer = ScriptedProposer([chunk(0.2), chunk(0.4), chunk(0.7), chunk(0.9), chunk(1.0), chunk(1.0)])
    predictor = FakePredictor()
    f, env = make("replan", predictor, proposer=proposer, candidates_per_round=2, max_replans=3)
    _, _, _, _, info = f.step(chunk(0.1))
    assert predictor.calls == [1, 2, 2]  # the proposal, then two rounds of two candidates
    rec = info["tmsp"]
    assert rec["replans"] == 2 and rec["reason"] == "accepted_after_replan"
    assert rec["p_success"] == pytest.approx(0.9)  # the best of the passing round, not the first
    assert proposer.feedback[0]["round"] == 1 and proposer.feedback[0]["reason"] == "below_threshold"
    assert env.steps == 5 + 2
    assert f.adapter.frames == 1  # one frame for the proposal and every replanning round


@pytest.mark.parametrize("fallback, executed", [("reject", False), ("best", True)])
def test_fallback_when_no_candidate_passes(fallback, executed):
    proposer = ScriptedProposer([chunk(0.2), chunk(0.45)])
    f, env = make("replan", proposer=proposer, candidates_per_round=1, max_replans=2, fallback=fallback)
    _, _, _, _, info = f.step(chunk(0.1))
    rec = info["tmsp"]
    assert rec["replans"] == 2 and rec["executed"] is executed
    assert rec["reason"] == ("fallback_best" if executed else "replans_exhausted")
    if executed:
        assert rec["p_success"] == pytest.approx(0.45)
    assert env.steps == (7 if executed else 0)


def test_audit_knows_every_rejection_true_or_false():
    f, env = make(threshold=0.9, audit=True)
    _, _, _, _, info = f.step(chunk(0.8))  # would succeed: a false rejection
    assert info["tmsp"]["audit"]["would_succeed"] == [True]
    f.step(chunk(0.2))  # would fail: a true rejection
    _, _, _, _, info = f.step(chunk(0.95))  # accepted: executed for real, not audited
    assert info["tmsp"]["audit"]["would_succeed"] == [None]
    assert (f.stats.false_rejections, f.stats.true_rejections, f.stats.audited) == (1, 1, 2)
    assert f.adapter.audits == 2 and env.steps == 7


@pytest.mark.parametrize(
    "bad, reason",
    [
        (np.zeros((9, 2), np.float32), "bad_shape"),  # longer than chunk_len
        (np.zeros((0, 2), np.float32), "bad_shape"),  # empty
        (np.zeros((5, 3), np.float32), "bad_shape"),
        (np.full((5, 2), np.nan, np.float32), "non_finite"),
        (np.full((5, 2), 3.0, np.float32), "out_of_bounds"),
        (np.array([["a", "b"]]), "bad_dtype"),
    ],
)
def test_a_chunk_that_cannot_be_scored_is_never_executed(bad, reason):
    predictor = FakePredictor()
    f, env = make(predictor=predictor, threshold=0.0)  # even a filter that accepts everything
    _, _, _, _, info = f.step(bad)
    assert env.steps == 0 and not info["tmsp"]["executed"] and predictor.calls == []
    assert info["tmsp"]["candidate_reasons"][0].startswith(reason)
    assert info["tmsp"]["reason"] == "unscorable" and f.stats.unscorable == 1


@pytest.mark.parametrize("fail", ["raise", "nan"])
@pytest.mark.parametrize("policy, executed", [("reject", False), ("execute", True)])
def test_predictor_failure_fails_closed_or_open(fail, policy, executed):
    f, env = make(predictor=FakePredictor(fail=fail), on_predictor_error=policy)
    _, _, _, _, info = f.step(chunk(0.9))
    rec = info["tmsp"]
    assert rec["predictor_failed"] and rec["executed"] is executed and f.stats.predictor_errors == 1
    assert env.steps == (7 if executed else 0)


def test_episode_summary_and_truncation_after_max_rejections():
    f, env = make(max_rejections=3)
    f.step(chunk(0.8))  # executed, succeeds
    f.step(chunk(0.1))
    f.step(chunk(0.1))
    _, _, terminated, truncated, info = f.step(chunk(0.1))
    assert truncated and not terminated
    ep = info["tmsp"]["episode"]
    assert ep["decisions"] == 4 and ep["executed"] == 1 and ep["rejected"] == 3 and ep["success"]
    assert ep["attempts_to_first_success"] == 1 and ep["wasted_executions"] == 0


def test_wasted_executions_are_counted():
    f, _ = make(threshold=0.0)
    f.step(chunk(0.3))  # executed (threshold 0), fails
    f.step(chunk(0.8))  # executed, succeeds
    assert f.stats.executed == 2 and f.stats.wasted_executions == 1 and f.stats.wasted_steps == 7
    assert f.stats.attempts_to_first_success == 2


def test_info_key_collision_is_refused():
    env = FakeChunkEnv()
    f = TMSPSafetyFilter(env, FakePredictor(), adapter=FakeAdapter(), info_key="echo", chunk_len=8)
    f.reset(seed=0)
    with pytest.raises(KeyError, match="info already has a 'echo' entry"):
        f.step(chunk(0.9))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(mode="maybe"), "mode must be one of"),
        (dict(mode="replan"), "needs a proposer"),
        (dict(fallback="coin"), "fallback must be one of"),
        (dict(threshold=2.0), "threshold must be in"),
        (dict(chunk_len=0), "chunk_len"),
        (dict(on_predictor_error="shrug"), "on_predictor_error"),
    ],
)
def test_bad_options_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TMSPSafetyFilter(FakeChunkEnv(), FakePredictor(), adapter=FakeAdapter(), **kwargs)


def test_action_space_is_a_chunk_of_the_env_actions():
    f, _ = make(chunk_len=8)
    assert f.action_space.shape == (8, 2) and f.action_space.low.min() == -1.0
    flat = FlattenChunkActions(f)
    assert flat.action_space.shape == (16,)
    flat.reset(seed=0)
    _, _, _, _, info = flat.step(np.full(16, 0.9, np.float32))
    assert info["tmsp"]["steps"] == 8 + 2
    with pytest.raises(ValueError, match=r"expected a flat action of shape \(16,\)"):
        flat.step(np.zeros(5, np.float32))


def test_checkers_pass():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    f, _ = make(chunk_len=4, record_times=False)  # equal infos for equal seeds: no wall-clock times
    check_env(f, skip_render_check=True)
    sb3_check_env(FlattenChunkActions(make(chunk_len=4)[0]), warn=True)


def _make_filtered():
    return TMSPSafetyFilter(FakeChunkEnv(), FakePredictor(), adapter=FakeAdapter(), chunk_len=4, settle_steps=0)


@pytest.mark.parametrize("vector", [gym.vector.SyncVectorEnv, gym.vector.AsyncVectorEnv])
def test_runs_inside_gymnasium_vector_envs(vector):
    envs = vector([_make_filtered, _make_filtered])
    try:
        envs.reset(seed=0)
        actions = np.stack([chunk(0.9, 4), chunk(0.1, 4)])
        obs, reward, terminated, truncated, info = envs.step(actions)
        assert obs[:, 0].tolist() == [4.0, 0.0]  # env 0 executed its chunk, env 1 was rejected
        assert info["tmsp"]["accepted"].tolist() == [True, False]
    finally:
        envs.close()


def test_a_passing_candidate_that_loses_to_a_better_one_is_not_a_rejection():
    proposer = ScriptedProposer([chunk(0.7), chunk(0.9)])
    f, _ = make("replan", proposer=proposer, candidates_per_round=2, max_replans=1, audit=True)
    _, _, _, _, info = f.step(chunk(0.2))
    assert info["tmsp"]["audit"]["would_succeed"] == [False, None, None]  # only the 0.2 one was rejected
    assert f.stats.audited == 1 and f.stats.false_rejections == 0
