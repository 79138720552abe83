"""Simulator helpers shared by the collector, the experts and the filter: snapshots that include
the step counter, executing a chunk with a settle period, and the base camera's frame."""

from __future__ import annotations

from typing import Any

import numpy as np

from tmsp_gym.trajectory import canonical_quaternions, read_tcp_state


def sensor_frames(env, sensor: str = "base_camera") -> np.ndarray:
    """(N, H, W, 3) uint8: what camera ``sensor`` of each sub-env sees now (renders)."""
    return env.unwrapped.get_sensor_images()[sensor]["rgb"].cpu().numpy().astype(np.uint8)


def sensor_cameras(env, sensor: str = "base_camera") -> tuple[np.ndarray, np.ndarray]:
    """(intrinsics (N, 3, 3), extrinsics (N, 3, 4)) of camera ``sensor``, OpenCV convention."""
    params = env.unwrapped.get_sensor_params()[sensor]
    return params["intrinsic_cv"].cpu().numpy(), params["extrinsic_cv"].cpu().numpy()


def render_frame(env, sensor: str = "base_camera") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frame (H, W, 3) uint8, intrinsics (3, 3), extrinsics (3, 4)) of a single env's camera now."""
    k, e = sensor_cameras(env, sensor)
    return sensor_frames(env, sensor)[0], k[0], e[0]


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
        """Put back the sim state and the step counter."""
        self.env.set_state_dict(self.state)
        self.env._elapsed_steps = self.elapsed.clone()


def require_rebuildable(manifest: dict[str, Any]) -> None:
    """Raise unless a reset to a scene's seed rebuilds its state: a lead-in's frames follow a chunk
    that the dataset does not store."""
    lead_in = manifest.get("lead_in")  # written by every collection since lead-ins exist; absent before
    if lead_in:
        raise ValueError(f"this dataset's scenes start after a {lead_in!r} lead-in chunk, so a reset to "
                         "their seeds does not rebuild them; expected a dataset collected without --lead-in")


class DatasetEnvs:
    """One state-only env per env id of a collected dataset, made on first use with its manifest's
    env kwargs (so a reset to a scene's seed rebuilds that scene); all closed on exit."""

    def __init__(self, manifest: dict[str, Any]):
        require_rebuildable(manifest)
        self.kwargs = {k: v for k, v in manifest.get("env_kwargs", {}).items() if k != "obs_mode"}
        self.envs: dict[str, Any] = {}

    def __getitem__(self, env_id: str):
        if env_id not in self.envs:
            from tmsp_gym.make import make_env  # heavy (ManiSkill): only when an env is needed

            self.envs[env_id] = make_env(env_id, obs_mode="state", **self.kwargs)
        return self.envs[env_id]

    def __enter__(self) -> DatasetEnvs:
        return self

    def __exit__(self, *exc) -> None:
        for env in self.envs.values():
            env.close()
