"""Stock ManiSkill tasks in the data engine on the real simulator: the motion planner with generic
perturbations through the command line, and a chunk longer than the task's own time limit."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.script_output import main_output
from tmsp.storage import read_shard
from tmsp_gym.instructions import BUILTIN_INSTRUCTIONS

pytestmark = pytest.mark.sim


def test_the_perturbed_motion_planner_collects_a_valid_stock_dataset(tmp_path, capsys):
    from tmsp.validate import validate_dataset

    out = tmp_path / "stock"
    main_output("collect_dataset", ["--out", str(out), "--scenes", "2", "--env-ids", "PickCube-v1", "--policy",
                                    "motion_planner", "--perturb", "--num-candidates", "3", "--no-progress"], capsys)
    report = validate_dataset(out)
    assert report["ok"], report["problems"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["env_kwargs"]["control_mode"] == "pd_joint_pos" and manifest["env_kwargs"]["max_episode_steps"] > 50
    assert manifest["config"]["perturb"] and manifest["policy"] == "motion_planner"
    scenes = [s for name in manifest["shards"] for s in read_shard(out / name)]
    assert len(scenes) + manifest["splits"]["train"].get("scenes_without_plan", 0) == 2
    for scene in scenes:
        assert scene.family == "carry" and scene.instruction in BUILTIN_INSTRUCTIONS["PickCube-v1"]
        base, *perturbed = scene.samples
        assert not base.mode.startswith("perturb_") and all(s.mode.startswith("perturb_") for s in perturbed)
        for s in scene.samples:
            assert s.planned.shape == (len(s.actions), 8) and s.executed.shape == s.planned.shape
            assert s.actions.shape[1] == 8  # pd_joint_pos: 7 joints and the gripper
        for s in perturbed:  # each trajectory is its own actions' forward kinematics, not the base's
            n = min(len(s.planned), len(base.planned))
            assert not np.array_equal(s.actions, base.actions) and (
                len(s.planned) != len(base.planned) or not np.array_equal(s.planned[:n], base.planned[:n]))
            # The planned TCP follows the executed one as closely as the base plan's does.
            assert np.abs(s.planned[:, :3] - s.executed[:, :3]).max() < 0.1


def test_a_chunk_longer_than_the_tasks_time_limit_runs_to_its_end_and_is_labelled():
    from agents.motion_planning import MotionPlanningExpert
    from tmsp_gym.make import make_env
    from tmsp_gym.sim import Snapshot, run_chunk

    env = make_env("PickCube-v1", control_mode="pd_joint_pos")  # PickCube's own limit: 50 steps
    try:
        assert env._max_episode_steps == 50  # ManiSkill's TimeLimitWrapper, the outermost wrapper
        env.reset(seed=101)
        snapshot = Snapshot(env)
        chunk = MotionPlanningExpert(env).propose()
        assert len(chunk) > 50
        executed, success = run_chunk(env, chunk.actions, 10)
        assert len(executed) == len(chunk) and success  # the whole plan ran, and it lifts the cube to the goal
        assert int(env.unwrapped.elapsed_steps[0]) > 50  # past the step at which the wrapper truncates
        snapshot.restore()
        _, cut_short = run_chunk(env, chunk.actions[:50], 10)
        assert not cut_short  # the plan's first 50 steps alone do not reach the goal
    finally:
        env.close()
