"""Simulator helpers shared by the collector, the experts and the filters: the one success rule
(``run_plan``: a chunk's actions, then settle steps, success read after the last), full-state
snapshots, and the base camera's frame."""

from __future__ import annotations

import copy
import weakref
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import sapien
import torch

from tmsp_gym.trajectory import canonical_quaternions, read_tcp_state


def sensor_frames(env, sensor: str = "base_camera") -> np.ndarray:
    """(N, H, W, 3) uint8: what camera ``sensor`` of each sub-env sees now (renders), with the goal
    markers a task hides from its cameras shown (``_hidden_objects``, e.g. PickCube's goal): an
    instruction names the goal, and a chunk's success cannot be told from a frame that lacks it.
    They are hidden again after, so the policy's own observations are unchanged."""
    skip_the_brdf_table(env)
    base = env.unwrapped
    hidden = list(base._hidden_objects)
    base._hidden_objects = []  # else the sensor render hides them again
    for obj in hidden:
        obj.show_visual()
    try:
        return base.get_sensor_images()[sensor]["rgb"].cpu().numpy().astype(np.uint8)
    finally:
        base._hidden_objects = hidden
        for obj in hidden:
            obj.hide_visual()


# SAPIEN's rasterizing shaders read a 512x512 BRDF table only to weight the environment map's light,
# and without an environment map that light is black whatever the table holds. SAPIEN still computes
# the table at the first render of each render context, on the CPU under lavapipe: 6-7 s. A zero table
# in its place gives the same frames, bit for bit (tests/test_render_sim.py).
_SCENES_WITH_ZERO_TABLE: weakref.WeakSet = weakref.WeakSet()


def skip_the_brdf_table(env) -> None:
    """Give every camera of ``env``'s scene a zero BRDF table, at the scene's first frame, where SAPIEN
    renders on the CPU and no sub-scene has an environment map (where one has, the table is left to
    SAPIEN). An environment map set after that is refused (ValueError)."""
    base = env.unwrapped
    scene = base.scene
    lit = any(sub.render_system.get_cubemap() is not None for sub in scene.sub_scenes)
    if scene in _SCENES_WITH_ZERO_TABLE:
        if lit:
            raise ValueError("an environment map was set on a scene after its first frame, which the scene's cameras "
                             "render with a zero BRDF table (right only without one): set it before the first frame")
        return
    if lit or not base.backend.render_device.is_cpu():
        return
    table = sapien.render.RenderTexture(np.zeros((1, 1, 2), np.float16), 2, format="R16G16Sfloat")
    for sensor in [*base._sensors.values(), *base._human_render_cameras.values()]:
        for camera in getattr(getattr(sensor, "camera", None), "_render_cameras", ()):
            camera.set_texture("BRDFLUT", table)
    _SCENES_WITH_ZERO_TABLE.add(scene)


def sensor_cameras(env, sensor: str = "base_camera") -> tuple[np.ndarray, np.ndarray]:
    """(intrinsics (N, 3, 3), extrinsics (N, 3, 4)) of camera ``sensor``, OpenCV convention."""
    params = env.unwrapped.get_sensor_params()[sensor]
    return params["intrinsic_cv"].cpu().numpy(), params["extrinsic_cv"].cpu().numpy()


def render_frame(env, sensor: str = "base_camera") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frame (H, W, 3) uint8, intrinsics (3, 3), extrinsics (3, 4)) of a single env's camera now."""
    k, e = sensor_cameras(env, sensor)
    return sensor_frames(env, sensor)[0], k[0], e[0]


def chunk_plan(actions: np.ndarray, settle_steps: int) -> np.ndarray:
    """(T + settle_steps, A): the chunk's actions, then its last action held ``settle_steps`` times."""
    actions = np.asarray(actions)
    return np.concatenate([actions, np.repeat(actions[-1:], settle_steps, axis=0)])


def run_plan(step: Callable[[np.ndarray], Any], actions: np.ndarray, settle_steps: int,
             stop: Callable[[Any], bool] | None = None) -> list[Any]:
    """The project's one success rule, as executed: every step of ``chunk_plan(actions, settle_steps)``
    through ``step``, never ending early on success or termination (a chunk that succeeds for a
    moment and then drops the object is a failure). The chunk's outcome is the task's success after
    the last of these steps. ``stop(output)`` may end it after a step (the filter: truncation).
    Returns each step's output. The filters step the outermost env (every wrapper sees each step);
    audits and labels step the base env (``run_chunk``); both read the same success."""
    outputs = []
    for action in chunk_plan(actions, settle_steps):
        outputs.append(step(action))
        if stop is not None and stop(outputs[-1]):
            break
    return outputs


