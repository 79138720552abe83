"""Train the behaviour-cloning chunk policy (agents.bc) on expert plans of freshly reset scenes,
then measure it on held-out scenes: localisation error and task success of its chunks.

    python scripts/train_bc.py --out agents/checkpoints/bc-default --scenes 200 --eval-scenes 20
"""

from __future__ import annotations

import sys
import time
from typing import Any

from tmsp.cli import (
    add_config_options,
    config_from_args,
    make_parser,
    prepare_outputs,
    run_main,
    setup_logging,
)

TRAIN_SEED_BASE = 500_000  # BC's scenes: disjoint from the dataset's and from eval_filter's seeds
HELD_OUT_SEED_BASE = 600_000
ENV_IDS = ("TMSPPick-v1", "TMSPPlace-v1", "TMSPPush-v1")


def evaluate_bc(net, env_ids, seeds, settle_steps: int = 10, progress: bool = False) -> dict:
    """Per family: success of the BC policy's first proposal, and its target error in metres."""
    import numpy as np
    from tqdm import tqdm

    from agents.bc import BCPolicy
    from tmsp_gym import make_env
    from tmsp_gym.sim import Snapshot, run_chunk

    out = {}
    for env_id in env_ids:
        env = make_env(env_id)
        policy = BCPolicy(env, net)
        successes, errors = [], []
        for seed in tqdm(seeds, desc=f"held out {env_id}", unit="scene", disable=not progress):
            env.reset(seed=seed)
            Snapshot(env).restore()
            chunk = policy.propose()
            base: Any = env.unwrapped  # a ManiSkill BaseEnv
            truth = base.task_spec().target_actor.pose.p[0].cpu().numpy()
            errors.append(float(np.linalg.norm(np.asarray(chunk.info["target"])[:2] - truth[:2])))
            successes.append(run_chunk(env, chunk.actions, settle_steps)[1])
        env.close()
        out[env_id] = dict(success_rate=float(np.mean(successes)), target_error_m_median=float(np.median(errors)),
                           scenes=len(seeds))
    return out


def main(argv=None) -> int:
    from agents.bc import BCConfig, collect_bc_data, save_bc, train_bc

    p = make_parser(__doc__)
    p.add_argument("--out", default="agents/checkpoints/bc-default", help="checkpoint folder")
    p.add_argument("--scenes", type=int, default=200, help="training scenes per task family")
    p.add_argument("--eval-scenes", type=int, default=20, help="held-out scenes per family")
    add_config_options(p, BCConfig)
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    a = p.parse_args(argv)
    if a.scenes < 1 or a.eval_scenes < 1:
        p.error(f"--scenes and --eval-scenes must be >= 1, got {a.scenes} and {a.eval_scenes}")
    setup_logging(a.verbose)
    cfg = config_from_args(BCConfig, a)  # validates before the collection starts
    prepare_outputs(f"{a.out}/metrics.json")
    from tmsp.storage import write_json_atomic
    from tmsp_gym.provenance import provenance

    progress = not a.no_progress
    t0 = time.perf_counter()
    data = collect_bc_data(list(ENV_IDS), list(range(TRAIN_SEED_BASE, TRAIN_SEED_BASE + a.scenes)), progress=progress)
    net, log = train_bc(data, cfg, progress=progress)
    held_out = list(range(HELD_OUT_SEED_BASE, HELD_OUT_SEED_BASE + a.eval_scenes))
    metrics = evaluate_bc(net, ENV_IDS, held_out, progress=progress)
    meta = dict(scenes_per_family=a.scenes, train_seed_base=TRAIN_SEED_BASE, held_out=metrics,
                final_train_loss=log["train_loss"][-1], seconds=time.perf_counter() - t0, **provenance())
    save_bc(a.out, net, meta)
    write_json_atomic(f"{a.out}/metrics.json", meta)
    summary = ", ".join(f"{k}: {v['success_rate']:.2f} success, {100 * v['target_error_m_median']:.1f} cm" for k, v in metrics.items())
    print(f"BC policy -> {a.out} ({meta['seconds']:.0f} s); held out: {summary}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
