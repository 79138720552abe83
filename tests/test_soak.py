"""The soak loops on the fake env, the leak verdicts on made-up samples and on real leaks of a fake
predictor, the script's exit status, and the script on the real sim."""

from __future__ import annotations

import json
import mmap
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

import scripts.soak
from tests.fakes import FakeAdapter, FakeChunkEnv, FakePredictor, chunk
from tests.script_output import last_line
from tmsp_gym.filter import FilterConfig, TMSPSafetyFilter
from tmsp_gym.soak import SoakConfig, process_resources, soak_decisions, soak_episodes, verdict

REPO = Path(__file__).resolve().parent.parent


def filtered(threshold, predictor=None):
    predictor = FakePredictor() if predictor is None else predictor
    return TMSPSafetyFilter(FakeChunkEnv(), predictor, threshold=threshold, adapter=FakeAdapter(),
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


@pytest.mark.parametrize("samples, grew", [
    ([sample(100, 900), sample(200, 990), sample(300, 1001), sample(400, 1000)], []),  # warm-up growth ignored
    ([sample(100, 900), sample(200, 1000), sample(300, 1010), sample(400, 1020)], []),  # +20 MB: the tolerance
    ([sample(100, 900), sample(200, 1000), sample(300, 1010), sample(400, 1030)], ["rss_mb"]),  # +30 MB after warm-up
    ([sample(200, 1000), sample(300, 1000, fds=9)], ["fds"]),  # a descriptor left open
    ([sample(200, 1000), sample(300, 1000, threads=5)], ["threads"]),  # a thread left running
    ([sample(200, 1000, fds=9, threads=5), sample(300, 1000)], []),  # fewer than after warm-up is flat
])
def test_verdict_flags_growth_after_warmup(samples, grew):
    v = verdict(samples, "decisions", after=150, per=1000, tolerance_mb=20)
    assert v["grew"] == grew and v["flat"] is (not grew)
    first_after_warmup = next(s for s in samples if s["decisions"] > 150)
    assert v["rss_after_warmup_mb"] == first_after_warmup["rss_mb"]


LEAK_BYTES = 2 * 1024 * 1024


class LeakyPredictor(FakePredictor):
    """A fake predictor that leaks one ``kind`` of resource on every call: 2 MB of memory it keeps,
    a file it opens and never closes, or a thread that waits on an Event; ``release`` frees them."""

    def __init__(self, kind: str | None):
        super().__init__()
        self.kind = kind
        self.kept: list[mmap.mmap] = []
        self.files: list = []
        self.threads: list[threading.Thread] = []
        self.stop = threading.Event()

    def predict_proba(self, images, instructions, trajectories, **kwargs):
        if self.kind == "rss_mb":
            # fresh pages mapped and written: the heap could hand back pages freed by earlier tests
            region = mmap.mmap(-1, LEAK_BYTES)
            region.write(b"\x01" * LEAK_BYTES)
            self.kept.append(region)
        elif self.kind == "fds":
            self.files.append(open(os.devnull))  # noqa: SIM115 (the leak under test)
        elif self.kind == "threads":
            thread = threading.Thread(target=self.stop.wait, daemon=True)
            thread.start()
            self.threads.append(thread)
        return super().predict_proba(images, instructions, trajectories, **kwargs)

    def release(self) -> None:
        for region in self.kept:
            region.close()
        self.kept.clear()
        for f in self.files:
            f.close()
        self.stop.set()
        for thread in self.threads:
            thread.join(timeout=5)


LEAK_SOAK = SoakConfig(decisions=40, episodes=0, sample_every=5, warmup=10)  # 30 leaking calls after warm-up


@pytest.mark.parametrize("kind", ["rss_mb", "fds", "threads", None])
def test_the_soak_loop_catches_a_real_leak_and_names_it(kind):
    """The loop, ``process_resources`` and ``verdict`` together, on a predictor that really leaks:
    +60 MB, +30 descriptors or +30 threads after warm-up; without a leak the same loop is flat."""
    predictor = LeakyPredictor(kind)
    try:
        samples = soak_decisions(filtered(1.0, predictor), lambda obs: chunk(0.9), LEAK_SOAK)
    finally:
        predictor.release()
    assert len(predictor.calls) == LEAK_SOAK.decisions  # every decision scored once
    v = verdict(samples, "decisions", LEAK_SOAK.warmup, 1000, LEAK_SOAK.rss_tolerance_mb)
    assert v["grew"] == ([kind] if kind else []) and v["flat"] is (kind is None)
    if kind == "fds":
        assert v["fds_final"] - v["fds_after_warmup"] == 25  # one per call after the first kept sample
    if kind == "threads":
        assert v["threads_final"] - v["threads_after_warmup"] == 25
    assert not any(t.is_alive() for t in predictor.threads)


def fake_run_soak(grew: str | None):
    """A ``run_soak`` whose decisions' samples grow ``grew`` (None: flat), without the simulator."""
    def run(cfg, policy):
        samples = [dict(decisions=x, rss_mb=1000.0, fds=8, threads=4) for x in (10, 20, 30)]
        if grew is not None:
            samples[-1][grew] += 50
        v = verdict(samples, "decisions", cfg.warmup, 1000, cfg.rss_tolerance_mb)
        return dict(decisions=samples, episodes=[], decisions_verdict=v)
    return run


@pytest.mark.parametrize("grew, status", [(None, 0), ("rss_mb", 1), ("fds", 1), ("threads", 1)])
def test_the_script_exits_1_when_a_verdict_is_not_flat(monkeypatch, capsys, tmp_path, grew, status):
    monkeypatch.setattr(scripts.soak, "run_soak", fake_run_soak(grew))
    out = tmp_path / "soak.json"
    assert scripts.soak.main(["--decisions", "30", "--warmup", "5", "--episodes", "0", "--json", str(out)]) == status
    printed = capsys.readouterr().out.splitlines()
    assert len(printed) == 2 and printed[0].startswith("decisions: RSS 1000 -> ")
    assert printed[0].endswith("flat" if grew is None else f"NOT flat (grew: {grew})")
    assert printed[-1] == f"soak: 30 decisions, 0 episodes: {'flat' if grew is None else 'NOT flat'}; results in {out}"
    assert json.loads(out.read_text())["decisions_verdict"]["flat"] is (grew is None)


# A real-sim decision costs ~1.3 s on 2 CPU cores. 20 decisions, the last 12 after warm-up (the frame
# cache and allocator settle in the first few: +20 MB seen there), and 4 episodes (3 after the first).
# Twelve decisions after an eight-decision warm-up are too few for the allocator to settle: under a
# loaded machine the heap grew 21.6 MB there with nothing leaking. The verdict's tolerance at scale
# is tested above on made-up samples and real leaks; here the script runs end to end on the real
# sim, with descriptors and threads held exactly and memory within a looser bound.
SIM_RSS_TOLERANCE_MB = 64
SIM_SOAK = ["--decisions", "20", "--episodes", "4", "--sample-every", "4", "--warmup", "8",
            "--rss-tolerance-mb", str(SIM_RSS_TOLERANCE_MB)]


@pytest.mark.sim
def test_soak_script_runs_on_the_real_sim(tmp_path):
    out = tmp_path / "soak.json"
    done = subprocess.run(
        [sys.executable, "scripts/soak.py", *SIM_SOAK, "--no-progress", "--json", str(out)],
        cwd=REPO, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr[-3000:]  # 0: memory, descriptors and threads flat
    assert "decisions: RSS" in done.stdout and "episodes: RSS" in done.stdout
    assert last_line(done.stdout) == f"soak: 20 decisions, 4 episodes: flat; results in {out}"
    result = json.loads(out.read_text())
    assert [s["decisions"] for s in result["decisions"]] == [4, 8, 12, 16, 20]
    assert [s["episodes"] for s in result["episodes"]] == [1, 2, 3, 4]
    for name in ("decisions", "episodes"):
        v = result[f"{name}_verdict"]
        assert v["flat"] is True and v["grew"] == [], v
        assert v["rss_growth_mb"] <= SIM_RSS_TOLERANCE_MB and v["rss_slope_mb"] is not None  # 2+ samples after warm-up
        assert v["fds_final"] == v["fds_after_warmup"] and v["threads_final"] == v["threads_after_warmup"]
