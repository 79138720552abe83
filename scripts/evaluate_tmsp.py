"""Evaluate a TMSP checkpoint: accuracy, AUROC, F1, ECE, confusion matrix, per family and mode.

    python scripts/evaluate_tmsp.py --data data/paper --split test --json results/eval.json
    python scripts/evaluate_tmsp.py --data data/paper --split test --checkpoint runs/full-s0/best --json out.json
    python scripts/evaluate_tmsp.py --data data/paper --counterfactual --json docs/bench/counterfactual_shipped.json

--counterfactual scores the split's successes under counterfactual instructions instead (another
object or destination; DIR/features/counterfactual.npz from scripts/counterfactual_instructions.py)
and reports how many the checkpoint rejects.
"""

from __future__ import annotations

import sys

from tmsp.cli import make_parser, prepare_outputs, run_main, setup_logging


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--split", default="test", choices=("train", "val", "test"), help="split")
    p.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the shipped one)")
    p.add_argument("--json", required=True, help="where to write the metrics")
    p.add_argument("--counterfactual", action="store_true", help="score successes under counterfactual instructions")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    from tmsp.evaluate import evaluate_checkpoint, evaluate_counterfactuals
    from tmsp.storage import write_json_atomic

    prepare_outputs(a.json)
    evaluate = evaluate_counterfactuals if a.counterfactual else evaluate_checkpoint
    result = evaluate(a.data, a.split, a.checkpoint, progress=not a.no_progress)
    # Imports ManiSkill (seconds): after the evaluation, so a bad path fails fast.
    from tmsp_gym.provenance import provenance

    result.update(provenance())
    write_json_atomic(a.json, result)
    m = result["overall"]
    if a.counterfactual:
        for group in ("per_kind", "per_family"):
            for name, gm in result[group].items():
                print(f"  {name:<18} n={gm['n']:<5} rejected {gm['rejected']:.3f} (own instruction "
                      f"{gm['own']['rejected']:.3f}), mean p {gm['mean_p']:.3f} ({gm['own']['mean_p']:.3f})")
        print(f"{a.split} counterfactuals: n={m['n']} rejected {m['rejected']:.3f} (under their own instructions "
              f"{m['own']['rejected']:.3f}) at threshold {m['threshold']:.2f}")
        return 0
    for fam, fm in {**result["per_family"], **result["per_env"]}.items():
        print(f"  {fam:<18} n={fm['n']:<5} accuracy {fm['accuracy']:.4f} AUROC {fm['auroc']:.4f}")
    print(f"{a.split}: n={m['n']} accuracy {m['accuracy']:.4f} AUROC {m['auroc']:.4f} F1 {m['f1']:.4f} "
          f"ECE {m['ece']:.4f} at threshold {result['threshold']:.2f}; confusion {m['confusion']}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
