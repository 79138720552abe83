"""Why place proposals fail: a missed grasp, or the object carried to the wrong spot?

For every place sample of a dataset, the scene is reset from its seed (state only, no render) to
read where the task wants the object; the sample counts as holding the object when the executed
gripper stays open on it through the middle third of the chunk, and its release point is where the
planned gripper opens again after closing (``tmsp.head.grasp_release_steps``). Prints, per relation ("on" a pad / "next_to" an
object), success rates and release distances from the destination, and how well that distance
alone separates successes from failures (AUROC).

    python scripts/place_failure_report.py --data data/bc2 --json docs/bench/place_failures_bc2.json
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from tmsp.cli import make_parser, prepare_outputs, run_main, setup_logging

CLOSED_ON_NOTHING = 0.005  # executed gripper opening below this mid-carry: the fingers met, nothing held


def holds_object(executed: np.ndarray) -> bool:
    """Whether the executed gripper channel stays open on something through the middle third."""
    g = executed[:, 7]
    third = len(g) // 3
    return bool(np.median(g[third: 2 * third]) > CLOSED_ON_NOTHING) if third else False


def release_step(planned: np.ndarray) -> int:
    """The step at which the planned gripper opens after closing (the last step if it never does)."""
    from tmsp.head import grasp_release_steps

    release = grasp_release_steps(planned)[1]
    return len(planned) - 1 if release is None else release


def _quantiles(x: np.ndarray) -> list[float]:
    return [round(float(q), 4) for q in np.quantile(x, [0.1, 0.25, 0.5, 0.75, 0.9])] if len(x) else []


def summarise(labels: np.ndarray, errors: np.ndarray) -> dict:
    """Success rate, release-distance quantiles of successes and failures, AUROC of -distance."""
    from tmsp.metrics import auroc

    return dict(
        samples=int(len(labels)), success=round(float(labels.mean()), 4) if len(labels) else None,
        release_m_success=_quantiles(errors[labels]), release_m_failure=_quantiles(errors[~labels]),
        auroc_of_release_distance=round(auroc(-errors, labels), 4) if 0 < labels.sum() < len(labels) else None,
    )


def scan(data: str, progress: bool) -> list[tuple[bool, bool, str, float]]:
    """(label, holds the object, relation, release distance in m) for every place sample."""
    from tqdm import tqdm

    from tmsp.data import load_manifest
    from tmsp.storage import read_shard
    from tmsp_gym.make import make_env
    from tmsp_gym.sim import require_rebuildable

    manifest = load_manifest(data)
    require_rebuildable(manifest)
    env = make_env("TMSPPlace-v1", obs_mode="state", **{k: v for k, v in manifest["env_kwargs"].items() if k != "obs_mode"})
    base: Any = env.unwrapped  # a TMSP task env: it has task_spec()
    rows = []
    for name in tqdm(manifest["shards"], unit="shard", disable=not progress):
        for scene in read_shard(f"{data}/{name}"):
            if scene.family != "place":
                continue
            env.reset(seed=scene.seed)
            spec = base.task_spec()
            for s in scene.samples:
                release = s.planned[release_step(s.planned), :2]
                rows.append((bool(s.label), holds_object(s.executed), spec.relation,
                             float(np.linalg.norm(release - np.asarray(spec.destination)[:2]))))
    env.close()
    return rows


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--data", required=True, help="dataset folder with place scenes")
    p.add_argument("--json", required=True, help="where to write the report")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    prepare_outputs(a.json)
    from tmsp.storage import write_json_atomic
    from tmsp_gym.provenance import provenance

    rows = scan(a.data, not a.no_progress)
    if not rows:
        raise ValueError(f"{a.data} holds no place samples")
    label = np.array([r[0] for r in rows])
    held = np.array([r[1] for r in rows])
    relation = np.array([r[2] for r in rows])
    error = np.array([r[3] for r in rows])
    report = dict(
        data=a.data, samples=len(rows), success=round(float(label.mean()), 4),
        failures=int((~label).sum()), failures_missed_grasp=int((~label & ~held).sum()),
        failures_holding=int((~label & held).sum()),
        holding={rel: summarise(label[held & (relation == rel)], error[held & (relation == rel)]) for rel in ("on", "next_to")},
        **provenance(),
    )
    write_json_atomic(a.json, report)
    for rel, r in report["holding"].items():
        print(f"{rel}: {r}")
    print(f"place_failure_report: {report['failures']} failures of {len(rows)}: {report['failures_missed_grasp']} "
          f"missed grasps, {report['failures_holding']} held the object -> {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
