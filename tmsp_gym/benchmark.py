"""The wasted-execution benchmark (definitions in ../shared/DESIGN.md): the same seeded episodes and
policy with the filter off, in "reject" mode and in "replan" mode, every rejection audited.

"off" is the same wrapper with threshold 0 (every scorable proposal runs, and its p_success is
still recorded), so all three modes share one code path and one accounting.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from tmsp_gym.filter import FilterConfig, TMSPSafetyFilter

log = logging.getLogger(__name__)
MODES = ("off", "reject", "replan")
POLICIES = ("noisy_expert", "bc", "expert")
EVAL_SEED_BASE = 700_000  # disjoint from the dataset's and the BC policy's scenes
SEEDS_PER_BLOCK = 10_000  # block B (--seed B) runs episode seeds EVAL_SEED_BASE + B * SEEDS_PER_BLOCK + i
CONTROL_HZ = 20.0  # ManiSkill's Panda control frequency: robot seconds = steps / 20
# Every episode rebuilds its scene (~0.2 s): a reset alone keeps something of the earlier episodes in
# the physics scene, so an episode's outcome would depend on what ran before it in the process.
FRESH_SCENE = {"reconfigure": True}
# The noisy expert: the expert, noisy experts and each injected failure mode, as often as in the data.
NOISY_EXPERT_WEIGHTS = {"expert": 1.0, "noise": 2.0, "missed_grasp_offset": 0.3, "missed_grasp_high": 0.3,
                        "wrong_object": 0.3, "early_close": 0.3, "midair_release": 0.3, "misplacement": 0.3,
                        "truncated": 0.3}


@dataclass
class BenchConfig:
    """What the filter benchmark runs: envs, policies, filter modes, episodes, budgets and threshold sweep."""
    env_ids: tuple[str, ...] = ("TMSPPick-v1", "TMSPPlace-v1", "TMSPPush-v1")
    policies: tuple[str, ...] = ("noisy_expert", "bc")
    modes: tuple[str, ...] = MODES
    episodes: int = 8  # per env and policy
    budget: int = 3  # executed chunks per episode
    max_proposals: int = 8  # step() calls per episode, so a filter that rejects everything ends too
    threshold: float | None = None  # None: the checkpoint's calibrated threshold
    raise_per_failure: float | None = None  # threshold logit raised per failed execution; None: the checkpoint's
    max_replans: int = 2
    candidates_per_round: int = 2
    seed: int = 0
    checkpoint: str | None = None
    bc_checkpoint: str | None = None
    settle_steps: int = 10
    sweep: tuple[float, ...] = tuple(np.round(np.linspace(0.05, 0.95, 19), 2))
    progress: bool = True

    def __post_init__(self) -> None:
        self.env_ids, self.policies, self.modes = tuple(self.env_ids), tuple(self.policies), tuple(self.modes)
        bad = [m for m in self.modes if m not in MODES] + [p for p in self.policies if p not in POLICIES]
        if bad or not self.modes or not self.policies or not self.env_ids:
            raise ValueError(f"modes from {MODES} and policies from {POLICIES}, none empty; got {self.modes}, {self.policies}")
        if "off" not in self.modes:
            raise ValueError("modes must include 'off': reductions are measured against it")
        if self.episodes < 1 or self.budget < 1 or self.max_proposals < self.budget:
            raise ValueError(f"episodes, budget >= 1 and max_proposals >= budget; got {self.episodes}, {self.budget}, {self.max_proposals}")


@dataclass
class ProposalLog:
    """Every proposal the filter saw, with its score and its true outcome (executed or audited)."""

    p: list[float] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)
    # Failed executions earlier in the episode: tells first proposals from re-asks after a failure
    # (-1 where pooled from a run that did not log it).
    failures_before: list[int] = field(default_factory=list)
    # Proposals rejected since the last execution: tells the policy's first proposal from a state
    # from its re-asks there (-1 likewise).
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


def make_policy(name: str, env, rng: np.random.Generator, bc_net=None, encoders=None):
    """A chunk policy by name: ``expert``, ``noisy_expert`` (failure injector) or ``bc``."""
    from agents.expert import ScriptedExpert
    from agents.failures import FailureInjector

    if name == "expert":
        return ScriptedExpert(env)
    if name == "noisy_expert":
        return FailureInjector(env, rng, NOISY_EXPERT_WEIGHTS)
    from agents.bc import BCPolicy

    return BCPolicy(env, bc_net, rng=rng, image_encoder=encoders[0], text_encoder=encoders[1])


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
    return [dict(threshold=float(r["threshold"]), raise_per_failure=raise_of(r),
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


def run_benchmark(cfg: BenchConfig) -> dict[str, Any]:
    """Run every env x policy x mode cell for ``cfg.episodes`` seeded episodes.

    Returns the config, threshold, seeds, per-cell results, pooled results, wall seconds and the
    AUROC over all logged proposals.
    """
    from tqdm import tqdm

    from tmsp import TMSPPredictor
    from tmsp.metrics import binary_metrics
    from tmsp_gym import make_env

    predictor = TMSPPredictor.from_pretrained(cfg.checkpoint)
    threshold = predictor.threshold if cfg.threshold is None else cfg.threshold
    if cfg.raise_per_failure is None:  # recorded as applied, like the threshold
        cfg = replace(cfg, raise_per_failure=getattr(predictor, "raise_per_failure", 0.0))
    bc_net = None
    if "bc" in cfg.policies:
        from agents.bc import load_bc

        bc_net = load_bc(cfg.bc_checkpoint)
    encoders = (predictor.image_encoder, predictor.text_encoder)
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
                results[f"{env_id}/{policy_name}"] = _run_cell(env, policy_name, seeds, cfg, predictor, threshold, bc_net, encoders, bar)
        finally:
            env.close()
    bar.close()
    pooled = _pool(results, cfg)
    return dict(config=_config_dict(cfg), threshold=threshold, seeds=seeds, cells=results, pooled=pooled,
                seconds=time.perf_counter() - t0, auroc_all=_auroc(results, binary_metrics),
                auroc_by_state=_auroc_by_state(results, binary_metrics))


def pool_runs(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Several ``run_benchmark`` results over disjoint episode blocks (``--seed``) as one: each
    task/policy cell's episodes and proposals joined, then pooled as one run's would be. The runs
    must share the predictor's threshold and everything but the seed block, episodes and modes; the
    modes all of them ran are pooled (a run with "replan" pools with one without, as off + reject)."""
    from tmsp.metrics import binary_metrics

    if not runs:
        raise ValueError("pool_runs needs at least one benchmark result")
    first = runs[0]
    same = ("env_ids", "policies", "budget", "max_proposals", "checkpoint", "bc_checkpoint")
    for run in runs[1:]:
        differing = [k for k in same if run["config"].get(k) != first["config"].get(k)]
        differing += ["raise_per_failure"] if raise_of(run) != raise_of(first) else []
        if differing or run["threshold"] != first["threshold"]:
            raise ValueError(f"runs to pool must differ only in their episodes; these differ in {differing or ['threshold']}")
    seeds = [s for run in runs for s in run["seeds"]]
    if len(set(seeds)) != len(seeds):
        raise ValueError("runs to pool repeat episode seeds: give each run its own --seed block")
    modes = tuple(m for m in first["config"]["modes"] if all(m in run["config"]["modes"] for run in runs))
    cfg = BenchConfig(**{**first["config"], "episodes": len(seeds), "modes": modes, "raise_per_failure": raise_of(first)})
    cells: dict[str, Any] = {}
    for run in runs:
        for name, cell in run["cells"].items():
            joined = cells.setdefault(name, {m: dict(episodes=[]) for m in cfg.modes} | dict(proposals={}))
            for mode in cfg.modes:
                joined[mode]["episodes"] += cell[mode]["episodes"]
                log = joined["proposals"].setdefault(mode, asdict(ProposalLog()))
                src = cell["proposals"][mode]
                for key in log:  # a count an older run did not log pools as unknown: -1
                    log[key] += src.get(key, [-1] * len(src["p"]))
    cells = {name: _summarise_cell(cell, cfg) for name, cell in cells.items()}
    return dict(config=_config_dict(cfg), threshold=first["threshold"], seeds=seeds, runs=len(runs), cells=cells,
                pooled=_pool(cells, cfg), auroc_all=_auroc(cells, binary_metrics),
                auroc_by_state=_auroc_by_state(cells, binary_metrics))


