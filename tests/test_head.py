"""The grounding head: trajectory points in the frame, distance features, the logistic fit, and a
predictor folder that uses it."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.script_output import last_json
from tests.test_ensemble import CAMERA, checkpoint, ensemble
from tests.test_predictor import inputs
from tmsp.features import project_to_camera
from tmsp.head import (
    DISPLACED_M,
    GEOMETRY,
    HEAD_VERSION,
    PATH_POINTS,
    START_STATES,
    GroundingHead,
    choose_l2,
    clip_ranges,
    feature_names,
    fit_logistic,
    geometry_features,
    grasp_release_steps,
    head_features,
    rest_position,
    start_displaced,
    trajectory_points,
)
from tmsp.locator import GroundingLocator, LocatorConfig, save_locator
from tmsp.predictor import TMSPPredictor

K, E = np.asarray(CAMERA["intrinsics"]), np.asarray(CAMERA["extrinsics"])
REST = np.array([0.0, -0.1, 0.05])  # where place_like starts


def make_head(weights, bias, low=None, high=None, locator=None):
    shape = (len(START_STATES), len(feature_names()))
    low = np.full(shape, -1e9) if low is None else low
    high = np.full(shape, 1e9) if high is None else high
    return GroundingHead(locator or GroundingLocator(LocatorConfig(8)), weights, bias, low, high, REST)


def place_like(t=20, grasp=5, release=12):
    traj = np.zeros((t, 8), np.float32)
    traj[:, 0] = np.linspace(0.0, 0.1, t)
    traj[:, 1] = np.linspace(-0.1, 0.1, t)
    traj[:, 2] = 0.05
    traj[:, 3] = 1.0
    traj[:, 7] = 0.04
    traj[grasp:release, 7] = 0.0
    return traj


def test_grasp_and_release_steps():
    assert grasp_release_steps(place_like()) == (5, 12)
    held = place_like(release=20)
    assert grasp_release_steps(held) == (5, None)
    open_all = place_like()
    open_all[:, 7] = 0.04
    assert grasp_release_steps(open_all) == (None, None)


def test_trajectory_points_project_the_grasp_the_table_under_release_and_end_and_the_end_itself():
    traj = place_like()
    pts = trajectory_points(traj, (K, E, 128))
    xyz = traj[:, :3].astype(np.float64)
    np.testing.assert_allclose(pts["grasp"], project_to_camera(xyz[5:6], K, E, 128)[0, :2] * 128, rtol=1e-5)
    table = xyz.copy()
    table[:, 2] = 0.0
    np.testing.assert_allclose(pts["release"], project_to_camera(table[12:13], K, E, 128)[0, :2] * 128, rtol=1e-5)
    np.testing.assert_allclose(pts["final"], project_to_camera(table[-1:], K, E, 128)[0, :2] * 128, rtol=1e-5)
    np.testing.assert_allclose(pts["end"], project_to_camera(xyz[-1:], K, E, 128)[0, :2] * 128, rtol=1e-5)
    assert not np.allclose(pts["end"], pts["final"])  # the TCP ends above the table
    assert pts["path"].shape == (PATH_POINTS, 2)
    assert np.isnan(trajectory_points(place_like(release=20), (K, E, 128))["release"]).all()


def test_geometry_features_values_and_missing_points():
    points = dict(grasp=np.array([10.0, 10.0]), release=np.array([np.nan, np.nan]), final=np.array([0.0, 4.0]),
                  end=np.array([3.0, 4.0]), path=np.array([[0.0, 0.0], [3.0, 0.0]]))
    g = geometry_features(points, target=np.array([7.0, 6.0]), dest=np.array([0.0, 0.0]))
    want = [np.log1p(5.0), 0.0, 0.0, 1.0, np.log1p(4.0), np.log1p(np.hypot(4.0, 6.0)), np.log1p(np.hypot(7.0, 2.0)),
            np.log1p(5.0)]
    np.testing.assert_allclose(g, want)
    assert len(g) == len(GEOMETRY)


def test_head_features_weigh_the_geometry_by_family():
    x = head_features(1.5, np.array([0.2, 0.8, 0.0, 0.0]), 0.9, 0.4, np.arange(len(GEOMETRY), dtype=float))
    names = feature_names()
    assert len(x) == len(names)
    assert x[names.index("tmsp_logit")] == 1.5 and x[names.index("dest_mass")] == 0.4
    assert x[names.index("place:final_dest")] == pytest.approx(0.8 * 4) and x[names.index("push:final_dest")] == 0.0
    assert x[names.index("pick:tmsp_logit")] == pytest.approx(0.2 * 1.5)


def test_the_start_state_and_the_rest_pose():
    traj = place_like()
    assert not start_displaced(traj, REST)
    assert start_displaced(traj, REST + [0.0, 0.0, DISPLACED_M * 1.01])
    assert not start_displaced(traj, REST + [0.0, DISPLACED_M * 0.99, 0.0])
    starts = [place_like() + [dx, 0, 0, 0, 0, 0, 0, 0] for dx in (0.0, 0.01, 0.5)]
    np.testing.assert_allclose(rest_position(starts), REST + [0.01, 0.0, 0.0], atol=1e-7)
    with pytest.raises(ValueError, match="rest pose"):
        rest_position([])


def test_the_head_clips_its_inputs_to_the_fitted_range_of_their_start_state():
    n = len(feature_names())
    low, high = np.array([np.full(n, -1.0), np.full(n, -3.0)]), np.array([np.full(n, 2.0), np.full(n, 0.5)])
    head = make_head(np.ones(n), 0.0, low=low, high=high)
    x = np.zeros((5, n + 1))
    x[1, 0], x[2, 0] = 1.5, 1e6
    x[3:, -1] = 1.0  # displaced: the second range
    x[3, 0], x[4, 0] = 1.5, -1e6
    np.testing.assert_allclose(head.logits(x), [0.0, 1.5, 2.0, 0.5, -3.0])  # far outside: no more sure than the range's edge
    with pytest.raises(ValueError, match="low must be <= high"):
        make_head(np.ones(n), 0.0, low=np.full((2, n), 3.0), high=np.full((2, n), 2.0))


def test_clip_ranges_are_each_start_states_own():
    x = np.array([[1.0, 5.0, 0.0], [3.0, -1.0, 0.0], [-2.0, 2.0, 1.0]])
    low, high = clip_ranges(x)
    np.testing.assert_array_equal(low, [[1.0, -1.0], [-2.0, 2.0]])
    np.testing.assert_array_equal(high, [[3.0, 5.0], [-2.0, 2.0]])
    low, high = clip_ranges(x[:2])  # no displaced chunk: the range of all of them
    np.testing.assert_array_equal(low, [[1.0, -1.0], [1.0, -1.0]])
    np.testing.assert_array_equal(high, [[3.0, 5.0], [3.0, 5.0]])


def test_logistic_fit_recovers_the_weights_and_the_penalty_shrinks_them():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20000, 3)) * [1.0, 2.0, 0.5] + [0.0, 1.0, -1.0]
    true_w = np.array([1.5, -0.5, 0.0])
    y = (rng.random(20000) < 1 / (1 + np.exp(-(x @ true_w + 0.3)))).astype(float)
    w, b = fit_logistic(x, y, l2=1e-6)
    np.testing.assert_allclose(w, true_w, atol=0.06)  # raw units
    assert b == pytest.approx(0.3, abs=0.06)
    w_big, _ = fit_logistic(x, y, l2=1e6)
    assert np.abs(w_big * x.std(0)).max() < 0.01  # standardised weights shrink to 0
    best, scores = choose_l2(x, y, candidates=(0.1, 1e6))
    assert best == 0.1 and scores[1e6] <= scores[0.1]
    assert best in scores and max(scores.values()) > 0.7
    with pytest.raises(ValueError, match="expected x"):
        fit_logistic(x[:, 0], y)


def test_logistic_fit_solves_the_penalised_likelihood_on_a_non_separable_set():
    """At the optimum the gradient of sum(log-loss) + l2 * |w_std|^2 / 2 is zero: checked by hand."""
    x = np.array([[0.0], [1.0], [2.0], [3.0], [1.5], [0.5]])
    y = np.array([0.0, 0.0, 1.0, 1.0, 0.0, 1.0])
    l2 = 0.5
    w, b = fit_logistic(x, y, l2=l2)
    p = 1 / (1 + np.exp(-(x @ w + b)))
    z = (x - x.mean(0)) / x.std(0)
    w_std = w * x.std(0)
    assert np.sum(p - y) == pytest.approx(0.0, abs=1e-6)  # the bias is not penalised
    np.testing.assert_allclose(z.T @ (p - y) + l2 * w_std, 0.0, atol=1e-6)
    assert 0 < w[0] < 5  # finite: the classes overlap


def test_logistic_fit_on_a_separable_set_is_bounded_by_the_penalty():
    x = np.array([[-2.0], [-1.0], [-0.5], [0.5], [1.0], [2.0]])
    y = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])
    weak, bias = fit_logistic(x, y, l2=1e-3)
    strong, _ = fit_logistic(x, y, l2=10.0)
    assert weak[0] > strong[0] > 0 and np.isfinite(weak).all()  # no MLE: the penalty alone keeps it finite
    p = 1 / (1 + np.exp(-(x @ weak + bias)))
    assert (p[y == 1] > 0.9).all() and (p[y == 0] < 0.1).all()


def test_choose_l2_folds_keep_both_classes():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(40, 2))
    y = np.zeros(40)
    y[:5] = 1.0  # rare successes: an unstratified fold of 8 may hold none, a stratified one holds 1
    x[:5] += 2.0
    best, scores = choose_l2(x, y, candidates=(0.1, 1.0), folds=5)
    assert set(scores) == {0.1, 1.0} and all(np.isfinite(v) for v in scores.values()) and best in scores


def test_head_json_round_trip_and_refusals():
    n = len(feature_names())
    low, high = -np.arange(2 * n).reshape(2, n), np.arange(2 * n).reshape(2, n)
    head = make_head(np.arange(n) / n, 0.5, low=low, high=high)
    meta = head.to_json()
    assert meta["format_version"] == HEAD_VERSION and set(meta["low"]) == set(START_STATES)
    again = GroundingHead.from_json(head.locator, json.loads(json.dumps(meta, allow_nan=False)))
    for name in ("weights", "low", "high", "rest"):
        np.testing.assert_array_equal(getattr(again, name), getattr(head, name))
    assert again.bias == head.bias
    with pytest.raises(ValueError, match="differ from this code"):
        GroundingHead.from_json(head.locator, dict(meta, features=meta["features"][:-1]))
    with pytest.raises(ValueError, match="differ from this code"):
        GroundingHead.from_json(head.locator, dict(meta, displaced_m=0.1))
    with pytest.raises(ValueError, match="format 2 is not supported .* fit the head again"):
        GroundingHead.from_json(head.locator, dict(meta, format_version=2))
    without_bias = {k: v for k, v in meta.items() if k != "bias"}
    with pytest.raises(ValueError, match=re.escape("grounding head lacks ['bias']: fit the head again")):
        GroundingHead.from_json(head.locator, without_bias)
    with pytest.raises(ValueError, match=re.escape("grounding head lacks ['low.displaced', 'high.rest', 'high.displaced']")):
        GroundingHead.from_json(head.locator, dict(meta, low={"rest": meta["low"]["rest"]}, high=[1.0]))
    with pytest.raises(ValueError, match=re.escape(f"head weights must have {n} entries, got shape (1,)")):
        make_head([0.0], 0.0)
    with pytest.raises(ValueError, match=re.escape(f"head low and high must be (2, {n}), got ({n},) and ({n},)")):
        make_head(np.zeros(n), 0.0, low=np.zeros(n), high=np.ones(n))
    with pytest.raises(ValueError, match="^head low must be <= high everywhere$"):
        make_head(np.zeros(n), 0.0, low=high, high=low)
    with pytest.raises(ValueError, match="rest must be a finite TCP position"):
        GroundingHead(head.locator, np.zeros(n), 0.0, head.low, head.high, [0.0, 0.0])


def test_the_shipped_head_file_is_read_and_an_earlier_format_refused(tmp_path):
    from tmsp.predictor import DEFAULT_CHECKPOINT, read_head

    shutil.copytree(DEFAULT_CHECKPOINT, tmp_path / "c")
    assert read_head(tmp_path / "c", "head.json").weights.shape == (n := len(feature_names()),)
    meta = json.loads((tmp_path / "c" / "head.json").read_text())
    flat = [*meta["low"]["rest"], *meta["low"]["displaced"], 0.0]
    older = dict(meta, format_version=2, features=[f"{s}:{f}" for s in START_STATES for f in meta["features"]] + ["displaced"],
                 weights=flat, low=flat, high=flat, mean=[0.0] * (2 * n + 1), std=[1.0] * (2 * n + 1))
    (tmp_path / "c" / "head.json").write_text(json.dumps(older))
    with pytest.raises(ValueError, match="format 2 is not supported"):
        read_head(tmp_path / "c", "head.json")


@pytest.fixture(scope="module")
def head_folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("head")
    folder = ensemble(root / "ens", [checkpoint(root / "a", 0, 1.0), checkpoint(root / "b", 1, 1.0)])
    torch.manual_seed(0)
    save_locator(folder / "locator", GroundingLocator(LocatorConfig(8)), {})
    n = len(feature_names())
    rng = np.random.default_rng(1)
    head = make_head(rng.normal(size=n), -0.2)
    (folder / "head.json").write_text(json.dumps(head.to_json()))
    meta = json.loads((folder / "ensemble.json").read_text())
    (folder / "ensemble.json").write_text(json.dumps(dict(meta, head="head.json")))
    return folder


def test_a_predictor_with_a_head_scores_through_it(head_folder):
    pred = TMSPPredictor.from_pretrained(head_folder)
    images, texts, trajs = inputs(b=3)
    trajs = [place_like(), place_like(t=30, release=25), place_like(t=25, release=25)]
    base, feats = pred.score_parts(images, texts, trajs)
    assert feats.shape == (3, len(feature_names()) + 1)
    np.testing.assert_allclose(feats[:, 0], base)  # the members' logit is the head's first input
    moved = [t + [0, 0, 0.2, 0, 0, 0, 0, 0] for t in trajs]  # the same chunks from a displaced start
    base_moved, feats_moved = pred.score_parts(images, texts, moved)
    np.testing.assert_allclose(feats_moved[:, 0], base_moved)
    assert not feats[:, -1].any() and feats_moved[:, -1].all()
    p = pred.predict_proba(images, texts, trajs)
    np.testing.assert_allclose(p, 1 / (1 + np.exp(-pred.head.logits(feats))), rtol=1e-12)
    # The destination can come from the episode's first frame; the rest stays the frame's own.
    assert pred.reads_start_frames
    _, same = pred.score_parts(images, texts, trajs, start_images=images)
    np.testing.assert_array_equal(same, feats)
    start = inputs(b=3, seed=5)[0]  # another frame
    _, from_start = pred.score_parts(start, texts, trajs)
    _, mixed = pred.score_parts(images, texts, trajs, start_images=start)
    names = feature_names()
    dest, target = names.index("dest_mass"), names.index("target_mass")
    assert not np.allclose(from_start[:, dest], feats[:, dest])
    np.testing.assert_allclose(mixed[:, dest], from_start[:, dest])
    np.testing.assert_allclose(mixed[:, target], feats[:, target])
    np.testing.assert_allclose(mixed[:, 0], feats[:, 0])  # the members read the frame itself
    with pytest.raises(ValueError, match="start_images must match"):
        pred.score_parts(images, texts, trajs, start_images=images[:2])
    shutil.copytree(head_folder, head_folder.parent / "no_head", ignore=shutil.ignore_patterns("head.json", "locator"))
    meta = json.loads((head_folder.parent / "no_head" / "ensemble.json").read_text())
    meta.pop("head")
    (head_folder.parent / "no_head" / "ensemble.json").write_text(json.dumps(meta))
    plain = TMSPPredictor.from_pretrained(head_folder.parent / "no_head")
    assert not plain.reads_start_frames
    np.testing.assert_allclose(plain.predict_proba(images, texts, trajs), 1 / (1 + np.exp(-base)), rtol=1e-9)
    assert plain.score_parts(images, texts, trajs)[1] is None


def test_a_head_without_its_locator_is_a_clear_error(head_folder, tmp_path):
    shutil.copytree(head_folder, tmp_path / "h", ignore=shutil.ignore_patterns("locator"))
    with pytest.raises(FileNotFoundError) as error:
        TMSPPredictor.from_pretrained(tmp_path / "h")
    assert str(error.value) == (f"locator file {tmp_path / 'h' / 'locator' / 'locator.safetensors'} is missing "
                                f"(expected locator.safetensors and locator.json)")
    meta = json.loads((tmp_path / "h" / "head.json").read_text())
    (tmp_path / "h" / "head.json").write_text(json.dumps(dict(meta, locator="../elsewhere")))
    with pytest.raises(ValueError, match="'locator' must lie inside .*, got '../elsewhere'"):
        TMSPPredictor.from_pretrained(tmp_path / "h")


def test_a_head_or_locator_outside_the_folder_is_refused(head_folder, tmp_path):
    shutil.copytree(head_folder, tmp_path / "h")
    ensemble_file = tmp_path / "h" / "ensemble.json"
    meta = json.loads(ensemble_file.read_text())
    ensemble_file.write_text(json.dumps(dict(meta, head=str(head_folder / "head.json"))))  # absolute, outside
    with pytest.raises(ValueError, match="the grounding head .* must lie inside .*, got '/"):
        TMSPPredictor.from_pretrained(tmp_path / "h")
    ensemble_file.write_text(json.dumps(meta))
    shutil.rmtree(tmp_path / "h" / "locator")
    (tmp_path / "h" / "locator").symlink_to(head_folder / "locator", target_is_directory=True)
    with pytest.raises(ValueError, match="'locator' must lie inside .*, got 'locator' \\(it resolves to "):
        TMSPPredictor.from_pretrained(tmp_path / "h")


@pytest.mark.parametrize("what", ["head", "locator"])
@pytest.mark.parametrize("how", ["absolute", "dotdot", "symlink"])
def test_every_way_out_of_the_folder_is_refused_for_the_head_and_its_locator(head_folder, tmp_path, what, how):
    from tmsp.predictor import read_head

    folder, outside = tmp_path / "h", tmp_path / "outside"
    shutil.copytree(head_folder, folder)
    shutil.copytree(head_folder, outside)
    out = outside / ("head.json" if what == "head" else "locator")
    name = {"absolute": str(out), "dotdot": f"../outside/{out.name}", "symlink": out.name}[how]
    if how == "symlink":
        inside = folder / out.name
        if inside.is_dir():
            shutil.rmtree(inside)
        else:
            inside.unlink()
        inside.symlink_to(out, target_is_directory=out.is_dir())
    head = "head.json"
    if what == "head":
        head = name
    else:
        meta = json.loads((folder / "head.json").read_text())
        (folder / "head.json").write_text(json.dumps(dict(meta, locator=name)))
    where = "the grounding head ('head' of ensemble.json)" if what == "head" else f"{folder / 'head.json'}: 'locator'"
    with pytest.raises(ValueError) as error:
        read_head(folder, head)
    assert str(error.value) == f"{where} must lie inside {folder}, got {name!r} (it resolves to {out})"
    assert read_head(outside, "head.json").weights.shape == (len(feature_names()),)  # what it names would load


def test_fit_head_script_writes_a_predictor_folder_that_scores_through_the_head(tmp_path, capsys):
    from scripts.fit_head import main as fit_head
    from tests.test_data import make_dataset
    from tmsp.cli import run_main

    (tmp_path / "ds").mkdir()
    make_dataset(tmp_path / "ds", frame_size=128)
    source = ensemble(tmp_path / "ens", [checkpoint(tmp_path / "a", 0, 1.0), checkpoint(tmp_path / "b", 1, 1.0)])
    save_locator(tmp_path / "loc", GroundingLocator(LocatorConfig(8)), dict(metrics=dict(note="m")))
    args = ["--locator", str(tmp_path / "loc"), "--data", str(tmp_path / "ds"), "--checkpoint", str(source)]
    assert run_main(fit_head, [*args, "--out", str(tmp_path / "h"), "--val-only", "elsewhere"]) == 2
    assert not (tmp_path / "h").exists()
    import tmsp.storage

    written, write = [], tmsp.storage.write_json_atomic  # the folder is built aside, renamed when complete
    with pytest.MonkeyPatch.context() as m:
        m.setattr(tmsp.storage, "write_json_atomic",
                  lambda path, data: written.append((Path(path), (tmp_path / "h").exists())) or write(path, data))
        assert fit_head([*args, "--out", str(tmp_path / "h")]) == 0
    assert written == [(tmp_path / "h.tmp" / "head.json", False), (tmp_path / "h.tmp" / "ensemble.json", False)]
    assert not (tmp_path / "h.tmp").exists()
    head = json.loads((tmp_path / "h" / "head.json").read_text())
    summary = last_json(capsys.readouterr().out)
    meta = json.loads((tmp_path / "h" / "ensemble.json").read_text())
    assert summary == dict(out=str(tmp_path / "h"), l2=head["l2"], test=meta["head_metrics"])
    assert head["fit_chunks"] == 16 and head["locator_metrics"] == dict(note="m")  # train 12 + val 4
    assert head["rest_from"] == [str(tmp_path / "ds")] and len(head["rest"]) == 3
    assert len(head["weights"]) == len(feature_names()) and head["format_version"] == HEAD_VERSION
    pred = TMSPPredictor.from_pretrained(tmp_path / "h")
    assert pred.head is not None and pred.threshold == 0.4  # the source's threshold, until chosen again
    assert run_main(fit_head, [*args, "--out", str(tmp_path / "h")]) == 2  # it exists: refused
    assert run_main(fit_head, [*args, "--checkpoint", str(tmp_path / "h"), "--out", str(tmp_path / "h2")]) == 2
    shutil.copytree(tmp_path / "ds", tmp_path / "after")
    manifest = json.loads((tmp_path / "after" / "manifest.json").read_text())
    (tmp_path / "after" / "manifest.json").write_text(json.dumps(dict(manifest, lead_in="noisy_expert")))
    lead_in_only = ["--locator", str(tmp_path / "loc"), "--data", str(tmp_path / "after"), "--checkpoint", str(source)]
    assert run_main(fit_head, [*lead_in_only, "--out", str(tmp_path / "h3")]) == 2  # no chunks from a reset: no rest pose
    assert not (tmp_path / "h3").exists()
