"""The data engine beyond the TMSP tasks, without the simulator: which envs a config takes, the
policy's env options under the user's, instructions and families, and scenes without a plan."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import tmsp_gym.collect as collect
from agents.factories import MotionPlannerFactory
from scripts.collect_dataset import parse_args, policies_for
from tests.test_collect_plan import TINY, fake_scenes
from tmsp.validate import validate_dataset
from tmsp_gym.collect import CollectConfig, with_policy_env, write_manifest
from tmsp_gym.make import get_family, get_instruction
from tmsp_gym.perturb import Perturbed

STOCK = ("PickCube-v1", "StackCube-v1", "PushCube-v1", "PullCube-v1", "LiftPegUpright-v1")


def test_any_registered_env_with_instructions_is_taken(tmp_path):
    cfg = CollectConfig(out=str(tmp_path), env_ids=(*STOCK, "TMSPPick-v1"))
    assert cfg.env_ids[-1] == "TMSPPick-v1"
    # An env without instructions of its own takes the user's.
    cfg = CollectConfig(out=str(tmp_path), env_ids=("PegInsertionSide-v1",),
                        instructions={"PegInsertionSide-v1": ["insert the peg into the hole"]})
    assert cfg.instructions == {"PegInsertionSide-v1": ("insert the peg into the hole",)}


@pytest.mark.parametrize("kwargs, message", [
    (dict(env_ids=("NoSuchEnv-v1",)),
     "env id 'NoSuchEnv-v1' is not a registered ManiSkill env (is the module that registers it imported?)"),
    (dict(env_ids=("PickCube-v1", "PegInsertionSide-v1")),
     "PegInsertionSide-v1 has no get_language_instruction() and no built-in instructions: give its instructions "
     '(CollectConfig.instructions, --instructions FILE.json: {"PegInsertionSide-v1": ["an instruction", ...]})'),
    (dict(env_ids=("PickCube-v1",), instructions={"PickCube-v1": []}),
     "instructions must map an env id to one or more non-empty strings, got {'PickCube-v1': ()}"),
    (dict(env_kwargs=dict(camera_size=64)),
     "env_kwargs must not set camera_size (a field of its own), got {'camera_size': 64}"),
    (dict(env_ids=()), "env_ids must name one or more registered ManiSkill envs, got ()"),
])
def test_config_errors_name_the_env(tmp_path, kwargs, message):
    with pytest.raises(ValueError) as error:
        CollectConfig(out=str(tmp_path), **kwargs)
    assert str(error.value) == message


def test_the_users_env_kwargs_win_over_the_policys_and_the_policys_tasks_are_kept(tmp_path):
    planner = MotionPlannerFactory()
    cfg = CollectConfig(out=str(tmp_path), env_ids=("PickCube-v1",), policy="motion_planner",
                        env_kwargs=dict(max_episode_steps=50, sim_freq=200))
    merged = with_policy_env(cfg, Perturbed(planner)).env_kwargs
    assert merged == dict(control_mode="pd_joint_pos", max_episode_steps=50, sim_freq=200)
    assert with_policy_env(CollectConfig(out=str(tmp_path)), lambda e, r: None).env_kwargs == {}
    with pytest.raises(ValueError) as error:
        with_policy_env(CollectConfig(out=str(tmp_path), env_ids=("PickCube-v1", "TMSPPick-v1"),
                                      policy="motion_planner"), planner)
    assert str(error.value) == ("the policy 'motion_planner' acts in ('PickCube-v1', 'StackCube-v1', 'PushCube-v1', "
                                "'PullCube-v1', 'LiftPegUpright-v1'), not in ('TMSPPick-v1',)")


def test_the_cli_builds_the_perturbed_planner_with_instructions_and_env_kwargs(tmp_path):
    instructions = tmp_path / "instructions.json"
    instructions.write_text(json.dumps({"PickCube-v1": ["lift it", "raise it"]}))
    cfg = parse_args(["--out", str(tmp_path / "ds"), "--scenes", "3", "--env-ids", "PickCube-v1", "--policy",
                      "motion_planner", "--perturb", "--num-candidates", "3", "--instructions", str(instructions),
                      "--env-kwargs", '{"max_episode_steps": 900}'])
    assert cfg.perturb and cfg.candidates == ("motion_planner",) * 3
    assert cfg.instructions == {"PickCube-v1": ("lift it", "raise it")} and cfg.env_kwargs == {"max_episode_steps": 900}
    candidates, lead_in = policies_for(cfg)
    assert isinstance(candidates, Perturbed) and isinstance(candidates.base, MotionPlannerFactory) and lead_in is None
    spec = parse_args(["--out", str(tmp_path / "b"), "--env-ids", "PickCube-v1", "--policy",
                       "agents.factories:motion_planner"])
    assert isinstance(policies_for(spec)[0], MotionPlannerFactory) and not spec.perturb


@pytest.mark.parametrize("args, message", [
    (["--perturb"], "--perturb perturbs the chunks of a --policy: give one"),
    (["--policy", "planner"], "--policy must be one of"),
    (["--policy", "motion_planner", "--env-kwargs", "[1]"], "--env-kwargs must be a JSON object, got [1]"),
])
def test_the_cli_refuses_bad_policy_options(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as exited:
        parse_args(["--out", str(tmp_path), *args])
    assert exited.value.code == 2 and message in capsys.readouterr().err


def fake_env(env_id: str, seed: int = 3, family: str | None = None, instruction: str | None = None):
    base = SimpleNamespace(spec=SimpleNamespace(id=env_id), _episode_seed=np.array([seed]))
    if family is not None:
        base.task_spec = lambda: SimpleNamespace(family=family)
    if instruction is not None:
        base.get_language_instruction = lambda: instruction
    return SimpleNamespace(unwrapped=base)


def test_families_and_instructions_of_stock_tmsp_and_other_envs():
    assert [get_family(fake_env(e)) for e in STOCK] == ["carry", "place", "push", "push", "pick"]
    assert get_family(fake_env("PegInsertionSide-v1")) == "other"
    assert get_family(fake_env("TMSPPlace-v1", family="place")) == "place"
    tmsp = fake_env("TMSPPick-v1", family="pick", instruction="pick up the red cube")
    assert get_instruction(tmsp) == "pick up the red cube"  # the task's own, as before
    mine = {"PegInsertionSide-v1": ("a", "b", "c"), "TMSPPick-v1": ("grab it",)}
    assert get_instruction(tmsp, mine) == "grab it"  # the caller's win
    chosen = {get_instruction(fake_env("PegInsertionSide-v1", seed), mine) for seed in range(30)}
    assert chosen == {"a", "b", "c"}  # by the episode seed
    assert get_instruction(fake_env("PegInsertionSide-v1", 7), mine) == get_instruction(fake_env("PegInsertionSide-v1", 7), mine)
    with pytest.raises(KeyError, match="PegInsertionSide-v1 has no get_language_instruction"):
        get_instruction(fake_env("PegInsertionSide-v1"))


def shard_skipping(skipped: dict[int, list[int]]):
    """A stand-in ``collect_shard``: scene ``first + j`` of shard ``first`` is skipped for j in skipped[first]."""
    rng = np.random.default_rng(5)

    def collect_shard(job, cfg, candidates, lead_in):
        scenes = fake_scenes(job, rng)
        drop = skipped.get(job.first, [])
        kept = [s for j, s in enumerate(scenes) if j not in drop]
        return dict(scenes=kept, without_plan=[job.first + j for j in drop], timing=dict(scenes=len(kept)))

    return collect_shard


def test_scenes_without_a_plan_are_counted_and_the_dataset_validates(tmp_path, monkeypatch):
    monkeypatch.setattr(collect, "collect_shard", shard_skipping({0: [1]}))
    cfg = CollectConfig(out=str(tmp_path), **{**TINY, "split_scenes": (3, 1, 0), "scenes_per_shard": 3})
    manifest = collect.collect(cfg, lambda e, r: None)["manifest"]
    assert manifest["splits"]["train"]["scenes"] == 2 and manifest["splits"]["train"]["scenes_without_plan"] == 1
    assert "scenes_without_plan" not in manifest["splits"]["val"]
    report = validate_dataset(tmp_path)
    assert report["ok"], report["problems"]
    assert report["splits"]["train"]["scenes_without_plan"] == 1
    # The skipped scene is accounted for, not lost: dropping the record breaks validation.
    manifest["splits"]["train"]["scenes_without_plan"] = 0
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    assert not validate_dataset(tmp_path)["ok"]


def test_a_folder_collected_before_these_fields_existed_resumes(tmp_path, monkeypatch):
    monkeypatch.setattr(collect, "collect_shard", shard_skipping({}))
    cfg = CollectConfig(out=str(tmp_path), **TINY)
    manifest = write_manifest(cfg)
    for name in ("env_kwargs", "instructions", "perturb"):
        del manifest["config"][name]
    (Path(tmp_path) / "manifest.json").write_text(json.dumps(manifest))
    collect.check_resumable(cfg)  # absent fields count as their defaults
    with pytest.raises(ValueError, match="perturb: False there, True here"):
        collect.check_resumable(CollectConfig(**{**asdict(cfg), "perturb": True}))


def test_a_shard_whose_every_scene_lacks_a_plan_is_a_clear_error(tmp_path, monkeypatch):
    from tmsp_gym.policy import NoProposalError

    monkeypatch.setattr(collect, "make_env", lambda env_id, **kwargs: SimpleNamespace(close=lambda: None))
    monkeypatch.setattr(collect, "collect_scene", lambda *args: None)
    cfg = CollectConfig(out=str(tmp_path), **TINY)
    job = collect.plan_shards(cfg)[0]
    with pytest.raises(NoProposalError) as error:
        collect.collect_shard(job, cfg, lambda e, r: None)
    assert str(error.value) == ("no scene of shard train-0000000-0000000.h5 had a plan (seeds [0]); "
                                "collect with more --scenes-per-shard")


class PlanlessSceneEnv:
    """Just what ``collect_scene`` reads of an env (its observation is the scene seed)."""

    def __init__(self):
        self.unwrapped, self.spec, self.seed = self, SimpleNamespace(id="TMSPPick-v1"), None

    def reset(self, seed):
        self.seed = seed

    def get_obs(self):
        return self.seed

    def close(self):
        pass


def test_a_policy_without_a_plan_skips_its_scene_in_the_real_shard_loop(tmp_path, monkeypatch):
    """``NoProposalError`` from the policy, through the real ``collect_scene`` / ``collect_shard`` /
    manifest: that scene alone is skipped and counted (the simulator replaced, nothing else)."""
    from tmsp_gym.policy import Chunk, NoProposalError

    monkeypatch.setattr(collect, "make_env", lambda env_id, **kwargs: PlanlessSceneEnv())
    monkeypatch.setattr(collect, "render_frame", lambda env: (np.full((16, 16, 3), env.seed % 200, np.uint8),
                                                             np.eye(3), np.eye(3, 4)))
    monkeypatch.setattr(collect, "Snapshot", lambda env: SimpleNamespace(restore=lambda: None))
    monkeypatch.setattr(collect, "get_family", lambda env: "pick")
    monkeypatch.setattr(collect, "get_instruction", lambda env, instructions: "pick it")
    monkeypatch.setattr(collect, "run_chunk", lambda env, actions, settle: (np.zeros((len(actions), 8), np.float32), True))
    planless = 1  # the scene index whose policy finds no plan

    def policy(env, rng):
        def propose(obs, feedback=None):
            if obs == planless:
                raise NoProposalError("no plan")
            return Chunk(np.zeros((4, 7), np.float32), np.zeros((4, 8), np.float32), "pd_ee_pose")
        return SimpleNamespace(propose=propose)

    cfg = CollectConfig(out=str(tmp_path), **{**TINY, "split_scenes": (3, 1, 0), "scenes_per_shard": 3})
    summary = collect.collect(cfg, policy)
    assert summary["timing"]["scenes_without_plan"] == 1 and summary["samples_collected"] == 3 * 4
    manifest = summary["manifest"]
    assert manifest["splits"]["train"]["scenes"] == 2 and manifest["splits"]["train"]["scenes_without_plan"] == 1
    assert validate_dataset(tmp_path)["ok"]
