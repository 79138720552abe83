"""Camera pose randomization: the ranges, the draws and the geometry (no simulator)."""

from __future__ import annotations

import math
import re
from types import SimpleNamespace

import numpy as np
import pytest
import sapien
from mani_skill.utils import sapien_utils

from tmsp_gym.camera import CameraJitter, CameraOffset, draw_offset, jitter_camera, look_at_point, offset_pose
from tmsp_gym.envs.base import CAMERA_EYE, CAMERA_TARGET

TRAIN = CameraJitter(yaw_deg=(0, 15), pitch_deg=(0, 15), shift_m=(0, 0.10))
BAND = CameraJitter(yaw_deg=(15, 20), pitch_deg=(15, 20), shift_m=(0.10, 0.13))
BASE_POSE = sapien_utils.look_at(CAMERA_EYE, CAMERA_TARGET).sp


def draws(jitter: CameraJitter, n: int = 400) -> np.ndarray:
    """(n, 5): |yaw|, |pitch|, the shift's length, yaw and pitch of scenes 0..n-1."""
    out = []
    for seed in range(n):
        o = draw_offset(jitter, seed)
        out.append((abs(o.yaw_deg), abs(o.pitch_deg), float(np.linalg.norm(o.shift_m)), o.yaw_deg, o.pitch_deg))
    return np.array(out)


@pytest.mark.parametrize("jitter", [TRAIN, BAND])
def test_every_magnitude_is_in_its_range_with_both_signs(jitter):
    d = draws(jitter)
    for column, (low, high) in enumerate((jitter.yaw_deg, jitter.pitch_deg, jitter.shift_m)):
        assert d[:, column].min() >= low and d[:, column].max() <= high
        assert d[:, column].max() - d[:, column].min() > 0.8 * (high - low)  # the range is covered
    for column in (3, 4):
        assert 0.35 < np.mean(d[:, column] > 0) < 0.65


def test_the_band_lies_outside_the_training_range():
    inside, band = draws(TRAIN), draws(BAND)
    for column, edge in ((0, 15), (1, 15), (2, 0.10)):
        assert inside[:, column].max() <= edge <= band[:, column].min()


def test_draws_depend_on_the_scene_seed_only():
    assert draw_offset(TRAIN, 12) == draw_offset(TRAIN, 12)
    assert draw_offset(TRAIN, 12) != draw_offset(TRAIN, 13)
    assert draw_offset(CameraJitter(), 12) == CameraOffset(0.0, 0.0, (0.0, 0.0, 0.0))  # (0, 0) ranges: fixed


def test_the_shift_direction_is_spread_over_the_sphere():
    shifts = np.array([draw_offset(TRAIN, s).shift_m for s in range(400)])
    directions = shifts / np.linalg.norm(shifts, axis=1, keepdims=True)
    assert np.all(np.abs(directions.mean(axis=0)) < 0.15)
    assert np.all((directions > 0).any(axis=0) & (directions < 0).any(axis=0))


@pytest.mark.parametrize(
    "text, expected",
    [
        ("15,15,0.10", CameraJitter((0, 15), (0, 15), (0, 0.10))),
        ("15:20,15:20,0.10:0.13", BAND),
        ("0,5,0", CameraJitter((0, 0), (0, 5), (0, 0))),
    ],
)
def test_parse_reads_high_or_low_high(text, expected):
    assert CameraJitter.parse(text) == expected


PARSE_ERROR = ("camera jitter must be YAW,PITCH,SHIFT (degrees, degrees, metres), each HIGH or LOW:HIGH, "
               "e.g. 15,15,0.10 or 15:20,15:20,0.10:0.13; got {!r}")


@pytest.mark.parametrize("text", ["15,15", "15,15,0.1,2", "a,15,0.1", "15,,0.1", ""])
def test_parse_refuses_malformed_text_with_the_format(text):
    with pytest.raises(ValueError, match=re.escape(PARSE_ERROR.format(text))):
        CameraJitter.parse(text)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(yaw_deg=(20, 15)), "yaw_deg must be (low, high) with 0 <= low <= high, got (20, 15)"),
        (dict(pitch_deg=(-5, 5)), "pitch_deg must be (low, high) with 0 <= low <= high, got (-5, 5)"),
        (dict(shift_m=(0.1,)), "shift_m must be (low, high) with 0 <= low <= high, got (0.1,)"),
        (dict(shift_m=(0, math.inf)), "shift_m must be (low, high) with 0 <= low <= high, got (0, inf)"),
        (dict(yaw_deg=(0, 190)), "yaw_deg must not exceed 180 degrees, got (0.0, 190.0)"),
    ],
)
def test_bad_ranges_are_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        CameraJitter(**kwargs)


def test_parse_reports_a_bad_range_with_its_value():
    with pytest.raises(ValueError, match=re.escape("pitch_deg must be (low, high) with 0 <= low <= high, got (9.0, 3.0)")):
        CameraJitter.parse("15,9:3,0.1")


