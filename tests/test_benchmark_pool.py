"""pool_runs: eval_filter results over disjoint episode blocks joined into one (no simulator)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.script_output import last_line
from tmsp_gym.bench_report import markdown_table, rate, report_cells
from tmsp_gym.benchmark import BenchConfig, config_dict, pool_runs

MODES = ("off", "reject")


def episode(seed: int, mode: str) -> dict:
    """A made-up episode record whose counts depend on its seed and mode."""
    rng = np.random.default_rng(seed + (0 if mode == "off" else 1))
    executed = int(rng.integers(1, 4))
    wasted = int(rng.integers(0, executed + 1))
    rejected = 0 if mode == "off" else int(rng.integers(0, 3))
    false = int(rng.integers(0, rejected + 1))
    counts = dict(proposals=executed + rejected, decisions=executed + rejected, executed=executed,
                  rejected=rejected, wasted_executions=wasted, executed_steps=40 * executed, wasted_steps=40 * wasted,
                  execution_time_s=0.3 * executed, wasted_time_s=0.3 * wasted, decision_time_s=0.05,
                  true_rejections=rejected - false, false_rejections=false, replans=0,
                  attempts_to_first_success=1 if wasted < executed else None, success=wasted < executed)
    proposals = dict(p=[seed / 1000 % 1], success=[seed % 2 == 0], failures_before=[seed % 3], rejections_before=[seed % 2])
    return dict(task="TMSPPick-v1", policy="noisy_expert", mode=mode, seed=seed, counts=counts, proposals=proposals)


def run(seeds: list[int], block: int, threshold: float = 0.7, modes: tuple[str, ...] = MODES) -> dict:
    """A benchmark result shaped as run_benchmark's, for one task/policy cell."""
    cfg = BenchConfig(modes=modes, episodes=len(seeds), blocks=(block,), policies=("noisy_expert",),
                      env_ids=("TMSPPick-v1",), raise_per_failure=0.0)
    report = report_cells([episode(s, m) for s in seeds for m in modes], modes, cfg.sweep)
    return dict(config=config_dict(cfg), threshold=threshold, seeds=seeds, **report)


def test_pooling_blocks_equals_one_run_over_all_their_episodes():
    pooled = pool_runs([run([10, 11, 12], 0), run([20, 21], 1)])
    whole = run([10, 11, 12, 20, 21], 0)
    assert pooled["seeds"] == whole["seeds"] and pooled["runs"] == 2
    assert pooled["pooled"] == whole["pooled"]
    assert pooled["cells"] == whole["cells"]
    assert pooled["auroc_all"] == whole["auroc_all"] and pooled["auroc_all_ci"] == whole["auroc_all_ci"]
    assert pooled["config"]["blocks"] == [0, 1] and pooled["role"] == "report"
    assert "| all | reject |" in markdown_table(pooled)


def test_runs_pool_the_modes_they_all_ran():
    with_replan = run([10, 11, 12], 0, modes=("off", "reject", "replan"))
    pooled = pool_runs([with_replan, run([20, 21], 1)])
    assert list(pooled["config"]["modes"]) == ["off", "reject"] and set(pooled["pooled"]) == {"off", "reject", "sweep"}
    assert pooled["pooled"] == run([10, 11, 12, 20, 21], 0)["pooled"]


def test_runs_pool_with_runs_of_the_same_raise_only():
    no_raise, raised = run([20, 21], 1), run([30, 31], 2)
    raised["config"]["raise_per_failure"] = 1.0
    with pytest.raises(ValueError, match="raise_per_failure"):
        pool_runs([no_raise, raised])
    raised_too = run([40, 41], 3)
    raised_too["config"]["raise_per_failure"] = 1.0
    assert pool_runs([raised, raised_too])["config"]["raise_per_failure"] == 1.0  # recorded as applied


@pytest.mark.parametrize("key, value", [("policies", ["bc"]), ("policy_args", {"bc_checkpoint": "other"})])
def test_runs_of_other_policies_are_refused(key, value):
    other = run([20, 21], 1)
    other["config"][key] = value
    with pytest.raises(ValueError, match=key):
        pool_runs([run([10, 11], 0), other])


