"""The grounding head: corrects the TMSP logit with where the trajectory goes relative to where the
words point.

The transformer reads "where is the blue pad" and "does the release point land on it" from a few
thousand labelled chunks, and misses it for a policy that takes the object to the wrong pad. The
locator (``tmsp.locator``) learns the first from many simulator-labelled scenes; this head measures
the second directly: pixel distances in the frame between the target (destination) the locator finds
and the points where the trajectory closes the gripper, opens it again, passes and ends, weighted by
the task family the locator reads from the instruction. A logistic regression over those distances
and the TMSP logit, fitted on labelled chunks (``scripts/fit_head.py``), gives the final logit.

A chunk that starts displaced from the arm's rest pose (after a failed execution, the object knocked
aside) is measured the same way and weighed by the same weights; its inputs are clipped to the range
the chunks of its own start state spanned in the fit (the rest pose and after an execution give
different ranges), so a scene unlike any seen cannot drive the head to a certainty it never learned.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from sklearn.linear_model import LogisticRegression
from sklearn.model_selection import GridSearchCV, StratifiedKFold
from sklearn.pipeline import Pipeline, make_pipeline
from sklearn.preprocessing import StandardScaler

from tmsp.features import project_to_camera, resample_trajectory
from tmsp.locator import FAMILIES, GroundingLocator, map_positions

GEOMETRY = ("grasp_target", "no_grasp", "release_dest", "no_release", "final_dest", "path_target", "final_target",
            "end_dest")
PATH_POINTS = 32  # the path is resampled to this many points for its closest approach to the target
# A chunk starting farther than this from the rest pose is clipped to the displaced range. From a reset
# the start lies within 6 cm of it (99th percentile 5.5-5.9 cm); after a failed execution 95 % beyond.
DISPLACED_M = 0.06
START_STATES = ("rest", "displaced")  # row 0 and row 1 of the head's clip ranges
HEAD_VERSION = 4
Vector = Sequence[float] | np.ndarray


def feature_names() -> list[str]:
    """Names of one chunk's measurements (``head_features``): the head's weighted inputs, in order.
    The head's input rows (``GroundingHead.features``) carry the start state (0 rest, 1 displaced) after them."""
    names = ["tmsp_logit", *(f"p_{f}" for f in FAMILIES), "target_mass", "dest_mass"]
    return names + [f"{f}:{g}" for f in FAMILIES for g in ("tmsp_logit", *GEOMETRY)]


def start_displaced(traj: np.ndarray, rest: np.ndarray) -> bool:
    """Whether a (T, 8) trajectory starts more than DISPLACED_M from the rest TCP position ``rest``."""
    return bool(np.linalg.norm(np.asarray(traj[0, :3], np.float64) - rest) > DISPLACED_M)


def rest_position(trajectories: Sequence[np.ndarray]) -> np.ndarray:
    """The rest TCP position (3,): the median start of trajectories proposed right after a reset."""
    if not len(trajectories):
        raise ValueError("need at least one trajectory proposed after a reset to find the rest pose")
    return np.median(np.stack([np.asarray(t[0, :3], np.float64) for t in trajectories]), axis=0)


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
    opens again and at the end: a placed or pushed object rests there; NaN for no release), ``end``
    (the TCP itself at the end: where a held object is) and ``path`` (PATH_POINTS table points under
    the whole path)."""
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
                final=pixels(table[-1:])[0], end=pixels(xyz[-1:])[0],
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
        dist(points["final"], dest), path_target, dist(points["final"], target), dist(points["end"], dest),
    ])


def head_features(tmsp_logit: float, family_p: np.ndarray, target_mass: float, dest_mass: float,
                  geometry: np.ndarray) -> np.ndarray:
    """One chunk's measurements (``feature_names``): the TMSP logit and the geometry counted once
    per family, weighted by that family's probability, so each family gets its own weights."""
    per_family = np.outer(family_p, np.concatenate([[tmsp_logit], geometry])).ravel()
    return np.concatenate([[tmsp_logit], family_p, [target_mass, dest_mass], per_family])


