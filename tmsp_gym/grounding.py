"""Grounding labels: where, in each scene's frame, the instruction's target object and destination
are, read from the simulator by resetting the scene's env to its seed (collection did the same, so
it rebuilds the same scene). ``tmsp.features.save_grounding`` writes them beside the feature cache,
where a model with grounding maps (``ModelConfig.grounding_maps``) reads them as supervision.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from tmsp.data import load_manifest
from tmsp.features import project_to_camera, save_grounding
from tmsp.head import grasp_release_steps
from tmsp.storage import SceneRecord, read_shard
from tmsp_gym.collect import CollectConfig, run_lead_in
from tmsp_gym.make import get_instruction, make_env
from tmsp_gym.policy import PolicyFactory
from tmsp_gym.sim import DatasetEnvs, render_frame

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


def scene_labels(env, scene: SceneRecord) -> tuple[np.ndarray, np.ndarray]:
    """Reset ``env`` to the scene's seed; the target's and the destination's (u, v) in its frame."""
    env.reset(seed=scene.seed)
    target, dest = task_positions(env)
    size = scene.frame.shape[0]
    return (project_uv(target, scene.intrinsics, scene.extrinsics, size),
            project_uv(dest, scene.intrinsics, scene.extrinsics, size))


def grounding_labels(root: str | Path, check_expert: bool = True) -> dict[str, Any]:
    """Labels of every scene of the dataset at ``root``: ``seeds`` (S,), ``target_uv`` and ``dest_uv``
    (S, 2), plus checks that the reset rebuilt the collected scene: ``instruction_mismatch``, the
    seeds whose reset drew another instruction; in the table plane ``expert_grasp_cm``, the target's distance to each expert candidate's grasp point, and
    ``expert_release_cm``, the destination's to its release point (see ``expert_grasps``).
    One env per env id, made with the manifest's env kwargs and state observations."""
    root = Path(root)
    manifest = load_manifest(root)
    seeds, target_uv, dest_uv, grasp_cm, release_cm = [], [], [], [], []
    mismatched: list[int] = []  # seeds whose reset drew another instruction than the collected one
    with DatasetEnvs(manifest) as envs:
        for name in manifest["shards"]:
            for scene in read_shard(root / name):
                env = envs[scene.env_id]
                t_uv, d_uv = scene_labels(env, scene)
                seeds.append(scene.seed)
                target_uv.append(t_uv)
                dest_uv.append(d_uv)
                if get_instruction(env) != scene.instruction:
                    mismatched.append(scene.seed)
                if check_expert:
                    target, dest = task_positions(env)
                    for grasp, release in expert_grasps(scene):
                        grasp_cm.append(100 * float(np.linalg.norm(grasp[:2] - target[:2])))
                        if release is not None and dest is not None:
                            release_cm.append(100 * float(np.linalg.norm(release[:2] - dest[:2])))
    return dict(seeds=np.array(seeds, np.int64), target_uv=np.array(target_uv, np.float32).reshape(-1, 2),
                dest_uv=np.array(dest_uv, np.float32).reshape(-1, 2), expert_grasp_cm=np.array(grasp_cm),
                expert_release_cm=np.array(release_cm), instruction_mismatch=mismatched)


def expert_grasps(scene: SceneRecord, closed_below: float = 0.5) -> list[tuple[np.ndarray, np.ndarray | None]]:
    """Per expert candidate that closes its gripper (not push's): the planned TCP xyz where it closes
    and where it opens again (None if it keeps holding, as a pick does); see ``grasp_release_steps``."""
    out: list[tuple[np.ndarray, np.ndarray | None]] = []
    for s in scene.samples:
        grasp, release = grasp_release_steps(s.planned, closed_below)
        if s.mode == "expert" and grasp is not None:
            xyz = s.planned[:, :3].astype(np.float64)
            out.append((xyz[grasp], None if release is None else xyz[release]))
    return out


def write_grounding_labels(root: str | Path) -> dict[str, Any]:
    """Compute and save the dataset's grounding labels (``DIR/features/grounding.npz``); returns a
    summary: scenes, labels in the frame, and the expert checks' median, 95th percentile, max (cm)."""
    labels = grounding_labels(root)
    path = save_grounding(root, labels["seeds"], labels["target_uv"], labels["dest_uv"])
    summary: dict[str, Any] = dict(
        path=str(path),
        scenes=len(labels["seeds"]),
        target_in_frame=_in_frame(labels["target_uv"]),
        dest_labelled=int(np.isfinite(labels["dest_uv"]).all(1).sum()),
        dest_in_frame=_in_frame(labels["dest_uv"]),
        instruction_mismatch=labels["instruction_mismatch"],
    )
    for key in ("expert_grasp_cm", "expert_release_cm"):
        d = labels[key]
        summary[key] = dict(n=len(d), median=float(np.median(d)), p95=float(np.percentile(d, 95)),
                            max=float(d.max())) if len(d) else dict(n=0)
    return summary


def _in_frame(uv: np.ndarray) -> int:
    return int((np.isfinite(uv).all(1) & (uv >= 0).all(1) & (uv < 1).all(1)).sum())


# ----- scenes for training a locator: frames, instructions and where the words point ----------------
GROUNDING_SEED_BASE = 2_000_000  # disjoint from the datasets', the BC policy's and the benchmark's seeds


def grounding_scene(env, seed: int, lead_in: PolicyFactory | None = None) -> dict[str, Any]:
    """Reset ``env`` to ``seed`` and read, as the collector would, its frame and instruction, and the
    target's and destination's (u, v) in that frame (NaN for none).

    ``lead_in`` (a policy factory) first runs that policy's chunks until one fails, as a lead-in
    dataset's scene does (``tmsp_gym.collect.run_lead_in``, same seeding and settle steps): the frame
    then shows the arm where the failure left it, often over the table, and the objects where it left them."""
    env.reset(seed=seed)
    if lead_in is not None:
        run_lead_in(env, lead_in(env, np.random.default_rng(seed)), CollectConfig.settle_steps)
    frame, intrinsics, extrinsics = render_frame(env)
    target, dest = task_positions(env)
    size = frame.shape[0]
    return dict(seed=seed, env_id=env.unwrapped.spec.id, family=env.unwrapped.task_spec().family,
                instruction=get_instruction(env), frame=frame,
                target_uv=project_uv(target, intrinsics, extrinsics, size),
                dest_uv=project_uv(dest, intrinsics, extrinsics, size))


def collect_grounding_scenes(env_ids: list[str], seeds: list[int], camera_size: int = 128,
                             lead_in: PolicyFactory | None = None) -> dict[str, np.ndarray]:
    """One scene per (env id, seed) pair, cycling env ids over ``seeds``: arrays ``frames`` (N, H, W, 3)
    uint8, ``instructions``, ``env_ids``, ``families`` (N,) str, ``seeds`` (N,), ``target_uv`` and
    ``dest_uv`` (N, 2) float32. ``lead_in``: see ``grounding_scene``."""
    envs = {env_id: make_env(env_id, camera_size=camera_size) for env_id in env_ids}
    try:
        rows = [grounding_scene(envs[env_ids[i % len(env_ids)]], seed, lead_in) for i, seed in enumerate(seeds)]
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
