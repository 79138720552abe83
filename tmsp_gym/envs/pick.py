"""TMSPPick-v1: pick up the object the instruction names, among distractors."""

from __future__ import annotations

import numpy as np
from mani_skill.utils.registration import register_env

from tmsp_gym.envs.base import (
    MIN_SEPARATION,
    InstructedTabletopEnv,
    TaskSpec,
    sample_object_specs,
    sample_separated_xy,
)
from tmsp_gym.envs.objects import OBJECT_HALF_SIZE
from tmsp_gym.instructions import pick_instruction


@register_env("TMSPPick-v1", max_episode_steps=200)
class TMSPPickEnv(InstructedTabletopEnv):
    """Success: the named object is held and lifted ``lift_height`` above the table."""

    task_family = "pick"
    lift_height = 0.05

    def _sample_task(self, rng: np.random.Generator) -> TaskSpec:
        n = int(rng.integers(self.num_objects[0], self.num_objects[1] + 1))
        specs = sample_object_specs(rng, n)
        xys = sample_separated_xy(rng, n, [], MIN_SEPARATION)
        actors = self.place_objects(specs, xys, rng)
        target_xyz = np.array([*xys[0], OBJECT_HALF_SIZE + self.lift_height + 0.05])
        return TaskSpec(
            family="pick",
            instruction=pick_instruction(specs[0], specs[1:], rng),
            target=specs[0],
            target_actor=actors[0],
            distractors=specs[1:],
            distractor_actors=actors[1:],
            destination=target_xyz,
        )

    def evaluate(self):
        """Success: the target is grasped and lifted ``lift_height`` above its resting height."""
        task = self.task_spec()
        grasped = self.agent.is_grasping(task.target_actor)
        lifted = self._target_xyz()[:, 2] > OBJECT_HALF_SIZE + self.lift_height
        return dict(success=grasped & lifted, is_grasped=grasped, lifted=lifted)
