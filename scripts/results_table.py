"""Aggregate training runs into the results table (mean +- std over seeds per variant).

    python scripts/results_table.py --runs runs/table --json docs/bench/results_table.json

Expects RUNS/<variant>-s<seed>/results.json as written by train_tmsp.py.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from tmsp.storage import write_json_atomic

ROW_NAMES = {
    "full": "TMSP (ours: conv trajectory encoder)",
    "no_traj_enc": "TMSP w/o Traj. Enc. (linear)",
    "camera_traj": "TMSP + trajectory in camera coordinates",
    "no_traj": "no trajectory (image + instruction)",
    "no_image": "no image (trajectory + instruction)",
    "no_text": "no instruction (image + trajectory)",
    "traj_in_image": "TMSP + trajectory read in the image (glimpses; shipped)",
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", required=True)
    p.add_argument("--json", required=True)
    a = p.parse_args(argv)
    by_variant = defaultdict(list)
    for path in sorted(Path(a.runs).glob("*/results.json")):
        r = json.loads(path.read_text())
        variant = r.get("variant") or path.parent.name.rsplit("-s", 1)[0]
        by_variant[variant].append(r["test"]["overall"])
    rows = {}
    print("| model | seeds | accuracy (%) | AUROC | F1 | ECE |\n|---|---|---|---|---|---|")
    for variant in ROW_NAMES:
        runs = by_variant.get(variant)
        if not runs:
            continue
        stat = {k: (float(np.mean([m[k] for m in runs])), float(np.std([m[k] for m in runs]))) for k in ("accuracy", "auroc", "f1", "ece")}
        rows[variant] = dict(seeds=len(runs), **{k: dict(mean=m, std=s) for k, (m, s) in stat.items()})
        acc = stat["accuracy"]
        print(f"| {ROW_NAMES[variant]} | {len(runs)} | {100 * acc[0]:.1f} +- {100 * acc[1]:.1f} | "
              f"{stat['auroc'][0]:.3f} +- {stat['auroc'][1]:.3f} | {stat['f1'][0]:.3f} | {stat['ece'][0]:.3f} |")
    write_json_atomic(a.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
