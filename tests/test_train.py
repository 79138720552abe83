"""Training end to end on a tiny synthetic dataset, with the real frozen encoders."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

import tmsp.train
from tests.script_output import last_line
from tests.test_data import make_dataset
from tmsp.config import ModelConfig, TrainConfig
from tmsp.features import batch_from_features, concat_features, load_or_extract
from tmsp.predictor import TMSPPredictor
from tmsp.train import train
from tmsp.train_state import META_KEY, STATE_FILE

ROOT = Path(__file__).resolve().parents[1]
EPOCHS = 12  # resume tests: long enough that a SIGKILL lands mid-run, patience EPOCHS so none stops early


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    make_dataset(root, frame_size=128)
    return root


@pytest.fixture(scope="module")
def other_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds2")
    make_dataset(root, frame_size=128, seed=1)
    return root


def run(dataset, out, seed=0, variant="full", extra_data=(), **overrides):
    model = overrides.pop("model", None) or ModelConfig.for_variant(variant)
    options = {**dict(epochs=2, batch_size=8, num_threads=1, progress=False), **overrides}
    cfg = TrainConfig(
        data=str(dataset), out=str(out), seed=seed, variant=variant, model=model,
        extra_data=tuple(map(str, extra_data)), **options,
    )
    return train(cfg)


def test_train_writes_a_loadable_checkpoint_and_log(dataset, tmp_path):
    result = run(dataset, tmp_path / "a")
    assert 0.05 <= result["threshold"] <= 0.95
    assert set(result["test"]) == {"overall", "per_family", "per_mode"}
    assert result["test"]["overall"]["n"] == 4
    rows = list(csv.DictReader(open(result["log"])))
    assert len(rows) == 2 and float(rows[0]["train_loss"]) > 0
    # TensorBoard events beside the CSV: one scalar per column per epoch, the same values.
    scalars = event_scalars(tmp_path / "a")
    assert set(scalars) == {"train_loss", "val_loss", "val_accuracy", "val_auroc", "seconds"}
    for tag, points in scalars.items():
        assert [step for step, _ in points] == [0, 1]
        np.testing.assert_allclose([v for _, v in points], [float(r[tag]) for r in rows], atol=0.051 if tag == "seconds" else 1e-4)
    predictor = TMSPPredictor.from_pretrained(result["checkpoint"])
    assert predictor.threshold == result["threshold"]
    assert len(predictor.metadata["data_manifest_sha256"]) == 64
    # The features are cached: a second run does not extract again, and gives the same numbers.
    assert any((dataset / "features").glob("train-*.safetensors"))
    again = run(dataset, tmp_path / "b")
    a, b = again["test"]["overall"], result["test"]["overall"]
    assert a["confusion"] == b["confusion"]
    for key in ("accuracy", "auroc", "ece"):  # float summation order may differ at 1e-8
        assert a[key] == pytest.approx(b[key], abs=1e-6)


def test_camera_variant_trains_and_needs_cameras(dataset, tmp_path):
    result = run(dataset, tmp_path / "c", variant="camera_traj")
    predictor = TMSPPredictor.from_pretrained(result["checkpoint"])
    assert predictor.needs_camera
    frame = np.zeros((1, 128, 128, 3), np.uint8)
    with pytest.raises(ValueError, match="cameras"):
        predictor.predict_proba(frame, ["pick up the cube"], [np.zeros((3, 8), np.float32)])
    p = predictor.predict_proba(frame, ["pick up the cube"], [np.zeros((3, 8), np.float32)],
                                cameras=[(np.eye(3), np.eye(3, 4))])
    assert p.shape == (1,)


def test_concatenated_features_give_each_part_its_own_inputs(dataset, other_dataset):
    a, b = load_or_extract(dataset, "train"), load_or_extract(other_dataset, "train")
    both = concat_features([a, b])
    n_a = len(a["tensors"]["label"])
    assert len(both["tensors"]["label"]) == n_a + len(b["tensors"]["label"])
    for part, offset in ((a, 0), (b, n_a)):
        idx = torch.arange(len(part["tensors"]["label"]))
        want, got = batch_from_features(part, idx, True), batch_from_features(both, idx + offset, True)
        width = want["text"].shape[1]
        for key in want:
            value = got[key][:, :width] if key.startswith("text") else got[key]
            torch.testing.assert_close(value, want[key], rtol=0, atol=0)
    assert both["strings"]["mode"] == a["strings"]["mode"] + b["strings"]["mode"]


def test_extra_data_joins_training_and_is_tested_apart(dataset, other_dataset, tmp_path):
    result = run(dataset, tmp_path / "x", extra_data=[other_dataset])
    assert result["test"]["overall"]["n"] == 4  # the primary's test split only
    assert result["test_extra"][str(other_dataset)]["overall"]["n"] == 4
    meta = TMSPPredictor.from_pretrained(result["checkpoint"]).metadata
    assert len(meta["extra_data_manifest_sha256"]) == 1
    with pytest.raises(ValueError, match="repeats the primary"):
        TrainConfig(data=str(dataset), out=str(tmp_path), extra_data=(str(dataset),))


def test_the_batch_loss_is_the_mean_bce_and_rank_parts_sum_to_it(dataset):
    from tmsp.model import TMSPModel

    feats = load_or_extract(dataset, "train")
    cfg = TrainConfig(data=str(dataset), out="o", model=ModelConfig.for_variant("traj_in_image", dropout=0.0))
    torch.manual_seed(0)
    model = TMSPModel(cfg.model)
    idx = torch.arange(8)
    batch = batch_from_features(feats, idx, True)
    loss = tmsp.train._batch_loss(model, batch, torch.nn.BCEWithLogitsLoss(), 8)
    want = torch.nn.functional.binary_cross_entropy_with_logits(model(batch), batch["label"])
    torch.testing.assert_close(loss, want)
    # Two halves (two ranks' parts) sum to the whole batch's loss.
    halves = [tmsp.train._batch_loss(model, batch_from_features(feats, part, True), torch.nn.BCEWithLogitsLoss(), 8)
              for part in (idx[:4], idx[4:])]
    torch.testing.assert_close(halves[0] + halves[1], want)


# ----- resuming after a kill -------------------------------------------------------------------
class Killed(Exception):
    """Stands for a kill at a chosen moment of an epoch."""


@pytest.fixture(scope="module")
def uninterrupted(dataset, tmp_path_factory):
    # Extract first: a run that extracts the features itself differs at ~1e-7 from runs on the cache.
    for split in ("train", "val", "test"):
        load_or_extract(dataset, split)
    out = tmp_path_factory.mktemp("uninterrupted")
    return run(dataset, out, epochs=EPOCHS, patience=EPOCHS), out


def event_scalars(out: Path) -> dict[str, list[tuple[int, float]]]:
    """The TensorBoard scalars in ``out``, read back: tag -> [(epoch, value)]."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(out))
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def log_rows(out: Path) -> list[dict[str, str]]:
    """log.csv without its timing column."""
    return [{k: v for k, v in row.items() if k != "seconds"} for row in csv.DictReader(open(out / "log.csv"))]


