from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from scripts.choose_threshold import dev_blocks
from scripts.choose_threshold import main as choose
from tests.script_output import last_line
from tmsp.cli import run_main
from tmsp.predictor import DEFAULT_CHECKPOINT, ENSEMBLE_FILE, TMSPPredictor
from tmsp_gym.benchmark import EVAL_SEED_BASE, SEEDS_PER_BLOCK
from tmsp_gym.risk_control import METHOD, Calibration, RiskControlConfig, choose_operating_point

CELLS = ("TMSPPick-v1/noisy_expert", "TMSPPush-v1/bc")


def proposals(n: int, rng: np.random.Generator) -> dict[str, list]:
    """A cell's proposal log (bench_report.ProposalLog's lists) of exchangeable proposals."""
    success = rng.random(n) < 0.6
    p = rng.beta(np.where(success, 5.0, 2.0), np.where(success, 2.0, 4.0))
    failures = rng.poisson(np.where(success, 0.3, 0.9))
    return dict(p=p.tolist(), success=success.tolist(), failures_before=failures.tolist(),
                rejections_before=[0] * n)


def dev_run(blocks: list[int], checkpoint: str | None, modes=("off", "reject"), n: int = 400, role: str | None = "dev",
            cells: tuple[str, ...] = CELLS) -> dict:
    """An eval_filter result with what choose_threshold reads: role, config, seeds and proposal logs."""
    rng = np.random.default_rng(blocks[0])
    seeds = [EVAL_SEED_BASE + b * SEEDS_PER_BLOCK + i for b in blocks for i in range(3)]
    cells = {name: dict(task=name.split("/")[0], proposals={m: proposals(n, rng) for m in modes}) for name in cells}
    run = dict(config=dict(checkpoint=checkpoint, seed=blocks[0], modes=list(modes), raise_per_failure=1.5),
               threshold=0.22, seeds=seeds, cells=cells)
    return run if role is None else dict(run, role=role)


def write(tmp_path, name: str, run: dict) -> str:
    path = tmp_path / name
    path.write_text(json.dumps(run))
    return str(path)


def calibration_of(runs: list[dict], mode: str) -> Calibration:
    """The runs' proposals, each run a group."""
    logs = [run["cells"][name]["proposals"][mode] for run in runs for name in CELLS]
    group = [i for i, run in enumerate(runs) for name in CELLS for _ in run["cells"][name]["proposals"][mode]["p"]]
    return Calibration(**{k: np.concatenate([log[k] for log in logs]) for k in ("p", "success", "failures_before")},
                       group=np.array(group))


@pytest.fixture
def ckpt(tmp_path):
    folder = tmp_path / "ckpt"
    shutil.copytree(DEFAULT_CHECKPOINT, folder)  # the shipped ensemble: ensemble.json
    meta = json.loads((folder / ENSEMBLE_FILE).read_text())
    for key in ("threshold_validation", "threshold_source"):  # as before any choice
        meta.pop(key)
    (folder / ENSEMBLE_FILE).write_text(json.dumps(meta))
    return folder


