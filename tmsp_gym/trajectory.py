"""End-effector trajectories: the 8-D format the predictor reads, and conversions to and from
Panda controller actions.

A trajectory is float32 (T, 8): TCP position xyz (world frame, metres), TCP orientation quaternion
wxyz (world frame), gripper opening in [0, 1] (0 closed, 1 fully open).
"""

from __future__ import annotations

import numpy as np
import torch
from mani_skill.utils.geometry.rotation_conversions import (
    euler_angles_to_matrix,
    matrix_to_euler_angles,
    matrix_to_quaternion,
    quaternion_to_matrix,
)

from tmsp.features import validate_trajectory  # noqa: F401  (re-exported: one check for both packages)
from tmsp.storage import TRAJ_DIM  # noqa: F401  (re-exported)

GRIPPER_OPEN = 1.0  # normalized gripper action of ManiSkill's Panda
GRIPPER_CLOSED = -1.0
# The Panda gripper action in [-1, 1] maps linearly to a finger target in [-0.01, 0.04] m.
FINGER_LOW, FINGER_HIGH = -0.01, 0.04


def gripper_opening_from_action(action: np.ndarray) -> np.ndarray:
    """Commanded opening in [0, 1] for normalized gripper actions in [-1, 1]."""
    finger = FINGER_LOW + (np.clip(action, -1.0, 1.0) + 1.0) / 2.0 * (FINGER_HIGH - FINGER_LOW)
    return np.clip(finger / FINGER_HIGH, 0.0, 1.0).astype(np.float32)


def gripper_opening_from_qpos(finger_qpos: np.ndarray) -> np.ndarray:
    """Measured opening in [0, 1] from one finger joint position (metres)."""
    return np.clip(np.asarray(finger_qpos) / FINGER_HIGH, 0.0, 1.0).astype(np.float32)


def canonical_quaternions(quats: np.ndarray) -> np.ndarray:
    """Fix the sign of (T, 4) quaternions: the first has its largest-magnitude component positive,
    each next one the sign closest to its predecessor, so a trajectory has no sign jumps."""
    q = np.array(quats, dtype=np.float64, copy=True).reshape(-1, 4)
    if len(q) == 0:
        return q
    if q[0, np.argmax(np.abs(q[0]))] < 0:
        q[0] = -q[0]
    for t in range(1, len(q)):
        if np.dot(q[t], q[t - 1]) < 0:
            q[t] = -q[t]
    return q


def top_down_rotation(yaw: np.ndarray) -> np.ndarray:
    """(N, 3, 3) world rotation of a TCP pointing straight down, turned by ``yaw`` about world z.

    The fingers close along world direction (sin yaw, -cos yaw).
    """
    yaw = np.atleast_1d(np.asarray(yaw, dtype=np.float64))
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.zeros((len(yaw), 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
    flip_x = np.diag([1.0, -1.0, -1.0])  # rotation by pi about x: the TCP z axis points down
    return rz @ flip_x


def pd_ee_pose_actions(positions: np.ndarray, yaws: np.ndarray, gripper: np.ndarray, base_xyz) -> np.ndarray:
    """(T, 7) ``pd_ee_pose`` actions (root-frame xyz, XYZ Euler angles, gripper) for top-down TCP
    poses at world ``positions`` (T, 3). The Panda's root is translated, not rotated, in these tasks."""
    rot = torch.as_tensor(top_down_rotation(yaws))
    euler = matrix_to_euler_angles(rot, "XYZ").numpy()
    xyz = np.asarray(positions, dtype=np.float64) - np.asarray(base_xyz, dtype=np.float64)
    return np.concatenate([xyz, euler, np.asarray(gripper)[:, None]], axis=1).astype(np.float32)


def pd_ee_pose_to_trajectory(actions: np.ndarray, base_xyz, base_quat=None) -> np.ndarray:
    """Planned (T, 8) trajectory from (T, 7) ``pd_ee_pose`` actions: the targets the controller
    tracks, in the world frame of a robot root at ``base_xyz`` turned by ``base_quat`` (wxyz; None:
    not rotated, as in the TMSP tasks)."""
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim != 2 or actions.shape[1] != 7:
        raise ValueError(f"expected pd_ee_pose actions of shape (T, 7), got {actions.shape}")
    rot = euler_angles_to_matrix(torch.as_tensor(actions[:, 3:6]), "XYZ")
    xyz = actions[:, :3]
    if base_quat is not None:
        base_rot = quaternion_to_matrix(torch.as_tensor(np.asarray(base_quat, dtype=np.float64)))
        rot = base_rot @ rot
        xyz = xyz @ base_rot.numpy().T
    quat = canonical_quaternions(matrix_to_quaternion(rot).numpy())
    xyz = xyz + np.asarray(base_xyz, dtype=np.float64)
    opening = gripper_opening_from_action(actions[:, 6])
    return np.concatenate([xyz, quat, opening[:, None]], axis=1).astype(np.float32)


def read_tcp_state(env) -> np.ndarray:
    """(8,) the TCP pose and gripper opening the simulator has now (world frame). The quaternion
    sign is canonical per pose; ``canonical_quaternions`` over a recorded sequence makes it continuous."""
    agent = env.unwrapped.agent
    p = agent.tcp.pose.p[0].cpu().numpy()
    q = canonical_quaternions(agent.tcp.pose.q[0].cpu().numpy())[0]
    finger = agent.robot.get_qpos()[0, -1].cpu().numpy()
    return np.concatenate([p, q, gripper_opening_from_qpos(finger)[None]]).astype(np.float32)
