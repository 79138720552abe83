"""Soak test: 10,000 filter decisions and 500 episodes in one process, watching memory, file
descriptors and threads.

    python scripts/soak.py --json docs/bench/soak.json
    python scripts/soak.py --policy mypkg.policies:make_policy --decisions 2000 --episodes 100

Exit code 1 when memory grows by more than --rss-tolerance-mb after warm-up, or descriptors or
threads do not return to their warm-up count.
"""

from __future__ import annotations

import sys

from agents.factories import PROJECT_POLICIES, policy_factory
from tmsp.cli import make_parser, run_main, setup_logging
from tmsp.storage import write_json_atomic
from tmsp_gym.provenance import provenance
from tmsp_gym.soak import SoakConfig, run_soak


def main(argv=None) -> int:
    d = SoakConfig()
    p = make_parser(__doc__)
    p.add_argument("--decisions", type=int, default=d.decisions, help="filter decisions (scored, not executed)")
    p.add_argument("--episodes", type=int, default=d.episodes, help="episodes: reset + one filtered chunk")
    p.add_argument("--env-id", default=d.env_id, help="task")
    p.add_argument("--policy", default=d.policy, metavar="NAME|SPEC",
                   help=f"proposing policy: one of {', '.join(PROJECT_POLICIES)} or package.module:factory")
    p.add_argument("--seed", type=int, default=d.seed, help="first episode seed")
    p.add_argument("--sample-every", type=int, default=d.sample_every, help="decisions between resource samples")
    p.add_argument("--warmup", type=int, default=d.warmup, help="decisions left out of the memory trend")
    p.add_argument("--rss-tolerance-mb", type=float, default=d.rss_tolerance_mb, help="growth after warm-up that counts as flat")
    p.add_argument("--json", default=None, help="write samples and verdicts here")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    cfg = SoakConfig(decisions=a.decisions, episodes=a.episodes, env_id=a.env_id, policy=a.policy, seed=a.seed,
                     sample_every=a.sample_every, warmup=a.warmup, rss_tolerance_mb=a.rss_tolerance_mb,
                     progress=not a.no_progress)
    try:
        policy = policy_factory(cfg.policy)
    except ValueError as e:
        p.error(str(e))
    result = run_soak(cfg, policy)
    result.update(config=vars(a), **provenance())
    if a.json:
        write_json_atomic(a.json, result)
    flat = True
    for name in ("decisions", "episodes"):
        v = result.get(f"{name}_verdict")
        if v is None:
            continue
        flat &= v["flat"]
        print(f"{name}: RSS {v['rss_after_warmup_mb']:.0f} -> {v['rss_final_mb']:.0f} MB after warm-up "
              f"(growth {v['rss_growth_mb']:+.1f} MB), fds {v['fds_after_warmup']} -> {v['fds_final']}, "
              f"threads {v['threads_after_warmup']} -> {v['threads_final']}: {'flat' if v['flat'] else 'NOT flat'}")
    return 0 if flat else 1


if __name__ == "__main__":
    sys.exit(run_main(main))
