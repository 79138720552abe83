"""Collect a TMSP dataset: seeded ManiSkill scenes, candidate chunks, success labels.

    python scripts/collect_dataset.py --out data/paper --preset paper --workers 2
    python scripts/collect_dataset.py --out data/small --scenes 20 --seed 0
    python scripts/collect_dataset.py --out data/paper --preset paper --shard 0/4   # machine 0 of 4
    python scripts/collect_dataset.py --out data/paper --preset paper --backend ray --address auto  # a Ray cluster
    python scripts/collect_dataset.py --out data/mine --scenes 20 --policy mypkg.policies:make_policy
    python scripts/collect_dataset.py --out data/cam --scenes 200 --camera-jitter 15,15,0.10  # camera poses
    python scripts/collect_dataset.py --out data/stock --scenes 100 --env-ids PickCube-v1 StackCube-v1 \
        --policy motion_planner --perturb --num-candidates 5   # stock tasks, the planner and perturbations

Re-running the same command resumes: complete shards are kept, the rest are collected (a folder
collected with another config is refused; one driver at a time holds its collect.lock). With
--backend ray each shard is one Ray task, retried (--retries) when it raises or its worker dies. The
candidates are the project's candidate slots (--candidates), or with --policy a project policy by
name or a user's, package.module:factory (a callable (env, rng) -> ChunkPolicy, see tmsp_gym.policy),
asked --num-candidates times per scene; each sample's mode is its chunk's ``mode``. With --perturb
the policy is asked once per scene and the other candidates are generic perturbations of its chunk
(tmsp_gym.perturb). The envs are built with the policy's env options (its ``env_kwargs``: control
mode, time limit) under --env-kwargs; envs with no instructions of their own take --instructions.
"""

from __future__ import annotations

import argparse
import json
import sys

from agents.factories import (
    LEAD_INS,
    PROJECT_POLICIES,
    CandidateSlotsFactory,
    is_spec,
    lead_in_factory,
    policy_factory,
)
from tmsp.cli import add_config_options, config_from_args, make_parser, run_main, setup_logging
from tmsp_gym.camera import CameraJitter
from tmsp_gym.collect import PRESETS, CollectConfig, collect
from tmsp_gym.perturb import Perturbed
from tmsp_gym.policy import PolicyFactory

SLOTS_HELP = ("candidate slots per scene: expert, failure (a drawn mode), a mode name, or bc / bc_sample "
              "(the BC policy's most likely / a sampled chunk)")


def build_parser() -> argparse.ArgumentParser:
    p = make_parser(__doc__)
    add_config_options(p, CollectConfig, skip=("split_scenes", "policy", "policy_args", "shard_index", "num_shards",
                                                "camera_jitter", "env_kwargs", "instructions", "perturb"),
                       options=dict(candidates=dict(help=SLOTS_HELP), lead_in=dict(help=(
                           "start each scene after this policy's failed chunk (frames after a failure): one of "
                           f"{', '.join(LEAD_INS)} or package.module:factory"))))
    p.add_argument("--preset", choices=sorted(PRESETS), default=None, help="a named size (paper: 13,915 samples)")
    p.add_argument("--scenes", type=int, default=None, help="total scenes, split 80/10/10 (overrides the preset)")
    p.add_argument("--shard", default="0/1", help="i/n: collect only shard i of n")
    p.add_argument("--policy", dest="policy_spec", default=None, metavar="NAME|SPEC",  # not CollectConfig.policy's default
                   help=f"a project policy ({', '.join(PROJECT_POLICIES)}) or a user's policy factory, "
                        "package.module:factory, proposes the candidates instead of the slots")
    p.add_argument("--perturb", action="store_true",
                   help="with --policy: candidate 0 is the policy's chunk, the others generic perturbations of it")
    p.add_argument("--env-kwargs", type=json.loads, default={}, metavar="JSON",
                   help='make_env options over the policy\'s own, e.g. \'{"max_episode_steps": 800}\'')
    p.add_argument("--instructions", dest="instructions_file", default=None, metavar="FILE.json",
                   help='instructions per env id, {"MyEnv-v1": ["do this", ...]}: one is chosen per scene')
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
        if not is_spec(a.policy_spec) and a.policy_spec not in PROJECT_POLICIES:
            p.error(f"--policy must be one of {PROJECT_POLICIES} or package.module:factory, got {a.policy_spec!r}")
        kwargs.update(candidates=(a.policy_spec,) * a.num_candidates, policy=a.policy_spec, perturb=a.perturb)
    elif a.perturb:
        p.error("--perturb perturbs the chunks of a --policy: give one")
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
    if a.instructions_file is not None:
        kwargs["instructions"] = read_instructions(p, a.instructions_file)
    if not isinstance(a.env_kwargs, dict):
        p.error(f"--env-kwargs must be a JSON object, got {a.env_kwargs!r}")
    return config_from_args(CollectConfig, a, shard_index=i, num_shards=n, env_kwargs=a.env_kwargs,
                            policy_args=dict(bc_checkpoint=a.bc_checkpoint), **kwargs)


def read_instructions(p: argparse.ArgumentParser, path: str) -> dict[str, tuple[str, ...]]:
    """The --instructions file: a JSON object of env id -> list of instructions."""
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, ValueError) as e:
        p.error(f"--instructions {path}: not a readable JSON file ({e})")
    if not isinstance(data, dict) or not all(isinstance(v, list) for v in data.values()):
        p.error(f'--instructions {path}: expected {{"EnvId-v1": ["an instruction", ...]}}, got {str(data)[:200]}')
    return {k: tuple(v) for k, v in data.items()}


def policies_for(cfg: CollectConfig) -> tuple[PolicyFactory, PolicyFactory | None]:
    """The candidate and lead-in factories ``cfg`` names: the project's slots and lead-ins or users' specs."""
    bc_checkpoint = cfg.policy_args.get("bc_checkpoint")
    if is_spec(cfg.policy) or cfg.policy in PROJECT_POLICIES:
        candidates: PolicyFactory = policy_factory(cfg.policy, bc_checkpoint)
    else:
        candidates = CandidateSlotsFactory(cfg.candidates, bc_checkpoint)
    if cfg.perturb:
        candidates = Perturbed(candidates)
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
