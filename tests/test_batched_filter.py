"""The batched filter on a fake N-env batch: one predictor call, per-env masks, holds for the rest."""

from __future__ import annotations

import numpy as np
import pytest

from tests.fakes import FakeBatchedAdapter, FakeBatchedEnv, FakePredictor, chunk
from tmsp_gym.batched_filter import TMSPBatchedSafetyFilter


def make(predictor=None, n=3):
    env = FakeBatchedEnv(n)
    f = TMSPBatchedSafetyFilter(env, predictor or FakePredictor(), chunk_len=6, reject_reward=-1.0,
                                adapter=FakeBatchedAdapter(n))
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


def test_wrong_batch_shape_is_a_clear_error():
    f, _ = make()
    with pytest.raises(ValueError, match=r"chunks must be \(num_envs=3, T >= 1, 2\), got \(2, 4, 2\)"):
        f.step(np.stack([chunk(0.9, 4)] * 2))
