"""Counterfactual instructions of a dataset: per scene, instructions naming another object or another
destination, under which the scene's successful chunks fail.

    python scripts/counterfactual_instructions.py --data data/paper data/bc data/bc2
    python scripts/counterfactual_instructions.py --data data/paper --verify 300 --json docs/bench/counterfactual_verify.json

For every scene, resets its env to the scene's seed (as the collector did), builds the task asked of
each other object (not a "next to" task's reference) and, for place "on" and push, of each other pad
or region, and keeps those the task's own evaluate() calls not done at reset. Their instructions are
encoded by the frozen text encoder and written to DIR/features/counterfactual.npz (tied to
DIR/manifest.json by its SHA-256), which `train_tmsp.py --counterfactual` needs.

--verify N replays N collected successes (drawn at random) from their scene's reset instead, and
counts how many alternatives succeed too on the state they end in (labels the sidecar would get wrong).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence

from tmsp.cli import make_parser, prepare_outputs, run_main, setup_logging


def main(argv: Sequence[str] | None = None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--data", nargs="+", required=True, metavar="DIR", help="dataset folders (manifest.json + shards)")
    p.add_argument("--verify", type=int, default=0, metavar="N", help="replay N successes per dataset instead")
    p.add_argument("--json", default=None, help="with --verify: where to write the counts")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    if a.json:
        prepare_outputs(a.json)
    from tmsp.storage import write_json_atomic
    from tmsp_gym.counterfactual import verify_by_replay, write_counterfactuals  # heavy: after the arguments

    reports = []
    for root in a.data:
        report = verify_by_replay(root, a.verify) if a.verify > 0 else write_counterfactuals(root)
        reports.append({"data": root, **report})
        print(json.dumps(reports[-1]))
    if a.json:
        write_json_atomic(a.json, reports)
    wrong = sum(sum(r.get("alternative_success", {}).values()) for r in reports)
    print(summary_line(reports, wrong) + (f" -> {a.json}" if a.json else ""))
    return 1 if wrong else 0


def summary_line(reports: list[dict], wrong: int) -> str:
    """What the run did over every dataset, in one line."""
    n = f"{len(reports)} dataset{'s' * (len(reports) != 1)}"
    if "replayed" in reports[0]:
        replayed = sum(r["replayed"] for r in reports)
        reproduced = sum(r["label_reproduced"] for r in reports)
        return (f"counterfactual_instructions: {replayed} successes replayed in {n}, {reproduced} reproduced; "
                f"{wrong} alternatives succeed too")
    alternatives = sum(r["alternatives"] for r in reports)
    return f"counterfactual_instructions: {alternatives} alternatives for {sum(r['scenes'] for r in reports)} scenes in {n}"


if __name__ == "__main__":
    sys.exit(run_main(main))
