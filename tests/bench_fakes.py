"""A fake simulator for the benchmark's run, log and fan-out tests: episode records made up from
the job's seed and mode (deterministic, so any process gives the same), a predictor stand-in
carrying an operating point, and a subprocess entry point for the kill-and-resume test."""

from __future__ import annotations

import json
import os
import sys
import time
import zlib

import numpy as np

from tmsp_gym.accounting import EpisodeStats
from tmsp_gym.benchmark import MODES, BenchConfig, EpisodeJob, record_episode

RAISING_SEED = 700_002  # the fake simulator raises in this episode's reject mode
SLEEP_ENV = "TMSP_FAKE_EPISODE_S"  # seconds each fake episode takes (the kill test needs time to kill)


class FakeBenchPredictor:
    """What run_benchmark reads of a predictor: the operating point and the metadata."""

    def __init__(self, dev_blocks=(1,), alpha: float | None = 0.1):
        self.threshold, self.raise_per_failure = 0.5, 0.0
        source = dict(rule="test", dev_blocks=list(dev_blocks))
        if alpha is not None:
            source |= dict(alpha=alpha, confidence=0.9)
        self.metadata = dict(threshold=0.5, threshold_source=source)


def fake_factory(env, rng):
    """Never called by the fake simulator; stands for a policy in the cells."""
    raise AssertionError("the fake simulator builds no policy")


class TMSPOnly:
    """A factory carrying the optional attributes the benchmark reads."""

    env_ids = ("TMSPPick-v1", "TMSPPush-v1")
    env_kwargs = {"max_episode_steps": 600}

    def __call__(self, env, rng):
        raise AssertionError("the fake simulator builds no policy")


def fake_play(job: EpisodeJob) -> tuple[dict, dict]:
    """Counts and proposals made up from the job (the same in any process)."""
    time.sleep(float(os.environ.get(SLEEP_ENV, "0")))
    if job.seed == RAISING_SEED and job.mode == "reject":
        raise RuntimeError("the simulator fell over")
    rng = np.random.default_rng([job.seed, MODES.index(job.mode), zlib.crc32(f"{job.task}/{job.policy}".encode())])
    stats = EpisodeStats()
    for _ in range(int(rng.integers(1, job.cfg.budget + 1))):
        stats.record_execution(40, 0.3, bool(rng.random() < 0.4))
        stats.decisions += 1
        if stats.success:
            break
    if job.mode != "off":
        for _ in range(int(rng.integers(0, 3))):
            stats.rejected += 1
            stats.decisions += 1
            stats.record_audit(bool(rng.random() < 0.3))
    stats.proposals = stats.decisions
    n = stats.proposals
    proposals = dict(p=rng.random(n).round(4).tolist(), success=(rng.random(n) < 0.4).tolist(),
                     failures_before=rng.integers(0, 2, n).tolist(), rejections_before=[0] * n)
    return stats.to_dict(), proposals


def fake_episode_job(job: EpisodeJob) -> dict:
    """The episode record of ``job`` in the fake simulator."""
    return record_episode(job, fake_play)


def tiny_config(**changes) -> BenchConfig:
    """Two tasks, two policies, off and reject, block 0 of 4 episodes."""
    return BenchConfig(**dict(dict(env_ids=("TMSPPick-v1", "TMSPPush-v1"), policies=("a", "b"), modes=("off", "reject"),
                                   episodes=4, blocks=(0,), progress=False), **changes))


def main(out: str) -> int:
    """Run the tiny benchmark in the fake simulator with its log beside ``out``, then write ``out``."""
    import tmsp_gym.benchmark as benchmark
    from tmsp_gym.bench_log import log_path_for

    benchmark.load_predictor = lambda checkpoint: FakeBenchPredictor()
    result = benchmark.run_benchmark(tiny_config(blocks=(0, 2)), {"a": fake_factory, "b": fake_factory},
                                     log_path=log_path_for(out), episode_fn=fake_episode_job)
    with open(out, "w") as f:
        json.dump(result, f)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
