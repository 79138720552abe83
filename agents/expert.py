"""A scripted expert for the instructed tabletop tasks: keyframes from the simulator state,
interpolated into a whole-manipulation chunk of ``pd_ee_pose`` actions.

The plan is a list of keyframes, so the failure injector can edit it the way real policies fail
(grasp too high, close too early, ...) before it becomes actions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import gymnasium as gym
import numpy as np

from tmsp_gym.envs.base import ROBOT_BASE_XYZ, InstructedTabletopEnv
from tmsp_gym.envs.objects import OBJECT_HALF_SIZE
from tmsp_gym.policy import Chunk
from tmsp_gym.trajectory import GRIPPER_CLOSED, GRIPPER_OPEN, pd_ee_pose_actions, pd_ee_pose_to_trajectory

MAX_STEP = 0.02  # metres of TCP travel per control step (20 Hz): 0.4 m/s
APPROACH_HEIGHT = 0.10  # above the object before descending
GRASP_DEPTH = 0.0  # TCP height above the object centre when the fingers close
CLOSE_STEPS = 6
OPEN_STEPS = 4


@dataclass(frozen=True)
class Keyframe:
    """Move the TCP to ``pos`` (world) with wrist ``yaw`` and ``gripper`` commanded all the way,
    then hold there for ``hold`` steps. ``phase`` names the motion for the failure injector."""

    pos: tuple[float, float, float]
    yaw: float
    gripper: float
    hold: int = 0
    phase: str = ""


def grasp_yaw(actor, shape: str) -> float:
    """Wrist yaw that closes the fingers on two faces of a cube (any yaw fits a ball or a can)."""
    if shape != "cube":
        return 0.0
    q = actor.pose.q[0].cpu().numpy()  # wxyz, rotation about z only
    theta = 2.0 * math.atan2(q[3], q[0])
    return float((theta + math.pi / 4) % (math.pi / 2) - math.pi / 4)


def pick_keyframes(xyz: np.ndarray, yaw: float, lift_to: float) -> list[Keyframe]:
    """Approach above, descend, close the gripper and lift to height ``lift_to`` (world, metres)."""
    x, y, z = (float(v) for v in xyz)
    grasp_z = z + GRASP_DEPTH
    return [
        Keyframe((x, y, z + APPROACH_HEIGHT), yaw, GRIPPER_OPEN, phase="approach"),
        Keyframe((x, y, grasp_z), yaw, GRIPPER_OPEN, hold=1, phase="descend"),
        Keyframe((x, y, grasp_z), yaw, GRIPPER_CLOSED, hold=CLOSE_STEPS, phase="close"),
        Keyframe((x, y, lift_to), yaw, GRIPPER_CLOSED, hold=1, phase="lift"),
    ]


def place_keyframes(dest: np.ndarray, yaw: float, carry_height: float) -> list[Keyframe]:
    """Carry at ``carry_height``, lower onto ``dest``, open the gripper and retreat upwards."""
    x, y, z = (float(v) for v in dest)
    return [
        Keyframe((x, y, carry_height), yaw, GRIPPER_CLOSED, phase="carry"),
        Keyframe((x, y, z + 0.005), yaw, GRIPPER_CLOSED, hold=1, phase="lower"),
        Keyframe((x, y, z + 0.005), yaw, GRIPPER_OPEN, hold=OPEN_STEPS, phase="release"),
        Keyframe((x, y, z + 0.08), yaw, GRIPPER_OPEN, phase="retreat"),
    ]


def push_keyframes(start_xy: np.ndarray, goal_xy: np.ndarray) -> list[Keyframe]:
    """Closed fingers pushing the object's back face along start -> goal, broad side first."""
    direction = goal_xy - start_xy
    direction = direction / max(np.linalg.norm(direction), 1e-6)
    yaw = float(math.atan2(direction[1], direction[0]))
    behind = start_xy - direction * (OBJECT_HALF_SIZE + 0.035)
    end = goal_xy - direction * (OBJECT_HALF_SIZE + 0.012)
    z = OBJECT_HALF_SIZE
    return [
        Keyframe((behind[0], behind[1], z + APPROACH_HEIGHT), yaw, GRIPPER_CLOSED, phase="approach"),
        Keyframe((behind[0], behind[1], z), yaw, GRIPPER_CLOSED, hold=1, phase="descend"),
        Keyframe((end[0], end[1], z), yaw, GRIPPER_CLOSED, hold=2, phase="push"),
        Keyframe((end[0], end[1], z + 0.08), yaw, GRIPPER_CLOSED, phase="retreat"),
    ]


