"""Aggregate training runs into the results table (mean +- std over seeds per variant).

    python scripts/results_table.py --runs runs/table --json docs/bench/results_table.json

Expects RUNS/<variant>-s<seed>/results.json as written by train_tmsp.py.
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from pathlib import Path

from tmsp.cli import make_parser, prepare_outputs, run_main, setup_logging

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
    p = make_parser(__doc__)
    p.add_argument("--runs", required=True, help="folder of run folders (RUNS/<variant>-s<seed>/results.json)")
    p.add_argument("--json", required=True, help="where to write the table")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    import numpy as np

    from tmsp.storage import write_json_atomic

    if not Path(a.runs).is_dir():
        raise FileNotFoundError(f"--runs {a.runs} is not a folder")
    paths = sorted(Path(a.runs).glob("*/results.json"))
    if not paths:
        raise FileNotFoundError(f"no {a.runs}/*/results.json: no finished runs of train_tmsp.py there")
    prepare_outputs(a.json)
    by_variant = defaultdict(list)
    for path in paths:
        try:
            r = json.loads(path.read_text())
            overall = r["test"]["overall"]
        except (json.JSONDecodeError, KeyError, TypeError) as error:
            raise ValueError(f"{path} is not a train_tmsp.py results.json ({error!r})") from error
        variant = r.get("variant") or path.parent.name.rsplit("-s", 1)[0]
        by_variant[variant].append(overall)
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
    unknown = sorted(set(by_variant) - set(ROW_NAMES))
    skipped = f"; not in the table: {', '.join(unknown)}" if unknown else ""
    print(f"results_table: {len(rows)} variants from {len(paths)} runs -> {a.json}{skipped}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
