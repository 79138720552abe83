"""The summary line each script ends a successful run with, for the scripts no other test runs: called
in process on a tiny synthetic dataset and an untrained checkpoint, the simulator, benchmarks and training
loops replaced by fakes (their own tests run them for real)."""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.script_output import last_line
from tests.test_data import edit_manifest, make_dataset
from tests.test_ensemble import CAMERA
from tmsp.checkpoint import save_checkpoint
from tmsp.config import ModelConfig
from tmsp.model import TMSPModel


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ds")
    make_dataset(root, frame_size=128)
    edit_manifest(root, lambda m: m.update(complete=True))  # as the collector writes it
    return root


@pytest.fixture(scope="module")
def untrained(tmp_path_factory) -> Path:
    """A checkpoint of an untrained model, not calibrated (no temperature)."""
    import torch

    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("ckpt") / "model"
    meta = dict(threshold=0.5, variant="traj_in_image", camera=CAMERA, metrics={})
    save_checkpoint(folder, TMSPModel(ModelConfig.for_variant("traj_in_image")), meta)
    return folder


def test_evaluate_tmsp_then_results_figures_end_with_the_metrics_and_the_files(dataset, untrained, tmp_path, capsys):
    from scripts.evaluate_tmsp import main as evaluate
    from scripts.results_figures import main as figures

    out = tmp_path / "eval.json"
    assert evaluate(["--data", str(dataset), "--checkpoint", str(untrained), "--json", str(out), "--no-progress"]) == 0
    result = json.loads(out.read_text())
    m = result["overall"]
    assert m["n"] == 4
    assert last_line(capsys.readouterr().out) == (
        f"test: n=4 accuracy {m['accuracy']:.4f} AUROC {m['auroc']:.4f} F1 {m['f1']:.4f} "
        f"ECE {m['ece']:.4f} at threshold {result['threshold']:.2f}; confusion "
        f"{ {k: m['confusion'][k] for k in ('tp', 'fp', 'tn', 'fn')} }")  # the file's keys are sorted
    assert figures(["--data", str(dataset), "--eval-json", str(out), "--out-dir", str(tmp_path / "fig")]) == 0
    pngs = [tmp_path / "fig" / name for name in ("reliability.png", "examples.png")]
    assert last_line(capsys.readouterr().out) == f"wrote {pngs[0]} and {pngs[1]}"
    assert all(png.stat().st_size > 0 for png in pngs)


def test_dataset_report_ends_with_the_sample_count(dataset, tmp_path, capsys):
    from scripts.dataset_report import main

    out = tmp_path / "report.json"
    assert main(["--data", str(dataset), "--json", str(out)]) == 0
    complete = json.loads(out.read_text())["complete"]
    assert last_line(capsys.readouterr().out) == f"dataset_report: 20 samples of {dataset} (complete={complete}) -> {out}"


def test_calibrate_checkpoint_ends_with_the_temperature_and_thresholds(dataset, untrained, tmp_path, capsys):
    from scripts.calibrate_checkpoint import main

    folder = tmp_path / "model"
    shutil.copytree(untrained, folder)
    assert main(["--checkpoint", str(folder), "--data", str(dataset)]) == 0
    meta = json.loads((folder / "config.json").read_text())
    test = meta["metrics"]["test"]
    assert re.fullmatch(
        rf"calibrated {re.escape(str(folder))}: temperature {meta['temperature']:.3f}, threshold 0\.50 -> "
        rf"{meta['threshold']:.3f}, test ECE \d+\.\d{{3}} -> {test['ece']:.3f}, accuracy {test['accuracy']:.3f} \(unchanged\)",
        last_line(capsys.readouterr().out))


