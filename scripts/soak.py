"""Soak test: 10,000 filter decisions and 500 episodes in one process, watching memory, file
descriptors and threads.

    python scripts/soak.py --json docs/bench/soak.json
    python scripts/soak.py --policy mypkg.policies:make_policy --decisions 2000 --episodes 100

Exit code 1 when memory grows by more than --rss-tolerance-mb after warm-up, or descriptors or
threads end above their warm-up count (the line names which grew).
"""

from __future__ import annotations

import sys

from agents.factories import PROJECT_POLICIES, policy_factory
from tmsp.cli import add_config_options, config_from_args, make_parser, run_main, setup_logging
from tmsp.storage import write_json_atomic
from tmsp_gym.provenance import provenance
from tmsp_gym.soak import SoakConfig, run_soak


def main(argv=None) -> int:
    p = make_parser(__doc__)
    add_config_options(p, SoakConfig, options=dict(policy=dict(
        help=f"proposing policy: one of {', '.join(PROJECT_POLICIES)} or package.module:factory")))
    p.add_argument("--json", default=None, help="write samples and verdicts here")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    cfg = config_from_args(SoakConfig, a)
    try:
        policy = policy_factory(cfg.policy)
    except ValueError as e:
        p.error(str(e))
    result = run_soak(cfg, policy)
    result.update(config=vars(a), **provenance())
    if a.json:
        write_json_atomic(a.json, result)
    flat = report_verdicts(result)
    print(f"soak: {cfg.decisions} decisions, {cfg.episodes} episodes: {'flat' if flat else 'NOT flat'}"
          + (f"; results in {a.json}" if a.json else ""))
    return 0 if flat else 1


def report_verdicts(result: dict) -> bool:
    """Print one line per soak verdict in ``result``; whether every one is flat."""
    flat = True
    for name in ("decisions", "episodes"):
        v = result.get(f"{name}_verdict")
        if v is None:
            continue
        flat &= v["flat"]
        print(f"{name}: RSS {v['rss_after_warmup_mb']:.0f} -> {v['rss_final_mb']:.0f} MB after warm-up "
              f"(growth {v['rss_growth_mb']:+.1f} MB), fds {v['fds_after_warmup']} -> {v['fds_final']}, "
              f"threads {v['threads_after_warmup']} -> {v['threads_final']}: "
              f"{'flat' if v['flat'] else 'NOT flat (grew: ' + ', '.join(v['grew']) + ')'}")
    return flat


if __name__ == "__main__":
    sys.exit(run_main(main))