def test_a_dev_run_makes_the_pool_a_dev_result():
    dev = run([20, 21], 1)
    dev["config"]["role"] = "dev"
    assert pool_runs([run([10, 11], 0), dev])["role"] == "dev"


def test_runs_whose_proposals_carry_no_seeds_are_refused():
    bare = run([10, 11], 0)
    del bare["cells"]["TMSPPick-v1/noisy_expert"]["proposals"]["off"]["seed"]
    with pytest.raises(ValueError, match="carry no episode seeds"):
        pool_runs([bare])


def test_auroc_by_state_splits_first_proposals_from_those_after_a_failure():
    from tmsp.metrics import binary_metrics

    seeds = list(range(10, 40))
    pooled = pool_runs([run(seeds, 0)])
    p, y, f = (np.array([s / 1000 % 1 for s in seeds]), np.array([s % 2 == 0 for s in seeds]),
               np.array([s % 3 for s in seeds]))
    twice = lambda m: (np.tile(p[m], 2), np.tile(y[m], 2))  # noqa: E731  (both modes log the same proposals)
    assert pooled["auroc_by_state"]["first"] == binary_metrics(*twice(f == 0))["auroc"]
    assert pooled["auroc_by_state"]["after_failure"] == binary_metrics(*twice(f > 0))["auroc"]
    assert pooled["auroc_by_state"]["first"] != pooled["auroc_by_state"]["after_failure"]


def test_one_run_pools_to_itself():
    one = run([1, 2, 3, 4], 0)
    assert pool_runs([one])["pooled"] == one["pooled"]


@pytest.mark.parametrize("second, message", [
    (run([1, 5], 1), "repeat episode seeds"),
    (run([7, 8], 1, threshold=0.5), "threshold"),
])
def test_runs_that_cannot_be_pooled_are_refused(second, message):
    with pytest.raises(ValueError, match=message):
        pool_runs([run([1, 2], 0), second])
    with pytest.raises(ValueError, match="at least one"):
        pool_runs([])


def test_pool_eval_filter_writes_the_pool_and_checks_the_bound_again(tmp_path, capsys):
    import json

    from scripts.pool_eval_filter import main

    paths = []
    for i, result in enumerate((run([10, 11, 12], 0), run([20, 21], 1))):
        result["bound"] = dict(alpha=0.1, confidence=0.9, rule="test", modes={})
        paths.append(tmp_path / f"b{i}.json")
        paths[-1].write_text(json.dumps(result))
    assert main([*map(str, paths), "--json", str(tmp_path / "pooled.json")]) == 0
    pooled = json.loads((tmp_path / "pooled.json").read_text())
    whole = json.loads(json.dumps(run([10, 11, 12, 20, 21], 0)))
    assert pooled["pooled"] == whole["pooled"] and pooled["inputs"] == list(map(str, paths))
    vs = whole["pooled"]["reject"]["vs_off"]
    assert pooled["bound"]["modes"]["reject"] == dict(
        false_rejection_rate=vs["false_rejection_rate"], interval=vs["false_rejection_rate_ci"],
        bound_held=vs["false_rejection_rate"] <= 0.1, upper_within_alpha=vs["false_rejection_rate_ci"][1] <= 0.1)
    modes = [m for m in whole["config"]["modes"] if m != "off"]
    assert modes, whole["config"]["modes"]
    per_mode = [f"{m}: wasted cut {rate(v['wasted_execution_reduction'], v['wasted_execution_reduction_ci'])}, "
                f"false rejections {rate(v['false_rejection_rate'], v['false_rejection_rate_ci'])}"
                for m in modes for v in [whole["pooled"][m]["vs_off"]]]
    assert last_line(capsys.readouterr().out) == "; ".join(
        ["pool_eval_filter: 2 runs, 5 episodes per task and policy", *per_mode]) + f" -> {tmp_path / 'pooled.json'}"