def run_chunk(env, actions: np.ndarray, settle_steps: int) -> tuple[np.ndarray, bool]:
    """The success rule (``run_plan``) on the base env, as audits and data labels use it:
    (executed (T, 8) TCP state after each action, the task's ``evaluate()`` success after the
    settle steps). The collected datasets were labelled by exactly this rule, so they and the
    checkpoints trained on them agree with what the filter executes."""
    base = env.unwrapped
    executed: list[np.ndarray] = []

    def step(action: np.ndarray) -> None:
        base.step(action)
        if len(executed) < len(actions):  # the TCP after each of the chunk's own actions, not the holds
            executed.append(read_tcp_state(env))

    run_plan(step, actions, settle_steps)
    states = np.stack(executed)
    states[:, 3:7] = canonical_quaternions(states[:, 3:7])
    return states, bool(base.evaluate()["success"][0])


CONTROLLER_FIELDS = ("_target_qpos", "_target_pose", "_start_qpos", "_step_size", "_step")  # ManiSkill's PD controllers


def _copy(value: Any) -> Any:
    """A copy that later in-place updates cannot reach (tensors and ManiSkill Poses are cloned)."""
    if isinstance(value, torch.Tensor):
        return value.clone()
    if hasattr(value, "raw_pose"):  # mani_skill.utils.structs.Pose
        return type(value).create(value.raw_pose.clone())
    if isinstance(value, dict):
        return {k: _copy(v) for k, v in value.items()}
    return copy.deepcopy(value)


def _controllers(base) -> list[Any]:
    """The agent's active controllers (each part of a CombinedController)."""
    controller = base.agent.controller
    return list(controller.controllers.values()) if hasattr(controller, "controllers") else [controller]


def _time_limits(env) -> list[gym.wrappers.TimeLimit]:
    """Gymnasium TimeLimit wrappers around the env: each counts its own steps."""
    out, e = [], env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, gym.wrappers.TimeLimit):
            out.append(e)
        e = e.env
    return out


class Snapshot:
    """The full state a chunk's outcome depends on, restorable any number of times.

    ManiSkill's state dict (actors and articulations; copied: its controller entries are the live
    tensors, and ``set_state_dict`` does not restore controllers), plus what it misses: each
    controller's targets and interpolation state (``CONTROLLER_FIELDS``: the target pose of the
    pd_ee_* controllers, the target and start joint positions of pd_joint_pos and the gripper,
    the interpolation step), the robot's joint drive targets, the base env's step counter and the
    step counters of Gymnasium ``TimeLimit`` wrappers around it. PhysX's contact caches are outside
    any state it exposes, so a branch that makes contact where the previous branch did may stray
    from it (docs/BENCHMARKS.md, the success rule: 3 of 100 random joint-space branches did)."""

    def __init__(self, env):
        self.env = env.unwrapped
        self.time_limits = _time_limits(env)
        self.state = _copy(self.env.get_state_dict())
        self.elapsed = self.env._elapsed_steps.clone()
        self.limit_counts = [w._elapsed_steps for w in self.time_limits]
        self.controllers = [{f: _copy(vars(c)[f]) for f in CONTROLLER_FIELDS if vars(c).get(f) is not None}
                            for c in _controllers(self.env)]
        robot = self.env.agent.robot
        self.drive_targets = robot.get_drive_targets().clone()

    def restore(self) -> None:
        """Put back the sim state, the controllers' state, the drive targets and the step counters."""
        self.env.set_state_dict(self.state)
        for controller, fields in zip(_controllers(self.env), self.controllers):
            for name, value in fields.items():
                setattr(controller, name, _copy(value))
        robot = self.env.agent.robot
        robot.set_joint_drive_targets(self.drive_targets.clone(), robot.get_active_joints())
        self.env._elapsed_steps = self.elapsed.clone()
        for wrapper, count in zip(self.time_limits, self.limit_counts):
            wrapper._elapsed_steps = count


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
