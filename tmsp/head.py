"""The grounding head: corrects the TMSP logit with where the trajectory goes relative to where the
words point.

The transformer reads "where is the blue pad" and "does the release point land on it" from a few
thousand labelled chunks, and misses it for a policy that takes the object to the wrong pad. The
locator (``tmsp.locator``) learns the first from many simulator-labelled scenes; this head measures
the second directly: pixel distances in the frame between the target (destination) the locator finds
and the points where the trajectory closes the gripper, opens it again, passes and ends, weighted by
the task family the locator reads from the instruction. A logistic regression over those distances
and the TMSP logit, fitted on labelled chunks (``scripts/fit_head.py``), gives the final logit.

The same chunk is worth less after a failed execution (the object knocked aside, the arm mid-way):
the head keeps two sets of weights, one for chunks that start at the arm's rest pose (the first
attempt after a reset) and one for chunks that start displaced from it (after an execution). Inputs
are clipped to the range the head was fitted on, so a scene unlike any seen cannot drive it to a
certainty it never learned.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from tmsp.features import project_to_camera, resample_trajectory
from tmsp.locator import FAMILIES, GroundingLocator, map_positions

GEOMETRY = ("grasp_target", "no_grasp", "release_dest", "no_release", "final_dest", "path_target", "final_target")
PATH_POINTS = 32  # the path is resampled to this many points for its closest approach to the target
# A chunk starting farther than this from the rest pose uses the displaced weights. From a reset the
# start lies within 6 cm of it (99th percentile 5.5-5.9 cm); after a failed execution 95 % lie beyond.
DISPLACED_M = 0.06
STATES = ("rest", "displaced")
HEAD_VERSION = 2
Vector = Sequence[float] | np.ndarray


def chunk_feature_names() -> list[str]:
    """Names of one chunk's measurements (``head_features``), before the state split."""
    names = ["tmsp_logit", *(f"p_{f}" for f in FAMILIES), "target_mass", "dest_mass"]
    return names + [f"{f}:{g}" for f in FAMILIES for g in ("tmsp_logit", *GEOMETRY)]


def feature_names() -> list[str]:
    """Names of the head's inputs, in order: every measurement once per start state, and the state."""
    return [f"{state}:{name}" for state in STATES for name in chunk_feature_names()] + ["displaced"]


def start_displaced(traj: np.ndarray, rest: np.ndarray) -> bool:
    """Whether a (T, 8) trajectory starts more than DISPLACED_M from the rest TCP position ``rest``."""
    return bool(np.linalg.norm(np.asarray(traj[0, :3], np.float64) - rest) > DISPLACED_M)


def rest_position(trajectories: Sequence[np.ndarray]) -> np.ndarray:
    """The rest TCP position (3,): the median start of trajectories proposed right after a reset."""
    if not len(trajectories):
        raise ValueError("need at least one trajectory proposed after a reset to find the rest pose")
    return np.median(np.stack([np.asarray(t[0, :3], np.float64) for t in trajectories]), axis=0)


def split_by_state(measurements: np.ndarray, displaced: bool) -> np.ndarray:
    """A chunk's head input (``feature_names``): its measurements in the slot of its start state."""
    zeros = np.zeros_like(measurements)
    pair = (zeros, measurements) if displaced else (measurements, zeros)
    return np.concatenate([*pair, [float(displaced)]])


def grasp_release_steps(planned: np.ndarray, closed_below: float = 0.5) -> tuple[int | None, int | None]:
    """The step at which a planned (T, 8) trajectory first closes its gripper (channel 7 below
    ``closed_below`` of its first value) and the first step after it at which it opens again; None
    for a grasp that never happens (or a gripper that starts closed), and for a release that does not."""
    grip = planned[:, 7]
    if grip[0] <= 0:
        return None, None
    closed = np.flatnonzero(grip < closed_below * grip[0])
    if not len(closed):
        return None, None
    opened = np.flatnonzero(grip[closed[0]:] >= closed_below * grip[0])
    return int(closed[0]), int(closed[0] + opened[0]) if len(opened) else None


def trajectory_points(traj: np.ndarray, camera: tuple[np.ndarray, np.ndarray, int]) -> dict[str, np.ndarray]:
    """Where a (T, 8) trajectory acts, in pixels of the frame: ``grasp`` (the TCP where the gripper
    closes; NaN if it never does), ``release`` and ``final`` (the table point under the TCP where it
    opens again and at the end: a placed or pushed object rests there; NaN for no release) and
    ``path`` (PATH_POINTS table points under the whole path)."""
    k, e, size = camera
    xyz = np.asarray(traj[:, :3], dtype=np.float64)
    table = xyz.copy()
    table[:, 2] = 0.0  # the table's surface

    def pixels(points: np.ndarray) -> np.ndarray:
        return project_to_camera(points, k, e, size)[:, :2] * size

    grasp, release = grasp_release_steps(traj)
    nan = np.full(2, np.nan)
    return dict(grasp=pixels(xyz[grasp : grasp + 1])[0] if grasp is not None else nan,
                release=pixels(table[release : release + 1])[0] if release is not None else nan,
                final=pixels(table[-1:])[0],
                path=pixels(resample_trajectory(table, PATH_POINTS)))


