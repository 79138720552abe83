"""scripts/eval_filter.py end to end with a tiny budget (real sim, shipped checkpoints)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from scripts.eval_filter import summary_line
from tests.script_output import last_line
from tmsp_gym.bench_log import log_path_for

pytestmark = pytest.mark.sim


BASE = [sys.executable, "scripts/eval_filter.py", "--env-ids", "TMSPPick-v1", "--policies", "noisy_expert", "bc",
        "--episodes", "2", "--budget", "2", "--max-proposals", "3", "--no-progress"]
COMMAND = [*BASE, "--role", "dev", "--blocks", "0"]


def run_benchmark(out, curve=None, extra=()):
    run = subprocess.run([*COMMAND, "--json", str(out), *(["--curve", str(curve)] if curve else []), *extra],
                         capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=900)
    assert run.returncode == 0, run.stderr[-2000:]
    return run


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bench")
    out, curve = tmp / "bench.json", tmp / "curve.png"
    return run_benchmark(out, curve), out, curve


def counts(result: dict) -> dict:
    """Every count of every episode, wall times left out."""
    return {cell: {mode: [{k: v for k, v in e.items() if not k.endswith("_time_s")} for e in data[mode]["episodes"]]
                   for mode in ("off", "reject", "replan")} for cell, data in result["cells"].items()}


def test_eval_filter_smoke(first_run):
    run, out, curve = first_run
    assert "| task / policy | mode |" in run.stdout and "eval_filter (dev, blocks [0]):" in run.stdout
    result = json.loads(out.read_text())
    assert last_line(run.stdout) == summary_line(result)  # the written result's summary, printed last
    assert result["role"] == "dev" and result["blocks"] == [0] and result["errors"] == 0
    assert len(log_path_for(out).read_text().splitlines()) == 1 + 2 * 3 * 2  # header + one line per episode
    assert curve.stat().st_size > 1000
    for mode in ("reject", "replan"):
        vs = result["pooled"][mode]["vs_off"]
        assert set(vs) >= {"wasted_execution_reduction", "false_rejection_rate", "wasted_execution_reduction_ci",
                           "false_rejection_rate_ci", "success_rate_change_ci"}
    off = result["pooled"]["off"]["summary"]
    assert off["rejected"] == 0 and off["executed"] >= 4  # filter off: every proposal runs
    for cell in result["cells"].values():  # the same seeds in every mode
        seeds = {m: [e["seed"] for e in cell[m]["episodes"]] for m in ("off", "reject", "replan")}
        assert seeds["off"] == seeds["reject"] == seeds["replan"]
        off_log = cell["proposals"]["off"]
        # Filter off, an episode goes on only after a failure: its k-th proposal follows k - 1 of them.
        assert len(off_log["failures_before"]) == len(off_log["p"]) == sum(e["executed"] for e in cell["off"]["episodes"])
        assert sorted(off_log["failures_before"]) == sorted(k for e in cell["off"]["episodes"] for k in range(e["executed"]))
        assert set(off_log["rejections_before"]) == {0}
        # Reject mode logs every proposal: each is a state's first (0) or the re-ask after the one before.
        counts = cell["proposals"]["reject"]["rejections_before"]
        assert counts[0] == 0 and all(k == 0 or k == prev + 1 for prev, k in zip(counts, counts[1:]))


def test_the_same_seeds_give_the_same_counts_in_a_second_process_that_resumes_a_cut_run(first_run, tmp_path):
    """The first run's log cut after its first episode (and a torn second line): the second process
    reads that one back and runs the other 11 again, which must repeat every count and every p."""
    _, out, _ = first_run
    cut = tmp_path / "cut.json"
    lines = log_path_for(out).read_text().splitlines(keepends=True)
    log_path_for(cut).write_text("".join(lines[:2]) + lines[2][:40])  # header, 1 episode, a torn second
    run = run_benchmark(cut)
    resumed, whole = json.loads(cut.read_text()), json.loads(out.read_text())
    assert resumed["resumed_episodes"] == 1 and counts(resumed) == counts(whole)
    assert resumed["pooled"]["off"]["summary"]["wasted_executions"] == whole["pooled"]["off"]["summary"]["wasted_executions"]
    assert "eval_filter (dev, blocks [0])" in run.stdout
    # Every proposal's p_success and outcome, of every cell and mode, equal
    proposals = [{cell: data["proposals"] for cell, data in r["cells"].items()} for r in (resumed, whole)]
    assert proposals[0] == proposals[1] and all(proposals[0][c][m]["p"] for c in proposals[0] for m in proposals[0][c])


def test_a_report_on_the_checkpoints_dev_blocks_is_refused(capsys):
    from scripts.eval_filter import main
    from tmsp.cli import run_main
    from tmsp.predictor import DEFAULT_CHECKPOINT, ENSEMBLE_FILE

    dev_blocks = json.loads((DEFAULT_CHECKPOINT / ENSEMBLE_FILE).read_text())["threshold_source"]["dev_blocks"]
    assert dev_blocks, "the shipped checkpoint records the blocks its operating point was chosen on"
    assert run_main(main, [*BASE[2:], "--blocks", str(dev_blocks[0]), "99"]) == 2  # role report, the default
    assert capsys.readouterr().err.startswith(f"error: blocks [{dev_blocks[0]}] are dev blocks of this checkpoint")


def test_an_episode_does_not_depend_on_what_ran_before_it(sim_env_factory):
    """The BC episode 700000 wasted one chunk more when it followed a noisy-expert reject episode in
    the same env (the scene kept something across the reset): each episode now rebuilds its scene."""
    import numpy as np

    from agents.factories import project_policy
    from tmsp import TMSPPredictor
    from tmsp_gym.bench_report import ProposalLog
    from tmsp_gym.benchmark import BenchConfig, run_episode
    from tmsp_gym.filter import FilterConfig, TMSPSafetyFilter

    predictor = TMSPPredictor.from_pretrained()
    env = sim_env_factory("TMSPPick-v1", cpu_gym_wrapper=True)
    cfg = BenchConfig(env_ids=("TMSPPick-v1",))

    def episode(policy_name: str, threshold: float, seed: int = 700_000):
        policy = project_policy(policy_name)(env, np.random.default_rng(seed))
        filtered = TMSPSafetyFilter(env, predictor, threshold=threshold, config=FilterConfig(
            raise_per_failure=0.5, audit=threshold > 0, max_rejections=None, settle_steps=cfg.settle_steps))
        log = ProposalLog()
        stats = run_episode(filtered, policy, seed, cfg, log)
        return {k: v for k, v in stats.items() if not k.endswith("_time_s")}, log.p, log.success

    alone = episode("bc", 0.0)
    episode("noisy_expert", predictor.threshold)
    assert episode("bc", 0.0) == alone
