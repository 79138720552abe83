"""Training end to end on a tiny synthetic dataset, with the real frozen encoders."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from tests.test_data import make_dataset
from tmsp.config import ModelConfig, TrainConfig
from tmsp.features import batch_from_features, concat_features, load_or_extract
from tmsp.predictor import TMSPPredictor
from tmsp.train import train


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


def run(dataset, out, seed=0, variant="full", extra_data=()):
    cfg = TrainConfig(
        data=str(dataset), out=str(out), seed=seed, epochs=2, batch_size=8, num_threads=1, progress=False,
        variant=variant, model=ModelConfig.for_variant(variant), extra_data=tuple(map(str, extra_data)),
    )
    return train(cfg)


def test_train_writes_a_loadable_checkpoint_and_log(dataset, tmp_path):
    result = run(dataset, tmp_path / "a")
    assert 0.05 <= result["threshold"] <= 0.95
    assert set(result["test"]) == {"overall", "per_family", "per_mode"}
    assert result["test"]["overall"]["n"] == 4
    rows = list(csv.DictReader(open(result["log"])))
    assert len(rows) == 2 and float(rows[0]["train_loss"]) > 0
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
