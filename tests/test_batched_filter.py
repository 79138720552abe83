"""The batched filter on a fake N-env batch: one predictor call, per-env masks, holds for the rest."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from tests.fakes import (
    FakeBatchedAdapter,
    FakeBatchedEnv,
    FakePredictor,
    StartFramePredictor,
    chunk,
    fake_camera,
    fake_frame,
)
from tmsp_gym.batched_filter import TMSPBatchedSafetyFilter
from tmsp_gym.filter_core import FilterConfig


def make(predictor=None, n=3, adapter=None, threshold=None, **options):
    env = FakeBatchedEnv(n)
    config = FilterConfig(**{**dict(chunk_len=6, reject_reward=-1.0, settle_steps=0), **options})
    f = TMSPBatchedSafetyFilter(env, predictor or FakePredictor(), threshold, config=config,
                                adapter=adapter or FakeBatchedAdapter(n))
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


def test_a_sub_env_that_terminates_mid_chunk_runs_its_whole_chunk_and_reports_its_last_steps_flag():
    f, env = make()
    c0, c1 = chunk(0.8, 4), chunk(0.7, 4)
    c0[1, 1] = 1.0  # sub-env 0 terminates after its second action only
    c1[-1, 1] = 1.0  # sub-env 1 terminates at its last action
    _, reward, terminated, _, info = f.step(np.stack([c0, c1, chunk(0.7, 4)]))
    assert info["tmsp"]["steps"].tolist() == [4, 4, 4] and terminated.tolist() == [False, True, False]
    np.testing.assert_allclose([a[0] for a in env.received], c0)  # not stopped by its termination
    assert reward.tolist() == [4.0, 4.0, 4.0]


def test_each_sub_envs_success_is_read_at_its_own_last_plan_step():
    f, env = make(settle_steps=1, adapter=FakeBatchedAdapter(3, steps_left=[3, 10, 10]))
    env.sticky = False  # success is the current action's: a sub-env that holds afterwards fails again
    early = chunk(0.9, 4)  # cut to 2 actions and 1 settle step: succeeds at its end, then holds at -0.5 (fails)
    drops = chunk(0.0, 4)
    drops[0, 0] = 0.9  # succeeds at its first action, then drops: a failure at its last step
    _, _, _, _, info = f.step(np.stack([early, drops, chunk(0.8, 4)]))
    rec = info["tmsp"]
    assert rec["steps"].tolist() == [3, 5, 5] and len(env.received) == 5
    assert rec["chunk_success"].tolist() == [True, False, True]
    assert info["success"].tolist() == [False, False, True]  # the batch's last step: sub-env 0 held since
    assert f.failures.tolist() == [0, 1, 0]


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
    assert info["tmsp"]["candidate_reasons"][0].startswith("predictor_error")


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
    assert rec["reason"][1] == "unscorable" and np.isnan(rec["p_success"][1])
    assert rec["candidate_reasons"][1].startswith(reason)
    assert rec["steps"].tolist() == [4, 0, 4] and all(np.allclose(a[1], [-0.5, -0.5]) for a in env.received)


def test_a_batch_of_another_dtype_is_unscorable_everywhere():
    f, env = make()
    _, _, _, _, info = f.step(np.full((3, 4, 2), "a"))
    assert env.received == [] and all(r == "unscorable" for r in info["tmsp"]["reason"])
    assert all(r.startswith("bad_dtype") for r in info["tmsp"]["candidate_reasons"])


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
    assert info["tmsp"]["reason"].tolist() == ["unscorable"] * 3
    assert info["tmsp"]["candidate_reasons"].tolist() == [
        "no_trajectory: no inverse kinematics solution",
        "blank_frame: every pixel is (0, 0, 0); the camera likely failed",
        "bad_instruction: expected a non-empty string, got ''",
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
    assert rec["reason"][0] == ("predictor_error_fail_open" if opened else "unscorable")
    assert rec["candidate_reasons"][0] == "predictor_error"  # the log has the error: see test_filter.py
    assert rec["candidate_reasons"][2].startswith("non_finite")
    assert len(env.received) == (4 if opened else 0)


def test_bad_predictor_error_policy_is_refused():
    with pytest.raises(ValueError, match=r"Expect `on_predictor_error` one of \('reject', 'execute'\), got 'shrug'"):
        make(on_predictor_error="shrug")


@pytest.mark.parametrize("kwargs, message", [
    (dict(mode="replan"), r"Expect `mode` one of \('reject',\), got 'replan'"),
    (dict(config=FilterConfig(audit=True)), r"Expect `audit` False for the batched filter"),
])
def test_replan_and_audit_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TMSPBatchedSafetyFilter(FakeBatchedEnv(2), FakePredictor(), adapter=FakeBatchedAdapter(2), **kwargs)


def test_chunks_are_cut_to_each_sub_envs_remaining_steps():
    late_high = np.concatenate([chunk(0.3, 2), chunk(0.9, 3)])  # scores 0.9 whole, 0.3 cut to 2 steps
    f, env = make(adapter=FakeBatchedAdapter(3, steps_left=[2, 10, 0]))
    _, reward, _, _, info = f.step(np.stack([late_high, chunk(0.8, 5), chunk(0.8, 5)]))
    rec = info["tmsp"]
    np.testing.assert_allclose(rec["p_success"][:2], [0.3, 0.8])  # scored on the part that would run
    assert np.isnan(rec["p_success"][2]) and rec["candidate_reasons"][2].startswith("episode_over")
    assert rec["accepted"].tolist() == [False, True, False] and rec["steps"].tolist() == [0, 5, 0]
    f, env = make(adapter=FakeBatchedAdapter(3, steps_left=[2, 10, 3]))
    _, reward, _, _, info = f.step(np.stack([chunk(0.8, 5)] * 3))
    rec = info["tmsp"]
    assert rec["steps"].tolist() == [2, 5, 3] and rec["dropped_steps"].tolist() == [3, 0, 2]
    assert len(env.received) == 5 and reward.tolist() == [2.0, 5.0, 3.0]
    np.testing.assert_allclose(env.received[3][[0, 2]], [[-0.5, -0.5], [-0.5, -0.5]])  # past their limits: hold
    f, env = make(adapter=FakeBatchedAdapter(3, steps_left=[4, 10, 2]), settle_steps=2)  # room for the settling
    _, reward, _, _, info = f.step(np.stack([chunk(0.8, 5)] * 3))
    rec = info["tmsp"]
    assert rec["steps"].tolist() == [2 + 2, 5 + 2, 0] and rec["dropped_steps"].tolist() == [3, 0, 0]
    assert rec["candidate_reasons"][2] == ("episode_over: 2 steps left, fewer steps left than the settle steps (2) "
                                           "plus one action; call reset()")
    assert len(env.received) == 7 and reward.tolist() == [4.0, 7.0, -1.0]


def test_steps_left_per_env_reads_a_batched_time_limit():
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
    single.step(torch.zeros((1, 2)))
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



@pytest.mark.parametrize(
    "moved",
    [(fake_camera(focal=120.0)[0], fake_camera()[1]), (fake_camera()[0], fake_camera(x=0.05)[1])],
    ids=["intrinsics", "extrinsics"],
)
def test_a_sub_envs_moved_camera_passes_its_current_frame_and_leaves_the_others_start(moved):
    predictor = StartFramePredictor()
    adapter = FakeBatchedAdapter(2, cameras=[fake_camera(), fake_camera()])
    f, _ = make(predictor=predictor, n=2, adapter=adapter)
    first = adapter._frames.copy()
    f.step(np.stack([chunk(0.3), chunk(0.3)]))
    adapter._frames = later = 255 - first
    adapter._cameras = [moved, fake_camera()]  # sub-env 0's camera moved; sub-env 1's: equal values, new arrays
    f.step(np.stack([chunk(0.3), chunk(0.3)]))
    assert np.array_equal(predictor.starts[0], first)
    assert np.array_equal(predictor.starts[1][0], later[0]) and np.array_equal(predictor.starts[1][1], first[1])


@pytest.mark.parametrize("bad", [np.zeros((8, 8, 3), np.uint8), (fake_frame() // 2).astype(np.float32)], ids=["blank", "bad"])
def test_a_blank_or_bad_first_frame_of_a_sub_env_is_never_kept_as_its_start_frame(bad):
    predictor, adapter = StartFramePredictor(), FakeBatchedAdapter(2, frames=[bad, fake_frame()])  # 0's camera failed
    f, env = make(predictor=predictor, n=2, adapter=adapter, threshold=0.0)
    _, _, _, _, info = f.step(np.stack([chunk(0.8), chunk(0.3)]))
    assert info["tmsp"]["candidate_reasons"][0].split(":")[0] == ("blank_frame" if bad.dtype == np.uint8 else "bad_frame")
    assert info["tmsp"]["executed"].tolist() == [False, True] and predictor.calls == [1]  # nothing scored on it
    good = 255 - fake_frame()
    adapter._frames = [good, fake_frame() // 3]
    f.step(np.stack([chunk(0.3), chunk(0.3)]))  # sub-env 0's first good frame: its start
    adapter._frames = [fake_frame() // 2, fake_frame() // 3]
    f.step(np.stack([chunk(0.3), chunk(0.3)]))
    assert predictor.calls == [1, 2, 2] and [np.array_equal(s[0], good) for s in predictor.starts[1:]] == [True, True]
    assert [np.array_equal(s[1], fake_frame()) for s in predictor.starts[1:]] == [True, True]  # 1 keeps its own


def test_spaces_follow_maniskill_single_and_batched():
    f, _ = make(n=3)
    assert f.single_action_space.shape == (6, 2) and f.action_space.shape == (3, 6, 2)
    assert f.single_action_space.low.min() == -1.0 and f.action_space.high.max() == 1.0


@pytest.mark.parametrize("as_torch", [True, False])
def test_takes_torch_or_numpy_and_returns_torch_on_the_env_device(as_torch):
    f, env = make()
    chunks = np.stack([chunk(0.8, 3), chunk(0.2, 3), chunk(0.6, 3)])
    _, reward, terminated, truncated, info = f.step(torch.as_tensor(chunks) if as_torch else chunks)
    for out, dtype in ((reward, torch.float32), (terminated, torch.bool), (truncated, torch.bool)):
        assert isinstance(out, torch.Tensor) and out.device == env.device and out.dtype == dtype and out.shape == (3,)
    assert reward.tolist() == [3.0, -1.0, 3.0] and info["tmsp"]["accepted"].tolist() == [True, False, True]
    assert all(isinstance(a, np.ndarray) for a in env.received)  # the fake env asserts it was given torch


def test_a_step_where_nothing_runs_returns_the_last_env_info():
    f, env = make()
    _, _, _, _, info = f.step(np.stack([chunk(0.1, 3)] * 3))
    assert env.received == [] and info["reset"] is True and info["success"].tolist() == [False] * 3
    assert info["tmsp"]["accepted"].tolist() == [False] * 3
    f.step(np.stack([chunk(0.8, 2), chunk(0.1, 2), chunk(0.1, 2)]))
    _, _, _, _, info = f.step(np.stack([chunk(0.1, 3)] * 3))
    assert "reset" not in info and info["success"].tolist() == [True, False, False] and len(env.received) == 2


def test_settle_steps_hold_each_accepted_chunks_last_action():
    f, env = make(settle_steps=2)
    c = chunk(0.8, 3)
    c[-1, 1] = 0.3
    ends = chunk(0.7, 3)
    ends[0, 1] = 1.0  # sub-env 2 terminates on its first action: it settles all the same
    _, reward, terminated, _, info = f.step(np.stack([c, chunk(0.1, 3), ends]))
    assert info["tmsp"]["steps"].tolist() == [5, 0, 5] and len(env.received) == 5 and reward.tolist() == [5.0, -1.0, 5.0]
    np.testing.assert_allclose([a[0] for a in env.received], [c[0], c[1], c[2], c[2], c[2]])
    np.testing.assert_allclose([a[2] for a in env.received], [ends[0], ends[1], ends[2], ends[2], ends[2]])
    np.testing.assert_allclose([a[1] for a in env.received], [[-0.5, -0.5]] * 5)  # rejected: it holds
    assert terminated.tolist() == [False, False, False]


def test_max_rejections_truncates_the_sub_env_and_its_next_episode_starts_from_zero():
    f, _ = make(max_rejections=2)
    f.step(np.stack([chunk(0.1, 2), chunk(0.8, 2), chunk(0.8, 2)]))
    _, _, _, truncated, _ = f.step(np.stack([chunk(0.1, 2), chunk(0.8, 2), chunk(0.1, 2)]))
    assert truncated.tolist() == [True, False, False] and f.core.rejections.tolist() == [0, 0, 1]


def test_runs_under_maniskill_vector_env_with_auto_reset():
    from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

    f, env = make(n=3)
    vec = ManiSkillVectorEnv(f, auto_reset=True)
    assert vec.single_action_space.shape == (6, 2) and vec.action_space.shape == (3, 6, 2)
    vec.reset(seed=0)
    f.core.failures[:] = [1, 1, 1]
    ends = chunk(0.9, 2)
    ends[-1, 1] = 1.0  # sub-env 1 terminates: ManiSkillVectorEnv resets it alone, through the filter
    _, reward, terminated, _, info = vec.step(torch.as_tensor(np.stack([chunk(0.1, 2), ends, chunk(0.8, 2)])))
    assert terminated.tolist() == [False, True, False] and env.resets[-1] == [1]
    assert f.failures.tolist() == [1, 0, 1] and reward.tolist() == [-1.0, 2.0, 2.0]
    assert info["final_info"]["tmsp"]["accepted"].tolist() == [False, True, True]


def test_runs_under_maniskill_sb3_vector_env():
    from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv
    from mani_skill.vector.wrappers.sb3 import ManiSkillSB3VectorEnv

    f, env = make(n=2)
    vec = ManiSkillSB3VectorEnv(ManiSkillVectorEnv(f))
    assert vec.action_space.shape == (6, 2) and vec.num_envs == 2
    obs = vec.reset()
    assert isinstance(obs, np.ndarray) and obs.shape == (2, 1)
    vec.step_async(np.stack([chunk(0.8, 6), chunk(0.2, 6)]))  # SB3 gives numpy
    obs, reward, dones, infos = vec.step_wait()
    assert reward.tolist() == [6.0, -1.0] and dones.tolist() == [False, False] and len(infos) == 2
    assert len(env.received) == 6


def test_a_camera_of_another_size_than_the_predictor_reads_is_refused_at_construction():
    adapter, predictor = FakeBatchedAdapter(2), FakePredictor()
    adapter.frame_size, predictor.image_size = (64, 64), 128
    with pytest.raises(ValueError, match=r"camera renders 64x64 frames but the predictor reads 128x128"):
        TMSPBatchedSafetyFilter(FakeBatchedEnv(2), predictor, adapter=adapter)
