"""The wasted-execution benchmark's accounting and report, on plain episode records (no simulator):
the records grouped into task/policy cells, per-episode counts summed into a cell's and the pooled
summaries, filter-on figures against filter-off, the threshold sweep, AUROC over the logged
proposals, and the markdown table. Definitions in docs/BENCHMARKS.md.

An episode record is what ``tmsp_gym.benchmark.run_episode_job`` returns: ``task``, ``policy``,
``mode``, ``seed`` and either ``counts`` (``EpisodeStats.to_dict()``) and ``proposals`` (a
``ProposalLog`` as a dict) or ``error`` (the exception's text).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tmsp.metrics import binary_metrics
from tmsp_gym.bench_intervals import add_intervals, wilson

CONTROL_HZ = 20.0  # ManiSkill's Panda control frequency: robot seconds = steps / 20
PROPOSAL_KEYS = ("p", "success", "failures_before", "rejections_before")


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
    successes = sum(bool(e["success"]) for e in episodes)
    return dict(
        episodes=len(episodes), **total,
        wasted_robot_s=total["wasted_steps"] / CONTROL_HZ,
        success_rate=successes / len(episodes) if episodes else None,
        success_rate_ci=wilson(successes, len(episodes)),
        attempts_to_first_success=float(np.mean(firsts)) if firsts else None,
        decision_over_execution=total["decision_time_s"] / total["execution_time_s"] if total["execution_time_s"] else None,
        # On a robot a chunk takes its steps at the control rate; the CPU sim runs ~5x faster than that.
        decision_over_robot_time=total["decision_time_s"] / (total["executed_steps"] / CONTROL_HZ) if total["executed_steps"] else None,
        decision_ms_per_decision=1000 * total["decision_time_s"] / max(total["decisions"], 1),
        execution_ms_per_chunk=1000 * total["execution_time_s"] / max(total["executed"], 1),
    )


def compare(off: dict, on: dict, executed_successes_on: int) -> dict[str, Any]:
    """Filter-on figures against filter-off over the same seeds, the rates with Wilson intervals
    (the paired bootstrap intervals are added by ``tmsp_gym.bench_intervals``)."""
    would_succeed = on["false_rejections"] + executed_successes_on
    audited_failures = on["true_rejections"] + on["wasted_executions"]
    rejected_audited = on["true_rejections"] + on["false_rejections"]
    change = None if on["success_rate"] is None or off["success_rate"] is None else on["success_rate"] - off["success_rate"]
    return dict(
        wasted_execution_reduction=1.0 - on["wasted_executions"] / off["wasted_executions"] if off["wasted_executions"] else None,
        false_rejection_rate=on["false_rejections"] / would_succeed if would_succeed else 0.0,
        false_rejection_rate_ci=wilson(on["false_rejections"], would_succeed),
        would_succeed=would_succeed,
        reject_precision=on["true_rejections"] / rejected_audited if rejected_audited else None,
        reject_precision_ci=wilson(on["true_rejections"], rejected_audited),
        reject_recall=on["true_rejections"] / audited_failures if audited_failures else None,
        reject_recall_ci=wilson(on["true_rejections"], audited_failures),
        success_rate_change=change,
    )


def threshold_sweep(p: Sequence[float], success: Sequence[bool], thresholds) -> list[dict[str, float]]:
    """Per proposal of the filter-off run: failures caught vs successes rejected at each threshold."""
    scores, y = np.asarray(p, dtype=float), np.asarray(success, dtype=bool)
    rows = []
    for t in thresholds:
        reject = scores < t
        rows.append(dict(
            threshold=float(t),
            wasted_saved=float(reject[~y].mean()) if (~y).any() else 0.0,
            false_rejection_rate=float(reject[y].mean()) if y.any() else 0.0,
        ))
    return rows


def group_cells(records: Iterable[dict[str, Any]], modes: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Episode records as task/policy cells, episodes in seed order: per mode the finished
    episodes' counts and the errors, and per mode the proposals of those episodes (their lists
    joined, with the ``seed`` of each proposal).

    The comparison is paired: a seed that raised in any mode of its cell is left out of the cell's
    figures in every mode (its error records are kept under ``errors``)."""
    by_cell: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        by_cell.setdefault(f"{r['task']}/{r['policy']}", []).append(r)
    cells = {}
    for name, rows in by_cell.items():
        rows = sorted(rows, key=lambda r: (r["seed"], modes.index(r["mode"])))
        failed = {r["seed"] for r in rows if "error" in r}
        cell: dict[str, Any] = dict(task=rows[0]["task"], policy=rows[0]["policy"], proposals={})
        for mode in modes:
            kept = [r for r in rows if r["mode"] == mode and r["seed"] not in failed]
            cell[mode] = dict(episodes=[dict(seed=r["seed"], **r["counts"]) for r in kept],
                              errors=[r for r in rows if r["mode"] == mode and "error" in r])
            joined: dict[str, list] = {k: [] for k in (*PROPOSAL_KEYS, "seed")}
            for r in kept:
                for k in PROPOSAL_KEYS:
                    joined[k] += r["proposals"][k]
                joined["seed"] += [r["seed"]] * len(r["proposals"]["p"])
            cell["proposals"][mode] = joined
        cells[name] = cell
    return cells


