"""Build ManiSkill envs the way this project runs them on a CPU machine."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from mani_skill.utils.wrappers import CPUGymWrapper

from tmsp_gym.instructions import BUILTIN_INSTRUCTIONS, builtin_instruction
from tmsp_gym.vulkan import explain_vulkan_error

CPU_DEFAULTS: dict[str, Any] = dict(
    obs_mode="state", control_mode="pd_ee_pose", sim_backend="cpu", render_backend="sapien_cpu"
)


def make_env(env_id: str, cpu_gym_wrapper: bool = False, **kwargs: Any) -> gym.Env:
    """``gym.make`` with CPU simulation and software rendering defaults (any kwarg overrides them).

    With ``cpu_gym_wrapper=True`` the env is wrapped in ManiSkill's ``CPUGymWrapper`` (numpy
    observations, Python scalars), which Gymnasium's and SB3's checkers expect.
    """
    options = {**CPU_DEFAULTS, **kwargs}
    try:
        env = gym.make(env_id, **options)
    except RuntimeError as error:
        if "vk::" in str(error) or "rendering device" in str(error) or "physical device" in str(error):
            raise explain_vulkan_error(error) from error
        raise
    if cpu_gym_wrapper:
        env = CPUGymWrapper(env)
    return env


def episode_seed(env: gym.Env) -> int:
    """The seed ManiSkill drew for the current episode."""
    base: Any = env.unwrapped  # a ManiSkill BaseEnv
    return int(np.asarray(base._episode_seed).ravel()[0])


def get_instruction(env: gym.Env) -> str:
    """The current episode's instruction: the task's own, or one of the stock task's paraphrases
    chosen by the episode seed (so it is fixed for the episode and reproducible)."""
    base = env.unwrapped
    if hasattr(base, "get_language_instruction"):
        return base.get_language_instruction()
    env_id = base.spec.id if base.spec is not None else type(base).__name__
    if env_id not in BUILTIN_INSTRUCTIONS:
        raise KeyError(
            f"{env_id} has no get_language_instruction() and no built-in instructions; "
            f"known: {sorted(BUILTIN_INSTRUCTIONS)} and the TMSP* tasks"
        )
    return builtin_instruction(env_id, np.random.default_rng(episode_seed(env)))
