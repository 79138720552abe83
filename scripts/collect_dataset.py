"""Collect a TMSP dataset: seeded ManiSkill scenes, candidate chunks, success labels.

    python scripts/collect_dataset.py --out data/paper --preset paper --workers 2
    python scripts/collect_dataset.py --out data/small --scenes 20 --seed 0
    python scripts/collect_dataset.py --out data/paper --preset paper --shard 0/4   # machine 0 of 4
    python scripts/collect_dataset.py --out data/mine --scenes 20 --policy mypkg.policies:make_policy

Re-running the same command resumes: complete shards are kept, the rest are collected. The
candidates are the project's candidate slots (--candidates), or with --policy package.module:factory
a user's policy (a callable (env, rng) -> ChunkPolicy, see tmsp_gym.policy), asked --num-candidates
times per scene; each sample's mode is its chunk's ``mode``.
"""

from __future__ import annotations

import argparse
import json
import sys

from agents.factories import LEAD_INS, CandidateSlotsFactory, is_spec, lead_in_factory
from tmsp.cli import make_parser, run_main, setup_logging
from tmsp_gym.collect import PRESETS, SPLITS, CollectConfig, collect
from tmsp_gym.policy import PolicyFactory, load_policy_factory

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
    p.add_argument("--policy", default=None, metavar="SPEC",
                   help="a user's policy factory, package.module:factory, proposes the candidates instead of the slots")
    p.add_argument("--num-candidates", type=int, default=len(D.candidates),
                   help="with --policy: candidates per scene (the policy is asked this many times)")
    p.add_argument("--bc-checkpoint", default=None, help="BC policy for bc slots and lead-ins (default: agents/checkpoints/bc-default)")
    p.add_argument("--lead-in", default=None, metavar="NAME|SPEC",
                   help=f"start each scene after this policy's failed chunk (frames after a failure): one of "
                        f"{', '.join(LEAD_INS)} or package.module:factory (default: none)")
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
    if a.policy is not None:
        if a.candidates or a.num_candidates < 1:
            p.error(f"--policy takes --num-candidates >= 1, not --candidates; got {a.candidates}, {a.num_candidates}")
        kwargs.update(candidates=(a.policy,) * a.num_candidates, policy=a.policy)
    elif a.candidates:
        kwargs["candidates"] = tuple(a.candidates)
        CandidateSlotsFactory(tuple(a.candidates))  # checks the slot names before anything runs
    if a.lead_in is not None and not is_spec(a.lead_in) and a.lead_in not in LEAD_INS:
        p.error(f"--lead-in must be one of {LEAD_INS} or package.module:factory, got {a.lead_in!r}")
    try:
        i, n = (int(x) for x in a.shard.split("/"))
    except ValueError:
        p.error(f"--shard must look like i/n, got {a.shard!r}")
    return CollectConfig(
        out=a.out, seed=a.seed, workers=a.workers, shard_index=i, num_shards=n, splits=tuple(a.splits),
        scenes_per_shard=a.scenes_per_shard, settle_steps=a.settle_steps, camera_size=a.camera_size, progress=not a.no_progress,
        lead_in=a.lead_in, policy_args=dict(bc_checkpoint=a.bc_checkpoint), **kwargs,
    )


def policies_for(cfg: CollectConfig) -> tuple[PolicyFactory, PolicyFactory | None]:
    """The candidate and lead-in factories ``cfg`` names: the project's slots and lead-ins or users' specs."""
    bc_checkpoint = cfg.policy_args.get("bc_checkpoint")
    if is_spec(cfg.policy):
        candidates: PolicyFactory = load_policy_factory(cfg.policy)
    else:
        candidates = CandidateSlotsFactory(cfg.candidates, bc_checkpoint)
    lead_in = lead_in_factory(cfg.lead_in, bc_checkpoint) if cfg.lead_in is not None else None
    return candidates, lead_in


def main(argv=None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    cfg = config_from_args(p, a)
    try:
        candidates, lead_in = policies_for(cfg)
    except ValueError as e:
        p.error(str(e))
    summary = collect(cfg, candidates, lead_in)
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
