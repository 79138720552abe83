"""One success rule on the real simulator: every project policy's chunks, run from the same restored
state, have the same outcome executed through the safety filter, audited by its adapter and
labelled the collector's way (tmsp_gym.sim.run_plan / run_chunk), at episode starts and after
failed executions alike; and the collector's own labels equal what the filter executes."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from tests.fakes import FakePredictor, fake_frame

pytestmark = pytest.mark.sim

SETTLE = 10  # FilterConfig's and CollectConfig's default
CHUNKS = 21  # per policy, at least 20
TMSP_TASKS = ("TMSPPick-v1", "TMSPPlace-v1", "TMSPPush-v1")
CONTINUE_IF_LEFT = 100  # steps an episode must have left to go on from a failed execution's state


class SuccessTrace(gym.Wrapper):
    """Records the env's success at every step the filter runs (to find chunks that succeed for a moment)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.trace: list[bool] = []

    def step(self, action):
        out = self.env.step(action)
        self.trace.append(bool(out[4]["success"]))
        return out


def filter_for(env):
    """The safety filter with the real ManiSkill adapter (its audit and steps left), a fixed frame
    (the verdict is not under test: threshold 0 runs every chunk; state-only envs render nothing)."""
    from tmsp_gym.adapter import ManiSkillAdapter
    from tmsp_gym.filter import FilterConfig, TMSPSafetyFilter

    class FixedFrameAdapter(ManiSkillAdapter):
        def frame(self):
            return fake_frame()

    trace = SuccessTrace(env)
    config = FilterConfig(settle_steps=SETTLE, max_rejections=None, audit=False)
    return TMSPSafetyFilter(trace, FakePredictor(), threshold=0.0, config=config,
                            adapter=FixedFrameAdapter(env, settle_steps=SETTLE)), trace


def three_ways(env, make_policy: Callable[[Any, np.random.Generator], Any], seeds, chunks: int,
               edit: Callable[[int, np.ndarray], np.ndarray] = lambda k, a: a, lead_in: Any = None) -> list[dict]:
    """Per chunk, from one restored state: executed (filter), audited (adapter), labelled (collector).
    After a failed execution the next chunk starts from the state it left (while steps remain);
    with a ``lead_in`` factory, every other episode starts after its failed chunk (as collected scenes can)."""
    from tmsp_gym.adapter import episode_steps_left
    from tmsp_gym.collect import run_lead_in
    from tmsp_gym.sim import Snapshot, run_chunk

    f, trace = filter_for(env)
    seeds, start, out, episodes = iter(seeds), None, [], 0
    while len(out) < chunks:
        if start is None:
            seed, episodes = next(seeds), episodes + 1
            f.reset(seed=seed)
            rng = np.random.default_rng(seed)
            after_failure = episodes % 2 == 0 and lead_in is not None
            if after_failure:  # every other episode starts where a failed lead-in chunk left it
                run_lead_in(env, lead_in(env, rng), SETTLE)
            start, policy = Snapshot(env), make_policy(env, rng)
        start.restore()
        actions = edit(len(out), np.asarray(policy.propose(env.unwrapped.get_obs()).actions))
        start.restore()  # a proposal may step the env from a snapshot of its own (the motion planner)
        trace.trace.clear()
        rec = f.step(actions)[4]["tmsp"]
        ran = actions[:len(actions) - rec["dropped_steps"]]  # what the filter ran: audit and label that
        assert rec["executed"] and rec["steps"] == len(ran) + SETTLE  # every action and settle step ran
        executed, moment = rec["chunk_success"], any(trace.trace)
        left = episode_steps_left(env)
        after = Snapshot(env)
        start.restore()
        audited = f.adapter.audit(ran)
        start.restore()  # the collector restores its snapshot before every candidate
        labelled = run_chunk(env, ran, SETTLE)[1]
        out.append(dict(executed=executed, audited=audited, labelled=labelled, transient=moment and not executed,
                        after_failure=after_failure))
        if executed or left is None or left < CONTINUE_IF_LEFT:
            start = None
        else:
            start, after_failure = after, True
    return out


def check_agree(outcomes: list[dict], both: bool = True) -> None:
    disagree = [o for o in outcomes if not o["executed"] == o["audited"] == o["labelled"]]
    assert not disagree, f"{len(disagree)} of {len(outcomes)} chunks disagree: {disagree}"
    assert len(outcomes) >= 20 and any(o["after_failure"] for o in outcomes)
    if both:
        assert {o["executed"] for o in outcomes} == {True, False}, outcomes


@pytest.fixture(scope="module")
def env_of(sim_env_factory):
    """One env per task and kwargs for the whole module (made on first use)."""
    made: dict = {}

    def get(env_id: str, **kwargs):
        key = (env_id, tuple(sorted(kwargs.items())))
        if key not in made:
            made[key] = sim_env_factory(env_id, cpu_gym_wrapper=True, **kwargs)
        return made[key]

    return get


