"""Build ManiSkill envs the way this project runs them on a CPU machine."""

from __future__ import annotations

import inspect
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from mani_skill.utils.registration import REGISTERED_ENVS
from mani_skill.utils.wrappers import CPUGymWrapper

from tmsp_gym.instructions import BUILTIN_INSTRUCTIONS, builtin_instruction, choose_instruction
from tmsp_gym.vulkan import explain_vulkan_error

# The task family a stock task's scenes record (``tmsp.locator.FAMILIES``); other envs: "other". PickCube-v1
# carries its cube to a goal in the air and holds it there: neither a pick nor a place.
STOCK_FAMILIES = {"PickCube-v1": "carry", "StackCube-v1": "place", "PushCube-v1": "push", "PullCube-v1": "push",
                  "LiftPegUpright-v1": "pick"}
OTHER_FAMILY = "other"
CPU_DEFAULTS: dict[str, Any] = dict(
    obs_mode="state", control_mode="pd_ee_pose", sim_backend="cpu", render_backend="sapien_cpu"
)


def make_env(env_id: str, cpu_gym_wrapper: bool = False, **kwargs: Any) -> gym.Env:
    """``gym.make`` with CPU simulation and software rendering defaults (any kwarg overrides them).

    With ``cpu_gym_wrapper=True`` the env is wrapped in ManiSkill's ``CPUGymWrapper`` (numpy
    observations, Python scalars), which Gymnasium's and SB3's checkers expect. ``camera_size`` (the
    TMSP tasks' option) is given to other envs as the size of every sensor camera.
    """
    options = _camera_size_as_sensor_config(env_id, {**CPU_DEFAULTS, **kwargs})
    try:
        env = gym.make(env_id, **options)
    except RuntimeError as error:
        if "vk::" in str(error) or "rendering device" in str(error) or "physical device" in str(error):
            raise explain_vulkan_error(error) from error
        raise
    if cpu_gym_wrapper:
        env = CPUGymWrapper(env)
    return env


def _camera_size_as_sensor_config(env_id: str, options: dict[str, Any]) -> dict[str, Any]:
    """``options`` with ``camera_size`` turned into ``sensor_configs`` for an env that does not take it."""
    spec = REGISTERED_ENVS.get(env_id)
    if "camera_size" not in options or spec is None or "camera_size" in inspect.signature(spec.cls).parameters:
        return options
    options = dict(options)
    size = options.pop("camera_size")
    options["sensor_configs"] = {**dict(width=size, height=size), **options.get("sensor_configs", {})}
    return options


def episode_seed(env: gym.Env) -> int:
    """The seed ManiSkill drew for the current episode."""
    base: Any = env.unwrapped  # a ManiSkill BaseEnv
    return int(np.asarray(base._episode_seed).ravel()[0])


def env_id_of(env: gym.Env) -> str:
    """The registered id of ``env`` (its class name where it has no spec)."""
    base = env.unwrapped
    return base.spec.id if base.spec is not None else type(base).__name__


def get_family(env: gym.Env) -> str:
    """The task family of the current episode: an instructed task's own, a stock task's by
    ``STOCK_FAMILIES``, else ``OTHER_FAMILY``."""
    base: Any = env.unwrapped
    if hasattr(base, "task_spec"):
        return base.task_spec().family
    return STOCK_FAMILIES.get(env_id_of(env), OTHER_FAMILY)


def get_instruction(env: gym.Env, instructions: Mapping[str, Sequence[str]] | None = None) -> str:
    """The current episode's instruction, chosen by the episode seed where there are several (so it is
    fixed for the episode and reproducible): one of ``instructions[env_id]`` where given (the caller's
    win), else the task's own, else one of the stock task's paraphrases."""
    base = env.unwrapped
    env_id = env_id_of(env)
    if instructions and env_id in instructions:
        return choose_instruction(instructions[env_id], np.random.default_rng(episode_seed(env)))
    if hasattr(base, "get_language_instruction"):
        return base.get_language_instruction()
    if env_id not in BUILTIN_INSTRUCTIONS:
        raise KeyError(
            f"{env_id} has no get_language_instruction() and no built-in instructions; "
            f"known: {sorted(BUILTIN_INSTRUCTIONS)} and the TMSP* tasks"
        )
    return builtin_instruction(env_id, np.random.default_rng(episode_seed(env)))
