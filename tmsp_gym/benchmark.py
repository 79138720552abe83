"""The wasted-execution benchmark (definitions in docs/BENCHMARKS.md): the same seeded episodes and
policies with the filter off, in "reject" mode and in "replan" mode, every rejection audited. The
policies come from the caller as factories (``tmsp_gym.policy.PolicyFactory``), by name.

The unit of work is one episode (task, policy, mode, seed): an ``EpisodeJob`` that
``run_episode_job`` runs in any process (envs and the predictor built once per process) and that
returns a plain record. The jobs fan out through ``tmsp_gym.fanout.run_tasks`` (local processes or
Ray); with a log (``tmsp_gym.bench_log``) each finished episode is kept as it ends, and a run
continues where a killed one stopped. Every figure is pooled from the episode records
(``tmsp_gym.bench_report``).

"off" is the same wrapper with threshold 0 (every scorable proposal runs, and its p_success is
still recorded), so all three modes share one code path and one accounting.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from tmsp import TMSPPredictor
from tmsp_gym.bench_log import EpisodeLog, episode_key
from tmsp_gym.bench_protocol import bound_check, bound_figures, check_protocol
from tmsp_gym.bench_report import ProposalLog, records_of, report_cells
from tmsp_gym.fanout import driver_lock, run_tasks
from tmsp_gym.filter import FilterConfig, TMSPSafetyFilter
from tmsp_gym.make import make_env
from tmsp_gym.policy import PolicyFactory
from tmsp_gym.provenance import git_commit
from tmsp_gym.sim import render_frame

log = logging.getLogger(__name__)
MODES = ("off", "reject", "replan")
ROLES = ("report", "dev")
TMSP_TASKS = ("TMSPPick-v1", "TMSPPlace-v1", "TMSPPush-v1")
STOCK_TASKS = ("PickCube-v1", "StackCube-v1", "PushCube-v1", "PullCube-v1", "LiftPegUpright-v1")
EVAL_SEED_BASE = 700_000  # disjoint from the dataset's and the BC policy's scenes
SEEDS_PER_BLOCK = 10_000  # block B runs episode seeds EVAL_SEED_BASE + B * SEEDS_PER_BLOCK + i
REPORT_BLOCKS = (74, 75, 76, 77)  # the shipped figure's blocks, fixed before any of them ran
# Every episode rebuilds its scene (~0.2 s): a reset alone keeps something of the earlier episodes in
# the physics scene, so an episode's outcome would depend on what ran before it in the process.
FRESH_SCENE = {"reconfigure": True}


@dataclass
class BenchConfig:
    """What the filter benchmark runs: tasks, policies, filter modes, episode blocks, budgets and sweep.

    ``policies`` name the caller's policy factories (``run_benchmark``'s mapping); each runs in the
    tasks it supports (its ``env_ids``, see tmsp_gym.policy). ``policy_args`` records how the caller
    built them (e.g. a checkpoint), for provenance. ``role`` "report" refuses the blocks the
    checkpoint's operating point was chosen on; "dev" runs anywhere (docs/BENCHMARKS.md, protocol).
    """

    env_ids: tuple[str, ...] = TMSP_TASKS + STOCK_TASKS  # tasks
    policies: tuple[str, ...] = ("noisy_expert", "bc", "motion_planner")  # the caller's policies, by name
    modes: tuple[str, ...] = field(default=MODES, metadata={"choices": MODES})  # filter modes (off: no filter)
    episodes: int = 8  # episodes per block, task and policy
    budget: int = 3  # executed chunks per episode
    max_proposals: int = 8  # step() calls per episode, so a filter that rejects everything ends too
    threshold: float | None = None  # decision threshold; None: the checkpoint's calibrated one
    # The threshold's logit raised by this per failed execution in an episode; None: the checkpoint's.
    raise_per_failure: float | None = None
    max_replans: int = 2  # "replan" mode: rounds of new proposals before the fallback
    candidates_per_round: int = 2  # "replan" mode: proposals scored together per round
    # Episode seed blocks, pooled: block B runs seeds EVAL_SEED_BASE + B * SEEDS_PER_BLOCK + i. The
    # default: the shipped checkpoint's report blocks (its dev blocks: its threshold_source).
    blocks: tuple[int, ...] = REPORT_BLOCKS
    role: str = field(default="report", metadata={"choices": ROLES})  # report: never on the checkpoint's dev blocks
    checkpoint: str | None = None  # predictor checkpoint folder; None: the shipped one
    policy_args: dict[str, Any] = field(default_factory=dict)
    settle_steps: int = 10  # steps holding the last action before reading success
    # Write every labelled decision of every episode and mode here (FilterConfig.log_dir,
    # tmsp_gym.decision_log): executed chunks, and the audited rejections of the filter-on modes.
    log_dir: str | None = field(default=None, metadata={"metavar": "DIR"})
    log_split: str = field(default="train", metadata={"choices": ("train", "val", "test")})  # the split logged to
    sweep: tuple[float, ...] = tuple(np.round(np.linspace(0.05, 0.95, 19), 2))  # thresholds swept over the filter-off proposals
    progress: bool = True  # progress bars

    def __post_init__(self) -> None:
        self.env_ids, self.policies, self.modes = tuple(self.env_ids), tuple(self.policies), tuple(self.modes)
        self.blocks = tuple(int(b) for b in self.blocks)
        bad = [m for m in self.modes if m not in MODES] + [p for p in self.policies if not isinstance(p, str) or not p]
        if bad or not self.modes or not self.policies or not self.env_ids or len(set(self.policies)) < len(self.policies):
            raise ValueError(f"modes from {MODES} and distinct policy names, none empty; got {self.modes}, {self.policies}")
        if "off" not in self.modes:
            raise ValueError("modes must include 'off': reductions are measured against it")
        if self.episodes < 1 or self.budget < 1 or self.max_proposals < self.budget:
            raise ValueError(f"episodes, budget >= 1 and max_proposals >= budget; got {self.episodes}, {self.budget}, {self.max_proposals}")
        if not self.blocks or min(self.blocks) < 0 or len(set(self.blocks)) < len(self.blocks):
            raise ValueError(f"blocks must be distinct episode blocks >= 0, at least one; got {self.blocks}")
        if self.episodes > SEEDS_PER_BLOCK:
            raise ValueError(f"a block holds {SEEDS_PER_BLOCK} episodes, got episodes={self.episodes}")
        if self.role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {self.role!r}")
        if self.log_split not in ("train", "val", "test"):
            raise ValueError(f"log_split must be train, val or test, got {self.log_split!r}")

    @property
    def seeds(self) -> list[int]:
        """The episode seeds of every block, block by block."""
        return [EVAL_SEED_BASE + b * SEEDS_PER_BLOCK + i for b in self.blocks for i in range(self.episodes)]


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to run anywhere: the task, the policy (name and picklable factory), the filter
    mode, the seed, the threshold it applies and the run's config (budgets, filter settings)."""

    task: str
    policy: str
    mode: str
    seed: int
    factory: PolicyFactory
    env_kwargs: tuple[tuple[str, Any], ...]
    threshold: float
    cfg: BenchConfig

    @property
    def key(self) -> tuple[str, str, str, int]:
        """(task, policy, mode, seed), as the episode log keys its records."""
        return (self.task, self.policy, self.mode, self.seed)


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


