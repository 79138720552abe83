"""TMSPSafetyFilter on a fake env, adapter and predictor: exact counts of what was executed."""

from __future__ import annotations

import logging
import re

import gymnasium as gym
import numpy as np
import pytest

from tests.fakes import (
    FakeAdapter,
    FakeChunkEnv,
    FakePredictor,
    ScriptedProposer,
    StartFramePredictor,
    chunk,
    fake_camera,
    fake_frame,
)
from tmsp_gym.filter import TMSPSafetyFilter
from tmsp_gym.filter_core import FilterConfig
from tmsp_gym.flatten import FlattenChunkActions


def make(mode="reject", predictor=None, adapter=None, time_limit=None, threshold=None, proposer=None, **options):
    env = FakeChunkEnv()
    options.setdefault("chunk_len", 8)
    options.setdefault("settle_steps", 2)
    wrapped = gym.wrappers.TimeLimit(env, time_limit) if time_limit else env
    f = TMSPSafetyFilter(wrapped, predictor or FakePredictor(), threshold, mode, config=FilterConfig(**options),
                         proposer=proposer, adapter=adapter or FakeAdapter())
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


def test_a_rejected_step_returns_the_last_env_info_beside_the_record():
    f, env = make()
    _, info = f.reset(seed=0)
    assert info["success"] is False and info["tmsp"] == dict(threshold=0.5, mode="reject")
    _, _, _, _, info = f.step(chunk(0.3))  # rejected before anything ran: the reset's info
    assert info["success"] is False and "echo" not in info and not info["tmsp"]["executed"]
    _, _, _, _, ran = f.step(chunk(0.8, length=3))
    ran["echo"][:] = 7  # what the caller does with its info does not leak into the next one
    _, _, _, _, info = f.step(chunk(0.2))  # rejected: the last executed step's info
    assert info["success"] is True and np.array_equal(info["echo"], chunk(0.8)[-1])
    assert info["tmsp"]["reason"] == "below_threshold" and info["is_success"] is True


class MinimalPredictor:
    """Implements ``SuccessPredictor`` and nothing else: scores every chunk 0.75."""

    threshold, raise_per_failure, image_size, reads_start_frames = 0.7, 0.0, 8, False

    def predict_proba(self, images, instructions, trajectories, *, cameras=None, start_images=None):
        return np.full(len(images), 0.75)


def test_any_success_predictor_drops_in():
    from tmsp_gym.protocol import SuccessPredictor

    predictor = MinimalPredictor()
    assert isinstance(predictor, SuccessPredictor) and not isinstance(object(), SuccessPredictor)
    f, env = make(predictor=predictor)
    assert f.threshold == 0.7 and f.image_size == 8
    _, _, _, _, info = f.step(chunk(0.1))
    assert info["tmsp"]["executed"] and info["tmsp"]["p_success"] == 0.75 and env.steps == 5 + 2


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
        (np.zeros((9, 2), np.float32), r"bad_shape: expected \(1..8, 2\), got \(9, 2\)"),  # longer than chunk_len
        (np.zeros((0, 2), np.float32), r"bad_shape: expected \(1..8, 2\), got \(0, 2\)"),  # empty (T = 0)
        (np.zeros((5, 3), np.float32), r"bad_shape: .* got \(5, 3\)"),
        (np.zeros(2, np.float32), r"bad_shape: .* got \(2,\)"),  # one action, not a chunk
        (np.zeros((1, 5, 2), np.float32), r"bad_shape: .* got \(1, 5, 2\)"),
        ([[0.1, 0.2], [0.3]], "bad_shape: expected a 2-column array, got .*inhomogeneous"),  # ragged
        (np.full((5, 2), np.nan, np.float32), "non_finite"),
        (np.full((5, 2), np.inf, np.float32), "non_finite"),
        (np.full((5, 2), -np.inf), "non_finite"),
        (np.full((5, 2), 3.0, np.float32), "out_of_bounds"),
        (np.full((5, 2), -1.0001), "out_of_bounds"),
        (np.array([["a", "b"]]), "bad_dtype: expected real numbers .*, got <U1"),
        (np.zeros((5, 2), bool), "bad_dtype: .* got bool"),
        (np.zeros((5, 2), complex), "bad_dtype: .* got complex128"),
        (np.array([[None, 0.0]] * 5), "bad_dtype: .* got object"),
    ],
)
def test_a_chunk_that_cannot_be_scored_is_never_executed(bad, reason):
    predictor = FakePredictor()
    f, env = make(predictor=predictor, threshold=0.0, on_predictor_error="execute")  # accepts everything it can score
    _, _, _, _, info = f.step(bad)
    assert env.steps == 0 and not info["tmsp"]["executed"] and predictor.calls == []
    assert re.match(reason, info["tmsp"]["candidate_reasons"][0])
    assert info["tmsp"]["reason"] == "unscorable" and f.stats.unscorable == 1


