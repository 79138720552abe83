"""The wasted-execution benchmark (definitions in docs/BENCHMARKS.md): the same seeded episodes and
policies with the filter off, in "reject" mode and in "replan" mode, every rejection audited. The
policies come from the caller as factories (``tmsp_gym.policy.PolicyFactory``), by name.

"off" is the same wrapper with threshold 0 (every scorable proposal runs, and its p_success is
still recorded), so all three modes share one code path and one accounting.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from tqdm import tqdm

from tmsp import TMSPPredictor
from tmsp_gym.bench_report import ProposalLog, auroc, auroc_by_state, pool_cells, summarise_cell
from tmsp_gym.filter import FilterConfig, TMSPSafetyFilter
from tmsp_gym.make import make_env
from tmsp_gym.policy import PolicyFactory
from tmsp_gym.sim import render_frame

log = logging.getLogger(__name__)
MODES = ("off", "reject", "replan")
EVAL_SEED_BASE = 700_000  # disjoint from the dataset's and the BC policy's scenes
SEEDS_PER_BLOCK = 10_000  # block B (--seed B) runs episode seeds EVAL_SEED_BASE + B * SEEDS_PER_BLOCK + i
# Every episode rebuilds its scene (~0.2 s): a reset alone keeps something of the earlier episodes in
# the physics scene, so an episode's outcome would depend on what ran before it in the process.
FRESH_SCENE = {"reconfigure": True}


@dataclass
class BenchConfig:
    """What the filter benchmark runs: envs, policies, filter modes, episodes, budgets and threshold sweep.

    ``policies`` name the caller's policy factories (``run_benchmark``'s mapping), each a cell per
    env; ``policy_args`` records how the caller built them (e.g. a checkpoint), for provenance.
    """

    env_ids: tuple[str, ...] = ("TMSPPick-v1", "TMSPPlace-v1", "TMSPPush-v1")  # tasks
    policies: tuple[str, ...] = ("noisy_expert", "bc")  # the caller's proposing policies, by name
    modes: tuple[str, ...] = field(default=MODES, metadata={"choices": MODES})  # filter modes (off: no filter)
    episodes: int = 8  # episodes per env and policy
    budget: int = 3  # executed chunks per episode
    max_proposals: int = 8  # step() calls per episode, so a filter that rejects everything ends too
    threshold: float | None = None  # decision threshold; None: the checkpoint's calibrated one
    # The threshold's logit raised by this per failed execution in an episode; None: the checkpoint's.
    raise_per_failure: float | None = None
    max_replans: int = 2  # "replan" mode: rounds of new proposals before the fallback
    candidates_per_round: int = 2  # "replan" mode: proposals scored together per round
    seed: int = 0  # episode seed block: seeds EVAL_SEED_BASE + seed * SEEDS_PER_BLOCK + i
    checkpoint: str | None = None  # predictor checkpoint folder; None: the shipped one
    policy_args: dict[str, Any] = field(default_factory=dict)
    settle_steps: int = 10  # steps holding the last action before reading success
    sweep: tuple[float, ...] = tuple(np.round(np.linspace(0.05, 0.95, 19), 2))  # thresholds swept over the filter-off proposals
    progress: bool = True  # progress bars

    def __post_init__(self) -> None:
        self.env_ids, self.policies, self.modes = tuple(self.env_ids), tuple(self.policies), tuple(self.modes)
        bad = [m for m in self.modes if m not in MODES] + [p for p in self.policies if not isinstance(p, str) or not p]
        if bad or not self.modes or not self.policies or not self.env_ids or len(set(self.policies)) < len(self.policies):
            raise ValueError(f"modes from {MODES} and distinct policy names, none empty; got {self.modes}, {self.policies}")
        if "off" not in self.modes:
            raise ValueError("modes must include 'off': reductions are measured against it")
        if self.episodes < 1 or self.budget < 1 or self.max_proposals < self.budget:
            raise ValueError(f"episodes, budget >= 1 and max_proposals >= budget; got {self.episodes}, {self.budget}, {self.max_proposals}")


def run_episode(filtered: TMSPSafetyFilter, policy, seed: int, cfg: BenchConfig, proposals: ProposalLog,
                watch=None) -> dict[str, Any]:
    """One episode in a freshly built scene: propose, filter, repeat until success, the budget or the
    proposal cap. ``watch(proposal, record, frame_before)``, if given, sees every step (for videos)."""
    obs, _ = filtered.reset(seed=seed, options=FRESH_SCENE)
    feedback, rejections_before = None, 0
    for _ in range(cfg.max_proposals):
        frame_before = filtered.adapter.frame() if watch is not None else None
        proposal = policy.propose(obs, feedback)
        failures_before = filtered.stats.wasted_executions
        obs, _, terminated, truncated, info = filtered.step(proposal)
        record = info[filtered.info_key]
        proposals.add(record, failures_before, rejections_before)
        rejections_before = 0 if record["executed"] else rejections_before + 1
        if watch is not None:
            watch(proposal, record, frame_before)
        feedback = None if record["executed"] else dict(p_success=record["p_success"], reason=record["reason"])
        if info["is_success"] or terminated or truncated or filtered.stats.executed >= cfg.budget:
            break
    return dict(seed=seed, **filtered.stats.to_dict())


def threshold_for_budget(sweep: list[dict[str, float]], budget: float) -> float:
    """The highest swept threshold whose false-rejection rate is at most ``budget``: the most wasted
    executions saved within the budget (both rise with the threshold). Raises if none fits."""
    if not 0.0 <= budget < 1.0:
        raise ValueError(f"a false-rejection budget is a fraction in [0, 1), got {budget}")
    fits = [row["threshold"] for row in sweep if row["false_rejection_rate"] <= budget]
    if not fits:
        raise ValueError(f"no swept threshold keeps false rejections within {budget:.0%} "
                         f"(lowest: {min(r['false_rejection_rate'] for r in sweep):.0%})")
    return float(max(fits))


def closed_loop_points(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each reject-mode run of the benchmark as an operating point: its threshold, raise per failure,
    wasted-execution cut and false-rejection rate, measured in the closed loop (re-proposals after a
    rejection included). The runs must share the checkpoint and the episode block."""
    if not runs:
        raise ValueError("closed_loop_points needs at least one benchmark result")
    keys = [(r["config"].get("checkpoint"), r["config"]["seed"], r["config"]["episodes"]) for r in runs]
    if len(set(keys)) > 1:
        raise ValueError(f"closed-loop runs must share checkpoint, episode block and episodes, got {sorted(set(map(str, keys)))}")
    missing = [i for i, r in enumerate(runs) if "reject" not in r["pooled"]]
    if missing:
        raise ValueError(f"runs {missing} have no reject mode: run eval_filter.py with --modes off reject")
    return [dict(threshold=float(r["threshold"]), raise_per_failure=float(r["config"]["raise_per_failure"]),
                 wasted_cut=r["pooled"]["reject"]["vs_off"]["wasted_execution_reduction"],
                 false_rejection_rate=r["pooled"]["reject"]["vs_off"]["false_rejection_rate"]) for r in runs]


