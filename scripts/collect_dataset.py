"""Collect a TMSP dataset: seeded ManiSkill scenes, candidate chunks, success labels.

    python scripts/collect_dataset.py --out data/paper --preset paper --workers 2
    python scripts/collect_dataset.py --out data/small --scenes 20 --seed 0
    python scripts/collect_dataset.py --out data/paper --preset paper --shard 0/4   # machine 0 of 4
    python scripts/collect_dataset.py --out data/paper --preset paper --backend ray --address auto  # a Ray cluster
    python scripts/collect_dataset.py --out data/mine --scenes 20 --policy mypkg.policies:make_policy
    python scripts/collect_dataset.py --out data/cam --scenes 200 --camera-jitter 15,15,0.10  # camera poses

Re-running the same command resumes: complete shards are kept, the rest are collected (a folder
collected with another config is refused; one driver at a time holds its collect.lock). With
--backend ray each shard is one Ray task, retried (--retries) when it raises or its worker dies. The
candidates are the project's candidate slots (--candidates), or with --policy package.module:factory
a user's policy (a callable (env, rng) -> ChunkPolicy, see tmsp_gym.policy), asked --num-candidates
times per scene; each sample's mode is its chunk's ``mode``.
"""

from __future__ import annotations

import argparse
import json
import sys

from agents.factories import LEAD_INS, CandidateSlotsFactory, is_spec, lead_in_factory
from tmsp.cli import add_config_options, config_from_args, make_parser, run_main, setup_logging
from tmsp_gym.camera import CameraJitter
from tmsp_gym.collect import PRESETS, CollectConfig, collect
from tmsp_gym.policy import PolicyFactory, load_policy_factory

SLOTS_HELP = ("candidate slots per scene: expert, failure (a drawn mode), a mode name, or bc / bc_sample "
              "(the BC policy's most likely / a sampled chunk)")


def build_parser() -> argparse.ArgumentParser:
    p = make_parser(__doc__)
    add_config_options(p, CollectConfig, skip=("split_scenes", "policy", "policy_args", "shard_index", "num_shards",
                                                   "camera_jitter"),
                       options=dict(candidates=dict(help=SLOTS_HELP), lead_in=dict(help=(
                           "start each scene after this policy's failed chunk (frames after a failure): one of "
                           f"{', '.join(LEAD_INS)} or package.module:factory"))))
    p.add_argument("--preset", choices=sorted(PRESETS), default=None, help="a named size (paper: 13,915 samples)")
    p.add_argument("--scenes", type=int, default=None, help="total scenes, split 80/10/10 (overrides the preset)")
    p.add_argument("--shard", default="0/1", help="i/n: collect only shard i of n")
    p.add_argument("--policy", dest="policy_spec", default=None, metavar="SPEC",  # not CollectConfig.policy's default
                   help="a user's policy factory, package.module:factory, proposes the candidates instead of the slots")
    p.add_argument("--num-candidates", type=int, default=len(p.get_default("candidates")),
                   help="with --policy: candidates per scene (the policy is asked this many times)")
    p.add_argument("--camera-jitter", dest="camera_jitter_spec", default=None, metavar="YAW,PITCH,SHIFT",
                   help="move the camera per scene: yaw and pitch (degrees) about its look-at point on the table and a "
                        "shift (metres), each magnitude HIGH (in [0, HIGH]) or LOW:HIGH, with a random sign, e.g. "
                        "15,15,0.10 or the band 15:20,15:20,0.10:0.13 (default: the fixed camera)")
    p.add_argument("--bc-checkpoint", default=None, help="BC policy for bc slots and lead-ins (default: agents/checkpoints/bc-default)")
    return p


def parse_args(argv=None) -> CollectConfig:
    p = build_parser()
    return collect_config(p, p.parse_args(argv))


def collect_config(p: argparse.ArgumentParser, a: argparse.Namespace) -> CollectConfig:
    """The config of the parsed options: --preset and --scenes give the split sizes, --shard the shard,
    --policy a user's policy asked --num-candidates times instead of the candidate slots."""
    kwargs = dict(PRESETS[a.preset]) if a.preset else {}
    if a.scenes is not None:
        if a.scenes < 1:
            p.error(f"--scenes must be >= 1, got {a.scenes}")
        n_val = max(1, a.scenes // 10) if a.scenes >= 3 else 0  # 1 or 2 scenes: all train
        kwargs["split_scenes"] = (a.scenes - 2 * n_val, n_val, n_val)
    slots_given = tuple(a.candidates) != p.get_default("candidates")
    if a.policy_spec is not None:
        if slots_given or a.num_candidates < 1:
            p.error(f"--policy takes --num-candidates >= 1, not --candidates; got {a.candidates}, {a.num_candidates}")
        kwargs.update(candidates=(a.policy_spec,) * a.num_candidates, policy=a.policy_spec)
    else:
        CandidateSlotsFactory(tuple(a.candidates))  # checks the slot names before anything runs
    if a.lead_in is not None and not is_spec(a.lead_in) and a.lead_in not in LEAD_INS:
        p.error(f"--lead-in must be one of {LEAD_INS} or package.module:factory, got {a.lead_in!r}")
    try:
        i, n = (int(x) for x in a.shard.split("/"))
    except ValueError:
        p.error(f"--shard must look like i/n, got {a.shard!r}")
    if a.camera_jitter_spec is not None:
        try:
            kwargs["camera_jitter"] = CameraJitter.parse(a.camera_jitter_spec)
        except ValueError as e:
            p.error(f"--camera-jitter: {e}")
    return config_from_args(CollectConfig, a, shard_index=i, num_shards=n,
                            policy_args=dict(bc_checkpoint=a.bc_checkpoint), **kwargs)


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
    cfg = collect_config(p, a)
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