def plan_keyframes(family: str, xyz: np.ndarray, yaw: float, destination: np.ndarray | None) -> list[Keyframe]:
    """The whole manipulation of a task family for an object at ``xyz`` (world) and a destination."""
    if family == "pick":
        return pick_keyframes(xyz, yaw, lift_to=OBJECT_HALF_SIZE + 0.13)
    if family == "place":
        carry = OBJECT_HALF_SIZE + 0.11
        assert destination is not None  # every place task has one
        return pick_keyframes(xyz, yaw, lift_to=carry) + place_keyframes(destination, yaw, carry)
    if family == "push":
        return push_keyframes(np.asarray(xyz)[:2], np.asarray(destination)[:2])
    raise ValueError(f"no plan for task family {family!r}")


def interpolate_keyframes(start: Keyframe, keyframes: list[Keyframe], max_step: float = MAX_STEP):
    """Per-step (positions (T, 3), yaws (T,), gripper (T,)) along straight segments."""
    positions, yaws, grippers = [], [], []
    prev = start
    for kf in keyframes:
        a, b = np.asarray(prev.pos), np.asarray(kf.pos)
        n = max(1, math.ceil(np.linalg.norm(b - a) / max_step)) if not np.allclose(a, b) else 0
        for i in range(1, n + 1):
            t = i / n
            positions.append(a + t * (b - a))
            yaws.append(prev.yaw + t * (kf.yaw - prev.yaw))
            grippers.append(kf.gripper)
        for _ in range(kf.hold):
            positions.append(b)
            yaws.append(kf.yaw)
            grippers.append(kf.gripper)
        prev = kf
    return np.asarray(positions), np.asarray(yaws), np.asarray(grippers, dtype=np.float32)


def keyframes_to_chunk(start: Keyframe, keyframes: list[Keyframe], mode: str, info: dict[str, Any]) -> Chunk:
    """Interpolate keyframes from ``start`` into a ``pd_ee_pose`` chunk with its (T, 8) TCP trajectory."""
    positions, yaws, grippers = interpolate_keyframes(start, keyframes)
    actions = pd_ee_pose_actions(positions, yaws, grippers, ROBOT_BASE_XYZ)
    return Chunk(
        actions=actions,
        ee_trajectory=pd_ee_pose_to_trajectory(actions, ROBOT_BASE_XYZ),
        control_mode="pd_ee_pose",
        mode=mode,
        info=info,
    )


class ScriptedExpert:
    """Plans the whole manipulation the instruction asks for, from the simulator's state."""

    control_mode = "pd_ee_pose"

    def __init__(self, env: gym.Env):
        base = env.unwrapped
        if not isinstance(base, InstructedTabletopEnv):
            raise TypeError(f"ScriptedExpert needs a TMSP* task env, got {type(base).__name__}")
        if base.control_mode != self.control_mode:
            raise ValueError(f"ScriptedExpert emits {self.control_mode} actions; env uses {base.control_mode!r}")
        self.env = env

    def start_keyframe(self) -> Keyframe:
        """Where the chunk starts: the TCP as it is now."""
        base: Any = self.env.unwrapped  # a ManiSkill BaseEnv
        tcp = base.agent.tcp.pose
        w, x, y, z = tcp.q[0].cpu().numpy()
        # For R = Rz(yaw) Rx(pi), the TCP x axis is (cos yaw, sin yaw, 0).
        yaw = math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))
        x, y, z = (float(v) for v in tcp.p[0].cpu().numpy())
        return Keyframe((x, y, z), float(yaw), GRIPPER_OPEN)

    def plan(self, target_actor=None, target_shape: str | None = None) -> list[Keyframe]:
        """Keyframes for the current task; ``target_actor`` overrides which object is handled."""
        base: Any = self.env.unwrapped
        task = base.task_spec()
        actor = target_actor if target_actor is not None else task.target_actor
        shape = target_shape if target_shape is not None else task.target.shape
        xyz = actor.pose.p[0].cpu().numpy()
        return plan_keyframes(task.family, xyz, grasp_yaw(actor, shape), task.destination)

    def propose(self, obs: Any = None, feedback: dict[str, Any] | None = None) -> Chunk:
        """The expert chunk for the current state; ``obs`` and ``feedback`` are ignored."""
        return keyframes_to_chunk(self.start_keyframe(), self.plan(), "expert", {})


def shift(kf: Keyframe, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0) -> Keyframe:
    """Copy of ``kf`` moved by (dx, dy, dz) metres."""
    return replace(kf, pos=(kf.pos[0] + dx, kf.pos[1] + dy, kf.pos[2] + dz))
