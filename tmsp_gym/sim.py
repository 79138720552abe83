"""Simulator helpers shared by the collector, the experts and the filter: snapshots that include
the step counter, executing a chunk with a settle period, and the base camera's frame."""

from __future__ import annotations

import numpy as np

from tmsp_gym.trajectory import canonical_quaternions, read_tcp_state


def render_frame(env) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frame (H, W, 3) uint8, intrinsics (3, 3), extrinsics (3, 4)) of the base camera now."""
    base = env.unwrapped
    images = base.get_sensor_images()["base_camera"]["rgb"]
    params = base.get_sensor_params()["base_camera"]
    frame = images[0].cpu().numpy().astype(np.uint8)
    return frame, params["intrinsic_cv"][0].cpu().numpy(), params["extrinsic_cv"][0].cpu().numpy()


def run_chunk(env, actions: np.ndarray, settle_steps: int) -> tuple[np.ndarray, bool]:
    """Execute ``actions`` then hold the last one ``settle_steps`` times; (executed (T, 8), success)."""
    base = env.unwrapped
    executed = []
    for a in actions:
        base.step(a)
        executed.append(read_tcp_state(env))
    for _ in range(settle_steps):
        base.step(actions[-1])
    executed = np.stack(executed)
    executed[:, 3:7] = canonical_quaternions(executed[:, 3:7])
    return executed, bool(base.evaluate()["success"][0])


class Snapshot:
    """The sim state plus the step counter (not part of ManiSkill's state dict)."""

    def __init__(self, env):
        self.env = env.unwrapped
        self.state = self.env.get_state_dict()
        self.elapsed = self.env._elapsed_steps.clone()

    def restore(self) -> None:
        self.env.set_state_dict(self.state)
        self.env._elapsed_steps = self.elapsed.clone()
