"""Pool several eval_filter runs over disjoint episode blocks into one result (more episodes, one table).

    python scripts/eval_filter.py --blocks 4 --modes off reject --json runs/b4.json   # and --blocks 5, 6, 7
    python scripts/pool_eval_filter.py runs/b4.json runs/b5.json runs/b6.json runs/b7.json --json runs/pooled.json

(One run of ``eval_filter.py --blocks 4 5 6 7`` gives the same figures.) The runs must share the
checkpoint, threshold, tasks, policies and budgets; the modes they all ran are pooled; their
episode seeds must not repeat. The pool is a "dev" result if any run was. Prints the same markdown
table as eval_filter.py over all their episodes, every rate with its 95 % interval.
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
    from tmsp_gym.bench_report import markdown_table, rate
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
    for mode in pooled["config"]["modes"]:
        if mode != "off":
            r = pooled["pooled"][mode]
            vs = r["vs_off"]
            line.append(f"{mode}: wasted cut {rate(vs['wasted_execution_reduction'], vs['wasted_execution_reduction_ci'])}, "
                        f"false rejections {rate(vs['false_rejection_rate'], vs['false_rejection_rate_ci'])}")
    print("; ".join(line) + f" -> {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
