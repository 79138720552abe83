"""run_benchmark on a fake simulator (tests/bench_fakes.py): cells from the factories, the report
protocol, the risk bound, the episode log (resume, errors, a real SIGKILL) and the Ray backend;
the intervals on plain episode records."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import tmsp_gym.benchmark as benchmark
from tests.bench_fakes import (
    RAISING_SEED,
    SLEEP_ENV,
    FakeBenchPredictor,
    TMSPOnly,
    fake_episode_job,
    fake_factory,
    tiny_config,
)
from tmsp_gym.bench_intervals import auroc_weighted
from tmsp_gym.bench_log import EpisodeLog, log_path_for
from tmsp_gym.bench_report import markdown_table, rate
from tmsp_gym.intervals import wilson_interval

REPO = Path(__file__).resolve().parent.parent
POLICIES = {"a": fake_factory, "b": fake_factory}
TIMES = ("seconds", "resumed_episodes")


@pytest.fixture
def fake_predictor(monkeypatch):
    predictor = FakeBenchPredictor()
    monkeypatch.setattr(benchmark, "load_predictor", lambda checkpoint: predictor)
    return predictor


def run(cfg=None, policies=POLICIES, **kwargs) -> dict:
    return benchmark.run_benchmark(cfg or tiny_config(), policies, episode_fn=fake_episode_job, **kwargs)


def figures(result: dict) -> dict:
    """A result as JSON would hold it, without what differs between runs of the same episodes."""
    return json.loads(json.dumps({k: v for k, v in result.items() if k not in TIMES}))


def test_cells_are_the_tasks_each_factory_supports_with_its_env_kwargs():
    cfg = tiny_config(env_ids=("TMSPPick-v1", "PickCube-v1", "TMSPPush-v1"))
    cells = benchmark.plan_cells(cfg, {"a": fake_factory, "b": TMSPOnly()})
    assert cells == [("TMSPPick-v1", "a", {}), ("TMSPPick-v1", "b", {"max_episode_steps": 600}),
                     ("PickCube-v1", "a", {}), ("TMSPPush-v1", "a", {}), ("TMSPPush-v1", "b", {"max_episode_steps": 600})]
    jobs = benchmark.episode_jobs(cfg, {"a": fake_factory, "b": TMSPOnly()}, threshold=0.4)
    assert len(jobs) == 5 * 2 * 4 and {j.threshold for j in jobs if j.mode == "off"} == {0.0}
    assert {j.env_kwargs for j in jobs if j.policy == "b"} == {(("max_episode_steps", 600),)}
    with pytest.raises(ValueError, match="policy 'b' acts in"):
        benchmark.plan_cells(tiny_config(env_ids=("PickCube-v1",)), {"a": fake_factory, "b": TMSPOnly()})


def test_the_default_cells_are_three_tmsp_and_five_stock_tasks_with_the_three_policies():
    cfg = benchmark.BenchConfig()
    assert cfg.env_ids == ("TMSPPick-v1", "TMSPPlace-v1", "TMSPPush-v1", "PickCube-v1", "StackCube-v1", "PushCube-v1",
                           "PullCube-v1", "LiftPegUpright-v1")
    assert cfg.policies == ("noisy_expert", "bc", "motion_planner")


@pytest.mark.parametrize("changes, message", [(dict(blocks=()), "blocks"), (dict(blocks=(1, 1)), "blocks"),
                                              (dict(blocks=(-1,)), "blocks"), (dict(role="final"), "role")])
def test_bad_blocks_or_role_are_refused(changes, message):
    with pytest.raises(ValueError, match=message):
        tiny_config(**changes)


def test_blocks_run_their_seeds_block_by_block():
    assert tiny_config(blocks=(3, 1), episodes=2).seeds == [730_000, 730_001, 710_000, 710_001]


def test_a_report_on_the_checkpoints_dev_blocks_is_refused(fake_predictor):
    with pytest.raises(ValueError, match=r"blocks \[1\] are dev blocks of this checkpoint .*--role dev"):
        run(tiny_config(blocks=(0, 1)))
    dev = run(tiny_config(blocks=(0, 1), role="dev"))
    assert dev["role"] == "dev" and dev["config"]["role"] == "dev" and dev["blocks"] == [0, 1]
    report = run(tiny_config(blocks=(0, 2)))
    assert report["role"] == "report" and report["blocks"] == [0, 2] and len(report["seeds"]) == 8


def test_the_bound_is_checked_against_the_checkpoints_alpha(fake_predictor):
    result = run()
    vs = result["pooled"]["reject"]["vs_off"]
    bound = result["bound"]
    assert bound["alpha"] == 0.1 and bound["confidence"] == 0.9
    assert bound["modes"]["reject"] == dict(false_rejection_rate=vs["false_rejection_rate"],
                                            interval=vs["false_rejection_rate_ci"],
                                            bound_held=vs["false_rejection_rate"] <= 0.1,
                                            upper_within_alpha=vs["false_rejection_rate_ci"][1] <= 0.1)
    assert run(tiny_config(threshold=0.3))["bound"] is None  # another operating point: not the checkpoint's bound
    fake_predictor.metadata["threshold_source"].pop("alpha")
    assert run()["bound"] is None


def test_the_bound_covers_only_the_tasks_it_was_chosen_on(fake_predictor):
    fake_predictor.metadata["threshold_source"]["tasks"] = ["TMSPPush-v1"]
    result = run()
    push = [cell["reject"] for name, cell in result["cells"].items() if name.startswith("TMSPPush-v1/")]
    false_rejections = sum(c["summary"]["false_rejections"] for c in push)
    would_succeed = sum(c["vs_off"]["would_succeed"] for c in push)
    bound = result["bound"]
    assert bound["tasks"] == ["TMSPPush-v1"] and bound["tasks_outside"] == ["TMSPPick-v1"]
    assert bound["modes"]["reject"]["false_rejection_rate"] == pytest.approx(false_rejections / would_succeed)
    assert bound["modes"]["reject"]["false_rejection_rate"] != result["pooled"]["reject"]["vs_off"]["false_rejection_rate"]


def test_an_episode_that_raises_is_an_error_and_the_run_goes_on(fake_predictor):
    result = run()
    cell = result["cells"]["TMSPPick-v1/a"]
    (error,) = cell["reject"]["errors"]
    assert error == dict(task="TMSPPick-v1", policy="a", mode="reject", seed=RAISING_SEED,
                         error="RuntimeError: the simulator fell over")
    assert result["errors"] == 4 and result["pooled"]["reject"]["errors"] == 4  # one per cell
    # Paired: the seed is left out of every mode of its cell.
    assert [e["seed"] for e in cell["off"]["episodes"]] == [700_000, 700_001, 700_003]
    assert "| TMSPPick-v1/a | reject | 3 (1) |" in markdown_table(result)


def test_the_log_resumes_skips_errors_and_retries_them_on_request(fake_predictor, tmp_path, monkeypatch):
    path = tmp_path / "r.json.episodes.jsonl"
    whole = run(log_path=path)
    assert whole["resumed_episodes"] == 0
    lines = path.read_text().splitlines()
    assert json.loads(lines[0])["header"]["config"]["blocks"] == [0] and len(lines) == 1 + 32
    # Keep the header and 10 episodes, then a torn line (killed mid-write): the rest runs again.
    path.write_text("\n".join(lines[:11]) + "\n" + lines[11][:25])
    calls = []
    monkeypatch.setattr(benchmark, "run_tasks", lambda fn, jobs, **kw: calls.append(len(jobs)) or [
        kw["on_result"](i, fn(job)) for i, job in enumerate(jobs)])
    resumed = run(log_path=path)
    assert calls == [22] and resumed["resumed_episodes"] == 10
    assert figures(resumed) == figures(whole)
    assert run(log_path=path)["resumed_episodes"] == 32 and calls[-1] == 0  # finished: nothing to run
    retried = run(log_path=path, retry_errors=True)
    assert calls[-1] == 4 and figures(retried) == figures(whole)  # the fake raises again


def test_a_log_of_another_config_is_refused(fake_predictor, tmp_path):
    path = tmp_path / "r.json.episodes.jsonl"
    run(tiny_config(episodes=2), log_path=path)
    with pytest.raises(ValueError, match=r"written by another run \(its header differs in \['config'\]\)"):
        run(tiny_config(episodes=3), log_path=path)
    with pytest.raises(ValueError, match="differs in"):
        EpisodeLog(path, dict(config={}))


def test_a_killed_run_resumes_to_the_figures_of_an_uninterrupted_one(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO), **{SLEEP_ENV: "0.1"})
    cmd = [sys.executable, "-m", "tests.bench_fakes"]
    out = tmp_path / "killed.json"
    log = log_path_for(out)
    proc = subprocess.Popen([*cmd, str(out)], cwd=REPO, env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while (not log.exists() or log.read_text().count("\n") < 1 + 20) and time.monotonic() < deadline:
        assert proc.poll() is None, "the run ended before it could be killed"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL and not out.exists()
    kept = log.read_text().count("\n") - 1
    assert 20 <= kept < 64  # 2 blocks x 4 episodes x 2 cells x 2 tasks x 2 modes
    done = subprocess.run([*cmd, str(out)], cwd=REPO, env=dict(env, **{SLEEP_ENV: "0"}), stdin=subprocess.DEVNULL,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    whole = tmp_path / "whole.json"
    done = subprocess.run([*cmd, str(whole)], cwd=REPO, env=dict(env, **{SLEEP_ENV: "0"}), stdin=subprocess.DEVNULL,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    resumed, uninterrupted = json.loads(out.read_text()), json.loads(whole.read_text())
    assert resumed["resumed_episodes"] == kept and uninterrupted["resumed_episodes"] == 0
    assert figures(resumed) == figures(uninterrupted)
    assert len(log.read_text().splitlines()) == 1 + 64  # each episode once: the killed one redone, no torn line kept


def test_the_ray_backend_gives_the_local_figures(fake_predictor):
    pytest.importorskip("ray")
    local = run()
    on_ray = run(backend="ray", workers=2)
    assert figures(on_ray) == figures(local)


def test_rates_carry_wilson_intervals_and_comparisons_paired_bootstrap_ones(fake_predictor):
    result = run(tiny_config(blocks=(0, 2, 3)))
    for cell in [*result["cells"].values(), result["pooled"]]:
        s, vs = cell["reject"]["summary"], cell["reject"]["vs_off"]
        assert s["success_rate_ci"] == pytest.approx(wilson_interval(round(s["success_rate"] * s["episodes"]), s["episodes"]))
        assert vs["false_rejection_rate_ci"] == wilson_interval(s["false_rejections"], vs["would_succeed"])
        rejected = s["true_rejections"] + s["false_rejections"]
        assert vs["reject_precision_ci"] == wilson_interval(s["true_rejections"], rejected)
        assert vs["reject_recall_ci"] == wilson_interval(s["true_rejections"], s["true_rejections"] + s["wasted_executions"])
        for key in ("wasted_execution_reduction", "success_rate_change"):
            lo, hi = vs[f"{key}_ci"]
            assert lo <= vs[key] <= hi and lo < hi
    lo, hi = result["auroc_all_ci"]
    assert lo <= result["auroc_all"] <= hi
    assert all(c["auroc_ci"][0] <= c["auroc"] <= c["auroc_ci"][1] for c in result["cells"].values())


def test_the_same_episodes_in_both_modes_change_nothing_with_certainty(fake_predictor):
    result = run()
    for cell in result["cells"].values():  # the off episodes standing in for the reject ones
        cell["reject"]["episodes"] = [dict(e) for e in cell["off"]["episodes"]]
    from tmsp_gym.bench_report import records_of, report_cells

    again = report_cells(records_of(result["cells"], ("off", "reject")), ("off", "reject"), [0.5])
    vs = again["pooled"]["reject"]["vs_off"]
    assert vs["wasted_execution_reduction_ci"] == (0.0, 0.0) and vs["success_rate_change_ci"] == (0.0, 0.0)


def test_the_weighted_auroc_is_scikit_learns():
    from sklearn.metrics import roc_auc_score

    rng = np.random.default_rng(0)
    p, y, w = rng.random(60).round(1), rng.random(60) < 0.5, rng.integers(0, 4, 60).astype(float)
    assert auroc_weighted(p, y, w) == pytest.approx(roc_auc_score(y[w > 0], p[w > 0], sample_weight=w[w > 0]))
    assert auroc_weighted(p, np.ones(60, bool), w) is None


def test_the_table_shows_every_rate_with_its_interval(fake_predictor):
    result = run()
    vs = result["pooled"]["reject"]["vs_off"]
    lo, hi = vs["false_rejection_rate_ci"]
    expected = f"{100 * vs['false_rejection_rate']:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}]"
    assert rate(vs["false_rejection_rate"], vs["false_rejection_rate_ci"]) == expected
    row = next(line for line in markdown_table(result).splitlines() if line.startswith("| all | reject |"))
    assert expected in row and row.count("[") == 6  # success, its change, cut, false rejections, precision, recall
    assert rate(None) == "-" and rate(0.5) == "50 %"


def test_a_second_driver_on_the_same_log_is_refused(fake_predictor, tmp_path):
    import socket

    from tmsp_gym.fanout import LockHeldError

    path = tmp_path / "r.json.episodes.jsonl"
    lock = Path(f"{path}.lock")
    lock.write_text(json.dumps(dict(pid=os.getpid(), host=socket.gethostname())))  # a live driver
    with pytest.raises(LockHeldError, match=f"being written by another driver: pid {os.getpid()} on {socket.gethostname()}"):
        run(log_path=path)
    assert not path.exists()  # nothing written
    assert json.loads(lock.read_text()) == dict(pid=os.getpid(), host=socket.gethostname())  # the holder's lock stays


def test_a_log_of_other_code_is_refused(fake_predictor, tmp_path, monkeypatch):
    path = tmp_path / "r.json.episodes.jsonl"
    run(tiny_config(episodes=2), log_path=path)
    monkeypatch.setattr(benchmark, "git_commit", lambda: "0" * 40)
    with pytest.raises(ValueError, match=r"differs in \['commit'\]"):
        run(tiny_config(episodes=2), log_path=path)


def test_a_bound_with_nothing_measured_is_not_called_held(monkeypatch):
    from tmsp_gym import bench_protocol

    pooled = {"reject": {"vs_off": dict(false_rejection_rate=0.0, false_rejection_rate_ci=None, would_succeed=0)}}
    monkeypatch.setattr(bench_protocol, "calibrated_pool", lambda *_: pooled)
    assert bench_protocol.bound_figures({}, ("off", "reject"), {"alpha": 0.1})["modes"]["reject"] == dict(
        false_rejection_rate=0.0, interval=None, bound_held=None, upper_within_alpha=None)


def test_the_summary_line_gives_role_blocks_intervals_errors_and_the_bound(fake_predictor):
    from scripts.eval_filter import summary_line

    result = run(tiny_config(blocks=(0, 2)))
    vs = result["pooled"]["reject"]["vs_off"]
    line = summary_line(result)
    assert line.startswith("eval_filter (report, blocks [0, 2]): ")
    assert f"false rejections {rate(vs['false_rejection_rate'], vs['false_rejection_rate_ci'])}" in line
    held = "held" if result["bound"]["modes"]["reject"]["bound_held"] else "NOT held"
    assert line.endswith(f"; 4 errors; bound alpha 0.1: reject {held}")


def test_a_log_split_that_is_no_split_is_refused():
    with pytest.raises(ValueError, match="log_split must be train, val or test, got 'dev'"):
        benchmark.BenchConfig(log_dir="logs", log_split="dev")