@pytest.mark.parametrize("value, dtype", [(-1.0, np.float32), (1.0, np.float64), (0, np.int64)])
def test_a_chunk_on_the_bounds_or_of_another_real_dtype_is_scored_and_run(value, dtype):
    predictor = FakePredictor()
    f, env = make(predictor=predictor, threshold=0.0)
    _, _, _, _, info = f.step(np.full((3, 2), value, dtype))
    assert info["tmsp"]["executed"] and info["tmsp"]["candidate_reasons"] == ["scored"] and env.steps == 3 + 2
    assert info["echo"].dtype == np.float32 and np.array_equal(info["echo"], [value, value])  # cast, then run
    assert predictor.calls == [1]


def test_a_chunk_the_adapter_cannot_convert_is_never_executed():
    adapter, predictor = FakeAdapter(), FakePredictor()

    def trajectory(actions):
        raise ValueError("no inverse kinematics solution")

    adapter.trajectory = trajectory
    f, env = make(predictor=predictor, adapter=adapter, threshold=0.0, on_predictor_error="execute")
    _, _, _, _, info = f.step(chunk(0.9))
    assert info["tmsp"]["candidate_reasons"] == ["no_trajectory: no inverse kinematics solution"]
    assert info["tmsp"]["reason"] == "unscorable" and not info["tmsp"]["executed"]
    assert env.steps == 0 and predictor.calls == [] and adapter.frames == 0  # refused before the frame is rendered


def test_a_chunk_longer_than_the_episode_has_left_is_cut_to_what_can_run():  # with room for its settle steps
    f, env = make(threshold=0.5, audit=True, time_limit=14)  # 14 steps per episode
    f.step(chunk(0.8, 6))  # 6 steps and 2 of settling: 6 left, room for 4 actions and their settling
    late = chunk(0.3, 6)
    late[4:, 0] = 0.9  # the part that cannot run would succeed (and would score 0.9)
    _, _, _, truncated, info = f.step(late)
    rec = info["tmsp"]
    assert rec["p_success"] == pytest.approx(0.3) and not rec["executed"]  # what can run was scored: rejected
    assert rec["audit"]["would_succeed"] == [False] and not truncated  # ... and audited: it would fail
    _, _, _, truncated, info = f.step(chunk(0.8, 6))
    assert info["tmsp"]["executed"] and info["tmsp"]["steps"] == 4 + 2 and info["tmsp"]["dropped_steps"] == 2
    assert env.steps == 14 and truncated and info["tmsp"]["episode"]["executed"] == 2
    _, _, _, _, info = f.step(chunk(0.8, 6))  # stepped past the end without a reset
    assert not info["tmsp"]["executed"] and env.steps == 14
    assert info["tmsp"]["candidate_reasons"][0].startswith("episode_over: 0 steps left, fewer steps left than the settle")
    f.reset(seed=1)
    _, _, _, _, info = f.step(chunk(0.8, 6))
    assert info["tmsp"]["steps"] == 8 and info["tmsp"]["dropped_steps"] == 0


@pytest.mark.parametrize("left", [1, 2])
def test_no_chunk_runs_when_only_the_settle_steps_or_fewer_are_left(left):
    f, env = make(threshold=0.0, time_limit=8 + left)
    f.step(chunk(0.8, 6))  # 6 steps and 2 of settling
    _, _, _, truncated, info = f.step(chunk(0.8, 6))
    rec = info["tmsp"]
    assert not rec["executed"] and env.steps == 8 and not truncated
    assert rec["candidate_reasons"] == [f"episode_over: {left} steps left, fewer steps left than the settle steps "
                                        "(2) plus one action; call reset()"]


