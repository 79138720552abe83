"""The soak loops on the fake env, the leak verdicts on made-up samples, and the script on the real sim."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.fakes import FakeAdapter, FakeChunkEnv, FakePredictor, chunk
from tmsp_gym.filter import FilterConfig, TMSPSafetyFilter
from tmsp_gym.soak import SoakConfig, process_resources, soak_decisions, soak_episodes, verdict

REPO = Path(__file__).resolve().parent.parent


def filtered(threshold):
    return TMSPSafetyFilter(FakeChunkEnv(), FakePredictor(), threshold=threshold, adapter=FakeAdapter(),
                            config=FilterConfig(chunk_len=8, settle_steps=0, max_rejections=4))


def test_decisions_are_counted_and_rejections_end_episodes():
    env = filtered(threshold=1.0)
    resets = []
    original = env.reset
    env.reset = lambda **kw: resets.append(kw["seed"]) or original(**kw)
    samples = soak_decisions(env, lambda obs: chunk(0.9), SoakConfig(decisions=10, episodes=0, sample_every=3, warmup=0))
    assert [s["decisions"] for s in samples] == [3, 6, 9, 10]
    assert resets == [0, 1, 2]  # max_rejections=4 truncates after every 4th decision
    assert env.stats.executed == 0 and env.stats.decisions == 2  # the stats of the current episode


def test_episodes_reset_and_execute_what_passes():
    env = filtered(threshold=0.5)
    samples = soak_episodes(env, lambda obs: chunk(0.9), SoakConfig(decisions=1, episodes=5, warmup=0))
    assert samples[-1]["episodes"] == 5 and env.stats.executed == 1


def test_resources_are_read_from_proc():
    r = process_resources()
    assert r["rss_mb"] > 10 and r["fds"] >= 3 and r["threads"] >= 1


def sample(x, rss, fds=8, threads=4):
    return dict(decisions=x, rss_mb=rss, fds=fds, threads=threads)


@pytest.mark.parametrize("samples, flat", [
    ([sample(100, 900), sample(200, 990), sample(300, 1001), sample(400, 1000)], True),  # warm-up growth ignored
    ([sample(100, 900), sample(200, 1000), sample(300, 1010), sample(400, 1030)], False),  # +30 MB after warm-up
    ([sample(200, 1000), sample(300, 1000, fds=9)], False),  # a descriptor left open
    ([sample(200, 1000), sample(300, 1000, threads=5)], False),  # a thread left running
])
def test_verdict_flags_growth_after_warmup(samples, flat):
    v = verdict(samples, "decisions", after=150, per=1000, tolerance_mb=20)
    assert v["flat"] is flat
    first_after_warmup = next(s for s in samples if s["decisions"] > 150)
    assert v["rss_after_warmup_mb"] == first_after_warmup["rss_mb"]


@pytest.mark.sim
def test_soak_script_runs_on_the_real_sim(tmp_path):
    out = tmp_path / "soak.json"
    done = subprocess.run(
        [sys.executable, "scripts/soak.py", "--decisions", "20", "--episodes", "2", "--sample-every", "5",
         "--warmup", "5", "--no-progress", "--json", str(out)],
        cwd=REPO, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=600,
    )
    assert done.returncode in (0, 1), done.stderr[-3000:]
    assert "decisions: RSS" in done.stdout and "episodes: RSS" in done.stdout
    assert out.is_file()
