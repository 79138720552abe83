"""What the safety filter needs from an env, behind one small interface.

``ManiSkillAdapter`` reads a ManiSkill env: the camera frame and its parameters, the instruction,
the planned trajectory of a chunk, and snapshots for auditing. Any other env works with an
adapter object that has the same methods (``EnvAdapter`` lists them).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

from tmsp_gym.checks import instruction_problem
from tmsp_gym.chunks import ChunkConverter
from tmsp_gym.sim import sensor_cameras, sensor_frames

ADAPTER_METHODS = ("frame", "camera", "instruction", "trajectory")  # what every adapter needs
HOOKS_NOTE = (
    "frame() -> uint8 (H, W, 3), camera() -> (K, E) or None, instruction() -> str, "
    "trajectory(actions (T, A)) -> (T, 8); with audit=True also can_audit = True and audit(actions) -> bool"
)


def missing_adapter_methods(adapter: Any) -> list[str]:
    """The ``EnvAdapter`` methods ``adapter`` lacks (audit is needed only for auditing)."""
    return [name for name in ADAPTER_METHODS if not callable(getattr(adapter, name, None))]


def episode_steps_left(env: gym.Env) -> int | None:
    """Steps before the env's time limit truncates the episode, or None if it has no known limit.

    Reads the outermost wrapper with a ``_max_episode_steps`` (Gymnasium's ``TimeLimit`` counts its
    own steps; ManiSkill's ``TimeLimitWrapper`` reads the base env's ``elapsed_steps``).
    """
    left = episode_steps_left_per_env(env)
    return None if left is None else int(left[0])


def episode_steps_left_per_env(env: gym.Env) -> np.ndarray | None:
    """(N,) steps each sub-env has before its time limit (N = 1 for a single env), or None.

    A batched ManiSkill env counts ``elapsed_steps`` per sub-env (sub-envs can be reset apart);
    Gymnasium's ``TimeLimit`` has one clock, broadcast to every sub-env.
    """
    e = env
    num_envs = int(getattr(env.unwrapped, "num_envs", 1))
    while isinstance(e, gym.Wrapper):
        limit = vars(e).get("_max_episode_steps")
        if limit is not None:
            if isinstance(e, gym.wrappers.TimeLimit):
                elapsed = e._elapsed_steps
            else:
                elapsed = getattr(e.unwrapped, "elapsed_steps", None)
            if elapsed is None:
                return None
            counts = np.asarray(elapsed.cpu() if hasattr(elapsed, "cpu") else elapsed, dtype=np.int64).reshape(-1)
            if counts.size not in (1, num_envs):
                return None
            return int(limit) - np.broadcast_to(counts, (num_envs,))
        e = e.env
    return None


@runtime_checkable
class EnvAdapter(Protocol):
    """The hooks of the filter. ``camera`` returns (intrinsics (3, 3), extrinsics (3, 4)) or None;
    ``audit`` executes actions from a snapshot of the current state, restores it, and returns
    whether the task would be accomplished (``can_audit`` False if the env cannot do that)."""

    can_audit: bool

    def frame(self) -> np.ndarray:
        """The current camera frame, uint8 (H, W, 3)."""
        ...

    def camera(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(intrinsics (3, 3), extrinsics (3, 4)) of the camera, or None if unknown."""
        ...

    def instruction(self) -> str:
        """The instruction of the current episode."""
        ...

    def trajectory(self, actions: np.ndarray) -> np.ndarray:
        """Planned (T, 8) TCP trajectory of a (T, A) action chunk."""
        ...

    def audit(self, actions: np.ndarray) -> bool:
        """Whether the chunk would accomplish the task, run from a snapshot that is then restored."""
        ...

    # Optional: ``steps_left() -> int | None`` (steps before the episode's time limit; without it the
    # filter reads a TimeLimit wrapper, see ``episode_steps_left``) and ``frame_size`` ((H, W), checked
    # against the predictor's ``image_size`` when the filter is built).


