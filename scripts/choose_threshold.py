"""Choose a checkpoint's operating point (threshold and raise per failure) by risk control on
development runs of the benchmark, and (with --write) store it in the checkpoint's config.json (an
ensemble's ensemble.json) with the evidence.

    python scripts/eval_filter.py --role dev --blocks 1 2 3 4 --modes off reject --checkpoint CKPT --json runs/dev.json
    python scripts/choose_threshold.py --dev runs/dev.json --alpha 0.10 --confidence 0.90 --checkpoint CKPT --write

The calibration proposals are every cell's reject-mode proposals (what the filter saw in the closed
loop, re-proposals after a rejection included), or a run's filter-off proposals when it has no reject
mode. Learn-then-Test (tmsp_gym/risk_control.py) keeps the points of a threshold x raise grid whose
false-rejection rate is shown to be at most --alpha at --confidence in each run's proposals (a
run is a group: the TMSP tasks' run and the stock tasks' keep a bound each, rather than one over
their pool, where the larger run would decide), and takes the one rejecting the most calibration
failures over all runs. The guarantee holds for episodes exchangeable with the dev episodes
(the same policies and task mix; the tasks are recorded, and the filter warns in any other task):
report on other blocks (eval_filter.py refuses the dev blocks
stored here, with ``--analysed-blocks``: blocks the checkpoint's design looked at, which are not
exchangeable with fresh ones). Runs marked ``role: "report"`` are refused. The threshold fitted on validation is
kept as ``threshold_validation``.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tmsp.checkpoint import META
from tmsp.cli import make_parser, run_main, setup_logging
from tmsp.predictor import DEFAULT_CHECKPOINT, ENSEMBLE_FILE
from tmsp.storage import write_json_atomic
from tmsp_gym.benchmark import EVAL_SEED_BASE, SEEDS_PER_BLOCK
from tmsp_gym.risk_control import (
    DEFAULT_RAISES,
    Calibration,
    RiskControlConfig,
    RiskControlResult,
    choose_operating_point,
)

RULE = "learn-then-test risk control of the false-rejection rate on dev-block proposals"


def dev_blocks(dev: dict) -> list[int]:
    """The episode blocks a run, or a pool of runs, covered (from its seeds; else its blocks or --seed)."""
    seeds = dev.get("seeds")
    if seeds:
        return sorted({(s - EVAL_SEED_BASE) // SEEDS_PER_BLOCK for s in seeds})
    return sorted(dev["blocks"]) if dev.get("blocks") else [dev["config"]["seed"]]


def scored_checkpoint(dev: dict) -> Path:
    """The checkpoint folder a run scored (its config's, or the shipped one)."""
    return Path(dev["config"].get("checkpoint") or DEFAULT_CHECKPOINT).resolve()


def check_dev_runs(devs: list[tuple[str, dict]]) -> None:
    """Refuse what is not a benchmark result, report runs, runs of different checkpoints and runs
    that share an episode block of a task."""
    for name, dev in devs:
        missing = [key for key in ("config", "cells") if not isinstance(dev.get(key), dict)]
        if missing:
            raise ValueError(f"{name} is not an eval_filter.py result: no {' or '.join(missing)}")
    reports = [name for name, dev in devs if dev.get("role") == "report"]
    if reports:
        raise ValueError(f"{', '.join(reports)}: role 'report'; choose on dev runs (eval_filter.py --role dev)")
    checkpoints = {str(scored_checkpoint(dev)) for _, dev in devs}
    if len(checkpoints) > 1:
        raise ValueError(f"the dev runs scored different checkpoints: {sorted(checkpoints)}")
    # A block's episodes are seeded per task, so runs on disjoint tasks may share block numbers.
    seen: dict[tuple[str, int], str] = {}
    for name, dev in devs:
        for task in sorted({cell["task"] for cell in dev["cells"].values()}):
            for block in dev_blocks(dev):
                if (task, block) in seen:
                    raise ValueError(f"block {block} of {task} is in both {seen[task, block]} and {name}: "
                                     "give each run its own blocks")
                seen[task, block] = name


def run_calibration(dev: dict) -> tuple[dict[str, list], dict[str, Any]]:
    """One run's calibration proposals, pooled over its cells, and where they came from."""
    cells = dev["cells"].values()
    mode = "reject" if cells and all("reject" in cell["proposals"] for cell in cells) else "off"
    logs = [cell["proposals"][mode] for cell in cells]
    joined = {key: [x for log in logs for x in log[key]] for key in ("p", "success", "failures_before")}
    source = dict(blocks=dev_blocks(dev), tasks=sorted({cell["task"] for cell in cells}), mode=mode,
                  proposals=len(joined["p"]), threshold=dev.get("threshold"),
                  raise_per_failure=dev["config"].get("raise_per_failure"))
    return joined, source


def calibration_from_runs(devs: list[tuple[str, dict]]) -> tuple[Calibration, list[dict[str, Any]]]:
    """Every run's calibration proposals as one set, each run a group, and one source record per run."""
    check_dev_runs(devs)
    runs = [run_calibration(dev) for _, dev in devs]
    proposals = {key: np.concatenate([np.asarray(r[0][key]) for r in runs]) for key in ("p", "success", "failures_before")}
    group = np.concatenate([np.full(len(r[0]["p"]), i) for i, r in enumerate(runs)])
    return Calibration(**proposals, group=group), [r[1] for r in runs]


def threshold_source(result: RiskControlResult, config: RiskControlConfig, sources: list[dict[str, Any]],
                     analysed_blocks: Sequence[int] = ()) -> dict:
    """The metadata's record of how the operating point was chosen: rule, method, alpha, confidence,
    the tasks, and as ``dev_blocks`` every block calibrated on or otherwise analysed (never to report)."""
    evidence = {k: v for k, v in result.to_dict().items() if k not in ("threshold", "raise_per_failure", "alpha",
                                                                      "confidence", "method")}
    return dict(rule=RULE, method=result.method, alpha=config.alpha, confidence=config.confidence,
                dev_blocks=sorted({b for s in sources for b in s["blocks"]} | set(analysed_blocks)),
                analysed_blocks=sorted(analysed_blocks),
                tasks=sorted({t for s in sources for t in s["tasks"]}), calibration=sources,
                grid=dict(thresholds=list(config.thresholds), raises=list(config.raises)), evidence=evidence)


def write_operating_point(checkpoint: str, devs: list[tuple[str, dict]], result: RiskControlResult, source: dict) -> Path:
    """Store the threshold, raise per failure and their source in the checkpoint the dev runs scored (refuses another)."""
    ran = scored_checkpoint(devs[0][1])
    if ran != Path(checkpoint).resolve():
        raise ValueError(f"the dev runs scored {ran}, not {checkpoint}: they say nothing of this checkpoint")
    meta_path = Path(checkpoint) / (ENSEMBLE_FILE if (Path(checkpoint) / ENSEMBLE_FILE).exists() else META)
    meta = json.loads(meta_path.read_text())
    meta.setdefault("threshold_validation", meta["threshold"])
    meta.update(threshold=result.threshold, raise_per_failure=result.raise_per_failure, threshold_source=source)
    write_json_atomic(meta_path, meta)
    return meta_path


def describe(result: RiskControlResult, sources: list[dict[str, Any]]) -> str:
    """On what it was chosen, what it did on the calibration proposals, and last what was chosen."""
    used = ", ".join(f"blocks {s['blocks']} ({s['mode']} mode, {s['proposals']} proposals)" for s in sources)
    cut = result.failure_rejection_rate
    per_run = ", ".join(f"{f}/{n}" for f, n in zip(result.group_false_rejections, result.group_successes))
    return (f"calibration: {used}; {result.successes} would succeed, {result.failures} would fail\n"
            f"on the calibration proposals: {result.false_rejection_rate:.1%} false rejections "
            f"({result.false_rejections}/{result.successes}; per run {per_run}; worst run's p = {result.p_value:.3g}), "
            f"{'-' if cut is None else f'{cut:.0%}'} of failures rejected\n"
            f"guarantee: false-rejection rate <= {result.alpha:g} with probability >= {result.confidence:g}, "
            "in episodes exchangeable with each run's\n"
            f"chosen: threshold {result.threshold:.2f}, raise per failure {result.raise_per_failure:g} "
            f"({result.valid_points} of {result.tested_points} points valid)")


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--dev", nargs="+", required=True, help="eval_filter.py --json output(s) of dev blocks")
    p.add_argument("--alpha", type=float, default=0.10, help="target false-rejection rate")
    p.add_argument("--confidence", type=float, default=0.90, help="probability the target holds (1 - delta)")
    p.add_argument("--raises", type=float, nargs="+", default=list(DEFAULT_RAISES),
                   help="raises per failure (logit units) to choose among")
    p.add_argument("--analysed-blocks", type=int, nargs="*", default=[], metavar="B",
                   help="blocks the checkpoint was designed or analysed on, not calibrated on: recorded as dev blocks")
    p.add_argument("--checkpoint", default=None, help="checkpoint folder the dev runs scored (checked)")
    p.add_argument("--write", action="store_true", help="store the choice in the checkpoint's config")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    if a.write and a.checkpoint is None:
        raise ValueError("--write needs --checkpoint")
    config = RiskControlConfig(alpha=a.alpha, confidence=a.confidence, raises=tuple(a.raises))
    devs = [(d, json.loads(Path(d).read_text())) for d in a.dev]
    calibration, sources = calibration_from_runs(devs)
    result = choose_operating_point(calibration, config)
    print(describe(result, sources))
    if a.write:
        path = write_operating_point(a.checkpoint, devs, result, threshold_source(result, config, sources, a.analysed_blocks))
        print(f"wrote threshold {result.threshold:.2f}, raise per failure {result.raise_per_failure:g} into {path}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
