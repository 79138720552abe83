"""Camera jitter on the real simulator: collected scenes see other poses, and their stored cameras
project the world onto the pixels where it is seen."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.script_output import main_output
from tmsp.features import project_to_camera
from tmsp.storage import read_shard
from tmsp_gym.camera import CameraJitter, jitter_camera
from tmsp_gym.make import make_env
from tmsp_gym.sim import render_frame

pytestmark = pytest.mark.sim
BAND = "15:20,15:20,0.10:0.13"


def segmentation(env, sensor: str = "base_camera") -> np.ndarray:
    """(H, W) per-scene actor ids the camera sees now (the render updated first, as ``render_frame`` does)."""
    base = env.unwrapped
    base.scene.update_render(update_sensors=True, update_human_render_cameras=False)
    base.capture_sensor_data()
    obs = base._sensors[sensor].get_obs(rgb=False, depth=False, position=False, segmentation=True)
    return obs["segmentation"][0, ..., 0].cpu().numpy()


def assert_projects_where_seen(env, actors, intrinsics, extrinsics, min_pixels: int) -> None:
    """The least occluded of ``actors`` covers ``min_pixels`` or more, and its centre, projected with
    the given camera, lands within 2 px of the centroid of its pixels."""
    seg = segmentation(env)
    masks = [np.argwhere(seg == int(a.per_scene_id[0])) for a in actors]
    best = int(np.argmax([len(m) for m in masks]))
    assert len(masks[best]) >= min_pixels, [len(m) for m in masks]
    seen = masks[best].mean(axis=0)[::-1] + 0.5  # (u, v) at pixel centres
    size = seg.shape[1]
    projected = project_to_camera(actors[best].pose.p.cpu().numpy(), intrinsics, extrinsics, size)[0, :2] * size
    assert np.linalg.norm(projected - seen) < 2.0, (projected, seen)


def test_jittered_scenes_differ_and_their_stored_cameras_project_onto_the_objects(tmp_path, capsys):
    out = tmp_path / "ds"
    main_output("collect_dataset", ["--out", str(out), "--scenes", "2", "--seed", "3", "--no-progress", "--env-ids",
                                    "TMSPPick-v1", "--candidates", "expert", "--camera-jitter", BAND], capsys)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["camera_jitter"] == dict(yaw_deg=[15, 20], pitch_deg=[15, 20], shift_m=[0.10, 0.13])
    scenes = [sc for path in sorted(out.glob("*.h5")) for sc in read_shard(path)]
    assert len(scenes) == 2
    a, b = scenes
    assert np.abs(a.extrinsics - b.extrinsics).max() > 0.05
    assert np.abs(a.frame.astype(int) - b.frame).mean() > 10

    env = make_env("TMSPPick-v1", camera_size=128)
    try:
        env.reset(seed=a.seed)
        fixed_frame, intrinsics, fixed_extrinsics = render_frame(env)
        np.testing.assert_array_equal(intrinsics, a.intrinsics)
        assert np.abs(fixed_extrinsics - a.extrinsics).max() > 0.05  # the band is away from the fixed camera
        jitter_camera(env, CameraJitter.parse(BAND), a.seed)  # after reset: render_frame follows the move
        frame, _, extrinsics = render_frame(env)
        np.testing.assert_allclose(extrinsics, a.extrinsics, rtol=0, atol=1e-6)
        assert np.abs(frame.astype(int) - a.frame).mean() < 2  # the collected frame (the arm may differ a little)
        assert np.abs(frame.astype(int) - fixed_frame).mean() > 10
        task = env.unwrapped.task_spec()
        assert_projects_where_seen(env, [task.target_actor, *task.distractor_actors], a.intrinsics, a.extrinsics,
                                  min_pixels=60)  # a TMSP object in full view covers ~100-200 px
    finally:
        env.close()


def test_a_stock_tasks_camera_is_moved_and_projects_its_cube():
    env = make_env("PickCube-v1")
    try:
        env.reset(seed=0)
        _, _, fixed = render_frame(env)
        jitter_camera(env, CameraJitter.parse("15,15,0.10"), 0)
        _, intrinsics, extrinsics = render_frame(env)
        assert np.abs(fixed - extrinsics).max() > 0.01
        assert_projects_where_seen(env, [env.unwrapped.cube], intrinsics, extrinsics, min_pixels=20)  # ~30 px
    finally:
        env.close()