def geometry_features(points: dict[str, np.ndarray], target: np.ndarray, dest: np.ndarray) -> np.ndarray:
    """(len(GEOMETRY),) log1p pixel distances between the trajectory's points and the located target
    and destination (pixels); a missing grasp or release gives distance 0 and its flag 1."""

    def dist(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.log1p(np.linalg.norm(a - b)))

    has_grasp, has_release = np.isfinite(points["grasp"]).all(), np.isfinite(points["release"]).all()
    path_target = float(np.log1p(np.linalg.norm(points["path"] - target, axis=1).min()))
    return np.array([
        dist(points["grasp"], target) if has_grasp else 0.0, 0.0 if has_grasp else 1.0,
        dist(points["release"], dest) if has_release else 0.0, 0.0 if has_release else 1.0,
        dist(points["final"], dest), path_target, dist(points["final"], target),
    ])


def head_features(tmsp_logit: float, family_p: np.ndarray, target_mass: float, dest_mass: float,
                  geometry: np.ndarray) -> np.ndarray:
    """One chunk's measurements (``chunk_feature_names``): the TMSP logit and the geometry counted once
    per family, weighted by that family's probability, so each family gets its own weights."""
    per_family = np.outer(family_p, np.concatenate([[tmsp_logit], geometry])).ravel()
    return np.concatenate([[tmsp_logit], family_p, [target_mass, dest_mass], per_family])


