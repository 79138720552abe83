"""Fit the grounding head on labelled chunks and write a predictor folder that uses it.

    python scripts/fit_head.py --locator runs/locator --out runs/head \
        --data data/paper data/bc data/bc2 data/bc_place data/bc_pick_push data/replay data/after_bc data/after_noisy

Every dataset's train and val chunks are scored through the product path (``TMSPPredictor``): the
members' logit and the trajectory's distances to where the locator finds the target and destination.
A dataset named in --val-only gives its val chunks only: the members were trained on its train
split, so their logit there is over-confident and would get too much weight. The L2 penalty is
chosen by 5-fold stratified cross-validated AUROC, then the head is fitted on all the chunks. The
rest pose that tells a first attempt from one after an execution (each clipped to the range of its
own start state's fit chunks) is the median start of the chunks of the datasets collected without a
lead-in (scenes straight after a reset).

OUT (must not exist; written whole or not at all) is a copy of --checkpoint with the locator in
OUT/locator, the head in OUT/head.json and ensemble.json naming it. The test split of each dataset
is reported before and after the head in ensemble.json's ``head_metrics``; the source's ``metrics``
and ``threshold_validation``, of its scores without the head, get the suffix ``_before_head``. The
decision threshold is kept from --checkpoint: choose it again for the new scores
(scripts/choose_threshold.py).
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

from tmsp.cli import make_parser, run_main, setup_logging


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--locator", required=True, help="locator folder (scripts/train_locator.py)")
    p.add_argument("--data", nargs="+", required=True, metavar="DIR", help="datasets whose chunks fit the head")
    p.add_argument("--val-only", nargs="*", default=[], metavar="DIR",
                   help="datasets of --data whose train split the members saw: only their val split is used")
    p.add_argument("--checkpoint", default=None, help="ensemble folder to extend (default: the shipped one)")
    p.add_argument("--out", required=True, help="predictor folder to write (must not exist)")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    out = Path(a.out)
    if out.exists():
        raise FileExistsError(f"{out} exists; choose a new folder (it is written whole or not at all)")
    import numpy as np
    import torch

    from tmsp.data import TMSPDataset, load_manifest
    from tmsp.head import (
        START_STATES,
        GroundingHead,
        choose_l2,
        clip_ranges,
        feature_names,
        fit_logistic,
        rest_position,
        split_features,
    )
    from tmsp.locator import load_locator
    from tmsp.metrics import auroc
    from tmsp.predictor import DEFAULT_CHECKPOINT, ENSEMBLE_FILE, TMSPPredictor, read_ensemble
    from tmsp.storage import write_json_atomic

    torch.set_num_threads(a.threads)
    source = Path(a.checkpoint or DEFAULT_CHECKPOINT)
    meta = read_ensemble(source)
    if meta.get("head"):
        raise ValueError(f"{source} already has a head ({meta['head']}); start from one without")
    locator, locator_meta = load_locator(a.locator)
    unknown = sorted(set(a.val_only) - set(a.data))
    if unknown:
        raise ValueError(f"--val-only names datasets that are not in --data: {unknown}")
    splits = {(d, s): TMSPDataset(d, s) for d in a.data for s in ("train", "val", "test")}
    fit = [(d, s) for d in a.data for s in ("train", "val") if s == "val" or d not in a.val_only]
    from_reset = [d for d in a.data if not load_manifest(d).get("lead_in")]
    if not from_reset:
        raise ValueError("--data needs a dataset collected without --lead-in: its chunks give the rest pose")
    rest = rest_position([splits[k].scenes[i].samples[j].planned for k in fit if k[0] in from_reset
                          for i, j in splits[k].index])
    n = len(feature_names())
    scorer = TMSPPredictor.from_pretrained(source)
    unbounded = np.full((len(START_STATES), n), np.inf)
    scorer.head = GroundingHead(locator, np.zeros(n), 0.0, -unbounded, unbounded, rest)  # inputs only
    feats = {k: split_features(scorer, ds) for k, ds in splits.items()}
    x = np.concatenate([feats[k][0] for k in fit])
    y = np.concatenate([feats[k][1] for k in fit])
    displaced = int(x[:, -1].sum())
    l2, l2_scores = choose_l2(x[:, :-1], y)
    w, b = fit_logistic(x[:, :-1], y, l2=l2)
    head = GroundingHead(locator, w, b, *clip_ranges(x), rest)
    report = {}
    for d in a.data:
        x_test, y_test, z_test = feats[(d, "test")]
        if len(y_test) and 0 < y_test.mean() < 1:
            report[d] = dict(n=len(y_test), auroc_before=auroc(z_test, y_test),
                             auroc_after=auroc(head.logits(x_test), y_test))
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)  # left by a killed run
    shutil.copytree(source, tmp)
    shutil.copytree(a.locator, tmp / "locator")
    write_json_atomic(tmp / "head.json", dict(head.to_json(), l2=l2, l2_val_auroc={str(k): v for k, v in l2_scores.items()},
                                              fit_splits=[f"{d}:{s}" for d, s in fit], fit_chunks=len(y),
                                              displaced_fit_chunks=displaced, rest_from=from_reset, locator_metrics=locator_meta.get("metrics")))
    for key in ("metrics", "threshold_validation"):  # of the source's scores without the head
        if key in meta:
            meta[f"{key}_before_head"] = meta.pop(key)
    meta.update(head="head.json", head_metrics=report, head_source=dict(checkpoint=str(source), locator=a.locator))
    write_json_atomic(tmp / ENSEMBLE_FILE, meta)
    tmp.rename(out)
    print(json.dumps(dict(out=str(out), l2=l2, test=report)))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