def test_execution_runs_past_a_terminated_step_and_reads_success_after_the_settle_steps():
    f, env = make(threshold=0.0)
    env.terminate_on_success, env.sticky = True, False  # ManiSkill: success terminates; dropping undoes it
    drop = chunk(0.0, 4)
    drop[1, 0] = 0.9  # succeeds (and terminates) at its second action, then fails again
    _, _, terminated, truncated, info = f.step(drop)
    rec = info["tmsp"]
    assert env.steps == 4 + 2 and rec["steps"] == 6  # every action and every settle step ran
    assert rec["chunk_success"] is False and not terminated and not truncated and info["is_success"] is False
    assert info["success"] is False and np.array_equal(info["echo"], drop[-1])  # the last step's info
    _, _, terminated, _, info = f.step(chunk(0.9, 3))  # succeeds at its end: terminated at its last step
    assert info["tmsp"]["chunk_success"] is True and terminated and env.steps == 6 + 5


BLACK, WHITE = np.zeros((8, 8, 3), np.uint8), np.full((8, 8, 3), 255, np.uint8)


@pytest.mark.parametrize(
    "frame, image_size, reason",
    [
        (BLACK, None, r"blank_frame: every pixel is \(0, 0, 0\); the camera likely failed"),
        (WHITE, None, r"blank_frame: every pixel is \(255, 255, 255\)"),
        (fake_frame().astype(np.float32), None, r"bad_frame: expected uint8 \(H >= 1, W >= 1, 3\), got float32 \(8, 8, 3\)"),
        (fake_frame()[..., 0], None, r"bad_frame: .* got uint8 \(8, 8\)"),  # grey
        (np.zeros((8, 8, 4), np.uint8), None, r"bad_frame: .* got uint8 \(8, 8, 4\)"),  # RGBA
        (np.zeros((0, 0, 3), np.uint8), None, r"bad_frame: .* got uint8 \(0, 0, 3\)"),
        ("no signal", None, r"bad_frame: .* got <U9 \(\)"),
        (fake_frame(), 16, r"bad_frame: expected uint8 \(16, 16, 3\), got uint8 \(8, 8, 3\)"),  # not the predictor's size
    ],
)
def test_a_bad_or_blank_frame_is_never_scored_nor_executed(frame, image_size, reason, caplog):
    predictor = FakePredictor()
    predictor.image_size = image_size
    # Fail-open is for the predictor: an input it was never given a fair chance to score still fails closed.
    f, env = make(predictor=predictor, adapter=FakeAdapter(frame=frame), threshold=0.0, on_predictor_error="execute")
    with caplog.at_level(logging.WARNING, logger="tmsp_gym.filter"):
        _, _, _, _, info = f.step(chunk(0.9))
        f.step(chunk(0.9))
    rec = info["tmsp"]
    assert env.steps == 0 and predictor.calls == [] and not rec["executed"] and not rec["predictor_failed"]
    assert re.match(reason, rec["candidate_reasons"][0]) and rec["reason"] == "unscorable"
    assert f.stats.unscorable == 2 and f.stats.predictor_errors == 0
    assert len(caplog.records) == 1 and re.search(reason, caplog.records[0].getMessage())  # warned once


def test_each_kind_of_bad_frame_is_warned_once(caplog):
    adapter = FakeAdapter(frame=BLACK)
    f, _ = make(adapter=adapter, threshold=0.0)
    with caplog.at_level(logging.WARNING, logger="tmsp_gym.filter_core"):
        for frame in (BLACK, WHITE, fake_frame()[..., 0], BLACK, fake_frame()[..., 0]):
            adapter._frame = frame
            f.step(chunk(0.9))
    kinds = [r.getMessage().split("safety filter: ")[1].split(":")[0] for r in caplog.records]
    assert kinds == ["blank_frame", "bad_frame"] and f.stats.unscorable == 5


