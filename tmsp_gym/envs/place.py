"""TMSPPlace-v1: put the named object on a coloured pad, or next to another named object."""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env

from tmsp_gym.envs.base import (
    OBJECT_REGION,
    InstructedTabletopEnv,
    TaskSpec,
    build_flat_marker,
    sample_object_specs,
    sample_separated_xy,
)
from tmsp_gym.envs.objects import COLORS, OBJECT_HALF_SIZE, ObjectSpec
from tmsp_gym.instructions import place_instruction

PAD_HALF = (0.045, 0.045, 0.005)
NUM_PADS = 2
NEXT_TO_RANGE = (0.04, 0.11)  # metres between centres that count as "next to"
NEXT_TO_DISTANCE = 0.07  # where the expert puts it


def free_spot_next_to(ref_xy: np.ndarray, occupied: list[np.ndarray], distance: float) -> np.ndarray:
    """The point ``distance`` from ``ref_xy`` (8 directions) farthest from ``occupied`` and on the table."""
    best: np.ndarray | None = None
    best_clearance = -np.inf
    for angle in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        p = ref_xy + distance * np.array([np.cos(angle), np.sin(angle)])
        inside = OBJECT_REGION[0][0] - 0.03 <= p[0] <= OBJECT_REGION[0][1] + 0.03 and abs(p[1]) <= 0.25
        clearance = float(min((np.linalg.norm(p - q) for q in occupied), default=1.0))
        if inside and clearance > best_clearance:
            best, best_clearance = p, clearance
    if best is None:
        raise RuntimeError(f"no spot {distance} m from {ref_xy} is on the table")
    return best


@register_env("TMSPPlace-v1", max_episode_steps=200)
class TMSPPlaceEnv(InstructedTabletopEnv):
    """Success ("on"): the object rests on the named pad. ("next_to"): it rests on the table
    4-11 cm from the named reference object, which has not been pushed more than 3 cm."""

    task_family = "place"

    def _load_fixtures(self) -> None:
        self.pads = [build_flat_marker(self.scene, f"pad_{i}", PAD_HALF, collision=True) for i in range(NUM_PADS)]

    def _sample_task(self, rng: np.random.Generator) -> TaskSpec:
        n = int(rng.integers(max(self.num_objects[0], 2), self.num_objects[1] + 1))
        specs = sample_object_specs(rng, n)
        points = sample_separated_xy(rng, n + NUM_PADS, [], 0.095)
        pad_xys, xys = points[:NUM_PADS], points[NUM_PADS:]
        pad_colors = [str(c) for c in rng.choice(sorted(COLORS), size=NUM_PADS, replace=False)]
        for (pad, material), xy, color in zip(self.pads, pad_xys, pad_colors):
            material.base_color = list(COLORS[color][0])
            pad.set_pose(sapien.Pose(p=[xy[0], xy[1], PAD_HALF[2]]))
        actors = self.place_objects(specs, xys, rng)
        relation = "on" if rng.random() < 0.5 else "next_to"
        reference: str | ObjectSpec  # a pad colour or an object
        if relation == "on":
            reference = pad_colors[0]
            dest_xy = pad_xys[0]
            dest_z = 2 * PAD_HALF[2] + OBJECT_HALF_SIZE
        else:
            reference = specs[1]
            dest_xy = free_spot_next_to(xys[1], xys[2:] + pad_xys, NEXT_TO_DISTANCE)
            dest_z = OBJECT_HALF_SIZE
        return TaskSpec(
            family="place",
            instruction=place_instruction(specs[0], reference, relation, specs[1:], rng),
            target=specs[0],
            target_actor=actors[0],
            distractors=specs[1:],
            distractor_actors=actors[1:],
            relation=relation,
            destination=np.array([dest_xy[0], dest_xy[1], dest_z]),
            extras=dict(pad_xy=np.array(pad_xys[0]), reference_xy=np.array(xys[1]), pad_colors=pad_colors),
        )

    def evaluate(self):
        """Success: the target rests on the pad, or next to the reference object (moved at most 3 cm)."""
        task = self.task_spec()
        xy = self._target_xyz()[:, :2]
        if task.relation == "on":
            offset = torch.abs(xy - torch.as_tensor(task.extras["pad_xy"], dtype=xy.dtype))
            placed = (offset <= PAD_HALF[0]).all(dim=1) & self._resting_on(2 * PAD_HALF[2] + OBJECT_HALF_SIZE)
        else:
            ref_xy = task.distractor_actors[0].pose.p[:, :2]
            dist = torch.linalg.norm(xy - ref_xy, dim=1)
            ref_moved = torch.linalg.norm(ref_xy - torch.as_tensor(task.extras["reference_xy"], dtype=xy.dtype), dim=1)
            near = (dist >= NEXT_TO_RANGE[0]) & (dist <= NEXT_TO_RANGE[1]) & (ref_moved <= 0.03)
            placed = near & self._resting_on(OBJECT_HALF_SIZE)
        return dict(success=placed)
