"""The wasted-execution benchmark: the same seeded episodes and policies with the TMSP filter off,
in reject mode and in replan mode; every rejection audited in the simulator.

    python scripts/eval_filter.py --json docs/bench/eval_filter.json --curve docs/figures/filter_tradeoff.png
    python scripts/eval_filter.py --policies --policy mypkg.policies:make_policy --json runs/mine.json

``--policies`` names the project's policies; ``--policy package.module:factory`` (repeatable) adds a
user's: a callable (env, rng) -> ChunkPolicy (see tmsp_gym.policy), run beside them under its spec.

Prints a markdown table; the JSON holds every count per task and policy, the pooled totals with
``wasted_execution_reduction`` and ``false_rejection_rate`` per filter-on mode, and the threshold sweep.
"""

from __future__ import annotations

import os
import sys

from agents.factories import PROJECT_POLICIES, policy_factory
from tmsp.cli import (
    add_config_options,
    config_from_args,
    make_parser,
    prepare_outputs,
    run_main,
    setup_logging,
)
from tmsp.storage import write_json_atomic
from tmsp_gym.bench_report import markdown_table, percent
from tmsp_gym.benchmark import BenchConfig, run_benchmark
from tmsp_gym.policy import load_policy_factory
from tmsp_gym.provenance import provenance


def plot_curve(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sweep = result["pooled"]["sweep"]
    fig, ax = plt.subplots(figsize=(4.8, 3.8))
    ax.plot([r["false_rejection_rate"] for r in sweep], [r["wasted_saved"] for r in sweep], "o-", ms=3,
            label="threshold sweep (filter-off proposals)")
    for mode, marker in (("reject", "s"), ("replan", "^")):
        if mode in result["pooled"]:
            vs = result["pooled"][mode]["vs_off"]
            if vs["wasted_execution_reduction"] is not None:
                ax.plot(vs["false_rejection_rate"], vs["wasted_execution_reduction"], marker, ms=8, label=f"{mode} (measured)")
    ax.axvline(0.10, color="grey", lw=0.8, ls="--")
    ax.axhline(0.70, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("false-rejection rate")
    ax.set_ylabel("wasted executions saved")
    raised = result["config"]["raise_per_failure"]
    ax.set_title(f"TMSP filter, threshold {result['threshold']:.2f}, raise {raised:g} per failure")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=120)
    os.replace(tmp, path)


def main(argv=None) -> int:
    p = make_parser(__doc__)
    add_config_options(p, BenchConfig, skip=("policy_args",), options=dict(policies=dict(
        nargs="*", choices=PROJECT_POLICIES, help="the project's proposing policies (none: only --policy ones)")))
    p.add_argument("--policy", action="append", default=[], metavar="SPEC",
                   help="a user's policy factory, package.module:factory (repeat for several)")
    p.add_argument("--bc-checkpoint", default=None, help="the bc policy's folder (default: agents/checkpoints/bc-default)")
    p.add_argument("--json", default=None, help="write everything here")
    p.add_argument("--curve", default=None, help="write the trade-off curve PNG here")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    policies = {name: policy_factory(name, a.bc_checkpoint) for name in a.policies}
    try:
        policies |= {spec: load_policy_factory(spec) for spec in a.policy}
    except ValueError as e:
        p.error(str(e))
    if not policies:
        p.error("no policy: name some with --policies or give --policy package.module:factory")
    prepare_outputs(a.json, a.curve)
    cfg = config_from_args(BenchConfig, a, policies=tuple(policies), policy_args=dict(bc_checkpoint=a.bc_checkpoint))
    result = run_benchmark(cfg, policies)
    print(markdown_table(result))
    if a.json:
        write_json_atomic(a.json, dict(**result, **provenance()))
    if a.curve:
        plot_curve(result, a.curve)
    pooled = result["pooled"]
    parts = [f"{m}: wasted cut {percent(pooled[m]['vs_off']['wasted_execution_reduction'])}, false rejections "
             f"{percent(pooled[m]['vs_off']['false_rejection_rate'])}, success {pooled[m]['summary']['success_rate']:.2f}"
             for m in cfg.modes if m != "off"]
    point = f"threshold {result['threshold']:.2f}, raise {result['config']['raise_per_failure']:g} per failure"
    print(f"eval_filter: {result['seconds']:.0f} s at {point}; off: success {pooled['off']['summary']['success_rate']:.2f}; "
          + "; ".join(parts))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