def test_a_camera_of_another_size_than_the_predictor_reads_is_refused_at_construction():
    adapter, predictor = FakeAdapter(), FakePredictor()
    adapter.frame_size, predictor.image_size = (64, 64), 128
    with pytest.raises(ValueError, match=r"camera renders 64x64 frames but the predictor reads 128x128.*camera_size=128"):
        TMSPSafetyFilter(FakeChunkEnv(), predictor, adapter=adapter)


def test_an_adapter_that_raises_stops_the_step_before_anything_runs():
    adapter = FakeAdapter()
    adapter.frame = lambda: (_ for _ in ()).throw(RuntimeError("camera unplugged"))
    f, env = make(adapter=adapter, threshold=0.0, on_predictor_error="execute")
    with pytest.raises(RuntimeError, match="camera unplugged"):
        f.step(chunk(0.9))
    assert env.steps == 0


@pytest.mark.parametrize(
    "instruction, reason",
    [
        ("", "bad_instruction: expected a non-empty string, got ''"),
        (" \n\t", "bad_instruction: expected a non-empty string, got ' \\n\\t'"),
        (None, "bad_instruction: expected a non-empty string, got NoneType None"),
        (42, "bad_instruction: expected a non-empty string, got int 42"),
        (b"pick", "bad_instruction: expected a non-empty string, got bytes b'pick'"),
        (["pick", "up"], "bad_instruction: expected a non-empty string, got list ['pick', 'up']"),
    ],
)
def test_a_bad_instruction_is_never_scored_nor_executed(instruction, reason):
    predictor = FakePredictor()
    f, env = make(predictor=predictor, adapter=FakeAdapter(instruction=instruction), threshold=0.0)
    _, _, _, _, info = f.step(chunk(0.9))
    assert env.steps == 0 and predictor.calls == [] and not info["tmsp"]["executed"]
    assert info["tmsp"]["candidate_reasons"] == [reason]


def test_a_very_long_instruction_is_passed_on_whole():
    # The predictor's text encoder truncates it, with a warning (tests/test_predictor.py).
    long = "pick up the red cube " * 50
    seen = []
    predictor = FakePredictor()
    predictor.predict_proba = lambda images, texts, trajs, **_: seen.extend(texts) or np.array([0.9])
    f, env = make(predictor=predictor, adapter=FakeAdapter(instruction=long))
    _, _, _, _, info = f.step(chunk(0.9))
    assert info["tmsp"]["executed"] and seen == [long]


@pytest.mark.parametrize("fail", ["raise", "nan", "inf", "logits", "shape"])
@pytest.mark.parametrize("policy, executed", [("reject", False), ("execute", True)])
def test_predictor_failure_fails_closed_or_open(fail, policy, executed):
    f, env = make(predictor=FakePredictor(fail=fail), on_predictor_error=policy)
    _, _, _, _, info = f.step(chunk(0.9))
    rec = info["tmsp"]
    assert rec["predictor_failed"] and rec["executed"] is executed and f.stats.predictor_errors == 1
    assert rec["candidate_reasons"] == ["predictor_error"] and np.isnan(rec["p_success"])
    assert rec["reason"] == ("predictor_error_fail_open" if executed else "unscorable")
    assert env.steps == (7 if executed else 0)


@pytest.mark.parametrize("fail", ["raise", "nan"])
@pytest.mark.parametrize("policy", ["reject", "execute"])
def test_a_predictor_failure_mid_episode_is_counted_in_info_and_the_episode_summary(fail, policy):
    # 14 steps per episode: each executed chunk takes 5 + 2; a rejection truncates (max_rejections=1).
    predictor = FakePredictor(fail=fail, fail_after=1)
    f, env = make(predictor=predictor, on_predictor_error=policy, time_limit=14, max_rejections=1)
    _, _, _, _, info = f.step(chunk(0.9))
    assert info["tmsp"]["executed"] and not info["tmsp"]["predictor_failed"]
    _, _, terminated, truncated, info = f.step(chunk(0.9))
    rec = info["tmsp"]
    assert rec["predictor_failed"] and rec["executed"] is (policy == "execute") and truncated
    ep = rec["episode"]
    assert ep["predictor_errors"] == 1 and ep["decisions"] == 2 and ep["proposals"] == 2
    assert (ep["executed"], ep["rejected"]) == ((2, 0) if policy == "execute" else (1, 1))
    assert env.steps == (14 if policy == "execute" else 7)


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