def operating_point_for_budget(points: list[dict[str, Any]], budget: float) -> dict[str, Any]:
    """The closed-loop point with the largest wasted-execution cut whose false-rejection rate is at
    most ``budget`` (ties: fewer false rejections). Raises if none fits."""
    if not 0.0 <= budget < 1.0:
        raise ValueError(f"a false-rejection budget is a fraction in [0, 1), got {budget}")
    fits = [pt for pt in points if pt["false_rejection_rate"] <= budget and pt["wasted_cut"] is not None]
    if not fits:
        raise ValueError(f"no closed-loop run keeps false rejections within {budget:.0%} "
                         f"(lowest: {min(pt['false_rejection_rate'] for pt in points):.0%})")
    return max(fits, key=lambda pt: (pt["wasted_cut"], -pt["false_rejection_rate"]))


def run_benchmark(cfg: BenchConfig, policies: Mapping[str, PolicyFactory]) -> dict[str, Any]:
    """Run every env x policy x mode cell for ``cfg.episodes`` seeded episodes.

    ``policies`` maps each of ``cfg.policies`` to its factory; every episode builds its policy anew
    with a generator seeded by the episode seed (the same first proposal in every mode). Returns the
    config, threshold, seeds, per-cell results, pooled results, wall seconds and the AUROC over all
    logged proposals.
    """
    if set(policies) != set(cfg.policies):
        raise ValueError(f"policies must map exactly cfg.policies {list(cfg.policies)} to factories, got {list(policies)}")
    predictor = TMSPPredictor.from_pretrained(cfg.checkpoint)
    threshold = predictor.threshold if cfg.threshold is None else cfg.threshold
    if cfg.raise_per_failure is None:  # recorded as applied, like the threshold
        cfg = replace(cfg, raise_per_failure=getattr(predictor, "raise_per_failure", 0.0))
    seeds = [EVAL_SEED_BASE + cfg.seed * SEEDS_PER_BLOCK + i for i in range(cfg.episodes)]
    results: dict[str, Any] = {}
    bar = tqdm(total=len(cfg.env_ids) * len(cfg.policies) * len(cfg.modes) * cfg.episodes, unit="episode",
               disable=not cfg.progress, desc="eval_filter")
    t0 = time.perf_counter()
    for env_id in cfg.env_ids:
        env = make_env(env_id, cpu_gym_wrapper=True)
        _warm_up(env, predictor)
        try:
            for policy_name in cfg.policies:
                results[f"{env_id}/{policy_name}"] = _run_cell(env, policies[policy_name], seeds, cfg, predictor, threshold, bar)
        finally:
            env.close()
    bar.close()
    return dict(config=config_dict(cfg), threshold=threshold, seeds=seeds, cells=results, pooled=pool_cells(results, cfg),
                seconds=time.perf_counter() - t0, auroc_all=auroc(results), auroc_by_state=auroc_by_state(results))


