"""Choose a checkpoint's decision threshold for a false-rejection budget on a development run of the
benchmark, and (with --write) store it in the checkpoint's config.json.

    python scripts/eval_filter.py --seed 1 --modes off reject --checkpoint CKPT --json runs/dev.json
    python scripts/choose_threshold.py --dev runs/dev.json --budget 0.10 --checkpoint CKPT --write

The threshold is the highest of the dev run's sweep (over its filter-off proposals) that rejects at
most --budget of the proposals that succeeded: the most wasted executions saved within the budget.
Pick it on an episode block you do not report (block 1 here), then report others (block 0 is the
default benchmark). The threshold fitted on validation is kept as ``threshold_validation``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from tmsp.cli import make_parser, run_main, setup_logging


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--dev", required=True, help="eval_filter.py --json output of the development block")
    p.add_argument("--budget", type=float, default=0.10, help="false-rejection budget, a fraction")
    p.add_argument("--checkpoint", default=None, help="checkpoint folder the dev run scored (checked)")
    p.add_argument("--write", action="store_true", help="store the threshold in the checkpoint's config.json")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    from tmsp.checkpoint import META
    from tmsp.predictor import DEFAULT_CHECKPOINT
    from tmsp.storage import write_json_atomic
    from tmsp_gym.benchmark import threshold_for_budget

    dev = json.loads(Path(a.dev).read_text())
    threshold = threshold_for_budget(dev["pooled"]["sweep"], a.budget)
    row = next(r for r in dev["pooled"]["sweep"] if r["threshold"] == threshold)
    print(f"threshold {threshold:.2f}: on the dev block {row['wasted_saved']:.0%} of wasted executions saved, "
          f"{row['false_rejection_rate']:.0%} false rejections (budget {a.budget:.0%})")
    if a.write:
        if a.checkpoint is None:
            raise ValueError("--write needs --checkpoint")
        meta_path = Path(a.checkpoint) / META
        meta = json.loads(meta_path.read_text())
        ran = dev["config"].get("checkpoint") or DEFAULT_CHECKPOINT
        if Path(ran).resolve() != Path(a.checkpoint).resolve():
            raise ValueError(f"{a.dev} scored {ran}, not {a.checkpoint}: its sweep says nothing of this checkpoint")
        meta.setdefault("threshold_validation", meta["threshold"])
        meta.update(threshold=threshold, threshold_source=dict(
            rule="highest sweep threshold within the false-rejection budget", budget=a.budget,
            dev_block=dev["config"]["seed"], dev_wasted_saved=row["wasted_saved"],
            dev_false_rejection_rate=row["false_rejection_rate"]))
        write_json_atomic(meta_path, meta)
        print(f"wrote threshold {threshold:.2f} into {meta_path}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
