from __future__ import annotations

import numpy as np
import pytest

from tmsp_gym.trajectory import (
    canonical_quaternions,
    gripper_opening_from_action,
    pd_ee_pose_actions,
    pd_ee_pose_to_trajectory,
    top_down_rotation,
    validate_trajectory,
)


def test_gripper_mapping_ends_and_middle():
    np.testing.assert_allclose(gripper_opening_from_action(np.array([-1.0, 1.0, 0.2])), [0.0, 1.0, 0.5], atol=1e-6)


def test_pd_ee_pose_round_trip_positions_and_top_down_orientation():
    rng = np.random.default_rng(0)
    pos = rng.uniform(-0.2, 0.3, size=(20, 3))
    yaw = rng.uniform(-np.pi, np.pi, size=20)
    grip = np.where(rng.random(20) < 0.5, -1.0, 1.0).astype(np.float32)
    base = (-0.615, 0.0, 0.0)
    actions = pd_ee_pose_actions(pos, yaw, grip, base)
    assert actions.shape == (20, 7) and actions.dtype == np.float32
    traj = pd_ee_pose_to_trajectory(actions, base)
    np.testing.assert_allclose(traj[:, :3], pos, atol=1e-5)
    np.testing.assert_allclose(traj[:, 7], (grip + 1) / 2, atol=1e-6)
    # The TCP z axis (third column of R) points down for every pose.
    w, x, y, z = traj[:, 3:7].T
    r22 = 1 - 2 * (x * x + y * y)
    np.testing.assert_allclose(r22, -1.0, atol=1e-5)
    assert top_down_rotation(0.0)[0] @ np.array([0, 0, 1]) == pytest.approx([0, 0, -1])


def test_canonical_quaternions_are_continuous():
    q = np.array([[0.0, 1.0, 0.0, 0.0], [0.01, -0.99, 0.0, 0.0], [-0.02, 0.98, 0.01, 0.0]])
    out = canonical_quaternions(q)
    assert out[0, 1] > 0
    assert all(np.dot(out[i], out[i - 1]) > 0 for i in range(1, 3))


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.zeros((5, 7)), "shape"),
        (np.zeros((0, 8)), "shape"),
        (np.full((3, 8), np.nan), "NaN"),
        (np.full((3, 8), np.inf), "NaN or inf"),
    ],
)
def test_validate_trajectory_errors(bad, message):
    with pytest.raises(ValueError, match=message):
        validate_trajectory(bad)


def test_bad_action_shape_is_refused():
    with pytest.raises(ValueError, match=r"\(T, 7\)"):
        pd_ee_pose_to_trajectory(np.zeros((4, 8)), (0, 0, 0))


def test_pd_ee_pose_targets_follow_a_rotated_robot_root():
    actions = np.array([[0.3, 0.0, 0.2, np.pi, 0.0, 0.0, 1.0]])
    plain = pd_ee_pose_to_trajectory(actions, (-0.6, 0.0, 0.0))
    np.testing.assert_allclose(pd_ee_pose_to_trajectory(actions, (-0.6, 0.0, 0.0), (1.0, 0, 0, 0)), plain, atol=1e-6)
    yaw90 = (np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4))  # the root turned 90 degrees about z
    turned = pd_ee_pose_to_trajectory(actions, (-0.6, 0.0, 0.0), yaw90)
    np.testing.assert_allclose(turned[0, :3], [-0.6, 0.3, 0.2], atol=1e-6)  # root x now points along world y
