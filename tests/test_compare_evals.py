"""Two predictors' evaluation files compared, with scene-resampled intervals (scripts/compare_evals.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scripts import compare_evals


def write_eval(path, p, labels, scenes=None, envs=None, episodes=None):
    predictions = {"p": list(map(float, p)), "label": list(map(int, labels))}
    if scenes is not None:
        predictions["scene"] = list(map(int, scenes))
    if episodes is not None:
        predictions["episode"] = list(map(int, episodes))
    if envs is not None:
        predictions["env"] = list(envs)
    path.write_text(json.dumps({"split": "test", "predictions": predictions}))
    return str(path)


def samples(n_scenes=12, per_scene=4, seed=0):
    rng = np.random.default_rng(seed)
    labels = np.tile([1, 1, 0, 0], n_scenes)[: n_scenes * per_scene]
    scenes = np.repeat(np.arange(n_scenes), per_scene)
    envs = np.where(scenes % 2 == 0, "A-v1", "B-v1")
    noisy = np.clip(0.5 + 0.3 * (labels - 0.5) + rng.normal(0, 0.3, labels.size), 0, 1)
    return labels, scenes, envs, noisy


def test_a_better_predictor_gains_with_an_interval_around_its_gain(tmp_path, capsys):
    labels, scenes, envs, noisy = samples()
    base = write_eval(tmp_path / "base.json", noisy, labels)  # an older file: no scenes
    new = write_eval(tmp_path / "new.json", 0.1 + 0.8 * labels, labels, scenes, envs)
    out = tmp_path / "cmp.json"
    assert compare_evals.main([base, new, "--per-env", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    auroc = result["all"]["auroc"]
    assert auroc["new"]["value"] == 1.0
    low, high = auroc["gain"]["ci95"]
    assert 0 < low <= auroc["gain"]["value"] <= high
    assert result["all"]["units"] == 12 and result["all"]["n"] == 48
    assert set(result["per_env"]) == {"A-v1", "B-v1"} and result["per_env"]["A-v1"]["n"] == 24
    assert "gain +" in capsys.readouterr().out


def test_the_same_predictor_gains_nothing():
    labels, scenes, _, noisy = samples()
    result = compare_evals.comparison(labels.astype(bool), noisy, noisy, scenes, n_boot=200)
    assert result["auroc"]["gain"]["value"] == 0 and result["auroc"]["gain"]["ci95"] == (0.0, 0.0)


def test_a_decision_log_resamples_whole_episodes(tmp_path):
    labels, scenes, _, noisy = samples()
    episodes = scenes // 3  # three decisions to an episode
    base = write_eval(tmp_path / "base.json", noisy, labels)
    new = write_eval(tmp_path / "new.json", 0.1 + 0.8 * labels, labels, scenes, episodes=episodes)
    out = tmp_path / "cmp.json"
    assert compare_evals.main([base, new, "--resample", "episode", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["resampled"] == "episode" and result["all"]["units"] == 4
    with pytest.raises(ValueError, match="records each sample's episode"):
        compare_evals.main([base, write_eval(tmp_path / "scenes.json", noisy, labels, scenes), "--resample", "episode"])


@pytest.mark.parametrize(("second", "message"), [
    ({"labels_differ": True}, "score different samples"),
    ({"no_scenes": True}, "records each sample's scene"),
])
def test_files_that_cannot_be_paired_are_refused(tmp_path, second, message):
    labels, scenes, _, noisy = samples()
    base = write_eval(tmp_path / "base.json", noisy, labels)
    other = 1 - labels if second.get("labels_differ") else labels
    new = write_eval(tmp_path / "new.json", noisy, other, None if second.get("no_scenes") else scenes)
    with pytest.raises(ValueError, match=message):
        compare_evals.main([base, new])


def test_a_file_that_is_not_an_evaluation_is_refused_naming_it(tmp_path):
    path = tmp_path / "other.json"
    path.write_text(json.dumps({"overall": {}}))
    with pytest.raises(ValueError, match="other.json: expected a file of scripts/evaluate_tmsp.py"):
        compare_evals.load_predictions(path)