# ----- one episode in any process: envs and the predictor built once per process ----------------
_ENVS: dict[str, Any] = {}
_PREDICTORS: dict[str | None, TMSPPredictor] = {}


def load_predictor(checkpoint: str | None) -> TMSPPredictor:
    """The predictor of ``checkpoint``, loaded once per process."""
    if checkpoint not in _PREDICTORS:
        _PREDICTORS[checkpoint] = TMSPPredictor.from_pretrained(checkpoint)
    return _PREDICTORS[checkpoint]


def _env_for(job: EpisodeJob):
    key = json.dumps([job.task, job.env_kwargs], default=str)
    if key not in _ENVS:
        if not _ENVS:
            atexit.register(close_envs)
        env = make_env(job.task, cpu_gym_wrapper=True, **dict(job.env_kwargs))
        _ENVS[key] = env
        _warm_up(env, load_predictor(job.cfg.checkpoint))
    return key, _ENVS[key]


def close_envs() -> None:
    """Close the envs this process built for episode jobs."""
    while _ENVS:
        _, env = _ENVS.popitem()
        env.close()


def play_episode(job: EpisodeJob) -> tuple[dict[str, Any], dict[str, list]]:
    """Run ``job``'s episode: its counts (``EpisodeStats``) and its logged proposals."""
    key, env = _env_for(job)
    try:
        cfg = job.cfg
        # The same policy randomness per episode in every mode: the first proposal is identical.
        policy = job.factory(env, np.random.default_rng(job.seed))
        filtered = TMSPSafetyFilter(
            env, load_predictor(cfg.checkpoint), threshold=job.threshold,
            mode="replan" if job.mode == "replan" else "reject", proposer=policy if job.mode == "replan" else None,
            config=FilterConfig(raise_per_failure=cfg.raise_per_failure, max_replans=cfg.max_replans,
                                candidates_per_round=cfg.candidates_per_round, audit=job.mode != "off",
                                max_rejections=None, settle_steps=cfg.settle_steps, log_dir=cfg.log_dir,
                                log_split=cfg.log_split))
        proposals = ProposalLog()
        counts = run_episode(filtered, policy, job.seed, cfg, proposals)
        filtered.flush_log()  # the env lives on for the next episode; this filter does not
    except Exception:
        _ENVS.pop(key).close()  # the next episode gets a fresh env, not one left in an unknown state
        raise
    counts.pop("seed")
    return counts, asdict(proposals)


