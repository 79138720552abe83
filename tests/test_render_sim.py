"""The frames the predictor reads (tmsp_gym.sim.sensor_frames). The zero BRDF table they are rendered
with (skip_the_brdf_table): the frames of SAPIEN's own table, bit for bit, on a project task and a
stock one; SAPIEN's own where an environment map lights the scene; a map set after the first frame
refused. And a goal the task hides from its cameras, shown."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import sapien

from tmsp_gym.sim import sensor_cameras, sensor_frames

pytestmark = pytest.mark.sim


def sapiens_own_frame(env) -> np.ndarray:
    """The base camera's frame, rendered with the table SAPIEN computes (this env's cameras never got ours)."""
    return env.unwrapped.get_sensor_images()["base_camera"]["rgb"].cpu().numpy().astype(np.uint8)


def light_with_an_environment_map(env, folder) -> None:
    faces = []
    for i, colour in enumerate([(255, 255, 255), (40, 40, 40), (255, 200, 160), (0, 0, 0), (90, 160, 255), (200, 200, 200)]):
        faces.append(str(folder / f"face{i}.png"))
        cv2.imwrite(faces[-1], np.full((8, 8, 3), colour, np.uint8))
    for sub in env.unwrapped.scene.sub_scenes:
        sub.render_system.set_cubemap(sapien.render.RenderCubemap(*faces))


@pytest.mark.parametrize("env_id", ["TMSPPick-v1", "PushCube-v1"])
def test_a_zero_table_renders_the_frames_of_sapiens_own(sim_env_factory, env_id):
    own, zero = sim_env_factory(env_id), sim_env_factory(env_id)
    for seed in (1, 2):
        own.reset(seed=seed)
        zero.reset(seed=seed)
        np.testing.assert_array_equal(sensor_frames(zero), sapiens_own_frame(own))


def test_the_frame_shows_the_goal_that_the_task_hides_from_its_cameras_and_hides_it_again(sim_env_factory):
    env = sim_env_factory("PickCube-v1")
    env.reset(seed=4)
    without_goal = sapiens_own_frame(env)[0]
    frame = sensor_frames(env)[0]
    np.testing.assert_array_equal(sapiens_own_frame(env)[0], without_goal)  # the policy's own view: unchanged
    k, e = (a[0] for a in sensor_cameras(env))
    x, y, depth = k @ e @ np.append(env.unwrapped.goal_site.pose.p[0].numpy(), 1.0)
    rows, cols = np.nonzero(np.any(frame != without_goal, axis=-1))
    assert len(rows) >= 4, "the goal marker covers no pixel"
    assert abs(cols.mean() - x / depth) < 3 and abs(rows.mean() - y / depth) < 3  # where the goal is
    marker = frame[rows, cols].astype(int)
    assert marker[:, 1].mean() > marker[:, 0].mean() + 40 and marker[:, 1].mean() > marker[:, 2].mean() + 40  # green


def test_an_environment_map_keeps_sapiens_table_and_one_set_late_is_refused(sim_env_factory, tmp_path):
    own, lit, late = (sim_env_factory("TMSPPick-v1") for _ in range(3))
    for env in (own, lit, late):
        env.reset(seed=3)
    light_with_an_environment_map(own, tmp_path)
    light_with_an_environment_map(lit, tmp_path)
    np.testing.assert_array_equal(sensor_frames(lit), sapiens_own_frame(own))  # the map's light, SAPIEN's table

    sensor_frames(late)  # its first frame: the zero table goes in
    light_with_an_environment_map(late, tmp_path)
    with pytest.raises(ValueError, match="environment map was set on a scene after its first frame"):
        sensor_frames(late)
    # What the refusal prevents: the zero table drops the map's specular light.
    assert not np.array_equal(sapiens_own_frame(late), sapiens_own_frame(own))


def test_the_benchmarks_first_frame_child_prints_its_stages(capsys):
    from scripts.bench_collect import main

    for table in ("sapien", "zero"):
        assert main(["--json", "-", "--first-frame-child", table]) == 0
        timing = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert timing["table"] == table and all(timing[k] > 0 for k in ("import_s", "make_and_reset_s", "first_frame_s"))