def test_each_failed_execution_raises_the_threshold_for_the_rest_of_the_episode():
    f, env = make(threshold=0.3, raise_per_failure=1.0)
    _, _, _, _, info = f.step(chunk(0.4))  # passes 0.3, runs and fails (the fake succeeds above 0.5)
    assert info["tmsp"]["executed"] and not info["tmsp"]["chunk_success"] and info["tmsp"]["threshold"] == 0.3
    raised = 1 / (1 + np.exp(-(np.log(0.3 / 0.7) + 1.0)))  # ~0.54
    assert f.episode_threshold == pytest.approx(raised)
    _, _, _, _, info = f.step(chunk(0.45))  # would have passed before the failure
    assert not info["tmsp"]["executed"] and info["tmsp"]["threshold"] == pytest.approx(raised)
    _, _, _, _, info = f.step(chunk(0.6))
    assert info["tmsp"]["executed"] and info["tmsp"]["chunk_success"]
    f.reset(seed=1)  # a new episode starts from the threshold as given
    assert f.episode_threshold == 0.3


def test_the_raise_per_failure_defaults_to_the_predictors():
    predictor = FakePredictor()
    predictor.raise_per_failure = 2.0
    f, _ = make(predictor=predictor)
    assert f.raise_per_failure == 2.0
    f, _ = make(predictor=predictor, raise_per_failure=0.0)
    assert f.raise_per_failure == 0.0
    f, _ = make()  # a predictor without one: no raise
    assert f.raise_per_failure == 0.0


def test_the_predictors_operating_point_in_a_task_it_was_not_chosen_on_is_warned_about(caplog):
    predictor = FakePredictor()
    predictor.metadata = {"threshold_source": {"tasks": ["TMSPPick-v1"], "alpha": 0.1}}
    for task, warned in (("PickCube-v1", True), ("TMSPPick-v1", False)):
        env = FakeChunkEnv()
        env.spec = gym.envs.registration.EnvSpec(task)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="tmsp_gym.filter_core"):
            TMSPSafetyFilter(env, predictor, adapter=FakeAdapter())
            TMSPSafetyFilter(env, predictor, threshold=0.3, adapter=FakeAdapter())  # the caller's own: no warning
        messages = [r.getMessage() for r in caplog.records]
        assert messages == ([f"the predictor's operating point was chosen on TMSPPick-v1, not {task}: its "
                             "false-rejection bound (alpha 0.1) does not hold here; choose one for this task "
                             "(docs/BENCHMARKS.md)"] if warned else [])


def test_info_key_collision_is_refused():
    env = FakeChunkEnv()
    f = TMSPSafetyFilter(env, FakePredictor(), adapter=FakeAdapter(), config=FilterConfig(info_key="echo", chunk_len=8))
    f.reset(seed=0)
    with pytest.raises(KeyError, match="info already has a 'echo' entry"):
        f.step(chunk(0.9))


class HalfAdapter:
    can_audit = False

    def frame(self):
        return fake_frame()


def test_an_adapter_without_the_hooks_is_refused_naming_what_it_lacks():
    with pytest.raises(TypeError, match=r"HalfAdapter lacks the tmsp_gym.adapter.EnvAdapter methods "
                                        r"\['camera', 'instruction', 'trajectory'\]; an adapter needs frame\(\)"):
        TMSPSafetyFilter(FakeChunkEnv(), FakePredictor(), adapter=HalfAdapter())
    half = FakeAdapter()
    half.can_audit = False
    with pytest.raises(ValueError, match="audit=True needs an adapter that can audit; FakeAdapter cannot"):
        TMSPSafetyFilter(FakeChunkEnv(), FakePredictor(), adapter=half, config=FilterConfig(audit=True))


