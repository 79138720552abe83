"""The batched filter on a fake N-env batch: one predictor call, per-env masks, holds for the rest."""

from __future__ import annotations

import numpy as np
import pytest

from tests.fakes import (
    FakeBatchedAdapter,
    FakeBatchedEnv,
    FakePredictor,
    StartFramePredictor,
    chunk,
    fake_frame,
)
from tmsp_gym.batched_filter import TMSPBatchedSafetyFilter


def make(predictor=None, n=3, adapter=None, **kwargs):
    env = FakeBatchedEnv(n)
    f = TMSPBatchedSafetyFilter(env, predictor or FakePredictor(), chunk_len=6, reject_reward=-1.0,
                                adapter=adapter or FakeBatchedAdapter(n), **kwargs)
    f.reset(seed=0)
    return f, env


def test_one_batched_call_and_per_env_masks():
    predictor = FakePredictor()
    f, env = make(predictor)
    chunks = np.stack([chunk(0.8, 4), chunk(0.2, 4), chunk(0.6, 4)])
    _, reward, terminated, truncated, info = f.step(chunks)
    assert predictor.calls == [3]
    rec = info["tmsp"]
    assert rec["accepted"].tolist() == [True, False, True]
    np.testing.assert_allclose(rec["p_success"], [0.8, 0.2, 0.6])
    assert len(env.received) == 4 and rec["steps"].tolist() == [4, 0, 4]
    for a in env.received:  # the rejected sub-env held; the others ran their chunks
        np.testing.assert_allclose(a[1], [-0.5, -0.5])
        np.testing.assert_allclose(a[[0, 2], 0], [0.8, 0.6])
    assert reward.tolist() == [4.0, -1.0, 4.0]


def test_a_sub_env_that_terminates_holds_for_the_rest_of_the_chunk():
    f, env = make()
    c0 = chunk(0.8, 4)
    c0[1, 1] = 1.0  # sub-env 0 terminates after its second action
    _, reward, terminated, _, info = f.step(np.stack([c0, chunk(0.7, 4), chunk(0.7, 4)]))
    assert info["tmsp"]["steps"].tolist() == [2, 4, 4] and terminated.tolist() == [True, False, False]
    np.testing.assert_allclose(env.received[2][0], [-0.5, -0.5])
    assert reward[0] == 2.0


def test_a_failed_execution_raises_that_sub_envs_threshold_until_its_episode_ends():
    f, env = make(threshold=0.3, raise_per_failure=1.0)
    _, _, _, _, info = f.step(np.stack([chunk(0.4, 2), chunk(0.8, 2), chunk(0.1, 2)]))  # 0 fails, 1 succeeds
    np.testing.assert_allclose(info["tmsp"]["threshold"], [0.3, 0.3, 0.3])
    assert f.failures.tolist() == [1, 0, 0]
    raised = 1 / (1 + np.exp(-(np.log(0.3 / 0.7) + 1.0)))
    _, _, _, _, info = f.step(np.stack([chunk(0.45, 2), chunk(0.45, 2), chunk(0.45, 2)]))
    np.testing.assert_allclose(info["tmsp"]["threshold"], [raised, 0.3, 0.3])
    assert info["tmsp"]["accepted"].tolist() == [False, True, True]
    end = chunk(0.99, 2)
    end[-1, 1] = 1.0  # sub-env 0's episode ends: its count restarts
    f.failures[:] = [2, 1, 1]
    f.step(np.stack([end, chunk(0.1, 2), chunk(0.1, 2)]))
    assert f.failures[0] == 0
    f.reset(seed=0, options=dict(env_idx=np.array([1])))  # a partial reset clears only its sub-envs
    assert f.failures.tolist() == [0, 0, 1]


def test_unscorable_and_failing_predictor_reject_without_stepping():
    f, env = make()
    bad = np.stack([np.full((4, 2), np.nan, np.float32), chunk(0.3, 4), chunk(0.1, 4)])
    obs0 = f._last_obs
    obs, reward, _, _, info = f.step(bad)
    assert env.received == [] and np.array_equal(obs, obs0) and obs is not obs0 and reward.tolist() == [-1.0] * 3
    assert info["tmsp"]["reason"][0].startswith("unscorable")
    f, env = make(FakePredictor(fail="raise"))
    _, _, _, _, info = f.step(np.stack([chunk(0.9, 4)] * 3))
    assert env.received == [] and not info["tmsp"]["accepted"].any()
    assert info["tmsp"]["reason"][0].startswith("predictor_error")