def records_of(cells: dict[str, dict[str, Any]], modes: Sequence[str]) -> list[dict[str, Any]]:
    """The episode records a result's cells were grouped from (``group_cells`` undone)."""
    records = []
    for cell in cells.values():
        for mode in modes:
            props = cell["proposals"][mode]
            if "seed" not in props:
                raise ValueError(f"cell {cell.get('task')}/{cell.get('policy')}: its proposals carry no episode "
                                 "seeds; rerun it with scripts/eval_filter.py to pool it")
            for e in cell[mode]["episodes"]:
                mine = [i for i, s in enumerate(props["seed"]) if s == e["seed"]]
                counts = {k: v for k, v in e.items() if k != "seed"}
                proposals = {k: [props[k][i] for i in mine] for k in PROPOSAL_KEYS}
                records.append(dict(task=cell["task"], policy=cell["policy"], mode=mode, seed=e["seed"],
                                    counts=counts, proposals=proposals))
            records += cell[mode].get("errors", [])
    return records


def summarise_cell(cell: dict[str, Any], modes: Sequence[str], sweep: Sequence[float]) -> dict[str, Any]:
    """A cell's per-mode summaries, filter-on figures against off, its threshold sweep and its AUROC."""
    for mode in modes:
        cell[mode]["summary"] = summarise(cell[mode]["episodes"])
    _compare_modes(cell, modes)
    off = cell["proposals"]["off"]
    cell["sweep"] = threshold_sweep(off["p"], off["success"], sweep)
    cell["auroc"] = auroc({"cell": cell})
    return cell


def pool_cells(cells: dict[str, dict[str, Any]], modes: Sequence[str], sweep: Sequence[float]) -> dict[str, Any]:
    """Totals over every task and policy, per mode, and the figures over the pooled totals."""
    pooled: dict[str, Any] = {}
    for mode in modes:
        pooled[mode] = dict(summary=summarise([e for cell in cells.values() for e in cell[mode]["episodes"]]),
                            errors=sum(len(cell[mode]["errors"]) for cell in cells.values()))
    _compare_modes(pooled, modes)
    p = [x for cell in cells.values() for x in cell["proposals"]["off"]["p"]]
    y = [x for cell in cells.values() for x in cell["proposals"]["off"]["success"]]
    pooled["sweep"] = threshold_sweep(p, y, sweep)
    return pooled


