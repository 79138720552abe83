"""Failure injection: turn the expert's plan into the mistakes real policies make.

Each mode is a named edit of the keyframe plan (or of the rendered chunk). Magnitudes are drawn
from ranges, so some injected chunks still succeed: the simulator's label decides, never the mode.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from agents.expert import CLOSE_STEPS, Keyframe, ScriptedExpert, keyframes_to_chunk, shift
from tmsp_gym.policy import Chunk
from tmsp_gym.trajectory import GRIPPER_CLOSED, GRIPPER_OPEN

FAILURE_MODES = (
    "missed_grasp_offset",  # grasp (or push contact) beside the object
    "missed_grasp_high",  # fingers close (or the pusher passes) above the object
    "wrong_object",  # the whole manipulation on a distractor
    "early_close",  # gripper closes before it reaches the object
    "midair_release",  # gripper opens while carrying
    "misplacement",  # the object goes to the wrong place (pick: not lifted high enough)
    "truncated",  # the chunk stops part-way
    "noise",  # jittered keyframes and steps; outcome varies
)
GRASP_FAMILIES = ("pick", "place")
MODES_BY_FAMILY = {
    "pick": FAILURE_MODES,
    "place": FAILURE_MODES,
    "push": tuple(m for m in FAILURE_MODES if m not in ("early_close", "midair_release")),
}
GRASP_PHASES = ("approach", "descend", "close", "lift")


def _random_direction(rng: np.random.Generator) -> np.ndarray:
    angle = rng.uniform(-np.pi, np.pi)
    return np.array([np.cos(angle), np.sin(angle)])


def missed_grasp_offset(plan: list[Keyframe], family: str, rng: np.random.Generator) -> list[Keyframe]:
    """Shift the grasp (or push contact) phases 3-5 cm sideways, in a random direction."""
    phases = GRASP_PHASES if family in GRASP_FAMILIES else ("approach", "descend", "push")
    d = _random_direction(rng) * rng.uniform(0.03, 0.05)
    return [shift(k, d[0], d[1]) if k.phase in phases else k for k in plan]


def missed_grasp_high(plan: list[Keyframe], family: str, rng: np.random.Generator) -> list[Keyframe]:
    """Raise the descend and close (or push) keyframes 4-6 cm, so the fingers miss above the object."""
    phases = ("descend", "close") if family in GRASP_FAMILIES else ("descend", "push")
    dz = rng.uniform(0.04, 0.06)
    return [shift(k, dz=dz) if k.phase in phases else k for k in plan]


def early_close(plan: list[Keyframe], family: str, rng: np.random.Generator) -> list[Keyframe]:
    """Close the gripper 3-8 cm above the object before descending, and keep it closed."""
    out: list[Keyframe] = []
    height = rng.uniform(0.03, 0.08)
    for k in plan:
        if k.phase == "descend":
            above = shift(k, dz=height)
            out.append(replace(above, gripper=GRIPPER_CLOSED, hold=CLOSE_STEPS, phase="early_close"))
            out.append(replace(k, gripper=GRIPPER_CLOSED))
        else:
            out.append(k)
    return out


def midair_release(plan: list[Keyframe], family: str, rng: np.random.Generator) -> list[Keyframe]:
    """Open the gripper part-way along the lift (pick) or the carry (place); stay open after."""
    phase = "lift" if family == "pick" else "carry"
    out: list[Keyframe] = []
    released = False
    prev = plan[0]
    for k in plan:
        if k.phase == phase and not released:
            t = rng.uniform(0.4, 0.8) if family == "pick" else rng.uniform(0.3, 0.7)
            mid = (float(prev.pos[0] + t * (k.pos[0] - prev.pos[0])), float(prev.pos[1] + t * (k.pos[1] - prev.pos[1])),
                   float(prev.pos[2] + t * (k.pos[2] - prev.pos[2])))
            out.append(replace(k, pos=mid, hold=0))
            out.append(replace(k, pos=mid, gripper=GRIPPER_OPEN, hold=3, phase="release_midair"))
            released = True
        if released and k.phase != "release_midair":
            k = replace(k, gripper=GRIPPER_OPEN)
        out.append(k)
        prev = k
    return out


def misplacement(plan: list[Keyframe], family: str, rng: np.random.Generator) -> list[Keyframe]:
    """Pick: lift 10-12 cm too low; place / push: shift the delivery 8-12 cm sideways."""
    if family == "pick":  # lifted, but not clear of the table
        return [shift(k, dz=-rng.uniform(0.10, 0.12)) if k.phase == "lift" else k for k in plan]
    phases = ("carry", "lower", "release", "retreat") if family == "place" else ("push", "retreat")
    d = _random_direction(rng) * rng.uniform(0.08, 0.12)
    return [shift(k, d[0], d[1]) if k.phase in phases else k for k in plan]


def noisy(plan: list[Keyframe], family: str, rng: np.random.Generator) -> list[Keyframe]:
    """Jitter every keyframe by Gaussian noise of a random sigma in 0.5-2 cm."""
    sigma = rng.uniform(0.005, 0.02)
    return [shift(k, *rng.normal(0.0, sigma, size=3)) for k in plan]


PLAN_EDITS = {
    "missed_grasp_offset": missed_grasp_offset,
    "missed_grasp_high": missed_grasp_high,
    "early_close": early_close,
    "midair_release": midair_release,
    "misplacement": misplacement,
    "noise": noisy,
}


class FailureInjector:
    """Proposes chunks in a named failure mode, or a mode drawn from ``mode_weights``.

    ``mode_weights`` maps mode names (``FAILURE_MODES`` and "expert") to relative weights; modes that
    do not apply to the task family are dropped before drawing.
    """

    control_mode = ScriptedExpert.control_mode

    def __init__(self, env, rng: np.random.Generator, mode_weights: dict[str, float] | None = None):
        self.expert = ScriptedExpert(env)
        self.env = env
        self.rng = rng
        weights = mode_weights if mode_weights is not None else {m: 1.0 for m in FAILURE_MODES}
        unknown = set(weights) - set(FAILURE_MODES) - {"expert"}
        if unknown:
            raise ValueError(f"unknown failure modes {sorted(unknown)}; known: {FAILURE_MODES + ('expert',)}")
        self.mode_weights = dict(weights)

    def draw_mode(self) -> str:
        """Draw a mode by ``mode_weights`` among those that apply to the current task's family."""
        family = self.env.unwrapped.task_spec().family
        allowed = {m: w for m, w in self.mode_weights.items() if m == "expert" or m in MODES_BY_FAMILY[family]}
        names = sorted(allowed)
        p = np.array([allowed[n] for n in names], dtype=np.float64)
        return names[int(self.rng.choice(len(names), p=p / p.sum()))]

    def propose(self, obs: Any = None, feedback: dict[str, Any] | None = None, mode: str | None = None) -> Chunk:
        """The expert chunk corrupted by ``mode`` (drawn if None); raise if the mode does not fit the family."""
        mode = mode if mode is not None else self.draw_mode()
        task = self.env.unwrapped.task_spec()
        if mode != "expert" and mode not in MODES_BY_FAMILY[task.family]:
            raise ValueError(f"mode {mode!r} does not apply to the {task.family!r} family")
        start = self.expert.start_keyframe()
        info: dict[str, Any] = {}
        if mode == "wrong_object":
            k = int(self.rng.integers(len(task.distractor_actors)))
            info["wrong_object"] = task.distractors[k].canonical_name
            plan = self.expert.plan(task.distractor_actors[k], task.distractors[k].shape)
        else:
            plan = self.expert.plan()
        if mode in PLAN_EDITS:
            plan = PLAN_EDITS[mode](plan, task.family, self.rng)
        chunk = keyframes_to_chunk(start, plan, mode, info)
        if mode == "truncated":
            keep = max(2, int(len(chunk) * self.rng.uniform(0.35, 0.8)))
            chunk = Chunk(chunk.actions[:keep], chunk.ee_trajectory[:keep], chunk.control_mode, mode, {"kept": keep})
        return chunk
