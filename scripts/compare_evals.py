"""Two predictors on the same samples: AUROC and accuracy of each, and the gain of the second, with
95 % bootstrap intervals that resample scenes (paired: both see the same resampled scenes).

    python scripts/compare_evals.py BASE.json NEW.json
    python scripts/compare_evals.py BASE.json NEW.json --per-env --json OUT.json
    python scripts/compare_evals.py BASE.json NEW.json --resample episode   # a decision log

BASE and NEW are files of ``scripts/evaluate_tmsp.py`` on the same data set and split. Each sample's
scene, task and episode are read from whichever file records them (older files do not); the labels
must be the same. --per-env repeats the figures per task. A decision log's scenes are decisions,
several to an episode: --resample episode draws whole episodes.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from tmsp.cli import make_parser, prepare_outputs, require_files, run_main, setup_logging

ACCURACY_THRESHOLD = 0.5


def load_predictions(path: str | Path) -> dict[str, Any]:
    """The ``predictions`` of an evaluate_tmsp file, with a clear error for any other file."""
    data = json.loads(Path(path).read_text())
    predictions = data.get("predictions") if isinstance(data, dict) else None
    if not isinstance(predictions, dict) or not {"p", "label"} <= set(predictions):
        raise ValueError(f"{path}: expected a file of scripts/evaluate_tmsp.py (predictions with p and label), "
                         f"found keys {sorted(data)[:8] if isinstance(data, dict) else type(data).__name__}")
    return predictions


@dataclass(frozen=True)
class PairedSamples:
    y: np.ndarray
    base: np.ndarray
    new: np.ndarray
    unit: np.ndarray  # what the bootstrap resamples: each sample's scene, or its episode
    env: np.ndarray | None  # None where neither file records each sample's task


def paired_samples(base: dict[str, Any], new: dict[str, Any], unit: str = "scene") -> PairedSamples:
    """Labels, base and new p, resampling units (``unit``: "scene" or "episode") and tasks of two
    predictions of the same samples."""
    if base["label"] != new["label"]:
        raise ValueError(f"the two files score different samples ({len(base['label'])} and {len(new['label'])} "
                         "labels, not the same): evaluate both on the same data set and split")
    units = new.get(unit) or base.get(unit)
    if units is None:
        raise ValueError(f"neither file records each sample's {unit}: evaluate NEW with this version of "
                         "scripts/evaluate_tmsp.py" + (" on a decision log" if unit == "episode" else ""))
    envs = new.get("env") or base.get("env")
    return PairedSamples(y=np.asarray(base["label"], dtype=bool), base=np.asarray(base["p"], dtype=float),
                         new=np.asarray(new["p"], dtype=float), unit=np.asarray(units),
                         env=None if envs is None else np.asarray(envs))


def comparison(y: np.ndarray, p_base: np.ndarray, p_new: np.ndarray, units: np.ndarray,
               n_boot: int = 2000) -> dict[str, Any]:
    """Per metric: each predictor's value and interval, and the gain (new - base) with its interval;
    the intervals resample ``units`` (each sample's scene or episode)."""
    from tmsp_gym.intervals import group_bootstrap_interval

    def figure(statistic: Callable[[np.ndarray], float | None]) -> dict[str, Any]:
        return {"value": statistic(np.arange(len(y))),
                "ci95": group_bootstrap_interval(statistic, units, n_boot=n_boot)}

    out: dict[str, Any] = {"n": int(len(y)), "units": int(len(np.unique(units)))}
    for key in ("auroc", "accuracy"):
        base, new = partial(_metric, key, y, p_base), partial(_metric, key, y, p_new)
        out[key] = {"base": figure(base), "new": figure(new), "gain": figure(partial(_gain, base, new))}
    return out


def _metric(key: str, y: np.ndarray, p: np.ndarray, rows: np.ndarray) -> float | None:
    """AUROC or accuracy (at ``ACCURACY_THRESHOLD``) of the samples ``rows`` (with repeats)."""
    from tmsp_gym.bench_intervals import auroc_weighted

    if key == "accuracy":
        return float(np.mean((p[rows] >= ACCURACY_THRESHOLD) == y[rows]))
    # By ranks, each sample weighted by how often it was drawn: fast enough for 2,000 resamples.
    return auroc_weighted(p, y, np.bincount(rows, minlength=len(y)).astype(float))


def _gain(base: Callable[[np.ndarray], float | None], new: Callable[[np.ndarray], float | None],
          rows: np.ndarray) -> float | None:
    a, b = base(rows), new(rows)
    return None if a is None or b is None else b - a


def _line(name: str, result: dict[str, Any]) -> str:
    def fmt(entry: dict[str, Any], signed: bool = False) -> str:
        if entry["value"] is None:
            return "n/a"
        sign = "+" if signed else ""
        ci = entry["ci95"]
        tail = f" [{ci[0]:{sign}.3f}, {ci[1]:{sign}.3f}]" if ci else ""
        return f"{entry['value']:{sign}.3f}{tail}"
    parts = [f"{name:<20} n={result['n']:<5}"]
    for key in ("auroc", "accuracy"):
        m = result[key]
        parts.append(f"{key} {fmt(m['base'])} -> {fmt(m['new'])}, gain {fmt(m['gain'], signed=True)}")
    return "  ".join(parts)


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("base", help="evaluate_tmsp file of the predictor compared against")
    p.add_argument("new", help="evaluate_tmsp file of the predictor whose gain is reported")
    p.add_argument("--per-env", action="store_true", help="also per task")
    p.add_argument("--resample", choices=("scene", "episode"), default="scene", help="what the intervals draw")
    p.add_argument("--json", default=None, help="where to write the figures")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    require_files([a.base, a.new], "an evaluation file", "run scripts/evaluate_tmsp.py --json FILE")
    prepare_outputs(a.json)
    s = paired_samples(load_predictions(a.base), load_predictions(a.new), a.resample)
    result: dict[str, Any] = {"base": str(a.base), "new": str(a.new), "resampled": a.resample,
                              "all": comparison(s.y, s.base, s.new, s.unit)}
    print(_line("all", result["all"]))
    if a.per_env:
        if s.env is None:
            raise ValueError("--per-env: neither file records each sample's task; evaluate NEW with this version "
                             "of scripts/evaluate_tmsp.py")
        result["per_env"] = {}
        for env in sorted(set(s.env.tolist())):
            rows = np.flatnonzero(s.env == env)
            result["per_env"][env] = comparison(s.y[rows], s.base[rows], s.new[rows], s.unit[rows])
            print(_line(env, result["per_env"][env]))
    if a.json:
        from tmsp.storage import write_json_atomic

        write_json_atomic(a.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
