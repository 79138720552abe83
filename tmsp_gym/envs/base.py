"""Shared machinery of the instructed tabletop tasks: a Panda, a table, several objects, one camera.

Objects come from a fixed pool (``POOL_PER_SHAPE`` actors of each shape) that is recoloured and
placed anew at every reset; pool actors a scene does not use are parked on the floor far away.
That keeps reset cheap (no scene rebuild) while shapes and colours change per episode.
Only ``num_envs=1`` (ManiSkill's CPU simulation) is supported, because the recolouring acts on the
single scene's render materials.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import sapien
import torch
from gymnasium.utils import seeding
from mani_skill.agents.robots import Panda
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.actor import Actor
from mani_skill.utils.structs.pose import Pose

from tmsp_gym.envs.objects import COLORS, OBJECT_HALF_SIZE, SHAPES, ObjectSpec

POOL_PER_SHAPE = 4
ROBOT_BASE_XYZ = (-0.615, 0.0, 0.0)
OBJECT_REGION = ((-0.12, 0.12), (-0.2, 0.2))  # x, y range on the table where objects are spawned
MIN_SEPARATION = 0.075  # metres between object centres, so the gripper fits between them
# The camera faces the robot across the table from above, so the arm hides few objects and every
# object covers ~10 px at 128x128 (measured in docs/DATA.md).
CAMERA_EYE = (0.36, 0.0, 0.42)
CAMERA_TARGET = (-0.06, 0.0, 0.0)
CAMERA_FOV = 0.9


@dataclass
class TaskSpec:
    """What the task asks, in sim terms, for scripted experts and analysis (not for the predictor)."""

    family: str
    instruction: str
    target: ObjectSpec
    target_actor: Actor
    distractors: list[ObjectSpec]
    distractor_actors: list[Actor]
    relation: str | None = None  # "on" | "next_to" for place, None otherwise
    destination: np.ndarray | None = None  # (3,) world xyz the target should end at
    extras: dict[str, Any] = field(default_factory=dict)


def _make_material(rgba) -> sapien.render.RenderMaterial:
    return sapien.render.RenderMaterial(base_color=list(rgba))


def _build_object(scene, shape: str, name: str):
    """One dynamic actor of ``shape`` with its own material (recoloured per episode)."""
    h = OBJECT_HALF_SIZE
    material = _make_material((0.5, 0.5, 0.5, 1.0))
    builder = scene.create_actor_builder()
    if shape == "cube":
        builder.add_box_collision(half_size=[h, h, h])
        builder.add_box_visual(half_size=[h, h, h], material=material)
    elif shape == "ball":
        builder.add_sphere_collision(radius=h)
        builder.add_sphere_visual(radius=h, material=material)
    elif shape == "cylinder":
        # SAPIEN cylinders lie along x; rotate about y so the can stands upright.
        upright = sapien.Pose(q=[np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0])
        builder.add_cylinder_collision(radius=h, half_length=h, pose=upright)
        builder.add_cylinder_visual(radius=h, half_length=h, material=material, pose=upright)
    else:
        raise ValueError(f"unknown shape {shape!r}")
    builder.initial_pose = sapien.Pose(p=[0, 0, h])
    return builder.build(name=name), material


def build_flat_marker(scene, name: str, half_size, collision: bool):
    """A thin coloured box on the table: a pad to place on (collision) or a goal region (visual only)."""
    material = _make_material((0.5, 0.5, 0.5, 1.0))
    builder = scene.create_actor_builder()
    if collision:
        builder.add_box_collision(half_size=half_size)
    builder.add_box_visual(half_size=half_size, material=material)
    builder.initial_pose = sapien.Pose(p=[0, 0, half_size[2]])
    return builder.build_kinematic(name=name), material


def sample_separated_xy(
    rng: np.random.Generator, n: int, occupied: list[np.ndarray], min_dist: float, region=OBJECT_REGION
) -> list[np.ndarray]:
    """``n`` xy points in ``region``, each ``min_dist`` away from the others and from ``occupied``."""
    points: list[np.ndarray] = []
    for _ in range(2000):
        if len(points) == n:
            return points
        p = np.array([rng.uniform(*region[0]), rng.uniform(*region[1])])
        if all(np.linalg.norm(p - q) >= min_dist for q in occupied + points):
            points.append(p)
    raise RuntimeError(f"could not place {n} objects {min_dist} m apart in {region}")


def sample_object_specs(rng: np.random.Generator, n: int) -> list[ObjectSpec]:
    """``n`` objects with distinct (shape, colour) pairs; shapes repeat, so colour often decides."""
    pairs = [(s, c) for s in SHAPES for c in COLORS]
    idx = rng.choice(len(pairs), size=n, replace=False)
    return [ObjectSpec(*pairs[i]) for i in idx]


class InstructedTabletopEnv(BaseEnv):
    """Base of the instructed tasks. Subclasses implement ``_sample_task`` and ``evaluate``."""

    SUPPORTED_ROBOTS = ["panda"]
    agent: Panda
    task_family: str = "base"

    def __init__(
        self,
        *args,
        robot_uids="panda",
        num_objects: tuple[int, int] = (3, 4),
        camera_size: int = 128,
        robot_init_qpos_noise: float = 0.02,
        **kwargs,
    ):
        lo, hi = num_objects
        if not 1 <= lo <= hi <= POOL_PER_SHAPE:
            raise ValueError(f"num_objects must satisfy 1 <= min <= max <= {POOL_PER_SHAPE}, got {num_objects}")
        if camera_size < 32:
            raise ValueError(f"camera_size must be >= 32 pixels, got {camera_size}")
        if kwargs.get("num_envs", 1) != 1:
            raise ValueError(f"{type(self).__name__} supports num_envs=1 only, got {kwargs['num_envs']}")
        self.num_objects = (lo, hi)
        self.camera_size = camera_size
        self.robot_init_qpos_noise = robot_init_qpos_noise
        self._task: TaskSpec | None = None
        # Without it ManiSkill keeps the episode seed across unseeded resets: every scene would repeat.
        kwargs.setdefault("enhanced_determinism", True)
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    def reset(self, seed=None, options=None):
        """ManiSkill's reset, also seeding ``np_random`` as Gymnasium's API promises."""
        if seed is not None:
            self._np_random, self._np_random_seed = seeding.np_random(int(np.ravel(seed)[0]))
        return super().reset(seed=seed, options=options)

    # ----- scene ---------------------------------------------------------------------------------
    @property
    def _default_sensor_configs(self):
        pose = sapien_utils.look_at(eye=CAMERA_EYE, target=CAMERA_TARGET)
        return [CameraConfig("base_camera", pose, self.camera_size, self.camera_size, CAMERA_FOV, 0.01, 100)]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at(eye=[0.5, 0.45, 0.5], target=[-0.05, 0.0, 0.05])
        return CameraConfig("render_camera", pose, 512, 512, 1.0, 0.01, 100)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=list(ROBOT_BASE_XYZ)))

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self.pool: dict[str, list[tuple[Actor, sapien.render.RenderMaterial]]] = {
            shape: [_build_object(self.scene, shape, f"{shape}_{i}") for i in range(POOL_PER_SHAPE)]
            for shape in SHAPES
        }
        self._load_fixtures()

    def _load_fixtures(self) -> None:
        """Family-specific fixed things (pads, goal regions)."""

    def _park_position(self, k: int) -> list[float]:
        floor = -self.table_scene.table_height
        return [2.0 + 0.1 * k, 2.0, floor + OBJECT_HALF_SIZE + 1e-3]

    # ----- episode -------------------------------------------------------------------------------
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        self.table_scene.initialize(env_idx)
        rng = np.random.default_rng(int(np.asarray(self._episode_seed).ravel()[0]))
        self._task = self._sample_task(rng)

    def place_objects(self, specs: list[ObjectSpec], xys: list[np.ndarray], rng: np.random.Generator) -> list[Actor]:
        """Recolour pool actors as ``specs``, put them at ``xys``, park the rest. Returns the actors."""
        used: dict[str, int] = {s: 0 for s in SHAPES}
        actors = []
        for spec, xy in zip(specs, xys):
            actor, material = self.pool[spec.shape][used[spec.shape]]
            used[spec.shape] += 1
            material.base_color = list(spec.rgba)
            yaw = rng.uniform(-np.pi, np.pi)
            q = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
            actor.set_pose(Pose.create_from_pq(torch.tensor([[xy[0], xy[1], OBJECT_HALF_SIZE]]), torch.tensor([q])))
            actors.append(actor)
        k = 0
        for shape in SHAPES:
            for actor, _ in self.pool[shape][used[shape] :]:
                actor.set_pose(sapien.Pose(p=self._park_position(k)))
                k += 1
        for actor in actors + [a for s in SHAPES for a, _ in self.pool[s]]:
            actor.set_linear_velocity(torch.zeros(1, 3))
            actor.set_angular_velocity(torch.zeros(1, 3))
        return actors

    def _sample_task(self, rng: np.random.Generator) -> TaskSpec:
        raise NotImplementedError

    # ----- language ------------------------------------------------------------------------------
    def get_language_instruction(self) -> str:
        """The instruction of the current episode (set at reset, fixed until the next reset)."""
        return self.task_spec().instruction

    def task_spec(self) -> TaskSpec:
        """The current episode's task in sim terms; raises before the first reset."""
        if self._task is None:
            raise RuntimeError("call reset() before asking for the task")
        return self._task

    # ----- success helpers -----------------------------------------------------------------------
    def _target_xyz(self) -> torch.Tensor:
        return self.task_spec().target_actor.pose.p  # (1, 3)

    def _resting_on(self, height: float, tol: float = 0.012) -> torch.Tensor:
        """The target rests at ``height`` (its centre) and is not held."""
        z = self._target_xyz()[:, 2]
        released = ~self.agent.is_grasping(self.task_spec().target_actor)
        return (torch.abs(z - height) < tol) & released

    def _get_obs_extra(self, info: dict):
        task = self.task_spec()
        obs = dict(tcp_pose=self.agent.tcp_pose.raw_pose)
        if "state" in self.obs_mode:
            obs.update(
                target_pose=task.target_actor.pose.raw_pose,
                destination=torch.as_tensor(
                    task.destination if task.destination is not None else np.zeros(3), dtype=torch.float32
                ).reshape(1, 3),
            )
        return obs

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        """Sparse success reward; these tasks are for success prediction, not reward shaping."""
        return info["success"].float()

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        """Same as the dense reward, which is already in [0, 1]."""
        return self.compute_dense_reward(obs, action, info)