def saved_epoch(out: Path) -> int:
    with safe_open(str(out / "last" / STATE_FILE), framework="pt") as f:
        return json.loads(f.metadata()[META_KEY])["epoch"]


def assert_same_run(result: dict, out: Path, reference: dict, reference_out: Path, atol: float = 0.0) -> None:
    """Same best epoch, test metrics to 1e-6, log and final weights of every epoch."""
    assert result["best_epoch"] == reference["best_epoch"]
    a, b = result["test"]["overall"], reference["test"]["overall"]
    assert a["confusion"] == b["confusion"]
    for key in ("accuracy", "auroc", "f1", "precision", "recall", "ece"):
        assert a[key] == pytest.approx(b[key], abs=1e-6, nan_ok=True), key
    for key in ("threshold", "temperature"):
        assert result[key] == pytest.approx(reference[key], abs=1e-6), key
    assert log_rows(out) == log_rows(reference_out)
    last, ref = load_file(str(out / "last" / STATE_FILE)), load_file(str(reference_out / "last" / STATE_FILE))
    assert last.keys() == ref.keys()
    for k in ref:
        torch.testing.assert_close(last[k], ref[k], rtol=0, atol=atol)


@pytest.mark.parametrize(("kill_epoch", "before_save"), [(0, False), (3, True)])
def test_killed_then_resumed_run_equals_an_uninterrupted_one(dataset, uninterrupted, tmp_path, monkeypatch,
                                                              kill_epoch, before_save):
    """Killed right after epoch k's state was saved, or after its log row but before its state."""
    real_save = tmsp.train.save_train_state

    def save_then_die(folder, state, *args):
        if before_save and state.epoch == kill_epoch:
            raise Killed
        path = real_save(folder, state, *args)
        if state.epoch == kill_epoch:
            raise Killed
        return path

    monkeypatch.setattr(tmsp.train, "save_train_state", save_then_die)
    out = tmp_path / "killed"
    with pytest.raises(Killed):
        run(dataset, out, epochs=EPOCHS, patience=EPOCHS)
    saved = kill_epoch - 1 if before_save else kill_epoch
    assert saved_epoch(out) == saved and len(log_rows(out)) == kill_epoch + 1
    monkeypatch.undo()
    result = run(dataset, out, epochs=EPOCHS, patience=EPOCHS)
    reference, reference_out = uninterrupted
    assert_same_run(result, out, reference, reference_out)
    assert [int(r["epoch"]) for r in log_rows(out)] == list(range(EPOCHS))  # the re-run epoch logged once
    assert [step for step, _ in event_scalars(out)["val_loss"]] == list(range(EPOCHS))  # in the events too