class GroundingHead:
    """A locator plus a logistic regression over ``feature_names`` (standardised inputs, clipped to
    [low, high], the range it was fitted on). ``rest`` is the TCP position (3,) chunks start from
    after a reset."""

    def __init__(self, locator: GroundingLocator, weights: Vector, bias: float, mean: Vector, std: Vector,
                 rest: Vector, low: Vector, high: Vector):
        n = len(feature_names())
        lengths = [len(v) for v in (weights, mean, std, low, high)]
        if set(lengths) != {n}:
            raise ValueError(f"head weights, mean, std, low and high must have {n} entries each, got {lengths}")
        if min(std) <= 0:
            raise ValueError(f"head std entries must be > 0, got min {min(std)}")
        if np.any(np.asarray(low) > np.asarray(high)):
            raise ValueError("head low must be <= high everywhere")
        if np.shape(rest) != (3,) or not np.isfinite(rest).all():
            raise ValueError(f"head rest must be a finite TCP position (x, y, z), got {rest!r}")
        self.locator = locator.eval()
        self.weights, self.bias = np.asarray(weights, np.float64), float(bias)
        self.mean, self.std = np.asarray(mean, np.float64), np.asarray(std, np.float64)
        self.low, self.high = np.asarray(low, np.float64), np.asarray(high, np.float64)
        self.rest = np.asarray(rest, np.float64)

    @torch.no_grad()
    def features(self, tmsp_logits: np.ndarray, inputs: dict[str, torch.Tensor], trajectories: list[np.ndarray],
                 cameras: list[tuple[np.ndarray, np.ndarray, int]],
                 start_inputs: dict[str, torch.Tensor] | None = None) -> np.ndarray:
        """(B, n_features) for a batch: the TMSP logits (B,), the model inputs (frozen image and text
        features), the validated trajectories and the (K, E, image size) cameras. ``start_inputs``:
        the same inputs of each episode's first frame, seen by the same camera, where the destination
        is read instead (it does not move, and the arm may hide it later); None: the frame's own."""
        maps, family = self.locator(inputs)
        uv, mass = map_positions(maps)  # (B, 2, 2), (B, 2)
        if start_inputs is not None:
            start_uv, start_mass = map_positions(self.locator(start_inputs)[0])
            uv[:, 1], mass[:, 1] = start_uv[:, 1], start_mass[:, 1]
        family_p = torch.softmax(family, -1).cpu().numpy()
        uv, mass = uv.cpu(), mass.cpu()  # read as numpy below
        rows = []
        for i, traj in enumerate(trajectories):
            size = cameras[i][2]
            target, dest = uv[i, 0].numpy() * size, uv[i, 1].numpy() * size
            geometry = geometry_features(trajectory_points(traj, cameras[i]), target, dest)
            measured = head_features(float(tmsp_logits[i]), family_p[i], float(mass[i, 0]), float(mass[i, 1]), geometry)
            rows.append(split_by_state(measured, start_displaced(traj, self.rest)))
        return np.stack(rows)

    def logits(self, features: np.ndarray) -> np.ndarray:
        """(B,) final logits of (B, n_features) inputs."""
        clipped = np.clip(features, self.low, self.high)
        return ((clipped - self.mean) / self.std) @ self.weights + self.bias

    def to_json(self) -> dict[str, Any]:
        """The linear part as plain JSON (the locator is saved beside it)."""
        return dict(format_version=HEAD_VERSION, format="tmsp-grounding-head", locator="locator", features=feature_names(),
                    weights=self.weights.tolist(), bias=self.bias, mean=self.mean.tolist(), std=self.std.tolist(),
                    low=self.low.tolist(), high=self.high.tolist(), rest=self.rest.tolist(), displaced_m=DISPLACED_M)

    @classmethod
    def from_json(cls, locator: GroundingLocator, meta: dict[str, Any]) -> GroundingHead:
        """Inverse of ``to_json``; refuses a head fitted on other inputs than this code computes."""
        if meta.get("features") != feature_names() or meta.get("displaced_m") != DISPLACED_M:
            raise ValueError(f"head features {meta.get('features')} (displaced beyond {meta.get('displaced_m')} m) differ "
                             f"from this code's {feature_names()} (beyond {DISPLACED_M} m)")
        return cls(locator, meta["weights"], meta["bias"], meta["mean"], meta["std"], meta["rest"], meta["low"], meta["high"])


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = 1.0, iterations: int = 50) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """L2-regularised logistic regression by Newton's method on standardised inputs:
    (weights, bias, mean, std). ``l2`` is the penalty on the weights (not the bias)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.ndim != 2 or len(x) != len(y) or len(x) < 2:
        raise ValueError(f"expected x (N, F) and y (N,) with N >= 2, got {x.shape} and {y.shape}")
    mean, std = x.mean(0), x.std(0)
    std[std < 1e-8] = 1.0  # a constant input keeps weight 0 under the penalty
    z = np.hstack([(x - mean) / std, np.ones((len(x), 1))])
    w = np.zeros(z.shape[1])
    penalty = np.full(z.shape[1], l2)
    penalty[-1] = 0.0
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-(z @ w)))
        grad = z.T @ (p - y) + penalty * w
        hess = (z * (p * (1 - p))[:, None]).T @ z + np.diag(penalty + 1e-9)
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    return w[:-1], float(w[-1]), mean, std


def chunk_measurements(x: np.ndarray) -> np.ndarray:
    """(N, ``chunk_feature_names``) from head inputs (N, ``feature_names``): each chunk's measurements,
    whichever state slot holds them (the other is zero)."""
    k = len(chunk_feature_names())
    return x[:, :k] + x[:, k : 2 * k]


def one_state_head(x: np.ndarray, y: np.ndarray, l2: float) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """Fit one set of weights for both start states on head inputs ``x`` (N, ``feature_names``):
    (weights, bias, mean, std) in that layout, each state's slot with the same weights. For fit data
    with too few chunks after an execution to weigh them apart."""
    w, b, mean, std = fit_logistic(chunk_measurements(x), y, l2=l2)
    per_unit = w / std
    n = len(feature_names())
    return np.concatenate([per_unit, per_unit, [0.0]]), float(b - per_unit @ mean), np.zeros(n), np.ones(n)


def split_features(predictor, ds) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(head inputs (N, F), labels (N,), the members' logits (N,)) of a ``TMSPDataset`` split,
    scored scene by scene through ``predictor.score_parts`` (the product path); the predictor needs a
    head (its locator computes the inputs; the weights are not used)."""
    xs: list[np.ndarray] = []
    ys: list[float] = []
    zs: list[np.ndarray] = []
    for scene in ds.scenes:
        trajs = [s.planned for s in scene.samples]
        z, x = predictor.score_parts(np.stack([scene.frame] * len(trajs)), [scene.instruction] * len(trajs), trajs,
                                     cameras=[(scene.intrinsics, scene.extrinsics)] * len(trajs))
        xs.append(x)
        zs.append(z)
        ys.extend(float(s.label) for s in scene.samples)
    n = len(feature_names())
    return (np.concatenate(xs) if xs else np.zeros((0, n)), np.array(ys), np.concatenate(zs) if zs else np.zeros(0))


def choose_l2(x: np.ndarray, y: np.ndarray, candidates: Sequence[float] = (0.1, 1.0, 10.0, 100.0), folds: int = 5,
              seed: int = 0) -> tuple[float, dict[float, float]]:
    """The penalty with the best mean held-out AUROC over ``folds`` random folds, and each one's."""
    from tmsp.metrics import auroc

    fold = np.random.default_rng(seed).permutation(len(y)) % folds
    scores = {}
    for l2 in candidates:
        held_out = []
        for k in range(folds):
            w, b, mean, std = fit_logistic(x[fold != k], y[fold != k], l2=l2)
            held_out.append(auroc(((x[fold == k] - mean) / std) @ w + b, y[fold == k]))
        scores[l2] = float(np.mean(held_out))
    return max(scores, key=lambda k: scores[k]), scores