def run_episode_job(job: EpisodeJob) -> dict[str, Any]:
    """The episode record of ``job`` in the simulator (``record_episode`` of ``play_episode``)."""
    return record_episode(job, play_episode)


def record_episode(job: EpisodeJob, play: Callable[[EpisodeJob], tuple[dict, dict]]) -> dict[str, Any]:
    """The episode record of ``job`` played by ``play``: its task, policy, mode and seed with its
    ``counts`` and ``proposals``, or with ``error`` (the exception's type and text) when the
    simulator or the policy raised, so one bad episode does not end the run."""
    head = dict(task=job.task, policy=job.policy, mode=job.mode, seed=job.seed)
    try:
        counts, proposals = play(job)
    except Exception as e:
        log.warning("episode %s raised %s: %s", job.key, type(e).__name__, e)
        return dict(head, error=f"{type(e).__name__}: {e}")
    return dict(head, counts=counts, proposals=proposals)


def _warm_up(env, predictor) -> None:
    """A process's first render builds SAPIEN's shaders (about a second): pay it before anything is timed."""
    env.reset(seed=0)
    frame, k, e = render_frame(env)
    predictor.predict_proba(frame[None], ["warm up"], [np.zeros((2, 8), np.float32)], cameras=[(k, e)])


EpisodeFn = Callable[[EpisodeJob], dict[str, Any]]


# ----- the run ---------------------------------------------------------------------------------
def plan_cells(cfg: BenchConfig, policies: Mapping[str, PolicyFactory]) -> list[tuple[str, str, dict[str, Any]]]:
    """The (task, policy, env kwargs) cells: every task of the run that each policy's factory
    supports (its ``env_ids``; absent: all), with the factory's ``env_kwargs``; task by task."""
    cells = []
    for name in cfg.policies:
        supported = getattr(policies[name], "env_ids", None)
        tasks = [t for t in cfg.env_ids if supported is None or t in supported]
        if not tasks:
            raise ValueError(f"policy {name!r} acts in {list(supported or [])}, none of the run's tasks {list(cfg.env_ids)}")
        cells += [(t, name, dict(getattr(policies[name], "env_kwargs", None) or {})) for t in tasks]
    return sorted(cells, key=lambda c: (cfg.env_ids.index(c[0]), cfg.policies.index(c[1])))


def episode_jobs(cfg: BenchConfig, policies: Mapping[str, PolicyFactory], threshold: float) -> list[EpisodeJob]:
    """Every episode of the run, cell by cell, mode by mode, seed by seed."""
    return [EpisodeJob(task, name, mode, seed, policies[name], tuple(sorted(kwargs.items())),
                       0.0 if mode == "off" else threshold, cfg)
            for task, name, kwargs in plan_cells(cfg, policies) for mode in cfg.modes for seed in cfg.seeds]


