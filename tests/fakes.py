"""A fake chunk env, adapter and predictor for the safety filter's unit tests.

The task is accomplished once an executed action has its first channel above 0.5; the fake
predictor scores a chunk by its largest first-channel value (clipped to [0, 1]), so a test writes
the probability it wants into the chunk. ``FakeBatchedEnv`` speaks torch, as ManiSkill's batched envs do.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch


def would_succeed(actions: np.ndarray) -> bool:
    return bool((np.asarray(actions)[:, 0] > 0.5).any())


def fake_frame(size: int = 8) -> np.ndarray:
    """A (size, size, 3) uint8 frame that is not blank (the filters refuse frames of one colour)."""
    return (np.arange(size * size * 3) % 251).astype(np.uint8).reshape(size, size, 3)


def chunk(p: float, length: int = 5) -> np.ndarray:
    """A chunk the fake predictor scores ``p``."""
    out = np.zeros((length, 2), np.float32)
    out[:, 0] = p
    return out


class FakeChunkEnv(gym.Env):
    """obs = (steps so far, last action[0], success); step echoes the action into info."""

    metadata = {"render_modes": []}

    def __init__(self, max_steps: int = 200):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.max_steps = max_steps
        self.steps, self.success = 0, False
        self.sticky = True  # False: success is this step's action only (an object dropped again)
        self.terminate_on_success = False  # True: terminated while successful, as ManiSkill's tasks

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.steps, self.success = 0, False
        return self._obs(0.0), {"success": False}

    def _obs(self, a0: float) -> np.ndarray:
        return np.array([self.steps, a0, float(self.success)], dtype=np.float32)

    def step(self, action):
        self.steps += 1
        self.success = (self.success and self.sticky) or float(action[0]) > 0.5
        info = {"success": self.success, "echo": np.asarray(action).copy()}
        terminated = self.success and self.terminate_on_success
        return self._obs(float(action[0])), float(self.success), terminated, self.steps >= self.max_steps, info


def fake_camera(focal: float = 100.0, x: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(intrinsics (3, 3), extrinsics (3, 4)): ``focal`` in pixels, the camera ``x`` metres along its axis."""
    k = np.array([[focal, 0.0, 4.0], [0.0, focal, 4.0], [0.0, 0.0, 1.0]])
    e = np.eye(3, 4)
    e[0, 3] = x
    return k, e


class FakeAdapter:
    """A fixed frame, camera and instruction (``frame=`` / ``camera=`` (K, E) / ``instruction=``
    replace them, for bad-input and camera tests; no camera by default); the trajectory is the
    chunk padded to 8 channels."""

    can_audit = True

    def __init__(self, env=None, frame=None, instruction="do the thing", camera=None):
        self.audits = 0
        self.frames = 0
        self._frame = fake_frame() if frame is None else frame
        self._camera = camera
        self._instruction = instruction

    def frame(self):
        self.frames += 1
        return self._frame

    def camera(self):
        return self._camera

    def instruction(self):
        return self._instruction

    def trajectory(self, actions):
        traj = np.zeros((len(actions), 8), np.float32)
        traj[:, : actions.shape[1]] = actions
        return traj

    def audit(self, actions):
        self.audits += 1
        return would_succeed(actions)


class FakePredictor:
    """A ``tmsp_gym.protocol.SuccessPredictor`` that reads no start frame (it records what it was
    given). ``fail``: "raise", or an output that is not (B,) probabilities: "nan", "inf", "logits"
    (values outside [0, 1]), "shape" (one value too few); ``fail_after`` calls succeed first."""

    threshold = 0.5
    raise_per_failure = 0.0
    image_size: int | None = None
    reads_start_frames = False

    def __init__(self, fail: str | None = None, fail_after: int = 0):
        self.calls: list[int] = []
        self.given_start_images: list = []
        self.fail, self.fail_after = fail, fail_after

    def predict_proba(self, images, instructions, trajectories, *, cameras=None, start_images=None):
        assert len(images) == len(instructions) == len(trajectories)
        self.calls.append(len(trajectories))
        self.given_start_images.append(start_images)
        p = np.array([np.clip(np.max(t[:, 0]), 0.0, 1.0) for t in trajectories])
        if self.fail is None or len(self.calls) <= self.fail_after:
            return p
        if self.fail == "raise":
            raise RuntimeError("model exploded")
        bad = dict(nan=np.full_like(p, np.nan), inf=np.full_like(p, np.inf), logits=p * 10 - 5, shape=p[:-1])
        return bad[self.fail]


