"""The wasted-execution benchmark: the same seeded episodes and policies with the TMSP filter off,
in reject mode and in replan mode; every rejection audited in the simulator.

    python scripts/eval_filter.py --blocks 4 5 6 7 --modes off reject --json runs/report.json
    python scripts/eval_filter.py --role dev --blocks 1 --json runs/dev1.json
    python scripts/eval_filter.py --policies --policy mypkg.policies:make_policy --json runs/mine.json
    python scripts/eval_filter.py --backend ray --address auto --json runs/report.json

Cells are every (task, policy) pair a policy's factory supports (its ``env_ids``; see
tmsp_gym.policy). ``--policies`` names the project's policies; ``--policy package.module:factory``
(repeatable) adds a user's: a callable (env, rng) -> ChunkPolicy, run beside them under its spec.

Protocol: ``--blocks`` runs several episode blocks, pooled (``--seed B`` is ``--blocks B``). Role
"report" (the default) refuses the blocks the checkpoint's operating point was chosen on (its
``threshold_source.dev_blocks``); ``--role dev`` runs anywhere and marks the result "dev".

Resume: with ``--json OUT`` every finished episode is appended to ``OUT.episodes.jsonl``; the same
command again skips the episodes already there and runs the rest. An episode that raises is kept
as an error (not run again unless ``--retry-errors``) and the run goes on.

Fan-out: ``--backend local --workers N`` runs N local processes; ``--backend ray`` one Ray task per
episode, on a local Ray (``--workers`` CPUs) or the cluster at ``--address`` ("auto": the one this
machine joined with ``ray start``). Only this process writes the log and the JSON.

Prints a markdown table, every rate with its 95 % interval; the JSON holds every count per task
and policy, the pooled figures with ``wasted_execution_reduction`` and ``false_rejection_rate``
(and their ``*_ci`` intervals) per filter-on mode, the threshold sweep, the errors, and ``bound``:
whether the checkpoint's false-rejection bound (``threshold_source.alpha``) held.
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
    shown_default,
)
from tmsp.storage import write_json_atomic
from tmsp_gym.bench_log import log_path_for
from tmsp_gym.bench_report import markdown_table, rate
from tmsp_gym.benchmark import EVAL_SEED_BASE, SEEDS_PER_BLOCK, BenchConfig, run_benchmark
from tmsp_gym.fanout import BACKENDS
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


HELD = {True: "held", False: "NOT held", None: "not measured (no proposal would have succeeded)"}


def summary_line(result: dict) -> str:
    """The run's one-line summary: the operating point, each mode's figures with their intervals,
    the errors and whether the checkpoint's bound held."""
    pooled = result["pooled"]
    parts = []
    for m in result["config"]["modes"]:
        s, vs = pooled[m]["summary"], pooled[m].get("vs_off")
        figures = f"success {rate(s['success_rate'], s['success_rate_ci'])}"
        if vs is not None:
            figures = (f"wasted cut {rate(vs['wasted_execution_reduction'], vs['wasted_execution_reduction_ci'])}, "
                       f"false rejections {rate(vs['false_rejection_rate'], vs['false_rejection_rate_ci'])}, {figures}")
        parts.append(f"{m}: {figures}")
    bound = result["bound"]
    held = "" if bound is None else "; bound alpha {:g}: {}".format(bound["alpha"], ", ".join(
        f"{m} {HELD[b['bound_held']]}" for m, b in bound["modes"].items()))
    point = f"threshold {result['threshold']:.2f}, raise {result['config']['raise_per_failure']:g} per failure"
    return (f"eval_filter ({result['role']}, blocks {result['blocks']}): {result['seconds']:.0f} s at {point}; "
            + "; ".join(parts) + f"; {result['errors']} errors" + held)


def main(argv=None) -> int:
    p = make_parser(__doc__)
    group = add_config_options(p, BenchConfig, skip=("policy_args", "blocks"), options=dict(policies=dict(
        nargs="*", choices=PROJECT_POLICIES, help="the project's proposing policies (none: only --policy ones)")))
    blocks = group.add_mutually_exclusive_group()
    blocks.add_argument("--blocks", type=int, nargs="+", default=None, metavar="B",
                        help=f"episode blocks, pooled: block B runs seeds {EVAL_SEED_BASE} + B * {SEEDS_PER_BLOCK} + i "
                             f"(default: {shown_default(BenchConfig.blocks)})")
    blocks.add_argument("--seed", type=int, default=None, metavar="B", help="one episode block: --blocks B")
    p.add_argument("--policy", action="append", default=[], metavar="SPEC",
                   help="a user's policy factory, package.module:factory (repeat for several)")
    p.add_argument("--bc-checkpoint", default=None, help="the bc policy's folder (default: agents/checkpoints/bc-default)")
    p.add_argument("--backend", choices=BACKENDS, default="local", help="where the episodes run")
    p.add_argument("--workers", type=int, default=1, help="local processes, or a local Ray's CPUs")
    p.add_argument("--address", default=None, help="a Ray cluster to join (--backend ray; 'auto': this machine's)")
    p.add_argument("--retry-errors", action="store_true", help="run again the episodes the log holds as errors")
    p.add_argument("--json", default=None, help="write everything here (and each episode to JSON.episodes.jsonl)")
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
    chosen = a.blocks if a.blocks is not None else [a.seed] if a.seed is not None else BenchConfig.blocks
    cfg = config_from_args(BenchConfig, a, policies=tuple(policies), blocks=tuple(chosen),
                           policy_args=dict(bc_checkpoint=a.bc_checkpoint))
    result = run_benchmark(cfg, policies, log_path=log_path_for(a.json) if a.json else None, backend=a.backend,
                           workers=a.workers, address=a.address, retry_errors=a.retry_errors)
    print(markdown_table(result))
    if a.json:
        write_json_atomic(a.json, dict(**result, **provenance()))
    if a.curve:
        plot_curve(result, a.curve)
    print(summary_line(result))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
