"""Grounding scenes: where, in a scene's frame, the instruction's target object and destination are,
read from the simulator; the grounding locator (``tmsp.locator``) trains on them.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from tmsp.features import project_to_camera
from tmsp_gym.camera import CameraJitter, jitter_camera
from tmsp_gym.collect import CollectConfig, run_lead_in
from tmsp_gym.make import env_id_of, get_family, get_instruction, make_env
from tmsp_gym.policy import PolicyFactory
from tmsp_gym.sim import render_frame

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


# The stock tasks' attributes holding the object to move and the place its instruction names (None: none).
STOCK_POSITIONS: dict[str, tuple[str, str | None]] = {
    "PickCube-v1": ("cube", "goal_site"), "StackCube-v1": ("cubeA", "cubeB"), "PushCube-v1": ("obj", "goal_region"),
    "PullCube-v1": ("obj", "goal_region"), "LiftPegUpright-v1": ("peg", None)}


def task_positions(env) -> tuple[np.ndarray, np.ndarray | None]:
    """The current episode's target object (world xyz) and destination (xyz, or None).

    An instructed task's pick has as ``destination`` the lift point above the object, which no word
    names: None. A stock task's are read from ``STOCK_POSITIONS`` (PickCube's goal is named: "move
    it to the goal"); another env has no known target, a ValueError naming the ones that do.
    """
    base = env.unwrapped
    if hasattr(base, "task_spec"):
        spec = base.task_spec()
        target = np.asarray(spec.target_actor.pose.p[0], dtype=np.float64)
        dest = None if spec.family == "pick" or spec.destination is None else np.asarray(spec.destination, np.float64)
        return target, dest
    env_id = env_id_of(env)
    if env_id not in STOCK_POSITIONS:
        raise ValueError(f"grounding scenes need where the task's target and destination are: the TMSP tasks and "
                         f"{sorted(STOCK_POSITIONS)} have them, {env_id} does not")
    target_name, dest_name = STOCK_POSITIONS[env_id]
    dest = None if dest_name is None else np.asarray(getattr(base, dest_name).pose.p[0], np.float64)
    return np.asarray(getattr(base, target_name).pose.p[0], np.float64), dest


# ----- scenes for training a locator: frames, instructions and where the words point ----------------
GROUNDING_SEED_BASE = 2_000_000  # disjoint from the datasets', the BC policy's and the benchmark's seeds


def grounding_scene(env, seed: int, lead_in: PolicyFactory | None = None,
                    camera_jitter: CameraJitter | None = None) -> dict[str, Any]:
    """Reset ``env`` to ``seed`` and read, as the collector would, its frame and instruction, and the
    target's and destination's (u, v) in that frame (NaN for none).

    ``lead_in`` (a policy factory) first runs that policy's chunks until one fails, as a lead-in
    dataset's scene does (``tmsp_gym.collect.run_lead_in``, same seeding and settle steps): the frame
    then shows the arm where the failure left it, often over the table, and the objects where it left them.
    ``camera_jitter`` moves the camera by the seed's draw first, as the collector does."""
    env.reset(seed=seed)
    if camera_jitter is not None:
        jitter_camera(env, camera_jitter, seed)
    if lead_in is not None:
        run_lead_in(env, lead_in(env, np.random.default_rng(seed)), CollectConfig.settle_steps)
    frame, intrinsics, extrinsics = render_frame(env)
    target, dest = task_positions(env)
    size = frame.shape[0]
    return dict(seed=seed, env_id=env_id_of(env), family=get_family(env),
                instruction=get_instruction(env), frame=frame,
                target_uv=project_uv(target, intrinsics, extrinsics, size),
                dest_uv=project_uv(dest, intrinsics, extrinsics, size))


def collect_grounding_scenes(env_ids: list[str], seeds: list[int], camera_size: int = 128,
                             lead_in: PolicyFactory | None = None,
                             camera_jitter: CameraJitter | None = None) -> dict[str, np.ndarray]:
    """One scene per (env id, seed) pair, cycling env ids over ``seeds``: arrays ``frames`` (N, H, W, 3)
    uint8, ``instructions``, ``env_ids``, ``families`` (N,) str, ``seeds`` (N,), ``target_uv`` and
    ``dest_uv`` (N, 2) float32. ``lead_in``, ``camera_jitter``: see ``grounding_scene``."""
    envs = {env_id: make_env(env_id, camera_size=camera_size) for env_id in env_ids}
    try:
        rows = [grounding_scene(envs[env_ids[i % len(env_ids)]], seed, lead_in, camera_jitter)
                for i, seed in enumerate(seeds)]
    finally:
        for env in envs.values():
            env.close()
    return dict(frames=np.stack([r["frame"] for r in rows]), seeds=np.array(seeds, np.int64),
                instructions=np.array([r["instruction"] for r in rows]), env_ids=np.array([r["env_id"] for r in rows]),
                families=np.array([r["family"] for r in rows]),
                target_uv=np.stack([r["target_uv"] for r in rows]).astype(np.float32),
                dest_uv=np.stack([r["dest_uv"] for r in rows]).astype(np.float32))


def save_grounding_scenes(path: str | Path, scenes: dict[str, np.ndarray]) -> Path:
    """Write ``scenes`` (``collect_grounding_scenes``) to ``path`` (.npz) under a temporary name, then
    rename it, so a reader never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **scenes)
    tmp.replace(path)
    return path
