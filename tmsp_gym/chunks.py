"""Chunk -> planned end-effector trajectory, for the Panda controllers the safety filter supports.

A chunk is (T, A) actions of the env's controller. Its planned trajectory is (T, 8) in the format
the predictor reads (``tmsp_gym.trajectory``): for absolute controllers the targets themselves, for
delta controllers the deltas integrated from the state the chunk starts in. ManiSkill's delta
controllers (``use_target=False``) apply each delta to the pose the robot has reached, and the PD
drive reaches about 40 % of a step's target within the step, so the deltas are integrated with
that gain (measured in free space: ``tests/test_chunks_sim.py``); integrating them at face value
would plan 2.5x the motion the robot makes.
"""

from __future__ import annotations

import numpy as np
import torch
from mani_skill.utils.geometry.rotation_conversions import (
    euler_angles_to_matrix,
    matrix_to_euler_angles,
    matrix_to_quaternion,
    quaternion_multiply,
    quaternion_to_matrix,
)

from tmsp_gym.kinematics import TCPKinematics
from tmsp_gym.trajectory import (
    FINGER_HIGH,
    FINGER_LOW,
    canonical_quaternions,
    gripper_opening_from_action,
    pd_ee_pose_to_trajectory,
)

SUPPORTED_CONTROL_MODES = ("pd_ee_delta_pose", "pd_ee_pose", "pd_joint_pos", "pd_joint_delta_pos")
# ManiSkill's Panda: delta actions in [-1, 1] scale to 0.1 m / 0.1 rad per step; the delta pose
# controller negates rotations (its rotation scale is ``rot_lower`` = -0.1).
DELTA_POS_SCALE, DELTA_ROT_SCALE, DELTA_JOINT_SCALE = 0.1, -0.1, 0.1
DELTA_TRACKING_GAIN = 0.4  # fraction of a delta target the Panda's PD drive reaches per control step
ARM_DOF = 7


def control_mode_of(env) -> str:
    """The env's controller name; raise if the safety filter cannot convert its chunks."""
    mode = getattr(env.unwrapped, "control_mode", None)
    if mode not in SUPPORTED_CONTROL_MODES:
        raise ValueError(
            f"control mode {mode!r} is not supported by the safety filter; supported: {list(SUPPORTED_CONTROL_MODES)}"
        )
    return mode


def _root_pose(env, i: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    pose = env.unwrapped.agent.robot.pose
    return pose.p[i].cpu().double(), pose.q[i].cpu().double()


def _root_to_world(pos_root: torch.Tensor, quat_root: torch.Tensor, root_p, root_q) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3) positions and (T, 4) wxyz quaternions in the robot's root frame -> world frame."""
    rot = quaternion_to_matrix(root_q)
    pos = pos_root @ rot.T + root_p
    quat = quaternion_multiply(root_q.expand_as(quat_root), quat_root)
    return pos.numpy(), quat.numpy()


def _tcp_in_root(env, i: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """The TCP pose of sub-env ``i`` in the robot's root frame: position (3,), wxyz quaternion (4,)."""
    root_p, root_q = _root_pose(env, i)
    tcp = env.unwrapped.agent.tcp.pose
    p = (tcp.p[i].cpu().double() - root_p) @ quaternion_to_matrix(root_q)
    conj = root_q * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=root_q.dtype)
    return p, quaternion_multiply(conj, tcp.q[i].cpu().double())


def _assemble(pos: np.ndarray, quat: np.ndarray, gripper_action: np.ndarray) -> np.ndarray:
    opening = gripper_opening_from_action(np.asarray(gripper_action))
    return np.concatenate([pos, canonical_quaternions(quat), opening[:, None]], axis=1).astype(np.float32)


def ee_pose_chunk_to_trajectory(env, actions: np.ndarray, i: int = 0) -> np.ndarray:
    """pd_ee_pose: (T, 7) root-frame xyz, XYZ Euler angles, gripper -> world targets (of sub-env ``i``)."""
    root_p, root_q = _root_pose(env, i)
    return pd_ee_pose_to_trajectory(actions, root_p.numpy(), root_q.numpy())


