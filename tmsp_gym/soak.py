"""Long-run checks: many filter decisions and many episodes in one process, watching what leaks.

``soak_decisions`` scores chunk after chunk through a :class:`~tmsp_gym.filter.TMSPSafetyFilter`
at threshold 1 (every chunk scored, none executed; ``max_rejections`` ends an episode, so the
frame changes every few decisions and the predictor's frame cache is exercised too).
``soak_episodes`` resets and runs one filtered chunk per episode at the checkpoint's threshold.
Both sample resident memory, open file descriptors and threads of this process as they go.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

from tmsp import TMSPPredictor
from tmsp_gym.filter import TMSPSafetyFilter
from tmsp_gym.make import make_env
from tmsp_gym.policy import PolicyFactory


@dataclass
class SoakConfig:
    """How long to soak. The first ``warmup`` decisions (allocator, caches, the first render)
    are excluded from the memory trend; ``rss_tolerance_mb`` is how much growth counts as flat."""

    decisions: int = 10_000  # filter decisions (scored, not executed)
    episodes: int = 500  # episodes: reset + one filtered chunk
    env_id: str = "TMSPPick-v1"  # task
    # The proposing policy's name or spec (recorded; the caller builds it).
    policy: str = field(default="noisy_expert", metadata={"metavar": "NAME|SPEC"})
    seed: int = 0  # first episode seed
    sample_every: int = 250  # decisions between resource samples
    warmup: int = 1_000  # decisions left out of the memory trend
    rss_tolerance_mb: float = 20.0  # growth after warm-up that counts as flat
    progress: bool = True  # progress bars

    def __post_init__(self) -> None:
        if self.decisions < 1 or self.episodes < 0 or self.sample_every < 1 or not 0 <= self.warmup < self.decisions:
            raise ValueError(
                f"need decisions >= 1, episodes >= 0, sample_every >= 1 and 0 <= warmup < decisions; got "
                f"{self.decisions}, {self.episodes}, {self.sample_every}, {self.warmup}"
            )


def process_resources() -> dict[str, float]:
    """Resident memory (MB), open file descriptors and OS threads of this process (Linux /proc)."""
    status = dict(line.split(":", 1) for line in open("/proc/self/status").read().splitlines() if ":" in line)
    return dict(
        rss_mb=int(status["VmRSS"].split()[0]) / 1024,
        fds=len(os.listdir("/proc/self/fd")),
        threads=int(status["Threads"]),
        python_threads=threading.active_count(),
    )


def soak_decisions(filtered, propose: Callable[[Any], Any], cfg: SoakConfig, bar=None) -> list[dict]:
    """``cfg.decisions`` filter steps; a resource sample every ``cfg.sample_every``."""
    samples: list[dict] = []
    episode = 0
    obs, _ = filtered.reset(seed=cfg.seed)
    for i in range(cfg.decisions):
        obs, _, terminated, truncated, _ = filtered.step(propose(obs))
        if terminated or truncated:
            episode += 1
            obs, _ = filtered.reset(seed=cfg.seed + episode)
        if (i + 1) % cfg.sample_every == 0 or i + 1 == cfg.decisions:
            samples.append(dict(decisions=i + 1, **process_resources()))
        if bar is not None:
            bar.update(1)
    return samples


def soak_episodes(filtered, propose: Callable[[Any], Any], cfg: SoakConfig, bar=None) -> list[dict]:
    """``cfg.episodes`` resets, each followed by one filtered chunk (executed when it passes)."""
    samples: list[dict] = []
    every = max(1, cfg.episodes // 20)
    for i in range(cfg.episodes):
        obs, _ = filtered.reset(seed=cfg.seed + 1_000_000 + i)
        filtered.step(propose(obs))
        if (i + 1) % every == 0 or i + 1 == cfg.episodes:
            samples.append(dict(episodes=i + 1, **process_resources()))
        if bar is not None:
            bar.update(1)
    return samples


def trend(samples: list[dict], x_key: str, after: int, per: float) -> dict[str, float | None]:
    """Memory after warm-up: first, last, peak, and the least-squares slope in MB per ``per`` x."""
    kept = [s for s in samples if s[x_key] > after] or samples[-1:]
    x = np.array([s[x_key] for s in kept], dtype=np.float64)
    rss = np.array([s["rss_mb"] for s in kept])
    slope = float(np.polyfit(x, rss, 1)[0] * per) if len(kept) >= 2 else None
    return dict(rss_after_warmup_mb=float(rss[0]), rss_final_mb=float(rss[-1]), rss_peak_mb=float(rss.max()),
                rss_growth_mb=float(rss[-1] - rss[0]), rss_slope_mb=slope)


def verdict(samples: list[dict], x_key: str, after: int, per: float, tolerance_mb: float) -> dict[str, Any]:
    """The trend plus whether memory, descriptors and threads stayed flat after warm-up: ``grew``
    names those that did not (``rss_mb`` grown by more than ``tolerance_mb``, ``fds`` or ``threads``
    above their count after warm-up), ``flat`` is whether none did."""
    out: dict[str, Any] = trend(samples, x_key, after, per)
    kept = [s for s in samples if s[x_key] > after] or samples[-1:]
    out.update(
        fds_after_warmup=kept[0]["fds"], fds_final=kept[-1]["fds"],
        threads_after_warmup=kept[0]["threads"], threads_final=kept[-1]["threads"],
    )
    grew = dict(rss_mb=out["rss_growth_mb"] > tolerance_mb, fds=out["fds_final"] > out["fds_after_warmup"],
                threads=out["threads_final"] > out["threads_after_warmup"])
    out["grew"] = [name for name, up in grew.items() if up]
    out["flat"] = not out["grew"]
    return out


def run_soak(cfg: SoakConfig, policy: PolicyFactory) -> dict[str, Any]:
    """Both soaks on the real simulator and the shipped predictor, ``policy`` (built once, with a
    generator seeded by ``cfg.seed``) proposing every chunk; returns samples and verdicts."""
    predictor = TMSPPredictor.from_pretrained()
    env = make_env(cfg.env_id, cpu_gym_wrapper=True)
    start = process_resources()
    t0 = time.perf_counter()
    try:
        propose = policy(env, np.random.default_rng(cfg.seed)).propose
        with tqdm(total=cfg.decisions, unit="decision", disable=not cfg.progress, desc="soak decisions") as bar:
            scoring_only = TMSPSafetyFilter(env, predictor, threshold=1.0, mode="reject")
            decisions = soak_decisions(scoring_only, propose, cfg, bar)
        t1 = time.perf_counter()
        with tqdm(total=cfg.episodes, unit="episode", disable=not cfg.progress, desc="soak episodes") as bar:
            executing = TMSPSafetyFilter(env, predictor, mode="reject")
            episodes = soak_episodes(executing, propose, cfg, bar) if cfg.episodes else []
        t2 = time.perf_counter()
    finally:
        env.close()
    result: dict[str, Any] = dict(
        start=start, decisions=decisions, episodes=episodes,
        decisions_seconds=t1 - t0, episodes_seconds=t2 - t1,
        decisions_verdict=verdict(decisions, "decisions", cfg.warmup, 1000, cfg.rss_tolerance_mb),
    )
    if episodes:
        result["episodes_verdict"] = verdict(episodes, "episodes", episodes[0]["episodes"], 100, cfg.rss_tolerance_mb)
    return result