def run_benchmark(cfg: BenchConfig, policies: Mapping[str, PolicyFactory], *, log_path: str | Path | None = None,
                  backend: str = "local", workers: int = 1, address: str | None = None,
                  retry_errors: bool = False, episode_fn: EpisodeFn | None = None) -> dict[str, Any]:
    """Run every task x policy x mode cell over the episodes of ``cfg.blocks``.

    ``policies`` maps each of ``cfg.policies`` to its factory; every episode builds its policy anew
    with a generator seeded by the episode seed (the same first proposal in every mode). With
    ``log_path`` each finished episode is appended there, and the episodes already in it (from an
    earlier run of this config) are not run again; error records neither, unless ``retry_errors``.
    The episodes run through ``tmsp_gym.fanout.run_tasks`` (``backend``, ``workers``, ``address``),
    each by ``episode_fn`` (default ``run_episode_job``; a picklable top-level function).
    Returns the config, role, blocks, threshold, seeds, per-cell and pooled figures with their
    intervals, the AUROC over all logged proposals, the error count, the risk bound and wall seconds.
    """
    if set(policies) != set(cfg.policies):
        raise ValueError(f"policies must map exactly cfg.policies {list(cfg.policies)} to factories, got {list(policies)}")
    predictor = load_predictor(cfg.checkpoint)
    threshold = predictor.threshold if cfg.threshold is None else cfg.threshold
    if cfg.raise_per_failure is None:  # recorded as applied, like the threshold
        cfg = replace(cfg, raise_per_failure=getattr(predictor, "raise_per_failure", 0.0))
    check_protocol(cfg, predictor.metadata)
    jobs = episode_jobs(cfg, policies, threshold)
    # The code's commit too: episodes of other code are not pooled with these.
    header = dict(config=config_dict(cfg, with_progress=False), threshold=threshold, commit=git_commit(),
                  cells=[[t, p, k] for t, p, k in plan_cells(cfg, policies)])
    t0 = time.perf_counter()
    with driver_lock(f"{log_path}.lock") if log_path is not None else contextlib.nullcontext():
        records, resumed = _run_jobs(jobs, EpisodeLog(log_path, header) if log_path is not None else None,
                                     retry_errors, cfg.progress, episode_fn or run_episode_job,
                                     dict(backend=backend, workers=workers, address=address))
    result = dict(config=config_dict(cfg), role=cfg.role, blocks=list(cfg.blocks), threshold=threshold, seeds=cfg.seeds,
                  **report_cells(records, cfg.modes, cfg.sweep), seconds=time.perf_counter() - t0, resumed_episodes=resumed)
    result["bound"] = bound_check(result["cells"], cfg, predictor)
    return result


def _run_jobs(jobs: list[EpisodeJob], episode_log: EpisodeLog | None, retry_errors: bool, progress: bool,
              episode_fn: EpisodeFn, fan_out: dict[str, Any]) -> tuple[list[dict[str, Any]], int]:
    """The records of ``jobs`` in job order: those the log holds, and the rest run (and logged as
    each arrives); with the number taken from the log."""
    done = episode_log.finished(retry_errors) if episode_log is not None else {}
    todo = [job for job in jobs if job.key not in done]
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), unit="episode", disable=not progress, desc="eval_filter")

    def arrived(_index: int, record: dict[str, Any]) -> None:
        if episode_log is not None:
            episode_log.append(record)
        done[episode_key(record)] = record
        bar.update(1)

    try:
        run_tasks(episode_fn, todo, on_result=arrived, **fan_out)
    finally:
        bar.close()
        close_envs()
    return [done[job.key] for job in jobs], len(jobs) - len(todo)


def pool_runs(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Several ``run_benchmark`` results over disjoint episode blocks as one: their episode records
    joined, then pooled as one run's would be. The runs must share the predictor's threshold and
    everything but the blocks, episodes and modes; the modes all of them ran are pooled (a run with
    "replan" pools with one without, as off + reject). The pooled config's ``episodes`` is the
    episodes per cell and mode over all the runs; its role is "dev" if any run's was. The bound is
    checked again on the pool when every run checked the same alpha."""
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
        raise ValueError("runs to pool repeat episode seeds: give each run its own --blocks")
    modes = tuple(m for m in first["config"]["modes"] if all(m in run["config"]["modes"] for run in runs))
    role = "dev" if any(run["config"]["role"] == "dev" for run in runs) else "report"
    blocks = sorted(b for run in runs for b in run["config"]["blocks"])
    config = dict(first["config"], episodes=len(seeds), modes=list(modes), blocks=blocks, role=role)
    records = [r for run in runs for r in records_of(run["cells"], modes)]
    pooled = dict(config=config, role=role, blocks=blocks, threshold=first["threshold"], seeds=seeds, runs=len(runs),
                  **report_cells(records, modes, first["config"]["sweep"]))
    bounds = [run.get("bound") or {} for run in runs]
    alphas = {b.get("alpha") for b in bounds}
    pooled["bound"] = bound_figures(pooled["cells"], modes, bounds[0]) if len(alphas) == 1 and None not in alphas else None
    return pooled


def config_dict(cfg: BenchConfig, with_progress: bool = True) -> dict[str, Any]:
    """``cfg`` as the JSON a result records (the sweep as plain floats); without ``with_progress``
    the display-only field left out (what an episode log's header compares)."""
    d = asdict(cfg)
    d["sweep"] = [float(x) for x in cfg.sweep]
    if not with_progress:
        d.pop("progress")
    return d