@pytest.mark.parametrize(
    "shape, message",
    [
        ((2, 4, 2), r"chunks must be \(num_envs=3, T >= 1, 2\), got \(2, 4, 2\)"),
        ((3, 0, 2), r"chunks must be \(num_envs=3, T >= 1, 2\), got \(3, 0, 2\)"),  # empty
        ((3, 4, 3), r"got \(3, 4, 3\)"),
        ((3, 7, 2), r"chunks are longer \(7\) than chunk_len=6"),
    ],
)
def test_wrong_batch_shape_is_a_clear_error(shape, message):
    f, env = make()
    with pytest.raises(ValueError, match=message):
        f.step(np.zeros(shape, np.float32))
    assert env.received == []


def _bad(kind):
    c = chunk(0.9, 4)
    c[2] = dict(nan=np.nan, inf=np.inf, out=1.5)[kind]
    return c


@pytest.mark.parametrize("kind, reason", [("nan", "non_finite"), ("inf", "non_finite"), ("out", "out_of_bounds")])
def test_a_sub_env_whose_chunk_cannot_be_scored_holds_while_the_others_run(kind, reason):
    predictor = FakePredictor()
    f, env = make(predictor, on_predictor_error="execute")  # fail-open does not apply to bad chunks
    _, _, _, _, info = f.step(np.stack([chunk(0.9, 4), _bad(kind), chunk(0.9, 4)]))
    rec = info["tmsp"]
    assert predictor.calls == [2] and rec["accepted"].tolist() == [True, False, True]
    assert rec["reason"][1].startswith(f"unscorable: {reason}") and np.isnan(rec["p_success"][1])
    assert rec["steps"].tolist() == [4, 0, 4] and all(np.allclose(a[1], [-0.5, -0.5]) for a in env.received)


def test_a_batch_of_another_dtype_is_unscorable_everywhere():
    f, env = make()
    _, _, _, _, info = f.step(np.full((3, 4, 2), "a"))
    assert env.received == [] and all(r.startswith("unscorable: bad_dtype") for r in info["tmsp"]["reason"])


def test_a_blank_frame_a_bad_instruction_or_an_unconvertible_chunk_rejects_its_sub_env_only():
    frames = np.stack([fake_frame()] * 3)
    frames[1] = 0  # sub-env 1's camera failed
    adapter = FakeBatchedAdapter(3, frames=frames, instructions=["do the thing", "do the thing", ""])
    original = adapter.trajectory

    def trajectory(actions, env_index):
        if env_index == 0:
            raise ValueError("no inverse kinematics solution")
        return original(actions, env_index)

    adapter.trajectory = trajectory
    predictor = FakePredictor()
    f, env = make(predictor, adapter=adapter)
    _, _, _, _, info = f.step(np.stack([chunk(0.9, 4)] * 3))
    reasons = info["tmsp"]["reason"].tolist()
    assert reasons == [
        "unscorable: no_trajectory: no inverse kinematics solution",
        "unscorable: blank_frame: every pixel is (0, 0, 0); the camera likely failed",
        "unscorable: bad_instruction: expected a non-empty string, got ''",
    ]
    assert predictor.calls == [] and env.received == []


@pytest.mark.parametrize("fail", ["raise", "nan", "inf", "logits", "shape"])
@pytest.mark.parametrize("policy", ["reject", "execute"])
def test_predictor_failure_fails_closed_or_open_and_is_counted(fail, policy):
    f, env = make(FakePredictor(fail=fail), on_predictor_error=policy)
    chunks = np.stack([chunk(0.9, 4), chunk(0.9, 4), _bad("nan")])
    _, _, _, _, info = f.step(chunks)
    rec = info["tmsp"]
    opened = policy == "execute"
    assert rec["predictor_failed"].tolist() == [True, True, False] and f.predictor_errors == 1
    assert rec["accepted"].tolist() == [opened, opened, False]  # the unscorable chunk never runs
    assert rec["reason"][0] == ("predictor_error_fail_open" if opened else
                                f"predictor_error: {'RuntimeError' if fail == 'raise' else 'FloatingPointError'}")
    assert rec["reason"][2].startswith("unscorable: non_finite")
    assert len(env.received) == (4 if opened else 0)


