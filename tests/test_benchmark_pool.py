"""pool_runs: eval_filter results over disjoint episode blocks joined into one (no simulator)."""

from __future__ import annotations

import numpy as np
import pytest

from tmsp_gym.bench_report import markdown_table, report_cells
from tmsp_gym.benchmark import EVAL_SEED_BASE, SEEDS_PER_BLOCK, BenchConfig, config_dict, pool_runs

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


SWEEP = [dict(threshold=t, wasted_saved=w, false_rejection_rate=f)
         for t, w, f in ((0.3, 0.5, 0.0), (0.4, 0.6, 0.06), (0.5, 0.7, 0.10), (0.6, 0.8, 0.25))]


def test_the_threshold_for_a_budget_is_the_highest_within_it():
    from tmsp_gym.benchmark import threshold_for_budget

    assert threshold_for_budget(SWEEP, 0.10) == 0.5
    assert threshold_for_budget(SWEEP, 0.05) == 0.3
    assert threshold_for_budget(SWEEP, 0.5) == 0.6
    with pytest.raises(ValueError, match="no swept threshold"):
        threshold_for_budget([dict(threshold=0.1, wasted_saved=0.1, false_rejection_rate=0.2)], 0.1)
    with pytest.raises(ValueError, match="fraction"):
        threshold_for_budget(SWEEP, 10)


def test_choose_threshold_writes_it_into_the_checkpoint_it_was_measured_on(tmp_path):
    import json
    import shutil

    from scripts.choose_threshold import main as choose
    from tmsp.cli import run_main
    from tmsp.predictor import DEFAULT_CHECKPOINT, TMSPPredictor

    ckpt = tmp_path / "ckpt"
    shutil.copytree(DEFAULT_CHECKPOINT / "members" / "0", ckpt)  # a single checkpoint: config.json
    before = json.loads((ckpt / "config.json").read_text())["threshold"]
    dev = tmp_path / "dev.json"
    dev.write_text(json.dumps(dict(pooled=dict(sweep=SWEEP), config=dict(checkpoint=str(ckpt), seed=1))))
    assert choose(["--dev", str(dev), "--budget", "0.1"]) == 0  # no --write: nothing changes
    assert json.loads((ckpt / "config.json").read_text())["threshold"] == before
    assert choose(["--dev", str(dev), "--budget", "0.1", "--checkpoint", str(ckpt), "--write"]) == 0
    meta = json.loads((ckpt / "config.json").read_text())
    assert meta["threshold"] == 0.5 and meta["threshold_validation"] == before
    assert meta["threshold_source"]["dev_blocks"] == [1] and meta["threshold_source"]["budget"] == 0.1
    assert TMSPPredictor.from_pretrained(ckpt).threshold == 0.5
    assert choose(["--dev", str(dev), "--budget", "0.05", "--checkpoint", str(ckpt), "--write"]) == 0
    assert json.loads((ckpt / "config.json").read_text())["threshold_validation"] == before  # kept, not overwritten
    dev.write_text(json.dumps(dict(pooled=dict(sweep=SWEEP), config=dict(checkpoint=None, seed=1))))
    assert run_main(choose, ["--dev", str(dev), "--checkpoint", str(ckpt), "--write"]) == 2  # it scored the shipped one
    assert json.loads((ckpt / "config.json").read_text())["threshold"] == 0.3


def closed_loop_run(threshold: float, raise_per_failure: float, cut: float, false_rate: float, block: int = 1,
                    checkpoint: str | None = None) -> dict:
    """A reject-mode result with the given pooled figures (what closed_loop_points reads)."""
    return dict(threshold=threshold, seeds=[EVAL_SEED_BASE + block * SEEDS_PER_BLOCK + i for i in range(8)],
                config=dict(checkpoint=checkpoint, blocks=[block], episodes=8,
                                                 raise_per_failure=raise_per_failure),
                pooled=dict(reject=dict(vs_off=dict(wasted_execution_reduction=cut, false_rejection_rate=false_rate))))


CLOSED = [closed_loop_run(0.5, 0.0, 0.50, 0.08), closed_loop_run(0.4, 1.0, 0.66, 0.09),
          closed_loop_run(0.5, 1.0, 0.75, 0.14), closed_loop_run(0.3, 1.0, 0.66, 0.04)]


def test_the_closed_loop_point_for_a_budget_cuts_most_within_it():
    from tmsp_gym.benchmark import closed_loop_points, operating_point_for_budget

    points = closed_loop_points(CLOSED)
    best = operating_point_for_budget(points, 0.10)
    assert (best["threshold"], best["raise_per_failure"]) == (0.3, 1.0)  # ties on the cut: fewer false rejections
    assert operating_point_for_budget(points, 0.2)["threshold"] == 0.5
    with pytest.raises(ValueError, match="no closed-loop run keeps false rejections within 1%"):
        operating_point_for_budget(points, 0.01)
    with pytest.raises(ValueError, match="must share checkpoint, episode blocks"):
        closed_loop_points([CLOSED[0], closed_loop_run(0.5, 0.0, 0.5, 0.1, block=2)])
    off_only = dict(CLOSED[0], pooled={})
    with pytest.raises(ValueError, match=r"runs \[1\] have no reject mode"):
        closed_loop_points([CLOSED[0], off_only])


def test_choose_threshold_closed_loop_writes_threshold_and_raise_together(tmp_path):
    import json
    import shutil

    from scripts.choose_threshold import main as choose
    from tmsp.cli import run_main
    from tmsp.predictor import DEFAULT_CHECKPOINT, ENSEMBLE_FILE, TMSPPredictor

    ckpt = tmp_path / "ckpt"
    shutil.copytree(DEFAULT_CHECKPOINT, ckpt)  # the shipped ensemble: ensemble.json
    devs = []
    for i, r in enumerate(CLOSED):
        path = tmp_path / f"dev{i}.json"
        path.write_text(json.dumps(dict(r, config=dict(r["config"], checkpoint=str(ckpt)))))
        devs.append(str(path))
    assert run_main(choose, ["--dev", *devs]) == 2  # several runs need --closed-loop
    assert choose(["--dev", *devs, "--closed-loop", "--checkpoint", str(ckpt), "--write"]) == 0
    meta = json.loads((ckpt / ENSEMBLE_FILE).read_text())
    assert meta["threshold"] == 0.3 and meta["raise_per_failure"] == 1.0
    assert meta["threshold_source"]["dev_wasted_cut"] == 0.66 and len(meta["threshold_source"]["candidates"]) == 4
    loaded = TMSPPredictor.from_pretrained(ckpt)
    assert loaded.threshold == 0.3 and loaded.raise_per_failure == 1.0


def test_the_dev_blocks_of_a_pooled_run_are_read_from_its_seeds():
    from scripts.choose_threshold import dev_blocks

    assert dev_blocks(dict(seeds=[710_000, 710_007, 730_002], config=dict(seed=1))) == [1, 3]
    assert dev_blocks(dict(config=dict(seed=2))) == [2]  # no seeds recorded: the run's own block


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
    assert "pool_eval_filter: 2 runs, 5 episodes" in capsys.readouterr().out
