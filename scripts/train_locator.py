"""Train the grounding locator on labelled scenes from scripts/collect_grounding.py.

    python scripts/train_locator.py --scenes data/grounding/part0.npz data/grounding/part1.npz \
        --out runs/locator

The scenes' frozen features are computed once and cached beside the first scene file
(``<name>.features.safetensors``, keyed by the scene files' names and sizes). Prints the held-out
scenes' metrics as JSON and writes them into the locator's metadata.
"""

from __future__ import annotations

import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from tmsp.cli import add_config_options, config_from_args, make_parser, require_files, run_main, setup_logging

log = logging.getLogger("train_locator")


def main(argv: Sequence[str] | None = None) -> int:
    from tmsp.locator import LocatorConfig, LocatorTrainConfig

    p = make_parser(__doc__)
    p.add_argument("--scenes", nargs="+", required=True, metavar="NPZ", help="scene files of collect_grounding.py")
    p.add_argument("--out", required=True, help="folder for locator.safetensors + locator.json")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    add_config_options(p, LocatorTrainConfig)
    add_config_options(p, LocatorConfig)
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    require_files(a.scenes, "scene file", "write it with scripts/collect_grounding.py")
    import torch

    from tmsp.locator import cached_scene_features, save_locator, train_locator

    torch.set_num_threads(a.threads)
    cfg = config_from_args(LocatorTrainConfig, a)
    model_cfg = config_from_args(LocatorConfig, a)
    feats = cached_scene_features(a.scenes)
    model, metrics = train_locator(feats, cfg, model_cfg, log=log.info)
    save_locator(a.out, model, dict(metrics=metrics, train_config=vars(cfg), scenes=[Path(s).name for s in a.scenes]))
    print(json.dumps(metrics))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
