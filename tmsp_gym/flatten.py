"""Flat actions for policies that emit one vector (stable-baselines3): a (chunk_len * A,) Box whose
vector is reshaped, row-major, into the (chunk_len, A) chunk the safety filter takes."""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class FlattenChunkActions(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Wrap a ``TMSPSafetyFilter`` (or any env with a 2-D Box action space) for flat-vector policies."""

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ActionWrapper.__init__(self, env)
        space = env.action_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 2:
            raise ValueError(f"expected a (chunk_len, A) Box action space, got {space}")
        self.chunk_shape = space.shape
        self.action_space = gym.spaces.Box(space.low.reshape(-1), space.high.reshape(-1), dtype=space.dtype)

    def action(self, action):
        """Reshape the flat (chunk_len * A,) vector into the (chunk_len, A) chunk."""
        flat = np.asarray(action)
        if flat.shape != self.action_space.shape:
            raise ValueError(f"expected a flat action of shape {self.action_space.shape}, got {flat.shape}")
        return flat.reshape(self.chunk_shape)


def pad_chunk(actions: np.ndarray, length: int) -> np.ndarray:
    """(T, A) -> (length, A) by repeating the last action (a hold for absolute controllers; for
    delta controllers pad with zeros instead), for fixed-shape batches such as ``gymnasium.vector``."""
    actions = np.asarray(actions)
    if actions.ndim != 2 or not 1 <= len(actions) <= length:
        raise ValueError(f"expected (1..{length}, A) actions, got {actions.shape}")
    return np.concatenate([actions, np.repeat(actions[-1:], length - len(actions), axis=0)], axis=0)