def test_the_choice_is_risk_control_on_the_reject_proposals_of_all_runs(tmp_path, ckpt, capsys):
    runs = [dev_run([1, 2], str(ckpt)), dev_run([3], str(ckpt))]
    devs = [write(tmp_path, f"dev{i}.json", r) for i, r in enumerate(runs)]
    before = json.loads((ckpt / ENSEMBLE_FILE).read_text())
    assert choose(["--dev", *devs, "--alpha", "0.1", "--confidence", "0.9"]) == 0  # no --write: nothing changes
    assert json.loads((ckpt / ENSEMBLE_FILE).read_text()) == before
    expected = choose_operating_point(calibration_of(runs, "reject"), RiskControlConfig(alpha=0.1, confidence=0.9))
    out = capsys.readouterr().out
    assert last_line(out) == (f"chosen: threshold {expected.threshold:.2f}, raise per failure "
                              f"{expected.raise_per_failure:g} ({expected.valid_points} of {expected.tested_points} points valid)")
    assert "blocks [1, 2] (reject mode, 800 proposals), blocks [3] (reject mode, 800 proposals)" in out

    assert choose(["--dev", *devs, "--checkpoint", str(ckpt), "--write"]) == 0
    assert last_line(capsys.readouterr().out) == (f"wrote threshold {expected.threshold:.2f}, raise per failure "
                                                  f"{expected.raise_per_failure:g} into {ckpt / ENSEMBLE_FILE}")
    meta = json.loads((ckpt / ENSEMBLE_FILE).read_text())
    assert (meta["threshold"], meta["raise_per_failure"]) == (expected.threshold, expected.raise_per_failure)
    assert meta["threshold_validation"] == before["threshold"]
    source = meta["threshold_source"]
    assert source["dev_blocks"] == [1, 2, 3] and source["alpha"] == 0.1 and source["confidence"] == 0.9
    assert source["tasks"] == ["TMSPPick-v1", "TMSPPush-v1"]  # the bound covers these tasks only
    assert source["analysed_blocks"] == []
    assert source["method"] == METHOD and "learn-then-test" in source["rule"]
    assert [s["mode"] for s in source["calibration"]] == ["reject", "reject"]
    assert source["calibration"][0] == dict(blocks=[1, 2], tasks=["TMSPPick-v1", "TMSPPush-v1"], mode="reject",
                                            proposals=800, threshold=0.22,
                                            raise_per_failure=1.5)
    assert source["grid"]["raises"] == [0.0, 0.5, 1.0, 1.5, 2.0] and len(source["grid"]["thresholds"]) == 99
    evidence = source["evidence"]
    assert evidence["false_rejections"] == expected.false_rejections and evidence["p_value"] == expected.p_value
    assert evidence["false_rejection_rate"] <= 0.1 and evidence["valid_points"] == expected.valid_points
    assert evidence["successes"] + evidence["failures"] == 1600
    loaded = TMSPPredictor.from_pretrained(ckpt)
    assert (loaded.threshold, loaded.raise_per_failure) == (expected.threshold, expected.raise_per_failure)

    # A second choice keeps the validation threshold, not the first choice's.
    assert choose(["--dev", *devs, "--alpha", "0.05", "--raises", "0", "--checkpoint", str(ckpt), "--write"]) == 0
    meta = json.loads((ckpt / ENSEMBLE_FILE).read_text())
    assert meta["threshold_validation"] == before["threshold"] and meta["raise_per_failure"] == 0.0
    assert meta["threshold_source"]["alpha"] == 0.05


def test_a_run_without_reject_mode_gives_its_off_proposals(tmp_path, ckpt):
    runs = [dev_run([1], str(ckpt), modes=("off",)), dev_run([2], str(ckpt), role=None)]
    devs = [write(tmp_path, f"dev{i}.json", r) for i, r in enumerate(runs)]
    assert choose(["--dev", *devs, "--checkpoint", str(ckpt), "--write"]) == 0
    source = json.loads((ckpt / ENSEMBLE_FILE).read_text())["threshold_source"]
    assert [s["mode"] for s in source["calibration"]] == ["off", "reject"]
    joined = Calibration(**{k: np.concatenate([getattr(calibration_of([runs[0]], "off"), k),
                                               getattr(calibration_of([runs[1]], "reject"), k)])
                            for k in ("p", "success", "failures_before")}, group=np.repeat([0, 1], 800))
    assert source["evidence"]["false_rejections"] == choose_operating_point(joined).false_rejections


def test_single_checkpoint_is_written_in_its_config(tmp_path):
    ckpt = tmp_path / "single"
    shutil.copytree(DEFAULT_CHECKPOINT / "members" / "0", ckpt)  # a single checkpoint: config.json
    before = json.loads((ckpt / "config.json").read_text())["threshold"]
    dev = write(tmp_path, "dev.json", dev_run([1], str(ckpt)))
    assert choose(["--dev", dev, "--checkpoint", str(ckpt), "--write"]) == 0
    meta = json.loads((ckpt / "config.json").read_text())
    assert meta["threshold_validation"] == before and meta["threshold_source"]["dev_blocks"] == [1]


