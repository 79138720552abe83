"""Collect a TMSP dataset: seeded ManiSkill scenes, candidate chunks, success labels.

    python scripts/collect_dataset.py --out data/paper --preset paper --workers 2
    python scripts/collect_dataset.py --out data/small --scenes 20 --seed 0
    python scripts/collect_dataset.py --out data/paper --preset paper --shard 0/4   # machine 0 of 4

Re-running the same command resumes: complete shards are kept, the rest are collected.
"""

from __future__ import annotations

import argparse
import json
import sys

from tmsp.cli import make_parser, run_main, setup_logging
from tmsp_gym.collect import LEAD_INS, PRESETS, SPLITS, CollectConfig, collect

D = CollectConfig  # the dataclass's field defaults are the options' defaults


def build_parser() -> argparse.ArgumentParser:
    p = make_parser(__doc__)
    p.add_argument("--out", required=True, help="dataset folder (created; resumed if it exists)")
    p.add_argument("--preset", choices=sorted(PRESETS), default=None, help="a named size (paper: 13,915 samples)")
    p.add_argument("--scenes", type=int, default=None, help="total scenes, split 80/10/10 (overrides the preset)")
    p.add_argument("--seed", type=int, default=D.seed, help="collection seed")
    p.add_argument("--workers", type=int, default=D.workers, help="parallel processes")
    p.add_argument("--shard", default="0/1", help="i/n: collect only shard i of n")
    p.add_argument("--splits", nargs="+", choices=SPLITS, default=list(SPLITS),
                   help="collect only these splits' shards (default: all)")
    p.add_argument("--scenes-per-shard", type=int, default=D.scenes_per_shard, help="scenes per HDF5 shard")
    p.add_argument("--camera-size", type=int, default=D.camera_size, help="frame width = height in pixels")
    p.add_argument("--env-ids", nargs="+", default=None, help=f"tasks to cycle through (default: {' '.join(D.env_ids)})")
    p.add_argument(
        "--candidates", nargs="+", default=None,
        help="candidate slots per scene: expert, failure (a drawn mode), a mode name, or bc / bc_sample "
        f"(the BC policy's most likely / a sampled chunk) (default: {' '.join(D.candidates)})",
    )
    p.add_argument("--bc-checkpoint", default=None, help="BC policy for bc slots (default: agents/checkpoints/bc-default)")
    p.add_argument("--lead-in", choices=LEAD_INS, default=None,
                   help="start each scene after this policy's failed chunk (frames after a failure; default: none)")
    p.add_argument("--settle-steps", type=int, default=D.settle_steps, help="steps holding the last action before labelling")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def parse_args(argv=None) -> CollectConfig:
    p = build_parser()
    return config_from_args(p, p.parse_args(argv))


def config_from_args(p: argparse.ArgumentParser, a: argparse.Namespace) -> CollectConfig:
    kwargs = dict(PRESETS[a.preset]) if a.preset else {}
    if a.scenes is not None:
        if a.scenes < 1:
            p.error(f"--scenes must be >= 1, got {a.scenes}")
        n_val = max(1, a.scenes // 10) if a.scenes >= 3 else 0  # 1 or 2 scenes: all train
        kwargs["split_scenes"] = (a.scenes - 2 * n_val, n_val, n_val)
    if a.env_ids:
        kwargs["env_ids"] = tuple(a.env_ids)
    if a.candidates:
        kwargs["candidates"] = tuple(a.candidates)
    try:
        i, n = (int(x) for x in a.shard.split("/"))
    except ValueError:
        p.error(f"--shard must look like i/n, got {a.shard!r}")
    return CollectConfig(
        out=a.out, seed=a.seed, workers=a.workers, shard_index=i, num_shards=n, splits=tuple(a.splits),
        scenes_per_shard=a.scenes_per_shard, settle_steps=a.settle_steps, camera_size=a.camera_size, progress=not a.no_progress,
        bc_checkpoint=a.bc_checkpoint, lead_in=a.lead_in, **kwargs,
    )


def main(argv=None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    cfg = config_from_args(p, a)
    summary = collect(cfg)
    m = summary["manifest"]
    splits = ", ".join(f"{s} {m['splits'][s].get('samples', 0)}" for s in ("train", "val", "test"))
    frac = summary["success_fraction"]
    print(json.dumps(summary["timing"]))
    print(
        f"collected {summary['samples_collected']} samples in {summary['shards_collected']} shards "
        f"({summary['shards_skipped']} already done); success {frac if frac is None else round(frac, 3)}; "
        f"dataset: {splits}; complete={m['complete']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