def raise_of(run: dict[str, Any]) -> float:
    """A run's raise per failure; runs from before it existed recorded none or None (no raise: 0)."""
    return float(run["config"].get("raise_per_failure") or 0.0)


def _warm_up(env, predictor) -> None:
    """A process's first render compiles shaders (~10 s): pay it before anything is timed."""
    from tmsp_gym.sim import render_frame

    env.reset(seed=0)
    frame, k, e = render_frame(env)
    predictor.predict_proba(frame[None], ["warm up"], [np.zeros((2, 8), np.float32)], cameras=[(k, e)])


def _run_cell(env, policy_name, seeds, cfg, predictor, threshold, bc_net, encoders, bar) -> dict[str, Any]:
    cell: dict[str, Any] = {}
    logs: dict[str, ProposalLog] = {}
    for mode in cfg.modes:
        logs[mode] = ProposalLog()
        episodes = []
        for seed in seeds:
            # The same policy randomness per episode in every mode: the first proposal is identical.
            policy = make_policy(policy_name, env, np.random.default_rng(seed), bc_net, encoders)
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
    return _summarise_cell(cell, cfg)


def _summarise_cell(cell: dict[str, Any], cfg: BenchConfig) -> dict[str, Any]:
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


def _pool(results: dict, cfg: BenchConfig) -> dict[str, Any]:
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


def _auroc(results: dict, binary_metrics, after_failure: bool | None = None) -> float | None:
    """AUROC of p_success over every logged proposal of every mode; with ``after_failure``, over
    those made after a failed execution in their episode (True) or before any (False) only."""
    p, y = [], []
    for log in (m for c in results.values() for m in c["proposals"].values()):
        for score, outcome, f in zip(log["p"], log["success"], log["failures_before"]):
            if after_failure is None or (f >= 0 and (f > 0) == after_failure):
                p.append(score)
                y.append(outcome)
    if len(set(y)) < 2:
        return None
    return float(binary_metrics(np.asarray(p), np.asarray(y, dtype=bool))["auroc"])


def _auroc_by_state(results: dict, binary_metrics) -> dict[str, float | None]:
    """AUROC over first proposals (no failure yet in the episode) and over proposals after a failure."""
    return dict(first=_auroc(results, binary_metrics, False), after_failure=_auroc(results, binary_metrics, True))


def _config_dict(cfg: BenchConfig) -> dict[str, Any]:
    d = asdict(cfg)
    d["sweep"] = [float(x) for x in cfg.sweep]
    return d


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
