"""Choose a checkpoint's operating point for a false-rejection budget on development runs of the
benchmark, and (with --write) store it in the checkpoint's config.json (an ensemble's ensemble.json).

From the sweep of one run (over its filter-off proposals, each scored once):

    python scripts/eval_filter.py --seed 1 --modes off reject --checkpoint CKPT --json runs/dev.json
    python scripts/choose_threshold.py --dev runs/dev.json --budget 0.10 --checkpoint CKPT --write

takes the highest swept threshold that rejects at most --budget of the proposals that succeeded.

From closed-loop runs (--closed-loop: reject mode itself at several --threshold / --raise-per-failure
settings on one block) takes the run with the largest wasted-execution cut within the budget, and
stores its threshold and raise per failure together. The closed loop is what a user gets: a policy
asked again after a rejection proposes something like its last proposal, so one scene the predictor
misjudges is rejected again and again; the sweep counts it once.

Pick on episode blocks you do not report (block 1 here; or blocks 1-3 pooled with
pool_eval_filter.py), then report others (block 0 is the default benchmark). The threshold fitted
on validation is kept as ``threshold_validation``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from tmsp.cli import make_parser, run_main, setup_logging


def dev_blocks(dev: dict) -> list[int]:
    """The episode blocks (``--seed``) a run, or a pool of runs, covered."""
    from tmsp_gym.benchmark import EVAL_SEED_BASE, SEEDS_PER_BLOCK

    seeds = dev.get("seeds")
    if not seeds:
        return [dev["config"]["seed"]]
    return sorted({(s - EVAL_SEED_BASE) // SEEDS_PER_BLOCK for s in seeds})


def from_sweep(dev: dict, budget: float) -> dict:
    """The sweep rule's threshold, and what it says of the dev block."""
    from tmsp_gym.benchmark import threshold_for_budget

    threshold = threshold_for_budget(dev["pooled"]["sweep"], budget)
    row = next(r for r in dev["pooled"]["sweep"] if r["threshold"] == threshold)
    print(f"threshold {threshold:.2f}: on the dev block {row['wasted_saved']:.0%} of wasted executions saved, "
          f"{row['false_rejection_rate']:.0%} false rejections (budget {budget:.0%})")
    return dict(threshold=threshold, raise_per_failure=0.0, source=dict(
        rule="highest sweep threshold within the false-rejection budget", budget=budget,
        dev_blocks=dev_blocks(dev), dev_wasted_saved=row["wasted_saved"],
        dev_false_rejection_rate=row["false_rejection_rate"]))


def from_closed_loop(devs: list[dict], budget: float) -> dict:
    """The closed-loop rule's threshold and raise per failure, and what they gave on the dev block."""
    from tmsp_gym.benchmark import closed_loop_points, operating_point_for_budget

    points = closed_loop_points(devs)
    for pt in sorted(points, key=lambda q: (q["raise_per_failure"], q["threshold"])):
        print(f"  threshold {pt['threshold']:.2f}, raise {pt['raise_per_failure']:g}: wasted cut "
              f"{pt['wasted_cut']:.0%}, false rejections {pt['false_rejection_rate']:.0%}")
    best = operating_point_for_budget(points, budget)
    print(f"chosen: threshold {best['threshold']:.2f}, raise per failure {best['raise_per_failure']:g} "
          f"(budget {budget:.0%})")
    return dict(threshold=best["threshold"], raise_per_failure=best["raise_per_failure"], source=dict(
        rule="closed-loop reject run with the largest wasted cut within the false-rejection budget", budget=budget,
        dev_blocks=dev_blocks(devs[0]), dev_wasted_cut=best["wasted_cut"],
        dev_false_rejection_rate=best["false_rejection_rate"], candidates=points))


def write_operating_point(checkpoint: str, devs: list[dict], chosen: dict) -> Path:
    """Store the threshold and raise per failure in the checkpoint the dev runs scored (refuses another)."""
    from tmsp.checkpoint import META
    from tmsp.predictor import DEFAULT_CHECKPOINT, ENSEMBLE_FILE
    from tmsp.storage import write_json_atomic

    ran = devs[0]["config"].get("checkpoint") or DEFAULT_CHECKPOINT
    if Path(ran).resolve() != Path(checkpoint).resolve():
        raise ValueError(f"the dev runs scored {ran}, not {checkpoint}: they say nothing of this checkpoint")
    meta_path = Path(checkpoint) / (ENSEMBLE_FILE if (Path(checkpoint) / ENSEMBLE_FILE).exists() else META)
    meta = json.loads(meta_path.read_text())
    meta.setdefault("threshold_validation", meta["threshold"])
    meta.update(threshold=chosen["threshold"], raise_per_failure=chosen["raise_per_failure"],
                threshold_source=chosen["source"])
    write_json_atomic(meta_path, meta)
    return meta_path


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--dev", nargs="+", required=True, help="eval_filter.py --json output(s) of the development block")
    p.add_argument("--closed-loop", action="store_true",
                   help="choose among the reject-mode runs given (threshold and raise per failure), not the sweep")
    p.add_argument("--budget", type=float, default=0.10, help="false-rejection budget, a fraction")
    p.add_argument("--checkpoint", default=None, help="checkpoint folder the dev runs scored (checked)")
    p.add_argument("--write", action="store_true", help="store the choice in the checkpoint's config")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    if len(a.dev) > 1 and not a.closed_loop:
        raise ValueError(f"the sweep rule reads one dev run, got {len(a.dev)}; pass --closed-loop to choose among runs")
    if a.write and a.checkpoint is None:
        raise ValueError("--write needs --checkpoint")
    devs = [json.loads(Path(d).read_text()) for d in a.dev]
    chosen = from_closed_loop(devs, a.budget) if a.closed_loop else from_sweep(devs[0], a.budget)
    if a.write:
        path = write_operating_point(a.checkpoint, devs, chosen)
        print(f"wrote threshold {chosen['threshold']:.2f}, raise per failure {chosen['raise_per_failure']:g} into {path}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
