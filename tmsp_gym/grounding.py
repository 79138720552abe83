"""Grounding scenes: where, in a scene's frame, the instruction's target object and destination are,
read from the simulator; the grounding locator (``tmsp.locator``) trains on them.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from tmsp.features import project_to_camera

log = logging.getLogger(__name__)


def project_uv(xyz: np.ndarray | None, intrinsics: np.ndarray, extrinsics: np.ndarray, image_size: int) -> np.ndarray:
    """(2,) pixel (u, v) of a world point divided by the image size, as the trajectory channels
    are; NaN for no point (None) or one behind the camera."""
    if xyz is None:
        return np.full(2, np.nan, np.float32)
    p = np.asarray(xyz, dtype=np.float64).reshape(1, 3)
    e = np.asarray(extrinsics, dtype=np.float64)
    if (p @ e[:, :3].T + e[:, 3])[0, 2] <= 0:
        return np.full(2, np.nan, np.float32)
    return project_to_camera(p, intrinsics, extrinsics, image_size)[0, :2]


def task_positions(env) -> tuple[np.ndarray, np.ndarray | None]:
    """The current episode's target object (world xyz) and destination (xyz, or None).

    A pick's ``destination`` is the lift point above the object, which no word names: None.
    """
    spec = env.unwrapped.task_spec()
    target = np.asarray(spec.target_actor.pose.p[0], dtype=np.float64)
    dest = None if spec.family == "pick" or spec.destination is None else np.asarray(spec.destination, np.float64)
    return target, dest


# ----- scenes for training a locator: frames, instructions and where the words point ----------------
GROUNDING_SEED_BASE = 2_000_000  # disjoint from the datasets', the BC policy's and the benchmark's seeds


def grounding_scene(env, seed: int, lead_in: str | None = None, bc_policy=None) -> dict[str, Any]:
    """Reset ``env`` to ``seed`` and read, as the collector would, its frame and instruction, and the
    target's and destination's (u, v) in that frame (NaN for none).

    ``lead_in`` (a name from ``tmsp_gym.collect.LEAD_INS``) first runs that policy's chunks until one
    fails, as a lead-in dataset's scene does: the frame then shows the arm where the failure left it,
    often over the table, and the objects where it left them."""
    from tmsp_gym.make import get_instruction
    from tmsp_gym.sim import render_frame

    env.reset(seed=seed)
    if lead_in is not None:
        from tmsp_gym.collect import CollectConfig, run_lead_in

        rng = np.random.default_rng(seed)
        if bc_policy is not None:
            bc_policy.rng = rng  # its draws depend on the scene seed only
        run_lead_in(env, lead_in, CollectConfig.settle_steps, rng, bc_policy)  # as a lead-in dataset's scene
    frame, intrinsics, extrinsics = render_frame(env)
    target, dest = task_positions(env)
    size = frame.shape[0]
    return dict(seed=seed, env_id=env.unwrapped.spec.id, family=env.unwrapped.task_spec().family,
                instruction=get_instruction(env), frame=frame,
                target_uv=project_uv(target, intrinsics, extrinsics, size),
                dest_uv=project_uv(dest, intrinsics, extrinsics, size))


def collect_grounding_scenes(env_ids: list[str], seeds: list[int], camera_size: int = 128,
                             lead_in: str | None = None) -> dict[str, np.ndarray]:
    """One scene per (env id, seed) pair, cycling env ids over ``seeds``: arrays ``frames`` (N, H, W, 3)
    uint8, ``instructions``, ``env_ids``, ``families`` (N,) str, ``seeds`` (N,), ``target_uv`` and
    ``dest_uv`` (N, 2) float32. ``lead_in``: see ``grounding_scene``; a "bc" lead-in uses the shipped
    BC policy."""
    from tmsp_gym.collect import LEAD_INS
    from tmsp_gym.make import make_env

    if lead_in is not None and lead_in not in LEAD_INS:  # before any env is made
        raise ValueError(f"lead_in must be None or one of {LEAD_INS}, got {lead_in!r}")
    envs = {env_id: make_env(env_id, camera_size=camera_size) for env_id in env_ids}
    bc_policies = _bc_policies(envs) if lead_in == "bc" else {}
    try:
        rows = [grounding_scene(envs[env_ids[i % len(env_ids)]], seed, lead_in, bc_policies.get(env_ids[i % len(env_ids)]))
                for i, seed in enumerate(seeds)]
    finally:
        for env in envs.values():
            env.close()
    return dict(frames=np.stack([r["frame"] for r in rows]), seeds=np.array(seeds, np.int64),
                instructions=np.array([r["instruction"] for r in rows]), env_ids=np.array([r["env_id"] for r in rows]),
                families=np.array([r["family"] for r in rows]),
                target_uv=np.stack([r["target_uv"] for r in rows]).astype(np.float32),
                dest_uv=np.stack([r["dest_uv"] for r in rows]).astype(np.float32))


def _bc_policies(envs: dict[str, Any]) -> dict[str, Any]:
    """The shipped BC policy on each env, sharing one network and one pair of encoders."""
    from agents.bc import BCPolicy, load_bc
    from tmsp.encoders import ImageEncoder, TextEncoder

    net, image_encoder, text_encoder = load_bc(None), ImageEncoder(), TextEncoder()
    return {k: BCPolicy(env, net, image_encoder=image_encoder, text_encoder=text_encoder) for k, env in envs.items()}


def save_grounding_scenes(path: str | Path, scenes: dict[str, np.ndarray]) -> Path:
    """Write ``scenes`` (``collect_grounding_scenes``) to ``path`` (.npz) under a temporary name, then
    rename it, so a reader never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **scenes)
    tmp.replace(path)
    return path
