"""Evaluate a TMSP checkpoint: accuracy, AUROC, F1, ECE, confusion matrix, per family and mode.

    python scripts/evaluate_tmsp.py --data data/paper --split test --json results/eval.json
    python scripts/evaluate_tmsp.py --data data/paper --split test --checkpoint runs/full-s0/best --json out.json
"""

from __future__ import annotations

import argparse
import sys

from tmsp.evaluate import evaluate_checkpoint
from tmsp.storage import write_json_atomic
from tmsp_gym.provenance import provenance


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--split", default="test", choices=("train", "val", "test"), help="split (default test)")
    p.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the shipped one)")
    p.add_argument("--json", required=True, help="where to write the metrics")
    a = p.parse_args(argv)
    result = evaluate_checkpoint(a.data, a.split, a.checkpoint)
    result.update(provenance())
    write_json_atomic(a.json, result)
    m = result["overall"]
    print(f"{a.split}: n={m['n']} accuracy {m['accuracy']:.4f} AUROC {m['auroc']:.4f} F1 {m['f1']:.4f} "
          f"ECE {m['ece']:.4f} at threshold {result['threshold']:.2f}; confusion {m['confusion']}")
    for fam, fm in result["per_family"].items():
        print(f"  {fam:<8} n={fm['n']:<5} accuracy {fm['accuracy']:.4f} AUROC {fm['auroc']:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