def ee_delta_pose_chunk_to_trajectory(env, actions: np.ndarray, i: int = 0) -> np.ndarray:
    """pd_ee_delta_pose: (T, 7) normalised deltas, integrated from the TCP pose now."""
    a = torch.as_tensor(np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0))
    root_p, root_q = _root_pose(env, i)
    p, q = _tcp_in_root(env, i)
    rot = a[:, 3:6].clone()
    norms = torch.linalg.norm(rot, dim=1, keepdim=True)
    rot = torch.where(norms > 1, rot / norms, rot) * (DELTA_ROT_SCALE * DELTA_TRACKING_GAIN)  # clipped by norm
    delta_q = matrix_to_quaternion(euler_angles_to_matrix(rot, "XYZ"))
    positions, quats = [], []
    for t in range(len(a)):
        p = p + a[t, :3] * (DELTA_POS_SCALE * DELTA_TRACKING_GAIN)
        q = quaternion_multiply(delta_q[t], q)  # root-aligned rotation: the delta acts on the left
        positions.append(p)
        quats.append(q)
    pos, quat = _root_to_world(torch.stack(positions), torch.stack(quats), root_p, root_q)
    return _assemble(pos, quat, actions[:, 6])


class JointChunkConverter:
    """pd_joint_pos / pd_joint_delta_pos chunks -> TCP trajectory by the robot's forward kinematics."""

    def __init__(self, env):
        self.kinematics = TCPKinematics(env)

    def __call__(self, env, actions: np.ndarray, delta: bool, i: int = 0) -> np.ndarray:
        """(T, 8) TCP trajectory of (T, A) joint actions; ``delta`` integrates from sub-env ``i``'s qpos."""
        actions = np.asarray(actions, dtype=np.float64)
        if delta:
            qpos = env.unwrapped.agent.robot.get_qpos()[i, :ARM_DOF].cpu().numpy().astype(np.float64)
            steps = np.clip(actions[:, :ARM_DOF], -1.0, 1.0) * (DELTA_JOINT_SCALE * DELTA_TRACKING_GAIN)
            arm = qpos + np.cumsum(steps, axis=0)
        else:
            arm = actions[:, :ARM_DOF]
        poses = self.kinematics.tcp_poses(arm)
        return _assemble(poses[:, :3], poses[:, 3:], actions[:, ARM_DOF])


class ChunkConverter:
    """Converts chunks of the env's controller to planned (T, 8) TCP trajectories (world frame).

    Built once per env; refuses any controller it cannot convert, with the supported list. In a
    batched env, ``env_index`` picks the sub-env whose state a delta chunk starts from (the robot's
    kinematic model is shared).
    """

    def __init__(self, env):
        self.control_mode = control_mode_of(env)
        self.action_dim = int(env.unwrapped.single_action_space.shape[-1])
        self._joint = JointChunkConverter(env) if "joint" in self.control_mode else None

    def __call__(self, env, actions: np.ndarray, env_index: int = 0) -> np.ndarray:
        """(T, 8) planned TCP trajectory of a (T, A) chunk; raise on a malformed chunk."""
        actions = np.asarray(actions)
        if actions.ndim != 2 or actions.shape[1] != self.action_dim or len(actions) == 0:
            raise ValueError(f"chunk must be (T >= 1, {self.action_dim}) {self.control_mode} actions, got {actions.shape}")
        if self.control_mode == "pd_ee_pose":
            return ee_pose_chunk_to_trajectory(env, actions, env_index)
        if self.control_mode == "pd_ee_delta_pose":
            return ee_delta_pose_chunk_to_trajectory(env, actions, env_index)
        return self._joint(env, actions, delta=self.control_mode == "pd_joint_delta_pos", i=env_index)

    def hold_actions(self, env) -> np.ndarray:
        """(N, A) actions that keep each sub-env's robot where it is (for envs whose chunk was rejected)."""
        base = env.unwrapped
        qpos = base.agent.robot.get_qpos().cpu().numpy().astype(np.float64)  # (N, dof)
        finger = qpos[:, -1]
        gripper = (finger - FINGER_LOW) / (FINGER_HIGH - FINGER_LOW) * 2.0 - 1.0  # inverse of the gripper map
        n = len(qpos)
        if self.control_mode in ("pd_ee_delta_pose", "pd_joint_delta_pos"):
            arm = np.zeros((n, self.action_dim - 1))
        elif self.control_mode == "pd_joint_pos":
            arm = qpos[:, :ARM_DOF]
        else:
            arm = np.stack([self._tcp_in_root(env, i) for i in range(n)])
        return np.concatenate([arm, np.clip(gripper, -1, 1)[:, None]], axis=1).astype(np.float32)

    @staticmethod
    def _tcp_in_root(env, i: int) -> np.ndarray:
        """(6,) the TCP pose of sub-env ``i`` as a pd_ee_pose target: root-frame xyz, XYZ Euler angles."""
        p, q = _tcp_in_root(env, i)
        return torch.cat([p, matrix_to_euler_angles(quaternion_to_matrix(q), "XYZ")]).numpy()