class GroundingHead:
    """A locator plus a logistic regression over ``feature_names`` in raw units (``weights`` (F,),
    ``bias``). ``low`` and ``high`` (2, F): the range each input is clipped to, row 0 for chunks that
    start at the rest pose, row 1 for chunks displaced from it (``START_STATES``). ``rest`` is the TCP
    position (3,) chunks start from after a reset."""

    def __init__(self, locator: GroundingLocator, weights: Vector, bias: float, low: np.ndarray, high: np.ndarray,
                 rest: Vector):
        n = len(feature_names())
        if np.shape(weights) != (n,):
            raise ValueError(f"head weights must have {n} entries, got shape {np.shape(weights)}")
        if np.shape(low) != (len(START_STATES), n) or np.shape(high) != (len(START_STATES), n):
            raise ValueError(f"head low and high must be ({len(START_STATES)}, {n}), got {np.shape(low)} and {np.shape(high)}")
        if np.any(np.asarray(low) > np.asarray(high)):
            raise ValueError("head low must be <= high everywhere")
        if np.shape(rest) != (3,) or not np.isfinite(rest).all():
            raise ValueError(f"head rest must be a finite TCP position (x, y, z), got {rest!r}")
        self.locator = locator.eval()
        self.weights, self.bias = np.asarray(weights, np.float64), float(bias)
        self.low, self.high = np.asarray(low, np.float64), np.asarray(high, np.float64)
        self.rest = np.asarray(rest, np.float64)

    @torch.no_grad()
    def features(self, tmsp_logits: np.ndarray, inputs: dict[str, torch.Tensor], trajectories: list[np.ndarray],
                 cameras: list[tuple[np.ndarray, np.ndarray, int]],
                 start_inputs: dict[str, torch.Tensor] | None = None) -> np.ndarray:
        """(B, F + 1) for a batch: each chunk's measurements (``feature_names``) and its start state
        (1: displaced from the rest pose), from the TMSP logits (B,), the model inputs (frozen image
        and text features), the validated trajectories and the (K, E, image size) cameras.
        ``start_inputs``: the same inputs of each episode's first frame, seen by the same camera, where
        the destination is read instead (it does not move, and the arm may hide it later); None: the
        frame's own."""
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
            rows.append(np.append(measured, float(start_displaced(traj, self.rest))))
        return np.stack(rows)

    def logits(self, features: np.ndarray) -> np.ndarray:
        """(B,) final logits of (B, F + 1) inputs (``features``)."""
        state = features[:, -1].astype(np.int64)
        clipped = np.clip(features[:, :-1], self.low[state], self.high[state])
        return clipped @ self.weights + self.bias

    def to_json(self) -> dict[str, Any]:
        """The linear part as plain JSON (the locator is saved beside it)."""
        return dict(format_version=HEAD_VERSION, format="tmsp-grounding-head", locator="locator", features=feature_names(),
                    weights=self.weights.tolist(), bias=self.bias,
                    low={s: self.low[i].tolist() for i, s in enumerate(START_STATES)},
                    high={s: self.high[i].tolist() for i, s in enumerate(START_STATES)},
                    rest=self.rest.tolist(), displaced_m=DISPLACED_M)

    @classmethod
    def from_json(cls, locator: GroundingLocator, meta: dict[str, Any]) -> GroundingHead:
        """Inverse of ``to_json``; refuses another format version and a head fitted on other inputs
        than this code computes."""
        if meta.get("format_version") != HEAD_VERSION:
            raise ValueError(f"grounding head format {meta.get('format_version')!r} is not supported (this code reads "
                             f"{HEAD_VERSION}): fit the head again with scripts/fit_head.py")
        if meta.get("features") != feature_names() or meta.get("displaced_m") != DISPLACED_M:
            raise ValueError(f"head features {meta.get('features')} (displaced beyond {meta.get('displaced_m')} m) differ "
                             f"from this code's {feature_names()} (beyond {DISPLACED_M} m)")
        lacking = [k for k in ("weights", "bias", "rest") if k not in meta]
        lacking += [f"{bound}.{s}" for bound in ("low", "high") for s in START_STATES
                    if not isinstance(meta.get(bound), dict) or s not in meta[bound]]
        if lacking:
            raise ValueError(f"grounding head lacks {lacking}: fit the head again with scripts/fit_head.py")
        low = np.array([meta["low"][s] for s in START_STATES])
        high = np.array([meta["high"][s] for s in START_STATES])
        return cls(locator, meta["weights"], meta["bias"], low, high, meta["rest"])


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = 1.0) -> tuple[np.ndarray, float]:
    """L2-regularised logistic regression on standardised inputs, ``l2`` the penalty on the
    standardised weights (not the bias): (weights, bias) in the raw units of ``x``."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.ndim != 2 or len(x) != len(y) or len(x) < 2:
        raise ValueError(f"expected x (N, F) and y (N,) with N >= 2, got {x.shape} and {y.shape}")
    return _raw_units(_logistic_pipeline(l2).fit(x, y))


def _logistic_pipeline(l2: float) -> Pipeline:
    # sklearn minimises C * sum(log-loss) + ||w||^2 / 2, i.e. sum(log-loss) + l2 * ||w||^2 / 2 at C = 1 / l2.
    return make_pipeline(StandardScaler(), LogisticRegression(C=1.0 / l2, max_iter=10_000, tol=1e-10))


def _raw_units(pipeline: Pipeline) -> tuple[np.ndarray, float]:
    """(weights, bias) of a fitted ``_logistic_pipeline`` on unstandardised inputs."""
    scaler, model = pipeline[0], pipeline[-1]
    w = model.coef_[0] / scaler.scale_
    return w, float(model.intercept_[0] - w @ scaler.mean_)


def clip_ranges(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) (2, F) of head input rows ``x`` (N, F + 1): the range of each start state's chunks;
    a state without chunks gets the range of all of them."""
    m, state = x[:, :-1], x[:, -1].astype(np.int64)
    low, high = np.tile(m.min(0), (len(START_STATES), 1)), np.tile(m.max(0), (len(START_STATES), 1))
    for i in range(len(START_STATES)):
        if (state == i).any():
            low[i], high[i] = m[state == i].min(0), m[state == i].max(0)
    return low, high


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
    n = len(feature_names()) + 1
    return (np.concatenate(xs) if xs else np.zeros((0, n)), np.array(ys), np.concatenate(zs) if zs else np.zeros(0))


def choose_l2(x: np.ndarray, y: np.ndarray, candidates: Sequence[float] = (0.1, 1.0, 10.0, 100.0), folds: int = 5,
              seed: int = 0) -> tuple[float, dict[float, float]]:
    """The penalty with the best mean held-out AUROC over ``folds`` stratified folds (each keeps the
    success rate, so none lacks a class), and each one's."""
    search = GridSearchCV(_logistic_pipeline(1.0), {"logisticregression__C": [1.0 / l2 for l2 in candidates]},
                          scoring="roc_auc", cv=StratifiedKFold(folds, shuffle=True, random_state=seed), refit=False)
    search.fit(np.asarray(x, np.float64), np.asarray(y, np.float64))
    scores = {float(l2): float(s) for l2, s in zip(candidates, search.cv_results_["mean_test_score"])}
    return max(scores, key=lambda k: scores[k]), scores
