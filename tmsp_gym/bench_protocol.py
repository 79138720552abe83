"""The benchmark's report protocol (docs/BENCHMARKS.md): episode blocks are dev blocks (for
choosing and analysing anything) or report blocks; a checkpoint records in its metadata's
``threshold_source`` the ``dev_blocks`` its operating point was chosen on, and the false-rejection
rate ``alpha`` that choice bounds, and the ``tasks`` of the proposals it was chosen on. A report
refuses the dev blocks, and says whether the bound held over the cells of those tasks.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from tmsp_gym.bench_intervals import add_intervals
from tmsp_gym.bench_report import pool_cells
from tmsp_gym.protocol import SuccessPredictor

if TYPE_CHECKING:
    from tmsp_gym.benchmark import BenchConfig


def check_protocol(cfg: BenchConfig, metadata: Mapping[str, Any]) -> None:
    """Refuse a report on the blocks the checkpoint's operating point was chosen on."""
    dev_blocks = sorted((metadata.get("threshold_source") or {}).get("dev_blocks") or [])
    chosen_on = sorted(set(cfg.blocks) & set(dev_blocks))
    if cfg.role == "report" and chosen_on:
        raise ValueError(f"blocks {chosen_on} are dev blocks of this checkpoint (its operating point was chosen on "
                         f"blocks {dev_blocks}): report on other --blocks, or run with --role dev")


def bound_check(cells: dict[str, Any], cfg: BenchConfig, predictor: SuccessPredictor) -> dict[str, Any] | None:
    """Whether the checkpoint's risk-control bound held (``bound_figures``). None when the
    checkpoint states no alpha or the run overrode its operating point (threshold or raise)."""
    source = getattr(predictor, "metadata", {}).get("threshold_source") or {}
    overridden = (cfg.threshold not in (None, predictor.threshold)
                  or cfg.raise_per_failure != getattr(predictor, "raise_per_failure", 0.0))
    if source.get("alpha") is None or overridden:
        return None
    return bound_figures(cells, cfg.modes, source)


def calibrated_pool(cells: dict[str, Any], modes: Sequence[str], tasks: Sequence[str] | None) -> dict[str, Any]:
    """The pooled figures, with their intervals, over the cells of ``tasks`` (all cells when None):
    a bound chosen on some tasks says nothing of the others."""
    kept = cells if tasks is None else {name: cell for name, cell in cells.items() if cell["task"] in tasks}
    pooled = pool_cells(kept, modes, sweep=())
    add_intervals(kept, pooled, modes)
    return pooled


def bound_figures(cells: dict[str, Any], modes: Sequence[str], source: Mapping[str, Any]) -> dict[str, Any]:
    """Per filter-on mode, over the cells of the tasks the operating point was chosen on
    (``source["tasks"]``; all when it names none), the false-rejection rate and its interval
    against ``source["alpha"]``: ``bound_held`` (rate <= alpha; None when no proposal would have
    succeeded, so nothing was measured) and ``upper_within_alpha`` (the interval's upper end <= alpha).
    ``tasks_outside``: the run's tasks the bound does not cover."""
    alpha, tasks = float(source["alpha"]), source.get("tasks")
    pooled = calibrated_pool(cells, modes, tasks)
    outside = sorted({cell["task"] for cell in cells.values()} - set(tasks)) if tasks is not None else []
    checked = {}
    for mode in (m for m in modes if m != "off"):
        vs = pooled[mode]["vs_off"]
        ci = vs["false_rejection_rate_ci"]
        checked[mode] = dict(false_rejection_rate=vs["false_rejection_rate"], interval=ci,
                             bound_held=None if not vs["would_succeed"] else vs["false_rejection_rate"] <= alpha,
                             upper_within_alpha=None if ci is None else ci[1] <= alpha)
    return dict(alpha=alpha, confidence=source.get("confidence"), rule=source.get("rule"), tasks=tasks,
                tasks_outside=outside, modes=checked)