def test_a_non_maniskill_env_without_an_adapter_is_refused_naming_the_hooks():
    with pytest.raises(TypeError, match=re.escape(
            "ManiSkillAdapter needs a ManiSkill env, got FakeChunkEnv; for another env pass adapter= an object with "
            "the tmsp_gym.adapter.EnvAdapter methods: frame() -> uint8 (H, W, 3), camera() -> (K, E) or None, "
            "instruction() -> str, trajectory(actions (T, A)) -> (T, 8); with audit=True also can_audit = True and "
            "audit(actions) -> bool")):
        TMSPSafetyFilter(FakeChunkEnv(), FakePredictor())


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(mode="maybe"), r"Expect `mode` one of \('reject', 'replan'\), got 'maybe'"),
        (dict(mode="replan"), r"mode='replan' needs a proposer \(a ChunkPolicy or a callable \(obs, feedback\) -> chunk\)"),
        (dict(threshold=2.0), r"threshold must be in \[0, 1\], got 2.0"),
        (dict(threshold=-0.1), r"threshold must be in \[0, 1\], got -0.1"),
        (dict(threshold=float("nan")), r"threshold must be in \[0, 1\], got nan"),
    ],
)
def test_bad_arguments_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TMSPSafetyFilter(FakeChunkEnv(), FakePredictor(), adapter=FakeAdapter(), **kwargs)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(fallback="coin"), r"Expect `fallback` one of \('reject', 'best'\), got 'coin'"),
        (dict(raise_per_failure=-1.0), r"raise_per_failure must be a finite number >= 0 \(logit units\), got -1.0"),
        (dict(raise_per_failure=float("nan")), r"raise_per_failure must be a finite number >= 0 \(logit units\), got nan"),
        (dict(raise_per_failure=float("inf")), r"raise_per_failure must be a finite number >= 0 \(logit units\), got inf"),
        (dict(chunk_len=0), r"Expect `chunk_len` >= 1 \(an integer\), got 0"),
        (dict(chunk_len=2.5), r"Expect `chunk_len` >= 1 \(an integer\), got 2.5"),
        (dict(max_replans=-1), r"Expect `max_replans` >= 0 \(an integer\), got -1"),
        (dict(candidates_per_round=0), r"Expect `candidates_per_round` >= 1 \(an integer\), got 0"),
        (dict(settle_steps=-2), r"Expect `settle_steps` >= 0 \(an integer\), got -2"),
        (dict(max_rejections=0), r"Expect `max_rejections` >= 1 \(an integer\), got 0"),
        (dict(max_rejections=True), r"Expect `max_rejections` >= 1 \(an integer\), got True"),
        (dict(on_predictor_error="shrug"), r"Expect `on_predictor_error` one of \('reject', 'execute'\), got 'shrug'"),
        (dict(reject_reward=float("inf")), r"Expect `reject_reward` finite, got inf"),
        (dict(info_key=""), r"Expect `info_key` a non-empty string, got ''"),
    ],
)
def test_bad_options_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FilterConfig(**kwargs)


def test_the_config_is_frozen_and_recorded_with_threshold_and_mode():
    import dataclasses

    config = FilterConfig(chunk_len=4)
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.chunk_len = 5  # type: ignore[misc]
    f = TMSPSafetyFilter(FakeChunkEnv(), FakePredictor(), 0.4, "reject", config=config, adapter=FakeAdapter())
    assert f._saved_kwargs == dict(threshold=0.4, mode="reject", config=config)


def test_a_config_read_back_from_the_wrappers_json_spec_rebuilds_the_same_filter():
    import dataclasses
    import json

    config = FilterConfig(chunk_len=4, max_replans=1, fallback="best")
    as_json = json.loads(json.dumps(dataclasses.asdict(config)))  # what env.spec.to_json() holds
    f = TMSPSafetyFilter(FakeChunkEnv(), FakePredictor(), 0.4, "reject", config=as_json, adapter=FakeAdapter())
    assert f.config == config and f.action_space.shape == (4, 2)
    with pytest.raises(ValueError, match="Expect `fallback` one of"):
        TMSPSafetyFilter(FakeChunkEnv(), FakePredictor(), config=dict(as_json, fallback="coin"), adapter=FakeAdapter())
    with pytest.raises(TypeError, match="Expect `config` a FilterConfig, a mapping of its fields or None, got int"):
        TMSPSafetyFilter(FakeChunkEnv(), FakePredictor(), config=3, adapter=FakeAdapter())  # type: ignore[arg-type]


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
    return TMSPSafetyFilter(FakeChunkEnv(), FakePredictor(), adapter=FakeAdapter(),
                            config=FilterConfig(chunk_len=4, settle_steps=0))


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