def test_results_table_ends_with_the_variants_and_what_it_left_out(tmp_path, capsys):
    from scripts.results_table import main

    overall = dict(accuracy=0.9, auroc=0.95, f1=0.8, ece=0.05)
    for run, variant in (("full-s0", "full"), ("full-s1", "full"), ("grounded-s0", None)):  # None: named by its folder
        (tmp_path / "runs" / run).mkdir(parents=True)
        results = dict(test=dict(overall=overall), **({"variant": variant} if variant else {}))
        (tmp_path / "runs" / run / "results.json").write_text(json.dumps(results))
    out = tmp_path / "table.json"
    assert main(["--runs", str(tmp_path / "runs"), "--json", str(out)]) == 0
    assert json.loads(out.read_text())["full"]["seeds"] == 2
    assert last_line(capsys.readouterr().out) == f"results_table: 1 variants from 3 runs -> {out}; not in the table: grounded"


def fake_heldout_scores(predictor, ds, known_words, *, test_part, test_words, seed):
    """What ``tmsp.vocabulary_eval.heldout_scores`` returns, every class rewording every sample."""
    from tmsp.lexicon import CLASSES

    n = len(ds)
    p = np.linspace(0.2, 0.8, n)
    part = {"samples": np.arange(n), "instructions": ["lift the crimson cube"] * n,
            "as_given": p[::-1].copy(), "read": p, "read_whole_lexicon": p}
    return {"labels": ds.labels(), "scene": np.arange(n) // 2, "in_vocabulary": p, **{c: part for c in CLASSES}}


def test_eval_vocabulary_ends_with_the_figures_of_all_samples(dataset, untrained, tmp_path, monkeypatch, capsys):
    import scripts.eval_vocabulary
    import tmsp.vocabulary_eval

    monkeypatch.setattr(tmsp.vocabulary_eval, "heldout_scores", fake_heldout_scores)  # its own tests score for real
    monkeypatch.setattr(scripts.eval_vocabulary, "BOOTSTRAP_SAMPLES", 20)
    out = tmp_path / "vocabulary.json"
    assert scripts.eval_vocabulary.main(["--data", str(dataset), "--checkpoint", str(untrained), "--json", str(out)]) == 0
    every = json.loads(out.read_text())["all"]
    assert every["n"] == 4
    assert last_line(capsys.readouterr().out) == (f"eval_vocabulary: all n=4 accuracy {every['accuracy']:.3f} "
                                                  f"AUROC {every['auroc']:.3f} -> {out}")


def test_eval_vocabulary_reports_a_class_no_instruction_names(dataset, untrained, tmp_path, monkeypatch, capsys):
    import scripts.eval_vocabulary
    import tmsp.vocabulary_eval

    def without_places(*args, **kwargs):
        result = fake_heldout_scores(*args, **kwargs)
        result["place"] = {"samples": np.array([], dtype=np.int64), "instructions": [], "as_given": np.array([]),
                           "read": np.array([]), "read_whole_lexicon": np.array([])}
        return result

    monkeypatch.setattr(tmsp.vocabulary_eval, "heldout_scores", without_places)
    monkeypatch.setattr(scripts.eval_vocabulary, "BOOTSTRAP_SAMPLES", 20)
    out = tmp_path / "vocabulary.json"
    assert scripts.eval_vocabulary.main(["--data", str(dataset), "--checkpoint", str(untrained), "--json", str(out)]) == 0
    assert json.loads(out.read_text())["classes"]["place"] == {"n": 0, "scenes": 0}
    assert "  place   n=0    (no instruction names a word of this class)" in capsys.readouterr().out.splitlines()


def run_result(workers: int, samples_per_s: float) -> dict:
    """What bench_collect.run returns, with made-up figures."""
    return dict(workers=workers, samples_per_s_wall=samples_per_s, samples_per_s_steady=2 * samples_per_s,
                seconds_per_scene=dict(reset=0.01, render=0.2, execute=1.5))


def test_bench_collect_ends_with_the_speed_up(tmp_path, monkeypatch, capsys):
    import scripts.bench_collect as bench

    monkeypatch.setattr(bench, "run", lambda w, scenes, seed, progress: run_result(w, {1: 2.0, 2: 3.0}[w]))
    monkeypatch.setattr(bench, "stage_medians", lambda scenes, seed, progress: dict(k=4, ms_per_scene_median={}))
    monkeypatch.setattr(bench, "first_frames", lambda repeats: dict(median_first_frame_s=dict(sapien=7.0, zero=1.0)))
    out = tmp_path / "bench.json"
    assert bench.main(["--scenes", "1", "--json", str(out), "--no-progress"]) == 0
    assert [r["workers"] for r in json.loads(out.read_text())["runs"]] == [1, 2]
    assert last_line(capsys.readouterr().out) == f"bench_collect: 2 vs 1 workers: 1.50x wall, 1.50x steady; results in {out}"


class FakeRenderEnv:
    def reset(self, seed=None):
        return None, {}

    def close(self) -> None:
        pass


def test_bench_predictor_ends_with_the_decision_time(untrained, tmp_path, monkeypatch, capsys):
    import tmsp_gym
    import tmsp_gym.sim
    from scripts.bench_predictor import main

    monkeypatch.setattr(tmsp_gym, "make_env", lambda env_id: FakeRenderEnv())  # no simulator: a fake render
    monkeypatch.setattr(tmsp_gym.sim, "render_frame", lambda env: np.zeros((128, 128, 3), np.uint8))
    out = tmp_path / "bench.json"
    assert main(["--checkpoint", str(untrained), "--runs", "1", "--threads", "1", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert last_line(capsys.readouterr().out) == (
        f"bench_predictor: {result['end_to_end_ms_per_decision_batch1']:.1f} ms a decision, "
        f"{result['end_to_end_over_render']:.2f}x a frame render; results in {out}")


def test_filter_video_ends_with_the_frame_count(tmp_path, monkeypatch, capsys):
    import scripts.filter_video
    import tmsp_gym
    from tmsp import TMSPPredictor

    episodes = iter([[np.zeros((16, 16, 3), np.uint8)] * 3, [np.full((16, 16, 3), 9, np.uint8)] * 5])
    monkeypatch.setattr(scripts.filter_video, "record_episode", lambda *args: (next(episodes), []))  # no simulator
    monkeypatch.setattr(TMSPPredictor, "from_pretrained", classmethod(lambda cls, *args: None))
    monkeypatch.setattr(tmsp_gym, "make_env", lambda env_id, cpu_gym_wrapper: FakeRenderEnv())
    out = tmp_path / "video.mp4"
    assert scripts.filter_video.main(["--out", str(out)]) == 0
    assert out.stat().st_size > 0
    assert last_line(capsys.readouterr().out) == f"filter_video: 5 frames -> {out} (left: filter off, right: filter on)"


class FakeModel:
    def save(self, path: str) -> None:
        Path(path + ".zip").write_bytes(b"model")


def test_train_ppo_filter_ends_with_the_filters_decisions(tmp_path, monkeypatch, capsys):
    import scripts.train_ppo_filter

    trained = dict(model=FakeModel(), timesteps=16, episodes=3, filter=dict(accepted=11, decisions=14))
    monkeypatch.setattr(scripts.train_ppo_filter, "train_ppo", lambda cfg, progress: dict(trained))  # no simulator
    assert scripts.train_ppo_filter.main(["--log-dir", str(tmp_path), "--no-progress"]) == 0
    seconds = json.loads((tmp_path / "results.json").read_text())["seconds"]
    assert last_line(capsys.readouterr().out) == (
        f"PPO through the filter: 16 chunks, 3 episodes, 11/14 accepted, {seconds:.0f} s; logs in {tmp_path}")


def test_setup_vulkan_ends_with_where_the_driver_is(tmp_path, capfd):
    from scripts.setup_vulkan import main

    library = tmp_path / "libvulkan_lvp.so"
    library.write_bytes(b"")
    (tmp_path / "lvp_icd.json").write_text(json.dumps({"ICD": {"library_path": str(library)}}))
    assert main(["--dest", str(tmp_path)]) == 0  # already there: nothing fetched
    icd = Path(os.path.realpath(tmp_path)) / "lvp_icd.json"
    assert last_line(capfd.readouterr().out) == f"vulkan: {icd} already present"