def test_bad_predictor_error_policy_is_refused():
    with pytest.raises(ValueError, match=r"on_predictor_error must be one of \('reject', 'execute'\), got 'shrug'"):
        make(on_predictor_error="shrug")


def test_chunks_are_cut_to_each_sub_envs_remaining_steps():
    late_high = np.concatenate([chunk(0.3, 2), chunk(0.9, 3)])  # scores 0.9 whole, 0.3 cut to 2 steps
    f, env = make(adapter=FakeBatchedAdapter(3, steps_left=[2, 10, 0]))
    _, reward, _, _, info = f.step(np.stack([late_high, chunk(0.8, 5), chunk(0.8, 5)]))
    rec = info["tmsp"]
    np.testing.assert_allclose(rec["p_success"][:2], [0.3, 0.8])  # scored on the part that would run
    assert np.isnan(rec["p_success"][2]) and rec["reason"][2].startswith("unscorable: episode_over")
    assert rec["accepted"].tolist() == [False, True, False] and rec["steps"].tolist() == [0, 5, 0]
    f, env = make(adapter=FakeBatchedAdapter(3, steps_left=[2, 10, 3]))
    _, reward, _, _, info = f.step(np.stack([chunk(0.8, 5)] * 3))
    rec = info["tmsp"]
    assert rec["steps"].tolist() == [2, 5, 3] and rec["dropped_steps"].tolist() == [3, 0, 2]
    assert len(env.received) == 5 and reward.tolist() == [2.0, 5.0, 3.0]
    np.testing.assert_allclose(env.received[3][[0, 2]], [[-0.5, -0.5], [-0.5, -0.5]])  # past their limits: hold


def test_steps_left_per_env_reads_a_batched_time_limit():
    import gymnasium as gym
    import torch

    from tmsp_gym.adapter import episode_steps_left, episode_steps_left_per_env

    class LimitWrapper(gym.Wrapper):  # like ManiSkill's: a limit here, the clock on the base env
        def __init__(self, env):
            super().__init__(env)
            self._max_episode_steps = 50

    base = FakeBatchedEnv(3)
    base.elapsed_steps = torch.tensor([0, 10, 50])
    env = LimitWrapper(base)
    assert episode_steps_left_per_env(env).tolist() == [50, 40, 0] and episode_steps_left(env) == 50
    assert episode_steps_left_per_env(base) is None
    single = gym.wrappers.TimeLimit(FakeBatchedEnv(1), max_episode_steps=7)
    assert episode_steps_left_per_env(single) is None  # not reset yet: no clock
    single.reset()
    single.step(np.zeros((1, 2), np.float32))
    assert episode_steps_left_per_env(single).tolist() == [6]


def test_a_negative_raise_per_failure_is_refused():
    with pytest.raises(ValueError, match="raise_per_failure must be a finite number >= 0"):
        make(raise_per_failure=-1.0)


def test_each_sub_env_reads_the_destination_in_its_own_episodes_first_frame():
    predictor, adapter = StartFramePredictor(), FakeBatchedAdapter(2)
    f, _ = make(predictor=predictor, n=2, adapter=adapter)
    first = adapter._frames.copy()
    later = 255 - first
    f.step(np.stack([chunk(0.8), chunk(0.8)]))
    adapter._frames = later
    ends = np.stack([chunk(0.8), chunk(0.8)])
    ends[0, :, 1] = 1.0  # sub-env 0's episode ends with this chunk
    f.step(ends)
    f.step(np.stack([chunk(0.8), chunk(0.8)]))  # sub-env 0 starts a new episode on the later frame
    assert np.array_equal(predictor.starts[1], first)
    assert np.array_equal(predictor.starts[2][0], later[0]) and np.array_equal(predictor.starts[2][1], first[1])
    f.reset(options={"env_idx": np.array([1])})  # a partial reset of sub-env 1
    adapter._frames = third = first // 2
    f.step(np.stack([chunk(0.8), chunk(0.8)]))
    assert np.array_equal(predictor.starts[3][0], later[0]) and np.array_equal(predictor.starts[3][1], third[1])