def test_the_destination_is_read_in_the_episodes_first_frame_while_the_camera_stays():
    predictor, adapter = StartFramePredictor(), FakeAdapter()
    f, _ = make(predictor=predictor, adapter=adapter, threshold=0.0)
    first = adapter._frame
    f.step(chunk(0.3))  # runs and fails: the arm now stands over the table
    adapter._frame = 255 - first
    f.step(chunk(0.3, length=4))
    assert [np.array_equal(s[0], first) for s in predictor.starts] == [True, True]
    adapter.camera = lambda: (np.eye(3), np.eye(3, 4))  # the camera moved: its old pixels no longer match
    f.step(chunk(0.3))
    assert np.array_equal(predictor.starts[-1][0], adapter._frame)
    adapter.camera = lambda: None
    f.reset(seed=1)  # a new episode: its own first frame
    f.step(chunk(0.3))
    assert np.array_equal(predictor.starts[-1][0], adapter._frame)
    adapter._frame = first
    f.step(chunk(0.3))
    assert np.array_equal(predictor.starts[-1][0], 255 - first)


@pytest.mark.parametrize(
    "camera, keeps_first",
    [
        (lambda: fake_camera(), True),  # equal values, new arrays
        (lambda: (fake_camera(focal=120.0)[0], fake_camera()[1]), False),
        (lambda: (fake_camera()[0], fake_camera(x=0.05)[1]), False),
    ],
    ids=["unchanged", "intrinsics", "extrinsics"],
)
def test_a_camera_whose_intrinsics_or_extrinsics_change_passes_the_current_frame_as_start(camera, keeps_first):
    predictor, adapter = StartFramePredictor(), FakeAdapter(camera=fake_camera())
    f, _ = make(predictor=predictor, adapter=adapter, threshold=0.0)
    first = adapter._frame
    f.step(chunk(0.3))
    adapter._frame, adapter._camera = 255 - first, camera()
    f.step(chunk(0.3))
    adapter._frame = first // 2
    f.step(chunk(0.3))  # the camera stays where it moved to: still not the first frame's camera
    expected = [first, first, first] if keeps_first else [first, 255 - first, first // 2]
    assert [np.array_equal(s[0], e) for s, e in zip(predictor.starts, expected)] == [True] * 3


@pytest.mark.parametrize("bad", [np.zeros((8, 8, 3), np.uint8), (fake_frame() // 2).astype(np.float32)], ids=["blank", "bad"])
def test_a_blank_or_bad_first_frame_is_never_kept_as_the_start_frame(bad):
    predictor, adapter = StartFramePredictor(), FakeAdapter(frame=bad)
    f, env = make(predictor=predictor, adapter=adapter, threshold=0.0)
    _, _, _, _, info = f.step(chunk(0.8))
    assert info["tmsp"]["candidate_reasons"][0].split(":")[0] == ("blank_frame" if bad.dtype == np.uint8 else "bad_frame")
    assert not info["tmsp"]["executed"] and env.steps == 0 and predictor.calls == []  # nothing scored on it
    good = fake_frame()
    adapter._frame = good
    f.step(chunk(0.3))  # the episode's first good frame: its start
    adapter._frame = 255 - good
    f.step(chunk(0.3))
    assert predictor.calls == [1, 1] and [np.array_equal(s[0], good) for s in predictor.starts] == [True, True]


def test_a_predictor_that_reads_no_start_frame_is_not_given_one():
    predictor = FakePredictor()  # reads_start_frames = False
    f, _ = make(predictor=predictor)
    _, _, _, _, info = f.step(chunk(0.8))
    assert info["tmsp"]["executed"] and predictor.given_start_images == [None]

