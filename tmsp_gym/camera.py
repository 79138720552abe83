"""Camera pose randomization: the base camera moved per scene, seeded by the scene seed.

The camera turns about the point on the table it looks at (yaw about the vertical, pitch up or down
in elevation), so the workspace stays in view, and is then translated. Each magnitude is drawn
uniformly in a ``[low, high]`` range with a random sign (the shift: its length in the range, its
direction uniform), so a band just outside a training range is one more ``CameraJitter``:

    train    = CameraJitter(yaw_deg=(0, 15), pitch_deg=(0, 15), shift_m=(0, 0.10))
    held_out = CameraJitter(yaw_deg=(15, 20), pitch_deg=(15, 20), shift_m=(0.10, 0.13))

``jitter_camera`` moves the sensor of a reset env; ``render_frame`` then returns that camera's frame
and extrinsics (CPU simulation: the GPU one caches camera poses).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import sapien
from mani_skill.utils import sapien_utils

Range = tuple[float, float]
# The camera's draws use their own stream of the scene seed, so the generator the collector seeds
# with the scene seed alone (the policies') draws the same numbers with and without jitter.
CAMERA_STREAM = 7
MAX_YAW_DEG = 180.0


@dataclass(frozen=True)
class CameraJitter:
    """Ranges of the magnitudes drawn per scene: yaw and pitch in degrees about the camera's look-at
    point on the table, shift in metres (the translation's length). ``(0, 0)`` keeps that one fixed."""

    yaw_deg: Range = (0.0, 0.0)
    pitch_deg: Range = (0.0, 0.0)  # positive: the camera looks more steeply down
    shift_m: Range = (0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("yaw_deg", "pitch_deg", "shift_m"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != 2 or not all(math.isfinite(v) for v in value) or not 0 <= value[0] <= value[1]:
                raise ValueError(f"{name} must be (low, high) with 0 <= low <= high, got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)
        if self.yaw_deg[1] > MAX_YAW_DEG:
            raise ValueError(f"yaw_deg must not exceed {MAX_YAW_DEG:g} degrees, got {self.yaw_deg!r}")

    @classmethod
    def parse(cls, text: str) -> CameraJitter:
        """From ``YAW,PITCH,SHIFT``, each ``HIGH`` (magnitudes in [0, HIGH]) or ``LOW:HIGH``:
        ``15,15,0.10`` (the training range) or ``15:20,15:20,0.10:0.13`` (a band just outside it)."""
        parts = text.split(",")
        try:
            if len(parts) != 3:
                raise ValueError
            ranges = [tuple(float(v) for v in p.split(":")) if ":" in p else (0.0, float(p)) for p in parts]
        except ValueError:
            raise ValueError(f"camera jitter must be YAW,PITCH,SHIFT (degrees, degrees, metres), each HIGH "
                             f"or LOW:HIGH, e.g. 15,15,0.10 or 15:20,15:20,0.10:0.13; got {text!r}") from None
        return cls(*ranges)  # type: ignore[arg-type]  # __post_init__ checks each is a pair


@dataclass(frozen=True)
class CameraOffset:
    """One scene's draw: yaw and pitch in degrees, shift (3,) in metres (world frame)."""

    yaw_deg: float
    pitch_deg: float
    shift_m: tuple[float, float, float]


def draw_offset(jitter: CameraJitter, scene_seed: int) -> CameraOffset:
    """The camera offset of scene ``scene_seed``: each magnitude uniform in its range, with a random sign;
    the shift's direction uniform on the sphere."""
    rng = np.random.default_rng([scene_seed, CAMERA_STREAM])

    def signed(bounds: Range) -> float:
        return float(rng.choice((-1.0, 1.0)) * rng.uniform(*bounds))

    yaw, pitch = signed(jitter.yaw_deg), signed(jitter.pitch_deg)
    direction = rng.normal(size=3)
    shift = abs(signed(jitter.shift_m)) * direction / np.linalg.norm(direction)
    return CameraOffset(yaw, pitch, (float(shift[0]), float(shift[1]), float(shift[2])))


def look_at_point(pose: sapien.Pose) -> np.ndarray:
    """(3,) where the camera's optical axis (SAPIEN cameras look along their x axis) meets the table
    plane z = 0; raises ValueError for a camera that does not look down."""
    eye = np.asarray(pose.p, dtype=np.float64)
    forward = np.asarray(pose.to_transformation_matrix(), dtype=np.float64)[:3, 0]
    if forward[2] >= 0 or eye[2] <= 0:
        raise ValueError(f"the camera at {eye.round(3).tolist()} looking along {forward.round(3).tolist()} "
                         "does not look down at the table, so it has no look-at point to turn about")
    return eye - eye[2] / forward[2] * forward


def offset_pose(pose: sapien.Pose, offset: CameraOffset) -> sapien.Pose:
    """``pose`` turned about its look-at point by the offset's yaw (about the vertical) and pitch (in
    elevation), then translated by its shift; it looks at the shifted look-at point, with no roll."""
    target = look_at_point(pose)
    arm = np.asarray(pose.p, dtype=np.float64) - target
    radius = float(np.linalg.norm(arm))
    azimuth = math.atan2(arm[1], arm[0]) + math.radians(offset.yaw_deg)
    elevation = math.asin(arm[2] / radius) + math.radians(offset.pitch_deg)
    if not 0 < elevation < math.pi / 2:
        raise ValueError(f"pitch {offset.pitch_deg:.1f} deg takes the camera to {math.degrees(elevation):.1f} deg "
                         "elevation; it must stay above the table and short of straight down (0 to 90)")
    eye = target + radius * np.array([math.cos(elevation) * math.cos(azimuth),
                                      math.cos(elevation) * math.sin(azimuth), math.sin(elevation)])
    shift = np.asarray(offset.shift_m)
    return sapien_utils.look_at(eye + shift, target + shift).sp


def jitter_camera(env, jitter: CameraJitter, scene_seed: int, sensor: str = "base_camera") -> CameraOffset:
    """Move camera ``sensor`` of a reset single env to its configured pose offset by scene
    ``scene_seed``'s draw (set on every scene: the sim keeps a camera pose across resets); returns the draw.

    Works on any env whose ``sensor`` is a fixed (not mounted) camera looking down at the table."""
    base = env.unwrapped
    if base.gpu_sim_enabled:
        raise ValueError("camera jitter needs the CPU simulation (the GPU one caches camera poses)")
    if sensor not in base._sensors:
        raise ValueError(f"{type(base).__name__} has no camera {sensor!r} to jitter; its sensors: {sorted(base._sensors)}")
    camera = base._sensors[sensor]
    if camera.entity is not None:  # a camera on a robot link or an actor moves with it
        raise ValueError(f"camera {sensor!r} is mounted on {camera.entity}; jitter moves fixed cameras only")
    offset = draw_offset(jitter, scene_seed)
    camera.camera.set_local_pose(offset_pose(camera.config.pose.sp, offset))
    return offset