# ----- geometry --------------------------------------------------------------------------------
def forward(pose: sapien.Pose) -> np.ndarray:
    return pose.to_transformation_matrix()[:3, 0]


def test_the_look_at_point_is_the_configured_target():
    np.testing.assert_allclose(look_at_point(BASE_POSE), CAMERA_TARGET, atol=1e-5)


def test_a_camera_that_does_not_look_down_has_no_look_at_point():
    up = sapien_utils.look_at((0.3, 0, 0.4), (-0.1, 0, 0.6)).sp
    with pytest.raises(ValueError, match="does not look down at the table"):
        look_at_point(up)


def test_no_offset_keeps_the_pose():
    pose = offset_pose(BASE_POSE, CameraOffset(0, 0, (0, 0, 0)))
    np.testing.assert_allclose(pose.to_transformation_matrix(), BASE_POSE.to_transformation_matrix(), atol=1e-5)


def test_yaw_turns_about_the_vertical_through_the_look_at_point():
    pose = offset_pose(BASE_POSE, CameraOffset(90, 0, (0, 0, 0)))
    target = np.array(CAMERA_TARGET)
    arm = np.array(CAMERA_EYE) - target
    np.testing.assert_allclose(pose.p, target + [-arm[1], arm[0], arm[2]], atol=1e-5)  # a quarter turn
    np.testing.assert_allclose(look_at_point(pose), target, atol=1e-5)


def test_pitch_raises_the_elevation_at_the_same_distance():
    pose = offset_pose(BASE_POSE, CameraOffset(0, 20, (0, 0, 0)))
    arm = pose.p - np.array(CAMERA_TARGET)
    base_arm = np.array(CAMERA_EYE) - np.array(CAMERA_TARGET)
    assert math.degrees(math.asin(arm[2] / np.linalg.norm(arm))) == pytest.approx(45 + 20, abs=1e-3)
    assert np.linalg.norm(arm) == pytest.approx(np.linalg.norm(base_arm), abs=1e-5)
    np.testing.assert_allclose(look_at_point(pose), CAMERA_TARGET, atol=1e-5)


def test_the_shift_translates_the_camera_keeping_its_direction():
    shift = (0.03, -0.05, 0.04)
    pose = offset_pose(BASE_POSE, CameraOffset(0, 0, shift))
    np.testing.assert_allclose(pose.p, np.array(CAMERA_EYE) + shift, atol=1e-5)
    np.testing.assert_allclose(forward(pose), forward(BASE_POSE), atol=1e-5)


def test_a_pitch_past_straight_down_is_refused():
    with pytest.raises(ValueError, match=re.escape("pitch 50.0 deg takes the camera to 95.0 deg elevation")):
        offset_pose(BASE_POSE, CameraOffset(0, 50, (0, 0, 0)))


class FakeEnv:
    """What ``jitter_camera`` reads of a ManiSkill env: the sim backend and the sensors."""

    def __init__(self, sensors: dict, gpu: bool = False):
        self.unwrapped, self.gpu_sim_enabled, self._sensors = self, gpu, sensors


class FakeCamera:
    def __init__(self, entity=None):
        self.entity, self.config = entity, SimpleNamespace(pose=SimpleNamespace(sp=BASE_POSE))
        self.camera = SimpleNamespace(set_local_pose=self.record)
        self.poses: list[sapien.Pose] = []

    def record(self, pose: sapien.Pose) -> None:
        self.poses.append(pose)


def test_jitter_camera_sets_the_drawn_pose_from_the_configured_one():
    camera = FakeCamera()
    offset = jitter_camera(FakeEnv({"base_camera": camera}), TRAIN, 5)
    assert offset == draw_offset(TRAIN, 5)
    jitter_camera(FakeEnv({"base_camera": camera}), TRAIN, 5)  # from the configured pose, not the last one
    assert len(camera.poses) == 2
    for pose in camera.poses:
        np.testing.assert_allclose(pose.to_transformation_matrix(),
                                   offset_pose(BASE_POSE, offset).to_transformation_matrix(), rtol=0, atol=0)


@pytest.mark.parametrize(
    "env, message",
    [
        (FakeEnv({"base_camera": FakeCamera()}, gpu=True),
         "camera jitter needs the CPU simulation (the GPU one caches camera poses)"),
        (FakeEnv({"hand_camera": FakeCamera()}), "FakeEnv has no camera 'base_camera' to jitter; its sensors: ['hand_camera']"),
        (FakeEnv({"base_camera": FakeCamera(entity="panda_hand")}),
         "camera 'base_camera' is mounted on panda_hand; jitter moves fixed cameras only"),
    ],
)
def test_jitter_camera_refuses_what_it_cannot_move(env, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        jitter_camera(env, TRAIN, 0)