def test_resume_checks_the_config(dataset, uninterrupted, tmp_path, monkeypatch):
    reference, reference_out = uninterrupted
    out = tmp_path / "copy"
    out.mkdir()
    (out / "last").mkdir()
    (out / "last" / STATE_FILE).write_bytes((reference_out / "last" / STATE_FILE).read_bytes())
    with pytest.raises(ValueError, match=r"another train config; differing fields: lr \(saved 0.0003, now 0.001\)"):
        run(dataset, out, epochs=EPOCHS, patience=EPOCHS, lr=1e-3)
    with monkeypatch.context() as m:  # the dataset's manifest changed since the state was saved
        m.setattr(tmsp.train, "manifest_hash", lambda root: "c" * 64)
        with pytest.raises(ValueError, match=r"the datasets changed since it was saved \(manifest sha256 expected "
                                             r"\['[0-9a-f]{64}'\], got \['c{64}'\]\)"):
            run(dataset, out, epochs=EPOCHS, patience=EPOCHS)
    # A finished run resumes with nothing left to train (threads may differ), and ends the same.
    again = run(dataset, out, epochs=EPOCHS, patience=EPOCHS, num_threads=2)
    assert again["best_epoch"] == reference["best_epoch"] and log_rows(out) == []  # no epoch was re-run
    assert again["test"]["overall"]["confusion"] == reference["test"]["overall"]["confusion"]
    # resume=False starts over.
    fresh = run(dataset, out, epochs=2, lr=1e-3, resume=False)
    assert len(log_rows(out)) == 2 and fresh["best_epoch"] in (0, 1) and saved_epoch(out) == 1


