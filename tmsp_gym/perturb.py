"""Generic perturbations of any chunk policy's proposals, needing no task knowledge.

A policy that proposes good chunks gives a predictor no failures to learn from. ``Perturbed(base)``
is a policy factory whose policy asks the base policy once per state (``feedback`` None, as the data
engine asks its first candidate) and answers each ask with ``feedback={"candidate": k}`` with one
perturbation of that chunk, its kind drawn from the generator (other feedback goes to the base):

- offset: the arm's targets shifted by a drawn vector, ramped in over ``ramp_steps`` so the
  target does not jump; end-effector controllers shift the TCP position (``perturb_ee_offset``),
  joint controllers the arm's joints (``perturb_joint_offset``);
- gripper_timing: the gripper channel earlier or later by a drawn number of steps;
- truncation: the chunk's first drawn fraction;
- noise: smooth noise (white noise under a moving average) on the same channels as the offset.

Magnitudes are drawn from ranges that hold both outcomes: the simulator labels each chunk, never the
perturbation's name. Each perturbed chunk's ``ee_trajectory`` is recomputed from its actions by
``ChunkConverter``; its ``mode`` is ``perturb_<kind>``, its ``info`` the base chunk's mode and the
drawn magnitude. Delta controllers get the same displacement as per-step increments.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from tmsp_gym.chunks import ARM_DOF, DELTA_JOINT_SCALE, DELTA_POS_SCALE, DELTA_TRACKING_GAIN, ChunkConverter
from tmsp_gym.policy import Chunk, ChunkPolicy, PolicyFactory

PERTURBATIONS = ("offset", "gripper_timing", "truncation", "noise")


@dataclass(frozen=True)
class PerturbConfig:
    """Which perturbations are drawn (uniformly, per candidate) and the ranges of their magnitudes."""

    kinds: tuple[str, ...] = PERTURBATIONS
    ee_offset_m: tuple[float, float] = (0.005, 0.05)  # length of an end-effector offset, metres
    joint_offset_rad: tuple[float, float] = (0.01, 0.1)  # length of a joint-space offset of the arm, radians
    ramp_steps: int = 10  # offsets and noise grow linearly over the chunk's first steps
    gripper_shift_steps: tuple[int, int] = (2, 15)  # the gripper channel moves this many steps earlier or later
    keep_fraction: tuple[float, float] = (0.6, 0.98)  # a truncated chunk keeps this fraction of its steps
    noise_ee_m: tuple[float, float] = (0.002, 0.02)  # standard deviation of end-effector position noise
    noise_joint_rad: tuple[float, float] = (0.005, 0.05)  # standard deviation of joint noise
    noise_window: int = 15  # steps of the moving average that smooths the noise

    def __post_init__(self) -> None:
        unknown = [k for k in self.kinds if k not in PERTURBATIONS]
        if not self.kinds or unknown:
            raise ValueError(f"kinds must be one or more of {PERTURBATIONS}, got {self.kinds}")
        for name in ("ee_offset_m", "joint_offset_rad", "gripper_shift_steps", "keep_fraction", "noise_ee_m",
                     "noise_joint_rad"):
            low, high = getattr(self, name)
            if not 0 <= low <= high:
                raise ValueError(f"{name} must be a range 0 <= low <= high, got {(low, high)}")
        if self.keep_fraction[1] > 1 or self.ramp_steps < 1 or self.noise_window < 1:
            raise ValueError(f"keep_fraction must be within [0, 1], ramp_steps and noise_window >= 1; got "
                             f"{self.keep_fraction}, {self.ramp_steps}, {self.noise_window}")


@dataclass(frozen=True)
class ArmSpace:
    """Where a controller's arm targets sit in its actions (``channels``); delta
    controllers (``step_scale`` not None) move the target by ``step_scale`` units per unit action."""

    name: str  # "ee" or "joint": the offset's mode is perturb_<name>_offset
    channels: slice
    step_scale: float | None


ARM_SPACES = {
    "pd_ee_pose": ArmSpace("ee", slice(0, 3), None),
    "pd_ee_delta_pose": ArmSpace("ee", slice(0, 3), DELTA_POS_SCALE * DELTA_TRACKING_GAIN),
    "pd_joint_pos": ArmSpace("joint", slice(0, ARM_DOF), None),
    "pd_joint_delta_pos": ArmSpace("joint", slice(0, ARM_DOF), DELTA_JOINT_SCALE * DELTA_TRACKING_GAIN),
}


def applicable_kinds(actions: np.ndarray, kinds: tuple[str, ...]) -> list[str]:
    """``kinds`` that change ``actions``: a gripper that never moves has no timing to shift."""
    gripper_moves = np.ptp(actions[:, -1]) > 0
    return [k for k in kinds if k != "gripper_timing" or gripper_moves] or list(kinds)


def _ramp(length: int, steps: int) -> np.ndarray:
    """(T, 1): from 1/steps up to 1 over the first ``steps`` steps, then 1."""
    return np.minimum(1.0, np.arange(1, length + 1) / steps)[:, None]


def _random_direction(rng: np.random.Generator, dims: int) -> np.ndarray:
    v = rng.normal(size=dims)
    return v / np.linalg.norm(v)


def smooth_noise(rng: np.random.Generator, length: int, dims: int, window: int) -> np.ndarray:
    """(T, D) noise of unit standard deviation, correlated over about ``window`` steps."""
    white = rng.normal(size=(length + window - 1, dims))
    kernel = np.ones(window) / np.sqrt(window)  # a moving sum of window unit normals over sqrt(window)
    return np.stack([np.convolve(white[:, d], kernel, mode="valid") for d in range(dims)], axis=1)


def add_displacement(actions: np.ndarray, displacement: np.ndarray, space: ArmSpace) -> np.ndarray:
    """``actions`` with their arm targets moved by ``displacement`` (T, C) (delta controllers: its steps)."""
    out = np.array(actions, dtype=np.float64)
    if space.step_scale is None:
        out[:, space.channels] += displacement
    else:
        out[:, space.channels] += np.diff(displacement, axis=0, prepend=0.0) / space.step_scale
    return out


def perturb_actions(actions: np.ndarray, kind: str, rng: np.random.Generator, space: ArmSpace,
                    cfg: PerturbConfig) -> tuple[np.ndarray, str, dict[str, Any]]:
    """(perturbed actions, mode, drawn magnitude) of one perturbation of ``kind``."""
    actions = np.asarray(actions, dtype=np.float64)
    length, dims = len(actions), space.channels.stop - space.channels.start
    if kind == "offset":
        size = rng.uniform(*(cfg.ee_offset_m if space.name == "ee" else cfg.joint_offset_rad))
        offset = _random_direction(rng, dims) * size
        moved = add_displacement(actions, _ramp(length, cfg.ramp_steps) * offset, space)
        return moved, f"perturb_{space.name}_offset", dict(offset=[round(float(v), 4) for v in offset])
    if kind == "gripper_timing":
        shift = int(rng.integers(cfg.gripper_shift_steps[0], cfg.gripper_shift_steps[1] + 1)) * int(rng.choice([-1, 1]))
        out = actions.copy()  # shift > 0: step t takes the gripper action of step t + shift (earlier)
        out[:, -1] = actions[np.clip(np.arange(length) + shift, 0, length - 1), -1]
        return out, "perturb_gripper_timing", dict(gripper_earlier_by=shift)
    if kind == "truncation":
        keep = max(1, int(round(length * rng.uniform(*cfg.keep_fraction))))
        return actions[:keep].copy(), "perturb_truncation", dict(kept=keep)
    if kind == "noise":
        std = rng.uniform(*(cfg.noise_ee_m if space.name == "ee" else cfg.noise_joint_rad))
        noise = smooth_noise(rng, length, dims, cfg.noise_window) * std * _ramp(length, cfg.ramp_steps)
        return add_displacement(actions, noise, space), "perturb_noise", dict(noise_std=round(float(std), 4))
    raise ValueError(f"perturbations are {PERTURBATIONS}, got {kind!r}")


def perturb_chunk(chunk: Chunk, rng: np.random.Generator, space: ArmSpace, cfg: PerturbConfig,
                  trajectory: Callable[[np.ndarray], np.ndarray]) -> Chunk:
    """One perturbation of ``chunk``, its kind drawn from the applicable ``cfg.kinds``; ``trajectory``
    maps its actions to their (T, 8) planned TCP trajectory."""
    kinds = applicable_kinds(chunk.actions, cfg.kinds)
    kind = kinds[int(rng.integers(len(kinds)))]
    actions, mode, magnitude = perturb_actions(chunk.actions, kind, rng, space, cfg)
    actions = actions.astype(np.float32)
    info = dict(base_mode=chunk.mode, perturbation=kind, **magnitude)
    return Chunk(actions, trajectory(actions), chunk.control_mode, mode, info)


class PerturbedPolicy:
    """``base``'s chunk for each new state (feedback None), perturbations of it when asked with
    ``feedback={"candidate": k}`` (see the module docstring); any other feedback is the base's."""

    def __init__(self, env: gym.Env, base: ChunkPolicy, rng: np.random.Generator, cfg: PerturbConfig):
        self.converter = ChunkConverter(env)
        if base.control_mode != self.converter.control_mode:
            raise ValueError(f"the base policy proposes {base.control_mode!r} chunks, the env runs "
                             f"{self.converter.control_mode!r}")
        self.env, self.base, self.rng, self.cfg = env, base, rng, cfg
        self.control_mode = base.control_mode
        self.space = ARM_SPACES[self.control_mode]
        self.chunk: Chunk | None = None  # the base's chunk for the state it was last asked in

    def propose(self, obs: Any = None, feedback: dict[str, Any] | None = None) -> Chunk:
        """The base chunk, or with ``{"candidate": k}`` feedback one perturbation of it."""
        if feedback is None or "candidate" not in feedback or self.chunk is None:
            self.chunk = self.base.propose(obs, feedback)
            return self.chunk
        return perturb_chunk(self.chunk, self.rng, self.space, self.cfg, lambda a: self.converter(self.env, a))


@dataclass(frozen=True)
class Perturbed:
    """A policy factory: ``base``'s policy with generic perturbations (``PerturbedPolicy``); it acts in
    the base's tasks with the base's env options (``env_ids``, ``env_kwargs``)."""

    base: PolicyFactory
    config: PerturbConfig = field(default_factory=PerturbConfig)

    @property
    def env_ids(self) -> tuple[str, ...] | None:
        """The base factory's tasks (None: any)."""
        return getattr(self.base, "env_ids", None)

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """The base factory's make_env options."""
        return dict(getattr(self.base, "env_kwargs", {}))

    def __call__(self, env: gym.Env, rng: np.random.Generator) -> PerturbedPolicy:
        """The base policy bound to ``env`` (built first, from ``rng``), perturbed with draws from ``rng``."""
        return PerturbedPolicy(env, self.base(env, rng), rng, self.config)
