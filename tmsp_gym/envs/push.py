"""TMSPPush-v1: push the named object into the goal region of the named colour."""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env

from tmsp_gym.envs.base import InstructedTabletopEnv, TaskSpec, build_flat_marker, sample_separated_xy
from tmsp_gym.envs.objects import COLORS, OBJECT_HALF_SIZE, SHAPES, ObjectSpec
from tmsp_gym.instructions import push_instruction

REGION_HALF = (0.05, 0.05, 0.0005)
NUM_REGIONS = 2
PUSHABLE_SHAPES = ("cube", "cylinder")  # a pushed ball rolls on past any goal


@register_env("TMSPPush-v1", max_episode_steps=200)
class TMSPPushEnv(InstructedTabletopEnv):
    """Success: the named object's centre is inside the named region, resting on the table."""

    task_family = "push"

    def _load_fixtures(self) -> None:
        self.regions = [
            build_flat_marker(self.scene, f"region_{i}", REGION_HALF, collision=False) for i in range(NUM_REGIONS)
        ]

    def _sample_specs(self, rng: np.random.Generator, n: int) -> list[ObjectSpec]:
        target = ObjectSpec(str(rng.choice(PUSHABLE_SHAPES)), str(rng.choice(sorted(COLORS))))
        others = [(s, c) for s in SHAPES for c in COLORS if (s, c) != (target.shape, target.color)]
        idx = rng.choice(len(others), size=n - 1, replace=False)
        return [target] + [ObjectSpec(*others[i]) for i in idx]

    def _sample_task(self, rng: np.random.Generator) -> TaskSpec:
        n = int(rng.integers(self.num_objects[0], self.num_objects[1] + 1))
        specs = self._sample_specs(rng, n)
        target_xy = sample_separated_xy(rng, 1, [], 0.0, region=((-0.08, 0.05), (-0.12, 0.12)))[0]
        # The goal lies 10-18 cm away, in the half plane the arm can push towards.
        for _ in range(100):
            angle, dist = rng.uniform(-np.pi, np.pi), rng.uniform(0.10, 0.18)
            goal_xy = target_xy + dist * np.array([np.cos(angle), np.sin(angle)])
            if -0.15 <= goal_xy[0] <= 0.15 and abs(goal_xy[1]) <= 0.22:
                break
        other_region = sample_separated_xy(rng, 1, [target_xy, goal_xy], 0.12)
        region_xys = [goal_xy] + other_region
        xys = [target_xy] + sample_separated_xy(rng, n - 1, region_xys + [target_xy], 0.085)
        colors = [str(c) for c in rng.choice(sorted(COLORS), size=NUM_REGIONS, replace=False)]
        for (region, material), xy, color in zip(self.regions, region_xys, colors):
            material.base_color = list(COLORS[color][0])
            region.set_pose(sapien.Pose(p=[xy[0], xy[1], REGION_HALF[2]]))
        actors = self.place_objects(specs, xys, rng)
        return TaskSpec(
            family="push",
            instruction=push_instruction(specs[0], colors[0], specs[1:], rng),
            target=specs[0],
            target_actor=actors[0],
            distractors=specs[1:],
            distractor_actors=actors[1:],
            destination=np.array([goal_xy[0], goal_xy[1], OBJECT_HALF_SIZE]),
            extras=dict(region_colors=colors, region_xy=np.array(goal_xy)),
        )

    def evaluate(self):
        """Success: the target rests inside the goal region."""
        task = self.task_spec()
        xy = self._target_xyz()[:, :2]
        offset = torch.abs(xy - torch.as_tensor(task.extras["region_xy"], dtype=xy.dtype))
        inside = (offset <= REGION_HALF[0]).all(dim=1)
        return dict(success=inside & self._resting_on(OBJECT_HALF_SIZE))