def test_sigkilled_script_resumes_to_the_same_result(dataset, uninterrupted, tmp_path):
    out = tmp_path / "sigkill"
    args = [sys.executable, str(ROOT / "scripts" / "train_tmsp.py"), "--data", str(dataset), "--out", str(out),
            "--epochs", str(EPOCHS), "--patience", str(EPOCHS), "--batch-size", "8", "--threads", "1", "--no-progress", "-v"]
    with open(tmp_path / "first.log", "w") as log:
        proc = subprocess.Popen(args, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 180
        while not (out / "last" / STATE_FILE).is_file() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        proc.kill()  # SIGKILL: no cleanup of any kind
        proc.wait()
    assert proc.returncode == -9, (tmp_path / "first.log").read_text()[-2000:]
    assert not (out / "results.json").exists() and saved_epoch(out) < EPOCHS - 1
    second = subprocess.run(args, cwd=ROOT, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stderr[-2000:]
    assert "resuming" in second.stderr
    reference, reference_out = uninterrupted
    result = json.loads((out / "results.json").read_text())
    assert_same_run(result, out, reference, reference_out, atol=1e-6)  # bitwise in practice
    t = result["test"]["overall"]
    assert last_line(second.stdout) == (
        f"full seed 0: best epoch {result['best_epoch']}, test accuracy {t['accuracy']:.4f}, AUROC {t['auroc']:.4f}, "
        f"F1 {t['f1']:.4f}, ECE {t['ece']:.4f} (threshold {result['threshold']:.2f}); checkpoint {result['checkpoint']}")


def test_extra_repeat_weighs_the_extra_train_split_only(dataset, other_dataset, tmp_path):
    from tmsp.train import _split_features

    cfg = TrainConfig(data=str(dataset), out=str(tmp_path), extra_data=(str(other_dataset),), extra_repeat=3)
    n = {s: len(load_or_extract(dataset, s)["tensors"]["label"]) for s in ("train", "val")}
    m = {s: len(load_or_extract(other_dataset, s)["tensors"]["label"]) for s in ("train", "val")}
    assert len(_split_features(cfg, "train")["tensors"]["label"]) == n["train"] + 3 * m["train"]
    assert len(_split_features(cfg, "val")["tensors"]["label"]) == n["val"] + m["val"]
    with pytest.raises(ValueError, match="extra_repeat must be >= 1, got 0"):
        TrainConfig(data=str(dataset), out=str(tmp_path), extra_repeat=0)


def test_select_by_auroc_keeps_the_epoch_of_the_best_validation_auroc(dataset, tmp_path):
    result = run(dataset, tmp_path / "auroc", select_by="auroc", epochs=4, patience=4, lr=3e-3)
    aurocs = [float(r["val_auroc"]) for r in csv.DictReader(open(result["log"]))]
    assert len(aurocs) == 4 and result["best_epoch"] == int(np.argmax(aurocs))
    with pytest.raises(ValueError, match="select_by must be"):
        TrainConfig(data=str(dataset), out=str(tmp_path), select_by="accuracy")


def test_init_from_starts_at_the_checkpoints_weights(dataset, other_dataset, tmp_path, monkeypatch):
    source = run(dataset, tmp_path / "source")["checkpoint"]
    started = {}
    fit = tmsp.train._fit

    def record_start(cfg, ctx, model, *args):
        started.update({k: v.clone() for k, v in model.state_dict().items()})
        return fit(cfg, ctx, model, *args)

    monkeypatch.setattr(tmsp.train, "_fit", record_start)
    result = run(other_dataset, tmp_path / "tuned", init_from=source, lr=1e-3)
    expected = load_file(f"{source}/model.safetensors")
    assert set(started) == set(expected)
    for key, value in expected.items():  # normalisation buffers too: the other data's are not used
        torch.testing.assert_close(started[key], value, rtol=0, atol=0)
    tuned = load_file(f"{result['checkpoint']}/model.safetensors")
    assert any(not torch.equal(tuned[k], expected[k]) for k in expected)  # and training moved them
    meta = json.loads(Path(result["checkpoint"], "config.json").read_text())
    assert meta["init_from"] == source


def test_a_fine_tune_on_scenes_of_several_cameras_keeps_the_default_camera_it_started_from(dataset, tmp_path,
                                                                                            monkeypatch):
    camera = dict(intrinsics=np.eye(3).tolist(), extrinsics=np.eye(3, 4).tolist())
    monkeypatch.setattr(tmsp.train, "_shared_camera", lambda roots: camera)  # as if its scenes shared one
    source = run(dataset, tmp_path / "source", variant="camera_traj")["checkpoint"]
    assert json.loads(Path(source, "config.json").read_text())["camera"] == camera
    monkeypatch.setattr(tmsp.train, "_shared_camera", lambda roots: None)  # the fine-tune's scenes: several
    alone = run(dataset, tmp_path / "alone", variant="camera_traj")["checkpoint"]
    tuned = run(dataset, tmp_path / "tuned", variant="camera_traj", init_from=source)["checkpoint"]
    assert json.loads(Path(alone, "config.json").read_text())["camera"] is None
    assert json.loads(Path(tuned, "config.json").read_text())["camera"] == camera


def test_init_from_refuses_another_model_config(dataset, tmp_path):
    source = run(dataset, tmp_path / "source")["checkpoint"]
    there = ModelConfig.for_variant("full").d_model
    with pytest.raises(ValueError) as refused:
        run(dataset, tmp_path / "tuned", init_from=source, model=ModelConfig.for_variant("full", d_model=32))
    assert f"its model config differs in ['d_model'] ([{there}] there, [32] here)" in str(refused.value)
