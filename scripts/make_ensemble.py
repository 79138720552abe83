"""Make an ensemble predictor folder from checkpoints: it scores as one predictor (the sigmoid of the
members' mean temperature-scaled logit) with a threshold fitted on a validation split.

    python scripts/make_ensemble.py --members tmsp/checkpoints/tmsp-default/members/0 runs/exp/cf-bc2-s1/best \
        --data data/paper --out runs/exp/ensemble

The members are copied into OUT/members/ (the folder is self-contained), the threshold is the
validation-accuracy optimum through the product path (raw frames and strings), as for one checkpoint,
and OUT/ensemble.json records it with the validation and test metrics. OUT must not exist; it
appears whole or not at all. Load it with TMSPPredictor.from_pretrained(OUT) or --checkpoint OUT.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from tmsp.cli import make_parser, run_main, setup_logging


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--members", nargs="+", required=True, metavar="CKPT", help="checkpoint folders (2 or more)")
    p.add_argument("--data", required=True, help="dataset whose val split fits the threshold (test is reported)")
    p.add_argument("--out", required=True, help="the ensemble folder to write (must not exist)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    out = Path(a.out)
    if out.exists():
        raise FileExistsError(f"{out} exists; choose a new folder (an ensemble is written whole or not at all)")
    if len(a.members) < 2:
        raise ValueError(f"an ensemble needs at least 2 members, got {len(a.members)}")
    from tmsp.data import TMSPDataset, manifest_hash
    from tmsp.evaluate import predict_split
    from tmsp.metrics import best_accuracy_threshold, binary_metrics
    from tmsp.predictor import ENSEMBLE_FILE, ENSEMBLE_VERSION, TMSPPredictor
    from tmsp.storage import write_json_atomic

    splits = {s: TMSPDataset(a.data, s) for s in ("val", "test")}  # a wrong path fails before any copying
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)  # left by a killed run
    names = [f"members/{i}" for i in range(len(a.members))]
    for src, name in zip(a.members, names):
        shutil.copytree(src, tmp / name)
    meta: dict = dict(format="tmsp-ensemble", format_version=ENSEMBLE_VERSION, members=names, threshold=0.5,
                member_sources=[str(m) for m in a.members], data_manifest_sha256=manifest_hash(a.data))
    write_json_atomic(tmp / ENSEMBLE_FILE, meta)
    predictor = TMSPPredictor.from_pretrained(tmp)
    p_val = predict_split(predictor, splits["val"], progress=not a.no_progress)
    threshold = best_accuracy_threshold(p_val, splits["val"].labels())
    p_test = predict_split(predictor, splits["test"], progress=not a.no_progress)
    meta.update(threshold=threshold, metrics=dict(val=binary_metrics(p_val, splits["val"].labels(), threshold),
                                                  test=binary_metrics(p_test, splits["test"].labels(), threshold)))
    write_json_atomic(tmp / ENSEMBLE_FILE, meta)
    tmp.rename(out)
    m = meta["metrics"]["test"]
    print(f"wrote {out}: {len(names)} members, threshold {threshold:.3f}; "
          f"test accuracy {m['accuracy']:.3f} AUROC {m['auroc']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
