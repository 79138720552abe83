"""Measure a grounding locator on labelled scenes it was not trained on.

    python scripts/eval_locator.py --locator tmsp/checkpoints/tmsp-default/locator \
        --scenes data/grounding_after/noisy_expert_part0.npz --json docs/bench/locator/shipped_after_failure.json

Per map (target object, destination): the share of scenes whose most likely cell is the labelled
one, and the median and 90th-percentile error of the read position in pixels, over all scenes of
the files and per task family. The scene files come from ``collect_grounding.py`` (with
``--lead-in`` for frames after a failed chunk).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

from tmsp.cli import make_parser, require_files, run_main, setup_logging


def main(argv: Sequence[str] | None = None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--locator", required=True, help="locator folder (locator.safetensors + locator.json)")
    p.add_argument("--scenes", nargs="+", required=True, metavar="NPZ", help="scene files of collect_grounding.py")
    p.add_argument("--json", default=None, help="write the metrics here (written whole, then renamed)")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    require_files(a.scenes, "scene file", "write it with scripts/collect_grounding.py")
    import torch

    from tmsp.locator import FAMILIES, cached_scene_features, load_locator, locator_metrics
    from tmsp.storage import write_json_atomic

    torch.set_num_threads(a.threads)
    model, _ = load_locator(a.locator)
    feats = cached_scene_features(a.scenes)
    every = torch.arange(len(feats["uv"]))
    report = dict(locator=a.locator, scenes=[Path(s).name for s in a.scenes], count=len(every),
                  all=locator_metrics(model, feats, every))
    for k, family in enumerate(FAMILIES):
        idx = every[feats["family"] == k]
        if len(idx):
            report[family] = locator_metrics(model, feats, idx)
    print(json.dumps(report, indent=1))
    if a.json:
        write_json_atomic(a.json, report)
    print(summary_line(report, a.json))
    return 0


def summary_line(report: dict, json_path: str | None) -> str:
    """The figures of all scenes in one line: family accuracy and, per map, top-cell accuracy and median error."""
    every = report["all"]
    maps = [f"{name} cell {m['cell_accuracy']:.3f}, median {m['median_px']:.1f} px"
            for name in ("target", "destination") if (m := every[name])["labels"]]
    return (f"eval_locator: {report['count']} scenes, family {every['family_accuracy']:.3f}; {'; '.join(maps)}"
            + (f" -> {json_path}" if json_path else ""))


if __name__ == "__main__":
    sys.exit(run_main(main))
