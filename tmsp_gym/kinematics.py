"""Forward kinematics of the env's own robot model (SAPIEN's Pinocchio model of the articulation),
to turn joint-space chunks into planned TCP trajectories."""

from __future__ import annotations

import numpy as np

from tmsp_gym.trajectory import canonical_quaternions, gripper_opening_from_action


class TCPKinematics:
    """TCP poses (world frame) for arm joint positions of the env's robot."""

    def __init__(self, env, tcp_link: str = "panda_hand_tcp"):
        agent = env.unwrapped.agent
        self.robot = agent.robot
        self.model = self.robot._objs[0].create_pinocchio_model()
        names = [link.name for link in self.robot.get_links()]
        if tcp_link not in names:
            raise ValueError(f"robot has no link {tcp_link!r}; links: {names}")
        self.tcp_index = names.index(tcp_link)
        self.dof = self.robot.dof[0].item() if hasattr(self.robot.dof, "__len__") else int(self.robot.dof)
        base = self.robot.pose
        self.base_p = base.p[0].cpu().numpy().astype(np.float64)
        self.base_q = base.q[0].cpu().numpy().astype(np.float64)

    def tcp_poses(self, arm_qpos: np.ndarray, finger_qpos: float = 0.04) -> np.ndarray:
        """(T, 7) world xyz + wxyz for (T, n_arm) joint positions (fingers do not move the TCP)."""
        import sapien

        base = sapien.Pose(self.base_p, self.base_q)
        out = np.zeros((len(arm_qpos), 7))
        for t, q_arm in enumerate(np.asarray(arm_qpos, dtype=np.float64)):
            q = np.full(self.dof, finger_qpos)
            q[: len(q_arm)] = q_arm
            self.model.compute_forward_kinematics(q)
            pose = base * self.model.get_link_pose(self.tcp_index)
            out[t, :3], out[t, 3:] = pose.p, pose.q
        out[:, 3:] = canonical_quaternions(out[:, 3:])
        return out


def pd_joint_pos_to_trajectory(kinematics: TCPKinematics, actions: np.ndarray) -> np.ndarray:
    """Planned (T, 8) trajectory from (T, 8) Panda ``pd_joint_pos`` actions (7 arm targets, gripper)."""
    actions = np.asarray(actions)
    if actions.ndim != 2 or actions.shape[1] != 8:
        raise ValueError(f"expected pd_joint_pos actions of shape (T, 8), got {actions.shape}")
    poses = kinematics.tcp_poses(actions[:, :7])
    opening = gripper_opening_from_action(actions[:, 7])
    return np.concatenate([poses, opening[:, None]], axis=1).astype(np.float32)
