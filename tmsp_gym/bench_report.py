"""The wasted-execution benchmark's accounting and report, on plain result dicts (no simulator):
per-episode counts summed into a cell's and the pooled summaries, filter-on figures against
filter-off, the threshold sweep, AUROC over the logged proposals, and the markdown table.
Definitions in docs/BENCHMARKS.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from tmsp.metrics import binary_metrics

if TYPE_CHECKING:
    from tmsp_gym.benchmark import BenchConfig

CONTROL_HZ = 20.0  # ManiSkill's Panda control frequency: robot seconds = steps / 20


@dataclass
class ProposalLog:
    """Every proposal the filter saw, with its score and its true outcome (executed or audited)."""

    p: list[float] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)
    # Failed executions earlier in the episode: tells first proposals from re-asks after a failure.
    failures_before: list[int] = field(default_factory=list)
    # Proposals rejected since the last execution: tells the policy's first proposal from a state
    # from its re-asks there.
    rejections_before: list[int] = field(default_factory=list)

    def add(self, record: dict, failures_before: int = 0, rejections_before: int = 0) -> None:
        """Log the scored candidates of one decision whose outcome is known (executed or audited)."""
        audits = record["audit"].get("would_succeed", []) if record["audit"] else []
        for i, p in enumerate(record["p_candidates"]):
            outcome = audits[i] if i < len(audits) else None
            if i == record["chosen"]:
                outcome = record["chunk_success"]
            if outcome is not None and np.isfinite(p):
                self.p.append(float(p))
                self.success.append(bool(outcome))
                self.failures_before.append(int(failures_before))
                self.rejections_before.append(int(rejections_before))


def summarise(episodes: list[dict]) -> dict[str, Any]:
    """Totals and rates over episodes of one (env, policy, mode)."""
    total = {k: sum(e[k] for e in episodes) for k in (
        "proposals", "decisions", "executed", "rejected", "wasted_executions", "executed_steps", "wasted_steps",
        "execution_time_s", "wasted_time_s", "decision_time_s", "true_rejections", "false_rejections", "replans")}
    firsts = [e["attempts_to_first_success"] for e in episodes if e["attempts_to_first_success"] is not None]
    return dict(
        episodes=len(episodes), **total,
        wasted_robot_s=total["wasted_steps"] / CONTROL_HZ,
        success_rate=float(np.mean([e["success"] for e in episodes])),
        attempts_to_first_success=float(np.mean(firsts)) if firsts else None,
        decision_over_execution=total["decision_time_s"] / total["execution_time_s"] if total["execution_time_s"] else None,
        # On a robot a chunk takes its steps at the control rate; the CPU sim runs ~5x faster than that.
        decision_over_robot_time=total["decision_time_s"] / (total["executed_steps"] / CONTROL_HZ) if total["executed_steps"] else None,
        decision_ms_per_decision=1000 * total["decision_time_s"] / max(total["decisions"], 1),
        execution_ms_per_chunk=1000 * total["execution_time_s"] / max(total["executed"], 1),
    )


def compare(off: dict, on: dict, executed_successes_on: int) -> dict[str, Any]:
    """Filter-on figures against filter-off over the same seeds."""
    would_succeed = on["false_rejections"] + executed_successes_on
    audited_failures = on["true_rejections"] + on["wasted_executions"]
    rejected_audited = on["true_rejections"] + on["false_rejections"]
    return dict(
        wasted_execution_reduction=1.0 - on["wasted_executions"] / off["wasted_executions"] if off["wasted_executions"] else None,
        false_rejection_rate=on["false_rejections"] / would_succeed if would_succeed else 0.0,
        reject_precision=on["true_rejections"] / rejected_audited if rejected_audited else None,
        reject_recall=on["true_rejections"] / audited_failures if audited_failures else None,
        success_rate_change=on["success_rate"] - off["success_rate"],
    )


def threshold_sweep(log_off: ProposalLog, thresholds) -> list[dict[str, float]]:
    """Per proposal of the filter-off run: failures caught vs successes rejected at each threshold."""
    p, y = np.asarray(log_off.p), np.asarray(log_off.success, dtype=bool)
    rows = []
    for t in thresholds:
        reject = p < t
        rows.append(dict(
            threshold=float(t),
            wasted_saved=float(reject[~y].mean()) if (~y).any() else 0.0,
            false_rejection_rate=float(reject[y].mean()) if y.any() else 0.0,
        ))
    return rows


def summarise_cell(cell: dict[str, Any], cfg: BenchConfig) -> dict[str, Any]:
    """A cell's per-mode summaries, filter-on figures against off, and its threshold sweep, from its
    episodes and logged proposals."""
    for mode in cfg.modes:
        cell[mode]["summary"] = summarise(cell[mode]["episodes"])
    off = cell["off"]["summary"]
    for mode in cfg.modes:
        if mode != "off":
            on = cell[mode]["summary"]
            cell[mode]["vs_off"] = compare(off, on, on["executed"] - on["wasted_executions"])
    cell["sweep"] = threshold_sweep(ProposalLog(**cell["proposals"]["off"]), cfg.sweep)
    return cell


def pool_cells(results: dict, cfg: BenchConfig) -> dict[str, Any]:
    """Totals over every env and policy, per mode, and the reductions over the pooled totals."""
    pooled: dict[str, Any] = {}
    for mode in cfg.modes:
        episodes = [e for cell in results.values() for e in cell[mode]["episodes"]]
        pooled[mode] = dict(summary=summarise(episodes))
    for mode in cfg.modes:
        if mode != "off":
            on = pooled[mode]["summary"]
            pooled[mode]["vs_off"] = compare(pooled["off"]["summary"], on, on["executed"] - on["wasted_executions"])
    off_log = ProposalLog()
    for cell in results.values():
        off_log.p += cell["proposals"]["off"]["p"]
        off_log.success += cell["proposals"]["off"]["success"]
    pooled["sweep"] = threshold_sweep(off_log, cfg.sweep)
    return pooled


def auroc(results: dict, after_failure: bool | None = None) -> float | None:
    """AUROC of p_success over every logged proposal of every mode; with ``after_failure``, over
    those made after a failed execution in their episode (True) or before any (False) only."""
    p, y = [], []
    for log in (m for c in results.values() for m in c["proposals"].values()):
        for score, outcome, f in zip(log["p"], log["success"], log["failures_before"]):
            if after_failure is None or (f > 0) == after_failure:
                p.append(score)
                y.append(outcome)
    if len(set(y)) < 2:
        return None
    return float(binary_metrics(np.asarray(p), np.asarray(y, dtype=bool))["auroc"])


def auroc_by_state(results: dict) -> dict[str, float | None]:
    """AUROC over first proposals (no failure yet in the episode) and over proposals after a failure."""
    return dict(first=auroc(results, False), after_failure=auroc(results, True))


def markdown_table(result: dict) -> str:
    """The per task/policy and pooled rows of a benchmark result, one per mode, as a markdown table."""
    head = ("| task / policy | mode | executed | wasted | wasted robot s | rejected (true / false) | success | "
            "attempts to 1st success | wasted cut | false rej. rate | decision / sim execution | decision / robot time |")
    lines = [head, "|" + "---|" * 12]
    rows = [(k, v) for k, v in result["cells"].items()] + [("all", result["pooled"])]
    for name, cell in rows:
        for mode in result["config"]["modes"]:
            s, vs = cell[mode]["summary"], cell[mode].get("vs_off", {})
            cut = vs.get("wasted_execution_reduction")
            lines.append(
                f"| {name} | {mode} | {s['executed']} | {s['wasted_executions']} | {s['wasted_robot_s']:.1f} | "
                f"{s['true_rejections']} / {s['false_rejections']} | {s['success_rate']:.2f} | "
                f"{_fmt(s['attempts_to_first_success'])} | {percent(cut)} | {percent(vs.get('false_rejection_rate'))} | "
                f"{percent(s['decision_over_execution'])} | {percent(s['decision_over_robot_time'])} |"
            )
    return "\n".join(lines)


def _fmt(x):
    return "-" if x is None else f"{x:.2f}"


def percent(x) -> str:
    """x as a whole percentage, "-" for None."""
    return "-" if x is None else f"{100 * x:.0f}%"
