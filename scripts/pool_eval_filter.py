"""Pool several eval_filter runs over disjoint episode blocks into one result (more episodes, one table).

    python scripts/eval_filter.py --seed 0 --modes off reject --json runs/b0.json   # and --seed 1, 2, 3
    python scripts/pool_eval_filter.py runs/b0.json runs/b1.json runs/b2.json runs/b3.json --json runs/pooled.json

The runs must share the checkpoint, threshold, tasks, policies, modes and budgets; their episode
seeds must not repeat. Prints the same markdown table as eval_filter.py over all their episodes.
"""

from __future__ import annotations

import json
import sys

from tmsp.cli import make_parser, prepare_outputs, run_main, setup_logging


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("runs", nargs="+", help="eval_filter.py --json outputs")
    p.add_argument("--json", required=True, help="where to write the pooled result")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    prepare_outputs(a.json)
    from tmsp.storage import write_json_atomic
    from tmsp_gym.bench_report import markdown_table, percent
    from tmsp_gym.benchmark import pool_runs
    from tmsp_gym.provenance import provenance

    runs = []
    for path in a.runs:
        with open(path) as f:
            runs.append(json.load(f))
    pooled = pool_runs(runs)
    write_json_atomic(a.json, dict(**pooled, inputs=a.runs, **provenance()))
    print(markdown_table(pooled))
    line = [f"pool_eval_filter: {len(runs)} runs, {len(pooled['seeds'])} episodes per task and policy"]
    for mode, r in pooled["pooled"].items():
        if mode not in ("off", "sweep"):
            vs = r["vs_off"]
            line.append(f"{mode}: wasted cut {percent(vs['wasted_execution_reduction'])}, "
                        f"false rejections {percent(vs['false_rejection_rate'])}")
    print("; ".join(line) + f" -> {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