def over_tasks(env_of, make_policy, lead_in: Any = None) -> list[dict]:
    per_task = -(-CHUNKS // len(TMSP_TASKS))
    outcomes: list[dict] = []
    for i, env_id in enumerate(TMSP_TASKS):
        outcomes += three_ways(env_of(env_id), make_policy, range(100 * i, 100 * i + 50), per_task, lead_in=lead_in)
    return outcomes


@pytest.fixture(scope="module")
def all_outcomes() -> dict[str, list[dict]]:
    return {}


@pytest.mark.parametrize("name", ["expert", "noisy_expert", "bc"])
def test_project_policies_have_one_outcome_executed_audited_and_labelled(env_of, all_outcomes, name):
    from agents.factories import noisy_expert, project_policy

    # The expert rarely fails from a reset: half its episodes start after a failed noisy chunk, and
    # both outcomes are checked over all policies.
    outcomes = over_tasks(env_of, project_policy(name), lead_in=noisy_expert if name == "expert" else None)
    all_outcomes[name] = outcomes
    check_agree(outcomes, both=name != "expert")


def test_a_user_policy_has_one_outcome_executed_audited_and_labelled(env_of, all_outcomes):
    from tests.user_policy import make_policy

    outcomes = over_tasks(env_of, make_policy)
    all_outcomes["user"] = outcomes
    check_agree(outcomes, both=False)  # a reach and a close: it never lifts, places or pushes


def test_the_motion_planner_has_one_outcome_executed_audited_and_labelled(env_of, all_outcomes):
    from agents.motion_planning import MotionPlanningExpert

    env = env_of("PickCube-v1", control_mode="pd_joint_pos", max_episode_steps=600)
    # Every third plan truncated (one of the errors a real planner suffers): failures, and states after them.
    outcomes = three_ways(env, lambda e, rng: MotionPlanningExpert(e), range(50), 20,
                          edit=lambda k, a: a[: len(a) // 3] if k % 3 == 0 else a)
    all_outcomes["motion_planner"] = outcomes
    check_agree(outcomes)


def test_both_outcomes_occurred_across_the_policies(all_outcomes):
    outcomes = [o for per_policy in all_outcomes.values() for o in per_policy]
    assert len(all_outcomes) == 5, sorted(all_outcomes)
    assert {o["executed"] for o in outcomes} == {True, False}


def test_a_mid_air_release_that_succeeded_for_a_moment_is_a_failure_every_way(env_of):
    """The case an early stop at the first success counted a success when executed."""
    from agents.failures import FailureInjector

    class Releases:
        def __init__(self, env, rng):
            self.injector = FailureInjector(env, rng)

        def propose(self, obs=None, feedback=None):
            return self.injector.propose(obs, feedback, mode="midair_release")

    outcomes = three_ways(env_of("TMSPPick-v1"), Releases, range(300, 350), 6)
    assert all(o["executed"] == o["audited"] == o["labelled"] for o in outcomes), outcomes
    assert any(o["transient"] for o in outcomes), "no mid-air release succeeded for a moment and then failed"


def test_the_collectors_labels_are_the_filters_outcomes(env_of):
    from agents.factories import project_policy
    from tmsp_gym.collect import CollectConfig, collect_scene
    from tmsp_gym.sim import Snapshot

    cfg = CollectConfig(out="unused", settle_steps=SETTLE, candidates=("expert", "failure", "failure"))
    labels, executed = [], []
    for i, env_id in enumerate(TMSP_TASKS):
        env = env_of(env_id)
        scene = collect_scene(env, 7 + i, cfg, {}, project_policy("noisy_expert"))
        f, _ = filter_for(env)
        f.reset(seed=7 + i)
        start = Snapshot(env)
        for sample in scene.samples:
            start.restore()
            executed.append(f.step(sample.actions)[4]["tmsp"]["chunk_success"])
            labels.append(bool(sample.label))
    assert labels == executed and len(labels) == len(TMSP_TASKS) * len(cfg.candidates)


@pytest.mark.parametrize("env_id, control_mode", [("TMSPPick-v1", "pd_ee_delta_pose"), ("TMSPPick-v1", "pd_ee_pose"),
                                                  ("PickCube-v1", "pd_joint_pos")])
def test_a_snapshot_restores_the_controllers_and_a_branch_from_it_repeats(env_of, env_id, control_mode):
    from tmsp_gym.sim import CONTROLLER_FIELDS, Snapshot, _controllers

    env = env_of(env_id, control_mode=control_mode)
    env.reset(seed=3)
    base = env.unwrapped
    rng = np.random.default_rng(0)
    for _ in range(3):
        env.step(rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32))
    snapshot = Snapshot(env)
    def controller_state():  # every field as a float64 tensor (a Pose by its raw pose), copied
        return [{f: torch.as_tensor(getattr(v, "raw_pose", v), dtype=torch.float64).clone()
                 for f, v in vars(c).items() if f in CONTROLLER_FIELDS and v is not None} for c in _controllers(base)]

    def same(a, b):
        return all(x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x) for x, y in zip(a, b))

    fields = controller_state()
    assert all("_target_qpos" in c for c in fields)
    drive = base.agent.robot.get_drive_targets().clone()
    actions = rng.uniform(env.action_space.low, env.action_space.high, (6, *env.action_space.shape)).astype(np.float32)
    qpos = []
    for _ in range(2):
        snapshot.restore()
        assert same(controller_state(), fields)
        assert torch.equal(base.agent.robot.get_drive_targets(), drive) and int(base._elapsed_steps[0]) == 3
        for a in actions:
            env.step(a)
        qpos.append(base.agent.robot.get_qpos().clone())
    # Not bit for bit: PhysX keeps contact caches outside any state, so a branch that touches down
    # where the branch before it ended can differ by ~1e-4 rad (Snapshot's docstring).
    assert torch.allclose(qpos[0], qpos[1], rtol=0, atol=1e-3), (qpos[0] - qpos[1]).abs().max()