@pytest.mark.parametrize("runs, message", [
    ([dev_run([1], None, role="report")], "role 'report'"),
    ([dev_run([1, 2], None), dev_run([2, 3], None)], "block 2 of TMSPPick-v1 is in both"),
    ([dev_run([1], None), dev_run([1], None)], "block 1 of TMSPPick-v1 is in both"),
    ([dev_run([1], None), dev_run([1], None, cells=("TMSPPush-v1/noisy_expert",))], "block 1 of TMSPPush-v1 is in both"),
    ([dev_run([1], None), dev_run([2], "elsewhere")], "different checkpoints"),
    ([dev_run([1], None, n=20)], "no operating point keeps false rejections within 0.1"),
    ([dict(pooled={})], "dev0.json is not an eval_filter.py result: no config or cells"),
])
def test_runs_that_cannot_calibrate_are_refused(tmp_path, capsys, runs, message):
    devs = [write(tmp_path, f"dev{i}.json", r) for i, r in enumerate(runs)]
    assert run_main(choose, ["--dev", *devs]) == 2
    assert message in capsys.readouterr().err


def test_the_same_file_twice_repeats_its_blocks(tmp_path, capsys):
    dev = write(tmp_path, "dev.json", dev_run([4], None))
    assert run_main(choose, ["--dev", dev, dev]) == 2
    assert "block 4 of TMSPPick-v1 is in both" in capsys.readouterr().err


def test_runs_on_other_tasks_may_share_block_numbers(tmp_path, capsys):
    stock = dev_run([1], None, cells=("PickCube-v1/motion_planner", "PushCube-v1/motion_planner"))
    devs = [write(tmp_path, "tmsp.json", dev_run([1, 2], None)), write(tmp_path, "stock.json", stock)]
    assert choose(["--dev", *devs]) == 0
    assert "blocks [1, 2] (reject mode, 800 proposals), blocks [1] (reject mode, 800 proposals)" in capsys.readouterr().out


def test_write_goes_only_into_the_checkpoint_the_runs_scored(tmp_path, ckpt, capsys):
    before = json.loads((ckpt / ENSEMBLE_FILE).read_text())
    dev = write(tmp_path, "dev.json", dev_run([1], None))  # scored the shipped checkpoint
    assert run_main(choose, ["--dev", dev, "--checkpoint", str(ckpt), "--write"]) == 2
    assert "they say nothing of this checkpoint" in capsys.readouterr().err
    assert run_main(choose, ["--dev", dev, "--write"]) == 2
    assert "--write needs --checkpoint" in capsys.readouterr().err
    assert json.loads((ckpt / ENSEMBLE_FILE).read_text()) == before


def test_the_dev_blocks_of_a_pooled_run_are_read_from_its_seeds():
    assert dev_blocks(dict(seeds=[710_000, 710_007, 730_002], config=dict(seed=1))) == [1, 3]
    assert dev_blocks(dict(blocks=[3, 2], config=dict(seed=2))) == [2, 3]  # no seeds: its blocks
    assert dev_blocks(dict(config=dict(seed=2))) == [2]  # neither: the run's own --seed block


def test_analysed_blocks_are_recorded_as_dev_blocks_without_being_calibrated_on(tmp_path, ckpt):
    devs = [write(tmp_path, "dev.json", dev_run([5], str(ckpt)))]
    assert choose(["--dev", *devs, "--analysed-blocks", "0", "1", "--checkpoint", str(ckpt), "--write"]) == 0
    source = json.loads((ckpt / ENSEMBLE_FILE).read_text())["threshold_source"]
    assert source["dev_blocks"] == [0, 1, 5] and source["analysed_blocks"] == [0, 1]
    assert [s["blocks"] for s in source["calibration"]] == [[5]]  # calibrated on block 5 only
