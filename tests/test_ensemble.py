"""Ensemble predictors: members scored on one encoding, the mean temperature-scaled logit decides."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.script_output import last_line
from tests.test_predictor import inputs
from tmsp.checkpoint import save_checkpoint
from tmsp.config import ModelConfig
from tmsp.model import TMSPModel
from tmsp.predictor import DEFAULT_CHECKPOINT, ENSEMBLE_FILE, TMSPPredictor

SHIPPED_MEMBER = DEFAULT_CHECKPOINT / "members" / "0"  # a single checkpoint of the shipped ensemble
CAMERA = json.loads((SHIPPED_MEMBER / "config.json").read_text())["camera"]


def checkpoint(folder, seed, temperature, variant="traj_in_image"):
    torch.manual_seed(seed)
    return save_checkpoint(folder, TMSPModel(ModelConfig.for_variant(variant)),
                           dict(threshold=0.5, temperature=temperature, variant=variant, camera=CAMERA))


def ensemble(folder, members, threshold=0.4):
    for i, m in enumerate(members):
        shutil.copytree(m, folder / f"members/{i}")
    meta = dict(format_version=1, members=[f"members/{i}" for i in range(len(members))], threshold=threshold)
    (folder / ENSEMBLE_FILE).write_text(json.dumps(meta))
    return folder


def logit(p):
    return np.log(p / (1 - p))


def test_the_ensemble_is_the_sigmoid_of_the_members_mean_scaled_logit(tmp_path):
    a, b = checkpoint(tmp_path / "a", 0, 1.5), checkpoint(tmp_path / "b", 1, 0.8)
    ens = TMSPPredictor.from_pretrained(ensemble(tmp_path / "ens", [a, b]))
    images, texts, trajs = inputs(b=3)
    p_a, p_b = (TMSPPredictor.from_pretrained(m).predict_proba(images, texts, trajs) for m in (a, b))
    p = ens.predict_proba(images, texts, trajs)
    np.testing.assert_allclose(logit(p), (logit(p_a) + logit(p_b)) / 2, atol=1e-6)
    assert ens.threshold == 0.4 and len(ens.members) == 2 and ens.needs_camera


def test_an_ensemble_of_one_checkpoint_twice_scores_as_it_does(tmp_path):
    ens = TMSPPredictor.from_pretrained(ensemble(tmp_path / "ens", [SHIPPED_MEMBER, SHIPPED_MEMBER]))
    images, texts, trajs = inputs(b=2, seed=3)
    want = TMSPPredictor.from_pretrained(SHIPPED_MEMBER).predict_proba(images, texts, trajs)
    np.testing.assert_allclose(ens.predict_proba(images, texts, trajs), want, atol=1e-9)


@pytest.mark.parametrize("change, message", [
    (dict(members=["members/0"]), "'members' must list at least 2 checkpoint folders, got ['members/0']"),
    (dict(members="members/0"), "'members' must list at least 2 checkpoint folders, got 'members/0'"),
    (dict(members=["members/0", "../elsewhere"]),
     "each of 'members' must lie inside {folder}, got '../elsewhere' (it resolves to {folder.parent}/elsewhere)"),
    (dict(members=["members/0", "/tmp"]), "each of 'members' must lie inside {folder}, got '/tmp' (it resolves to /tmp)"),
    (dict(threshold="high"), "'threshold' must be a number in [0, 1], got 'high'"),
    (dict(threshold=None), "'threshold' must be a number in [0, 1], got None"),
    (dict(threshold=float("nan")), "'threshold' must be a number in [0, 1], got nan"),
    (dict(threshold=True), "'threshold' must be a number in [0, 1], got True"),
    (dict(threshold=1.5), "'threshold' must be a number in [0, 1], got 1.5"),
    (dict(format_version=99), "ensemble format 99 is not supported (this code reads <= 1)"),
])
def test_a_malformed_ensemble_file_is_a_clear_error(tmp_path, change, message):
    a = checkpoint(tmp_path / "a", 0, 1.0)
    folder = ensemble(tmp_path / "ens", [a, a])
    meta = json.loads((folder / ENSEMBLE_FILE).read_text())
    (folder / ENSEMBLE_FILE).write_text(json.dumps({**meta, **change}))
    with pytest.raises(ValueError) as error:
        TMSPPredictor.from_pretrained(folder)
    assert str(error.value) == f"{folder / ENSEMBLE_FILE}: " + message.format(folder=folder)


def test_a_member_that_is_a_symlink_out_of_the_folder_is_refused(tmp_path):
    a = checkpoint(tmp_path / "a", 0, 1.0)
    folder = ensemble(tmp_path / "ens", [a, a])
    shutil.rmtree(folder / "members" / "1")
    (folder / "members" / "1").symlink_to(a, target_is_directory=True)  # a loadable checkpoint, outside
    with pytest.raises(ValueError, match=f"each of 'members' must lie inside .*, got 'members/1' \\(it resolves to {a}\\)"):
        TMSPPredictor.from_pretrained(folder)


@pytest.mark.parametrize("text, message", [
    ("[" * 200_000 + "]" * 200_000, "{path} is not valid JSON (ensemble): nested too deeply"),
    ("[1, 2]", "{path}: the ensemble file must hold a JSON object, got list"),
    ('"members"', "{path}: the ensemble file must hold a JSON object, got str"),
])
def test_an_ensemble_file_that_is_no_json_object_is_a_clear_error(tmp_path, text, message):
    a = checkpoint(tmp_path / "a", 0, 1.0)
    folder = ensemble(tmp_path / "ens", [a, a])
    (folder / ENSEMBLE_FILE).write_text(text)
    with pytest.raises(ValueError) as error:
        TMSPPredictor.from_pretrained(folder)
    assert str(error.value) == message.format(path=folder / ENSEMBLE_FILE)


def test_members_that_read_the_trajectory_differently_are_refused(tmp_path):
    a, b = checkpoint(tmp_path / "a", 0, 1.0), checkpoint(tmp_path / "b", 0, 1.0, variant="full")
    with pytest.raises(ValueError, match="share traj_resample and camera_traj"):
        TMSPPredictor.from_pretrained(ensemble(tmp_path / "ens", [a, b]))


def test_make_ensemble_fits_a_threshold_and_writes_a_whole_folder(tmp_path, capsys):
    from scripts.make_ensemble import main
    from tests.test_data import make_dataset
    from tmsp.cli import run_main

    data = tmp_path / "data"
    data.mkdir()
    make_dataset(data, frame_size=128)
    b = checkpoint(tmp_path / "b", 1, 1.0)
    out = tmp_path / "ens"
    args = ["--members", str(SHIPPED_MEMBER), str(b), "--data", str(data), "--out", str(out), "--no-progress"]
    assert main(args) == 0
    meta = json.loads((out / ENSEMBLE_FILE).read_text())
    assert meta["members"] == ["members/0", "members/1"] and 0.0 <= meta["threshold"] <= 1.0
    assert meta["metrics"]["val"]["n"] == 4 and meta["metrics"]["test"]["n"] == 4
    test = meta["metrics"]["test"]
    assert last_line(capsys.readouterr().out) == (f"wrote {out}: 2 members, threshold {meta['threshold']:.3f}; "
                                                  f"test accuracy {test['accuracy']:.3f} AUROC {test['auroc']:.3f}")
    assert not (tmp_path / "ens.tmp").exists()
    assert TMSPPredictor.from_pretrained(out).threshold == meta["threshold"]
    assert run_main(main, args) == 2  # the folder exists: refused, untouched
    assert json.loads((out / ENSEMBLE_FILE).read_text()) == meta


def test_make_ensemble_stopped_mid_build_leaves_no_out_folder(tmp_path, monkeypatch):
    from scripts.make_ensemble import main
    from tests.test_data import make_dataset

    (tmp_path / "data").mkdir()
    make_dataset(tmp_path / "data")
    out = tmp_path / "ens"

    def stopped(cls, folder, **kwargs):
        assert not out.exists() and (Path(folder) / "members" / "1" / "config.json").is_file()  # built aside
        raise KeyboardInterrupt  # as a kill there would stop it

    monkeypatch.setattr(TMSPPredictor, "from_pretrained", classmethod(stopped))
    with pytest.raises(KeyboardInterrupt):
        main(["--members", str(SHIPPED_MEMBER), str(SHIPPED_MEMBER), "--data", str(tmp_path / "data"), "--out", str(out)])
    assert not out.exists() and (tmp_path / "ens.tmp").is_dir()