class StartFramePredictor(FakePredictor):
    """A FakePredictor that reads ``start_images`` as a grounding head would, and records them."""

    reads_start_frames = True

    def __init__(self):
        super().__init__()
        self.starts: list[np.ndarray] = []

    def predict_proba(self, images, instructions, trajectories, *, cameras=None, start_images=None):
        assert start_images is not None and np.shape(start_images) == np.shape(images)
        self.starts.append(np.asarray(start_images).copy())
        return super().predict_proba(images, instructions, trajectories, cameras=cameras)


class ScriptedProposer:
    """Proposes the given chunks in order (a replanning policy under test's control)."""

    def __init__(self, chunks):
        self.chunks = list(chunks)
        self.feedback = []

    def propose(self, obs, feedback=None):
        self.feedback.append(feedback)
        return self.chunks.pop(0)


class FakeBatchedEnv(gym.Env):
    """N sub-envs stepping together, in torch like ManiSkill's batched envs; each records the actions it received."""

    reconfiguration_freq = 0  # as ManiSkill's: ManiSkillVectorEnv reads it
    device = torch.device("cpu")

    def __init__(self, num_envs: int = 3):
        self.metadata = {"render_modes": []}  # its own: ManiSkillVectorEnv updates the env's metadata in place
        self.num_envs = num_envs
        self.success = torch.zeros(num_envs, dtype=torch.bool)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (num_envs, 2), np.float32)
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (num_envs, 1), np.float32)
        self.received: list[np.ndarray] = []
        self.resets: list = []
        self.sticky = True  # False: success is the current action's only (an object dropped again)

    def reset(self, *, seed=None, options=None):
        env_idx = None if options is None else options.get("env_idx")
        self.resets.append(None if env_idx is None else torch.as_tensor(env_idx).tolist())
        if env_idx is None:
            self.received = []
            self.success[:] = False
        else:
            self.success[torch.as_tensor(env_idx)] = False
        return torch.zeros((self.num_envs, 1)), {"success": self.success.clone(), "reset": True}

    def step(self, action):
        assert isinstance(action, torch.Tensor) and action.device == self.device
        action = action.cpu().numpy()
        self.received.append(action.copy())
        obs = torch.full((self.num_envs, 1), float(len(self.received)))
        done = torch.as_tensor(action[:, 1] > 0.9)  # a sub-env terminates when its action[1] is high
        self.success = (self.success & self.sticky) | torch.as_tensor(action[:, 0] > 0.5)  # ... succeeds once its action[0] is
        truncated = torch.zeros(self.num_envs, dtype=torch.bool)
        return obs, torch.ones(self.num_envs), done, truncated, {"success": self.success.clone()}


class FakeBatchedAdapter:
    """``frames=`` (N, H, W, 3) / ``instructions=`` (N strings) / ``cameras=`` (N (K, E) or None) /
    ``steps_left=`` (N,) replace the defaults (no cameras, no time limit)."""

    def __init__(self, num_envs: int, frames=None, instructions=None, steps_left=None, cameras=None):
        self.num_envs = num_envs
        self._steps_left = steps_left
        self._frames = np.stack([fake_frame()] * num_envs) if frames is None else frames
        self._instructions = ["do the thing"] * num_envs if instructions is None else instructions
        self._cameras = [None] * num_envs if cameras is None else list(cameras)

    def frames(self):
        return self._frames

    def cameras(self):
        return list(self._cameras)

    def instructions(self):
        return list(self._instructions)

    def trajectory(self, actions, env_index):
        return FakeAdapter().trajectory(actions)

    def hold_actions(self):
        return np.full((self.num_envs, 2), -0.5, np.float32)

    def steps_left(self):
        return None if self._steps_left is None else np.asarray(self._steps_left)
