"""The policy interface the workflows call: a chunk, a chunk-proposing policy, and a factory of them.

The data engine, the benchmark and the soak never build a policy themselves: their caller passes a
``PolicyFactory`` (env, rng) -> ``ChunkPolicy``, the project's own or a user's, named on
a command line as ``package.module:factory`` and loaded by ``load_policy_factory``. A factory may
carry ``env_ids`` (the tasks its policy acts in) and ``env_kwargs`` (how to build their envs);
the benchmark runs it in those tasks only, with those envs (see ``PolicyFactory``).
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

__all__ = ["Chunk", "ChunkPolicy", "NoProposalError", "PolicyFactory", "load_policy_factory"]


@dataclass
class Chunk:
    """A proposed trajectory chunk.

    ``actions`` (T, A) float32 are controller actions for ``control_mode``; ``ee_trajectory`` (T, 8)
    float32 is the planned TCP trajectory (xyz, quaternion wxyz, gripper opening, world frame);
    ``mode`` names how it was made (e.g. "expert" or a failure mode): the data engine records it as
    the sample's mode, for analysis only.
    """

    actions: np.ndarray
    ee_trajectory: np.ndarray
    control_mode: str
    mode: str = "expert"
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.actions.ndim != 2 or self.ee_trajectory.shape != (len(self.actions), 8):
            raise ValueError(
                f"expected actions (T, A) and ee_trajectory (T, 8), got {self.actions.shape} and "
                f"{self.ee_trajectory.shape}"
            )

    def __len__(self) -> int:
        return len(self.actions)


class NoProposalError(RuntimeError):
    """A policy has no chunk for the current state (a planner that finds no plan). The data engine
    skips such a scene and counts it; any other exception is a fault."""


@runtime_checkable
class ChunkPolicy(Protocol):
    """Proposes a chunk for the env's current state; asked again after a rejection.

    ``feedback`` carries what the caller learned about earlier proposals in this state (e.g. the
    safety filter's verdict); a policy may ignore it. Privileged policies (scripted experts) are
    bound to their env at construction and read the simulator state; learned ones read ``obs``.
    """

    control_mode: str

    def propose(self, obs: Any, feedback: dict[str, Any] | None = None) -> Chunk:
        """The next chunk to try from the current state; ``feedback`` carries what earlier proposals got."""
        ...


# Builds a policy bound to ``env``, drawing its randomness from ``rng`` only (so runs repeat by seed).
# Workflows that fan out to processes pickle it: use a module-level function or a picklable object.
# Two optional attributes of the factory tell the benchmark (tmsp_gym.benchmark) where to run it:
#   env_ids: tuple[str, ...]  the tasks the policy can act in (absent: every task of the run);
#   env_kwargs: dict           extra make_env keyword arguments for its cells (e.g.
#                              control_mode="pd_joint_pos", max_episode_steps=600).
PolicyFactory = Callable[[gym.Env, np.random.Generator], ChunkPolicy]


def load_policy_factory(spec: str) -> PolicyFactory:
    """The callable named by ``spec``, "package.module:factory".

    The module is imported as usual, the current directory searched last (as ``python -m`` would
    search it first), so a command line run from a project's folder finds that project's modules.
    Raises ValueError naming what was expected and what came: no colon, module not found, attribute
    missing, or an attribute that is not callable.
    """
    module_name, sep, attribute = spec.partition(":")
    if not sep or not module_name or not attribute:
        raise ValueError(f"a policy factory is named 'package.module:factory', got {spec!r}")
    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.append(os.getcwd())
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        raise ValueError(f"policy factory {spec!r}: module {module_name!r} not found ({e}); expected an "
                         "importable module (is its folder on PYTHONPATH?)") from e
    factory = getattr(module, attribute, None)
    if factory is None:
        raise ValueError(f"policy factory {spec!r}: module {module_name!r} has no attribute {attribute!r}; "
                         f"expected a callable (env, rng) -> ChunkPolicy")
    if not callable(factory):
        raise ValueError(f"policy factory {spec!r}: {attribute!r} is a {type(factory).__name__}, not callable; "
                         "expected a callable (env, rng) -> ChunkPolicy")
    return factory