class ManiSkillAdapter:
    """The hooks for a (single-env) ManiSkill env.

    ``instruction``: a fixed string, a callable ``env -> str``, or None for the task's own
    (``tmsp_gym.make.get_instruction``); a sequence (one per sub-env, for the batched filter) is refused.
    ``settle_steps``: how long an audit holds the last action before reading success, as the filter
    executes a chunk and the collector labels one (the filter passes its own).
    """

    can_audit = True

    def __init__(self, env, sensor: str = "base_camera", instruction: str | Sequence[str] | Callable | None = None,
                 settle_steps: int = 10):
        from mani_skill.envs.sapien_env import BaseEnv

        base = env.unwrapped
        if not isinstance(base, BaseEnv):
            raise TypeError(
                f"ManiSkillAdapter needs a ManiSkill env, got {type(base).__name__}; for another env pass "
                f"adapter= an object with the tmsp_gym.adapter.EnvAdapter methods: {HOOKS_NOTE}"
            )
        if base.num_envs != 1:
            raise ValueError(f"this adapter reads one env; got num_envs={base.num_envs} (use TMSPBatchedSafetyFilter)")
        check_camera(base, sensor)
        if isinstance(instruction, str) or not (instruction is None or callable(instruction)):
            problem = instruction_problem(instruction)
            if problem:
                raise ValueError(f"instruction= must be a non-empty string, a callable env -> str or None; {problem}")
        self.env, self.sensor, self.settle_steps = env, sensor, int(settle_steps)
        self._instruction = instruction
        self._convert = ChunkConverter(env)

    @property
    def control_mode(self) -> str:
        """The env's controller name."""
        return self._convert.control_mode

    @property
    def frame_size(self) -> tuple[int, int]:
        """(H, W) of the camera's frames."""
        config = self.env.unwrapped._sensors[self.sensor].config
        return int(config.height), int(config.width)

    def steps_left(self) -> int | None:
        """Steps before the time limit truncates the episode (None: no known limit)."""
        return episode_steps_left(self.env)

    def frame(self) -> np.ndarray:
        """The sensor's current uint8 (H, W, 3) frame."""
        return sensor_frames(self.env, self.sensor)[0]

    def camera(self) -> tuple[np.ndarray, np.ndarray]:
        """The sensor's (intrinsics (3, 3), extrinsics (3, 4))."""
        k, e = sensor_cameras(self.env, self.sensor)
        return k[0], e[0]

    def instruction(self) -> str:
        """The given instruction string, the callable's result for the env, or the task env's own."""
        if isinstance(self._instruction, str):
            return self._instruction
        if callable(self._instruction):
            return self._instruction(self.env)
        from tmsp_gym.make import get_instruction

        return get_instruction(self.env)

    def trajectory(self, actions: np.ndarray) -> np.ndarray:
        """Planned (T, 8) TCP trajectory (world frame) of (T, A) actions of the env's controller."""
        return self._convert(self.env, actions)

    def audit(self, actions: np.ndarray) -> bool:
        """The chunk's outcome by the project's one success rule (``tmsp_gym.sim.run_chunk``: its
        actions, then the settle steps, success read after the last), run from a restored snapshot
        of the full state; the state is restored again afterwards."""
        from tmsp_gym.sim import Snapshot, run_chunk

        snapshot = Snapshot(self.env)
        try:
            snapshot.restore()  # the live state differs from a restored one by ~1e-5: branch from restores only
            _, success = run_chunk(self.env, actions, self.settle_steps)
        finally:
            snapshot.restore()
        return success


def check_camera(base, sensor: str) -> None:
    """Refuse a ManiSkill env without camera ``sensor``, saying which cameras it has."""
    cameras = sorted(base.get_sensor_params().keys())
    if not cameras:
        raise ValueError(
            f"{type(base).__name__} has no cameras; the safety filter scores each chunk against an RGB camera "
            f"frame: give the task a sensor camera (a CameraConfig in _default_sensor_configs, e.g. {sensor!r})"
        )
    if sensor not in cameras:
        raise ValueError(f"env has no camera {sensor!r}; its cameras: {cameras} (set FilterConfig(sensor=...) to one of them)")
