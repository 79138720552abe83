"""95 % intervals of the benchmark's figures (definitions in docs/BENCHMARKS.md): Wilson intervals
of the rates, and a paired bootstrap over episodes for the figures that compare modes (the wasted
executions cut and the success change, filter on against off over the same seeds) and for AUROC.

Per cell the bootstrap resamples the cell's episodes (one draw of seeds for every mode, so the pairs
stay together); pooled, it resamples episodes within each cell, so every cell keeps its size.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from tmsp_gym.intervals import bootstrap_interval, wilson_interval

CONFIDENCE = 0.95
N_BOOT = 2000
Interval = tuple[float, float] | None
Resample = Callable[[np.ndarray], np.ndarray]


def wilson(k: int, n: int) -> Interval:
    """The 95 % Wilson interval of k in n; None when n == 0."""
    return wilson_interval(int(k), int(n), CONFIDENCE)


@dataclass
class EpisodeArrays:
    """One cell's (or the pooled cells') episodes as arrays, row i the same seed in every mode."""

    wasted: dict[str, np.ndarray]  # mode -> (n,) wasted executions per episode
    success: dict[str, np.ndarray]  # mode -> (n,) episode success
    p: np.ndarray  # (P,) p_success of every logged proposal of every mode
    y: np.ndarray  # (P,) its true outcome
    unit: np.ndarray  # (P,) the row of its episode

    @classmethod
    def of_cell(cls, cell: dict[str, Any], modes: Sequence[str]) -> EpisodeArrays:
        """The arrays of a grouped cell (``tmsp_gym.bench_report.group_cells``)."""
        seeds = [e["seed"] for e in cell["off"]["episodes"]]
        if any([e["seed"] for e in cell[m]["episodes"]] != seeds for m in modes):
            raise ValueError(f"cell {cell.get('task')}/{cell.get('policy')}: its modes ran different seeds, "
                             "so they cannot be compared episode by episode")
        row = {s: i for i, s in enumerate(seeds)}
        props = [cell["proposals"][m] for m in modes]
        return cls(
            wasted={m: np.array([e["wasted_executions"] for e in cell[m]["episodes"]], float) for m in modes},
            success={m: np.array([bool(e["success"]) for e in cell[m]["episodes"]], float) for m in modes},
            p=np.array([x for pr in props for x in pr["p"]], float),
            y=np.array([x for pr in props for x in pr["success"]], bool),
            unit=np.array([row[s] for pr in props for s in pr["seed"]], int))

    @property
    def n(self) -> int:
        """The number of episodes (rows)."""
        return len(next(iter(self.wasted.values())))

    @classmethod
    def join(cls, parts: list[EpisodeArrays], modes: Sequence[str]) -> EpisodeArrays:
        """The cells' arrays one after another, each cell's rows offset past the ones before."""
        offsets = np.cumsum([0] + [a.n for a in parts])[:-1]
        return cls(
            wasted={m: np.concatenate([a.wasted[m] for a in parts]) for m in modes},
            success={m: np.concatenate([a.success[m] for a in parts]) for m in modes},
            p=np.concatenate([a.p for a in parts]), y=np.concatenate([a.y for a in parts]),
            unit=np.concatenate([a.unit + o for a, o in zip(parts, offsets)]).astype(int))


def within_cells(sizes: Sequence[int]) -> Resample:
    """Turns a draw of ``sum(sizes)`` rows over all cells into a draw within each cell: the rows of
    cell c take ``offset_c + value % size_c`` (uniform over the cell when the cells are equal in
    size, as every benchmark cell is unless an episode raised)."""
    offsets = np.cumsum([0, *sizes])

    def resample(idx: np.ndarray) -> np.ndarray:
        out = np.empty_like(idx)
        for lo, hi in zip(offsets[:-1], offsets[1:]):
            out[lo:hi] = lo + idx[lo:hi] % (hi - lo)
        return out

    return resample


def wasted_cut(a: EpisodeArrays, mode: str, rows: np.ndarray) -> float | None:
    """1 - wasted on / wasted off over the episodes ``rows`` (None when none was wasted off)."""
    off = a.wasted["off"][rows].sum()
    return None if off == 0 else float(1.0 - a.wasted[mode][rows].sum() / off)


def success_change(a: EpisodeArrays, mode: str, rows: np.ndarray) -> float:
    """Success rate on minus off over the episodes ``rows``."""
    return float(a.success[mode][rows].mean() - a.success["off"][rows].mean())


def weighted_auroc(a: EpisodeArrays, rows: np.ndarray) -> float | None:
    """AUROC of the proposals of the episodes ``rows``, each weighted by how often its episode was
    drawn (None when those proposals have one outcome only)."""
    return auroc_weighted(a.p, a.y, np.bincount(rows, minlength=a.n)[a.unit].astype(float))


def auroc_weighted(p: np.ndarray, y: np.ndarray, weight: np.ndarray) -> float | None:
    """The weighted AUROC (a tie counts a half), by ranks: P(p of a success > p of a failure).
    Computed here, not by scikit-learn, which takes ~100x longer per call on a bootstrap's few
    hundred proposals (its argument checks). None when the weighted proposals have one outcome."""
    values, rank = np.unique(p, return_inverse=True)
    pos = np.bincount(rank, weights=weight * y, minlength=len(values))
    neg = np.bincount(rank, weights=weight * ~y, minlength=len(values))
    if pos.sum() == 0 or neg.sum() == 0:
        return None
    below = np.cumsum(neg) - neg
    return float((pos * (below + 0.5 * neg)).sum() / (pos.sum() * neg.sum()))


def add_bootstrap(target: dict[str, Any], a: EpisodeArrays, modes: Sequence[str], resample: Resample) -> Interval:
    """Paired bootstrap intervals of ``target``'s wasted cut and success change per filter-on mode,
    written into its ``vs_off``; returns the interval of AUROC over its proposals."""
    def boot(statistic: Callable[[np.ndarray], float | None]) -> Interval:
        return bootstrap_interval(lambda idx: statistic(resample(idx)), a.n, confidence=CONFIDENCE, n_boot=N_BOOT)

    for mode in modes:
        if mode != "off":
            vs = target[mode]["vs_off"]
            vs["wasted_execution_reduction_ci"] = boot(functools.partial(wasted_cut, a, mode))
            vs["success_rate_change_ci"] = boot(functools.partial(success_change, a, mode))
    return boot(functools.partial(weighted_auroc, a))


def add_intervals(cells: dict[str, dict[str, Any]], pooled: dict[str, Any], modes: Sequence[str]) -> Interval:
    """Bootstrap intervals into every summarised cell (``auroc_ci`` and its ``vs_off``) and into
    ``pooled``'s ``vs_off`` (episodes resampled within cells); returns the pooled AUROC's interval."""
    parts = []
    for cell in cells.values():
        arrays = EpisodeArrays.of_cell(cell, modes)
        if arrays.n:
            cell["auroc_ci"] = add_bootstrap(cell, arrays, modes, lambda idx: idx)
            parts.append(arrays)
        else:  # every episode of the cell raised
            cell["auroc_ci"] = None
            for mode in (m for m in modes if m != "off"):
                cell[mode]["vs_off"] |= dict(wasted_execution_reduction_ci=None, success_rate_change_ci=None)
    if not parts:
        return None
    return add_bootstrap(pooled, EpisodeArrays.join(parts, modes), modes, within_cells([a.n for a in parts]))
