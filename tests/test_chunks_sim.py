"""Chunk -> planned TCP trajectory against the TCP poses that executing the chunk reaches."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.sim

T = 30


def smooth_chunk(env, mode: str, rng: np.random.Generator) -> np.ndarray:
    """A moderate chunk in free space for ``mode``: the gripper opens and closes half-way."""
    base = env.unwrapped
    t = np.linspace(0.0, 1.0, T)[:, None]
    wave = rng.normal(size=(3, 7))
    smooth = wave[0] + wave[1] * np.sin(3 * t) + wave[2] * np.cos(5 * t)  # (T, 7)
    if mode == "pd_ee_delta_pose":
        arm = np.clip(0.12 * smooth[:, :6], -1, 1)
        arm[:, 3:6] *= 0.5
    elif mode == "pd_joint_delta_pos":
        arm = np.clip(0.12 * smooth, -1, 1)
    elif mode == "pd_joint_pos":
        q0 = base.agent.robot.get_qpos()[0, :7].cpu().numpy()
        arm = q0 + t * 0.2 * np.clip(wave[0], -1, 1)  # a steady ramp: absolute targets lag fast ones
    else:  # pd_ee_pose: a slow line below the TCP, turning about z
        tcp = base.agent.tcp.pose.p[0].cpu().numpy() - base.agent.robot.pose.p[0].cpu().numpy()
        steps = np.arange(T)[:, None]
        arm = np.concatenate([tcp + steps * [0.004, 0.002, -0.003], np.tile([np.pi, 0, 0], (T, 1))], axis=1)
        arm[:, 5] = 0.01 * steps[:, 0]
    gripper = np.where(np.arange(T) < T // 2, 1.0, -1.0)[:, None]
    return np.concatenate([arm, gripper], axis=1).astype(np.float32)


def rotation_error_deg(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    return np.degrees(2 * np.arccos(np.clip(np.abs((qa * qb).sum(-1)), 0.0, 1.0)))


@pytest.mark.parametrize("mode", ["pd_ee_delta_pose", "pd_ee_pose", "pd_joint_pos", "pd_joint_delta_pos"])
def test_planned_trajectory_matches_the_executed_one(sim_env_factory, mode):
    from tmsp_gym.chunks import ChunkConverter
    from tmsp_gym.sim import run_chunk

    env = sim_env_factory("TMSPPick-v1", control_mode=mode)
    convert = ChunkConverter(env)
    rng = np.random.default_rng(0)
    for seed in range(2):
        env.reset(seed=seed)
        chunk = smooth_chunk(env, mode, rng)
        planned = convert(env, chunk)
        executed, _ = run_chunk(env, chunk, settle_steps=0)
        travel = np.linalg.norm(executed[:, :3] - executed[0, :3], axis=1).max()
        assert travel > 0.05, "the chunk must move the TCP for the comparison to mean anything"
        assert np.linalg.norm(planned[:, :3] - executed[:, :3], axis=1).max() < 0.02  # tracking lag of a moving target
        assert rotation_error_deg(planned[:, 3:7], executed[:, 3:7]).max() < 5.0
        # The gripper channel is the commanded opening: open first, closed at the end.
        assert planned[0, 7] == 1.0 and planned[-1, 7] == 0.0


def test_unsupported_controller_is_refused_with_the_list(sim_env_factory):
    from tmsp_gym.chunks import ChunkConverter

    env = sim_env_factory("TMSPPick-v1", control_mode="pd_ee_delta_pos")
    with pytest.raises(ValueError, match=r"pd_ee_delta_pos.*supported: \['pd_ee_delta_pose'"):
        ChunkConverter(env)