def _compare_modes(cell: dict[str, Any], modes: Sequence[str]) -> None:
    off = cell["off"]["summary"]
    for mode in modes:
        if mode != "off":
            on = cell[mode]["summary"]
            cell[mode]["vs_off"] = compare(off, on, on["executed"] - on["wasted_executions"])


def report_cells(records: Iterable[dict[str, Any]], modes: Sequence[str], sweep: Sequence[float]) -> dict[str, Any]:
    """Everything the result JSON reports from episode records: ``cells``, ``pooled``, ``errors``,
    ``auroc_all`` (with ``auroc_all_ci``) and ``auroc_by_state``, every rate with its 95 % interval."""
    cells = {name: summarise_cell(cell, modes, sweep) for name, cell in sorted(group_cells(records, modes).items())}
    pooled = pool_cells(cells, modes, sweep)
    out = dict(cells=cells, pooled=pooled, auroc_all=auroc(cells), auroc_by_state=auroc_by_state(cells),
               errors=sum(pooled[m]["errors"] for m in modes))
    out["auroc_all_ci"] = add_intervals(cells, pooled, modes)
    return out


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


TABLE_HEAD = ("| task / policy | mode | episodes (errors) | executed | wasted | wasted robot s | rejected (true / false) | "
              "success | success change | wasted cut | false rej. rate | reject precision | reject recall | AUROC | "
              "decision / robot time |")


def markdown_table(result: dict) -> str:
    """The per task/policy and pooled rows of a benchmark result, one per mode, as a markdown table;
    every rate with its 95 % interval."""
    lines = [TABLE_HEAD, "|" + "---|" * TABLE_HEAD.count(" | ") + "---|"]
    rows = [*result["cells"].items(), ("all", dict(result["pooled"], auroc=result["auroc_all"],
                                                   auroc_ci=result.get("auroc_all_ci")))]
    for name, cell in rows:
        for i, mode in enumerate(result["config"]["modes"]):
            s, vs = cell[mode]["summary"], cell[mode].get("vs_off", {})
            errors = cell[mode]["errors"] if isinstance(cell[mode]["errors"], int) else len(cell[mode]["errors"])
            auc = "-"
            if i == 0 and cell.get("auroc") is not None:  # a cell's AUROC is over all its modes: on its first row
                auc = f"{cell['auroc']:.2f} {interval(cell.get('auroc_ci'), digits=2, scale=1.0)}"
            lines.append(
                f"| {name} | {mode} | {s['episodes']} ({errors}) | {s['executed']} | {s['wasted_executions']} | "
                f"{s['wasted_robot_s']:.1f} | {s['true_rejections']} / {s['false_rejections']} | "
                f"{rate(s['success_rate'], s['success_rate_ci'])} | "
                f"{rate(vs.get('success_rate_change'), vs.get('success_rate_change_ci'))} | "
                f"{rate(vs.get('wasted_execution_reduction'), vs.get('wasted_execution_reduction_ci'))} | "
                f"{rate(vs.get('false_rejection_rate'), vs.get('false_rejection_rate_ci'))} | "
                f"{rate(vs.get('reject_precision'), vs.get('reject_precision_ci'))} | "
                f"{rate(vs.get('reject_recall'), vs.get('reject_recall_ci'))} | {auc} | "
                f"{percent(s['decision_over_robot_time'])} |"
            )
    return "\n".join(lines)


def interval(ci, digits: int = 0, scale: float = 100.0) -> str:
    """``[lo, hi]`` of an interval, scaled (whole percent by default); "" for None."""
    return "" if ci is None else f"[{scale * ci[0]:.{digits}f}, {scale * ci[1]:.{digits}f}]"


def rate(x, ci=None) -> str:
    """x as a whole percentage with its interval, ``74 % [66, 81]``; "-" for None."""
    if x is None:
        return "-"
    return f"{100 * x:.0f} % {interval(ci)}".rstrip()


def percent(x) -> str:
    """x as a whole percentage, "-" for None."""
    return "-" if x is None else f"{100 * x:.0f}%"
