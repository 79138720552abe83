"""What the safety filter needs from an env, behind one small interface.

``ManiSkillAdapter`` reads a ManiSkill env: the camera frame and its parameters, the instruction,
the planned trajectory of a chunk, and snapshots for auditing. Any other env works with an
adapter object that has the same methods (``EnvAdapter`` lists them).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np

from tmsp_gym.chunks import ChunkConverter
from tmsp_gym.sim import sensor_cameras, sensor_frames


@runtime_checkable
class EnvAdapter(Protocol):
    """The hooks of the filter. ``camera`` returns (intrinsics (3, 3), extrinsics (3, 4)) or None;
    ``audit`` executes actions from a snapshot of the current state, restores it, and returns
    whether the task would be accomplished (``can_audit`` False if the env cannot do that)."""

    can_audit: bool

    def frame(self) -> np.ndarray: ...

    def camera(self) -> tuple[np.ndarray, np.ndarray] | None: ...

    def instruction(self) -> str: ...

    def trajectory(self, actions: np.ndarray) -> np.ndarray: ...

    def audit(self, actions: np.ndarray) -> bool: ...


class ManiSkillAdapter:
    """The hooks for a (single-env) ManiSkill env.

    ``instruction``: a fixed string, a callable ``env -> str``, or None for the task's own
    (``tmsp_gym.make.get_instruction``). ``settle_steps``: how long an audit holds the last action
    before reading success, as the collector did when it labelled the training data.
    """

    can_audit = True

    def __init__(self, env, sensor: str = "base_camera", instruction: str | Callable | None = None, settle_steps: int = 10):
        from mani_skill.envs.sapien_env import BaseEnv

        base = env.unwrapped
        if not isinstance(base, BaseEnv):
            raise TypeError(
                f"ManiSkillAdapter needs a ManiSkill env, got {type(base).__name__}; for another env pass "
                f"adapter= an object with the tmsp_gym.adapter.EnvAdapter methods"
            )
        if base.num_envs != 1:
            raise ValueError(f"this adapter reads one env; got num_envs={base.num_envs} (use TMSPBatchedSafetyFilter)")
        cameras = sorted(base.get_sensor_params().keys())
        if sensor not in cameras:
            raise ValueError(f"env has no camera {sensor!r}; its cameras: {cameras}")
        self.env, self.sensor, self.settle_steps = env, sensor, int(settle_steps)
        self._instruction = instruction
        self._convert = ChunkConverter(env)

    @property
    def control_mode(self) -> str:
        return self._convert.control_mode

    def frame(self) -> np.ndarray:
        return sensor_frames(self.env, self.sensor)[0]

    def camera(self) -> tuple[np.ndarray, np.ndarray]:
        k, e = sensor_cameras(self.env, self.sensor)
        return k[0], e[0]

    def instruction(self) -> str:
        if isinstance(self._instruction, str):
            return self._instruction
        if callable(self._instruction):
            return self._instruction(self.env)
        from tmsp_gym.make import get_instruction

        return get_instruction(self.env)

    def trajectory(self, actions: np.ndarray) -> np.ndarray:
        return self._convert(self.env, actions)

    def audit(self, actions: np.ndarray) -> bool:
        from tmsp_gym.sim import Snapshot, run_chunk

        snapshot = Snapshot(self.env)
        try:
            snapshot.restore()  # the live state differs from a restored one by ~1e-5: branch from restores only
            _, success = run_chunk(self.env, actions, self.settle_steps)
        finally:
            snapshot.restore()
        return success
