"""Fit temperature scaling on the validation split for an existing checkpoint and write it into
the checkpoint's config.json (atomically). The decision threshold is mapped through the same
transform, so every accept/reject decision stays exactly what it was; only p_success changes.

    python scripts/calibrate_checkpoint.py --checkpoint runs/exp/cf-bc2-s1/best --data data/paper
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from tmsp.cli import make_parser, run_main, setup_logging


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--checkpoint", required=True, help="checkpoint folder (model.safetensors + config.json)")
    p.add_argument("--data", required=True, help="the dataset it was trained on (val and test splits are read)")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    import numpy as np

    from tmsp.checkpoint import META, load_checkpoint
    from tmsp.data import load_manifest
    from tmsp.features import load_or_extract
    from tmsp.metrics import binary_metrics, fit_temperature
    from tmsp.storage import write_json_atomic
    from tmsp.train import predict_features, predict_logits

    model, meta = load_checkpoint(a.checkpoint)
    if "temperature" in meta:
        raise ValueError(f"{a.checkpoint} is already calibrated (temperature {meta['temperature']:.3f}); nothing written")
    load_manifest(a.data)  # a missing dataset fails here, before any feature extraction
    feats = {s: load_or_extract(a.data, s, model.cfg.traj_resample) for s in ("val", "test")}
    y = {s: feats[s]["tensors"]["label"].numpy() > 0.5 for s in feats}
    temperature = fit_temperature(predict_logits(model, feats["val"]), y["val"])
    old = float(meta["threshold"])
    threshold = 1.0 / (1.0 + math.exp(-math.log(old / (1.0 - old)) / temperature))
    test = binary_metrics(predict_features(model, feats["test"], temperature), y["test"], threshold)
    before = binary_metrics(predict_features(model, feats["test"]), y["test"], old)
    if test["confusion"] != before["confusion"]:
        raise SystemExit("error: temperature scaling changed decisions (it must not); nothing written")
    meta.update(temperature=temperature, threshold=threshold, threshold_before_calibration=old)
    meta["metrics"]["test"] = test
    write_json_atomic(Path(a.checkpoint) / META, meta)
    print(f"calibrated {a.checkpoint}: temperature {temperature:.3f}, threshold {old:.2f} -> {threshold:.3f}, "
          f"test ECE {before['ece']:.3f} -> {test['ece']:.3f}, accuracy {test['accuracy']:.3f} (unchanged)")
    return 0 if np.isfinite(temperature) else 1


if __name__ == "__main__":
    sys.exit(run_main(main))