def pool_runs(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Several ``run_benchmark`` results over disjoint episode blocks (``--seed``) as one: each
    task/policy cell's episodes and proposals joined, then pooled as one run's would be. The runs
    must share the predictor's threshold and everything but the seed block, episodes and modes; the
    modes all of them ran are pooled (a run with "replan" pools with one without, as off + reject)."""
    if not runs:
        raise ValueError("pool_runs needs at least one benchmark result")
    first = runs[0]
    same = ("env_ids", "policies", "policy_args", "budget", "max_proposals", "checkpoint", "raise_per_failure")
    for run in runs[1:]:
        differing = [k for k in same if run["config"][k] != first["config"][k]]
        if differing or run["threshold"] != first["threshold"]:
            raise ValueError(f"runs to pool must differ only in their episodes; these differ in {differing or ['threshold']}")
    seeds = [s for run in runs for s in run["seeds"]]
    if len(set(seeds)) != len(seeds):
        raise ValueError("runs to pool repeat episode seeds: give each run its own --seed block")
    modes = tuple(m for m in first["config"]["modes"] if all(m in run["config"]["modes"] for run in runs))
    cfg = BenchConfig(**{**first["config"], "episodes": len(seeds), "modes": modes})
    cells: dict[str, Any] = {}
    for run in runs:
        for name, cell in run["cells"].items():
            joined = cells.setdefault(name, {m: dict(episodes=[]) for m in cfg.modes} | dict(proposals={}))
            for mode in cfg.modes:
                joined[mode]["episodes"] += cell[mode]["episodes"]
                log = joined["proposals"].setdefault(mode, asdict(ProposalLog()))
                for key in log:
                    log[key] += cell["proposals"][mode][key]
    cells = {name: summarise_cell(cell, cfg) for name, cell in cells.items()}
    return dict(config=config_dict(cfg), threshold=first["threshold"], seeds=seeds, runs=len(runs), cells=cells,
                pooled=pool_cells(cells, cfg), auroc_all=auroc(cells), auroc_by_state=auroc_by_state(cells))


def _warm_up(env, predictor) -> None:
    """A process's first render compiles shaders (~10 s): pay it before anything is timed."""
    env.reset(seed=0)
    frame, k, e = render_frame(env)
    predictor.predict_proba(frame[None], ["warm up"], [np.zeros((2, 8), np.float32)], cameras=[(k, e)])


def _run_cell(env, make_policy: PolicyFactory, seeds, cfg, predictor, threshold, bar) -> dict[str, Any]:
    cell: dict[str, Any] = {}
    logs: dict[str, ProposalLog] = {}
    for mode in cfg.modes:
        logs[mode] = ProposalLog()
        episodes = []
        for seed in seeds:
            # The same policy randomness per episode in every mode: the first proposal is identical.
            policy = make_policy(env, np.random.default_rng(seed))
            filtered = TMSPSafetyFilter(
                env, predictor, threshold=0.0 if mode == "off" else threshold,
                mode="replan" if mode == "replan" else "reject", proposer=policy if mode == "replan" else None,
                config=FilterConfig(raise_per_failure=cfg.raise_per_failure, max_replans=cfg.max_replans,
                                    candidates_per_round=cfg.candidates_per_round, audit=mode != "off",
                                    max_rejections=None, settle_steps=cfg.settle_steps),
            )
            episodes.append(run_episode(filtered, policy, seed, cfg, logs[mode]))
            bar.update(1)
        cell[mode] = dict(episodes=episodes)
    cell["proposals"] = {m: asdict(v) for m, v in logs.items()}
    return summarise_cell(cell, cfg)


def config_dict(cfg: BenchConfig) -> dict[str, Any]:
    """``cfg`` as the JSON a result records (the sweep as plain floats)."""
    d = asdict(cfg)
    d["sweep"] = [float(x) for x in cfg.sweep]
    return d


