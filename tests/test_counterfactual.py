"""Counterfactual instructions: the sidecar, the negatives they add to a split, and (real simulator)
that a successful chunk fails under every alternative."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch

import tmsp.features
from tests.script_output import last_line, main_output
from tests.test_data import make_dataset
from tmsp.data import load_manifest
from tmsp.features import (
    COUNTERFACTUAL_FILE,
    PER_SAMPLE,
    counterfactual_test,
    save_counterfactuals,
    with_counterfactuals,
)
from tmsp.metrics import counterfactual_metrics
from tmsp.storage import shard_scene_seeds

WIDTH, DIM = 32, 384  # the text encoder's padded length and width


def split_seeds(root, split):
    return [int(s) for n in load_manifest(root)["shards"] if n.startswith(split + "-")
            for s in shard_scene_seeds(root / n)]


def make_counterfactuals(root, alternatives_per_scene=(2, 0, 1, 1, 3), seed=0):
    """A sidecar giving scene i (over all splits) ``alternatives_per_scene[i]`` rows of random features."""
    seeds = [s for split in ("train", "val", "test") for s in split_seeds(root, split)]
    rows = [(s, k) for s, n in zip(seeds, alternatives_per_scene) for k in range(n)]
    rng = np.random.default_rng(seed)
    text = rng.normal(size=(len(rows), WIDTH, DIM)).astype(np.float16)
    mask = np.zeros((len(rows), WIDTH), bool)
    mask[:, :5] = True
    save_counterfactuals(root, [s for s, _ in rows], ["other_object"] * len(rows),
                         [f"alt {k} of {s}" for s, k in rows], text, mask)
    return seeds, rows, text


def fake_features(root, split, seed=0):
    """Per-sample and per-scene tensors shaped like the cache's, labels as the shards hold them."""
    from tmsp.data import TMSPDataset

    ds = TMSPDataset(root, split)
    n, s = len(ds), len(ds.scenes)
    rng = torch.Generator().manual_seed(seed)
    texts = sorted({sc.instruction for sc in ds.scenes})
    return dict(
        tensors=dict(
            img_global=torch.randn(s, 8, generator=rng).half(),
            text=torch.randn(len(texts), 20, DIM, generator=rng).half(),
            text_mask=torch.ones(len(texts), 20, dtype=torch.bool),
            traj=torch.randn(n, 64, 8, generator=rng),
            traj_cam=torch.randn(n, 64, 3, generator=rng),
            traj_len=torch.randint(5, 50, (n,), generator=rng),
            label=torch.tensor([float(ds.scenes[a].samples[b].label) for a, b in ds.index]),
            scene=torch.tensor([a for a, _ in ds.index]),
            instruction=torch.tensor([texts.index(ds.scenes[a].instruction) for a, _ in ds.index]),
        ),
        strings=dict(mode=[ds.scenes[a].samples[b].mode for a, b in ds.index],
                     family=[ds.scenes[a].family for a, _ in ds.index], instructions=texts),
    )


def test_each_success_gets_one_negative_taking_its_scenes_alternatives_in_turn(tmp_path):
    make_dataset(tmp_path)
    seeds, rows, text = make_counterfactuals(tmp_path)
    feats = fake_features(tmp_path, "train")
    out = with_counterfactuals(feats, tmp_path, "train")
    t, o = feats["tensors"], out["tensors"]
    n, n_text = len(t["label"]), len(t["text"])
    train_seeds = split_seeds(tmp_path, "train")
    successes = [i for i in range(n) if t["label"][i] > 0.5 and train_seeds[int(t["scene"][i])] != seeds[1]]
    assert len(o["label"]) == n + len(successes)  # scene 1 has no alternative: its successes add nothing
    for key in PER_SAMPLE:
        torch.testing.assert_close(o[key][:n], t[key])  # the collected samples are untouched
    assert (o["label"][n:] == 0).all()
    for key in ("traj", "traj_cam", "traj_len", "scene"):
        torch.testing.assert_close(o[key][n:], t[key][successes])
    taken: dict[int, int] = {}
    for j, i in enumerate(successes):
        seed = train_seeds[int(t["scene"][i])]
        own = [r for r, (s, _) in enumerate(rows) if s == seed]
        want = own[taken.get(seed, 0) % len(own)]
        taken[seed] = taken.get(seed, 0) + 1
        assert int(o["instruction"][n + j]) == n_text + want
        torch.testing.assert_close(o["text"][n_text + want], torch.from_numpy(text[want]))
        assert out["strings"]["instructions"][n_text + want] == f"alt {rows[want][1]} of {seed}"
    assert o["text"].shape[1] == WIDTH and not o["text_mask"][:n_text, 20:].any()  # padded, not read
    assert out["strings"]["mode"][n:] == ["counterfactual"] * len(successes)
    assert o["img_global"] is t["img_global"]  # per-scene features are shared, not copied


def test_the_test_view_holds_only_the_negatives(tmp_path):
    make_dataset(tmp_path)
    make_counterfactuals(tmp_path)
    feats = fake_features(tmp_path, "test")
    neg = counterfactual_test(feats, tmp_path)
    successes = int((feats["tensors"]["label"] > 0.5).sum())
    assert len(neg["tensors"]["label"]) == successes and (neg["tensors"]["label"] == 0).all()
    assert neg["strings"]["mode"] == ["counterfactual"] * successes
    assert len(neg["tensors"]["traj"]) == successes


def test_missing_stale_or_malformed_sidecar_is_a_clear_error(tmp_path, monkeypatch):
    make_dataset(tmp_path)
    feats = fake_features(tmp_path, "train")
    hint = f"run: python scripts/counterfactual_instructions.py --data {tmp_path}"
    with pytest.raises(FileNotFoundError, match=f"is missing: counterfactual negatives needs it; {hint}"):
        with_counterfactuals(feats, tmp_path, "train")
    make_counterfactuals(tmp_path)
    sidecar = tmp_path / "features" / COUNTERFACTUAL_FILE
    assert not list((tmp_path / "features").glob("*.tmp*"))
    written = sidecar.read_bytes()
    manifest = load_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({**manifest, "note": "changed"}))
    with pytest.raises(ValueError, match=re.escape(f"manifest.json than {tmp_path}'s (stale); {hint}")):
        with_counterfactuals(feats, tmp_path, "train")
    with pytest.raises(ValueError, match="counterfactuals need one row each: 2 seeds, 1 kinds"):
        save_counterfactuals(tmp_path, [1, 2], ["a"], ["x", "y"], np.zeros((2, 3, 4)), np.zeros((2, 3), bool))
    assert sidecar.read_bytes() == written  # the refused call left the old file
    with monkeypatch.context() as m:  # killed between the write and the rename: the old file stays whole
        m.setattr(tmsp.features.os, "replace", lambda *args: (_ for _ in ()).throw(OSError("killed")))
        with pytest.raises(OSError, match="killed"):
            save_counterfactuals(tmp_path, [1], ["a"], ["x"], np.zeros((1, 3, 4)), np.zeros((1, 3), bool))
    assert sidecar.read_bytes() == written


def test_counterfactual_metrics_count_rejections_below_the_threshold():
    m = counterfactual_metrics(np.array([0.1, 0.6, 0.4, 0.9]), 0.5)
    assert m["n"] == 4 and m["rejected"] == 0.5 and m["mean_p"] == pytest.approx(0.5)


def test_training_with_counterfactuals_adds_negatives_and_reports_them(tmp_path, monkeypatch):
    import tmsp.train
    from tests.test_train import run

    make_dataset(tmp_path, frame_size=128)
    make_counterfactuals(tmp_path)
    sizes = []
    real_epoch = tmsp.train._epoch
    monkeypatch.setattr(tmsp.train, "_epoch", lambda model, feats, *a: sizes.append(len(feats["tensors"]["label"]))
                        or real_epoch(model, feats, *a))
    result = run(tmp_path, tmp_path / "cf", counterfactual=True, epochs=1)
    plain = run(tmp_path, tmp_path / "plain", epochs=1)
    assert sizes[0] > sizes[1] == 12  # the tiny train split holds 12 samples
    m = result["test_counterfactual"]
    assert m["n"] > 0 and 0.0 <= m["rejected"] <= 1.0
    assert "test_counterfactual" not in plain
    assert result["val"]["overall"]["n"] == plain["val"]["overall"]["n"] == 4  # validation as collected


# ----- the real simulator ------------------------------------------------------------------------
@pytest.mark.sim
@pytest.mark.parametrize("env_id", ["TMSPPick-v1", "TMSPPlace-v1", "TMSPPush-v1"])
def test_an_expert_success_fails_under_every_alternative(sim_env_factory, env_id):
    from agents.expert import ScriptedExpert
    from tmsp_gym.counterfactual import alternative_specs, is_done_under
    from tmsp_gym.sim import Snapshot, run_chunk

    env = sim_env_factory(env_id, obs_mode="state")
    kinds, checked = set(), 0
    for seed in range(6):
        first = [alt.instruction for _, alt in alternative_specs(env, seed)]
        alts = alternative_specs(env, seed)
        assert [alt.instruction for _, alt in alts] == first  # the wording repeats by scene seed
        spec = env.unwrapped.task_spec()
        assert alts, f"seed {seed}: no alternative"
        assert all(alt.instruction != spec.instruction for _, alt in alts)
        assert len({alt.instruction for _, alt in alts}) == len(alts)
        snap = Snapshot(env)
        snap.restore()
        _, success = run_chunk(env, ScriptedExpert(env).propose().actions, 10)
        if not success:
            continue
        for kind, alt in alts:
            kinds.add(kind)
            assert not is_done_under(env, alt), f"seed {seed}: {alt.instruction!r} is done too"
            checked += 1
        assert env.unwrapped.task_spec() is spec  # the episode's own task is put back
    assert checked >= 6
    assert kinds == ({"other_object"} if env_id == "TMSPPick-v1" else {"other_object", "other_destination"})


def test_a_checkpoint_is_scored_on_the_swapped_instructions_through_the_product_path(tmp_path):
    from tmsp.data import TMSPDataset
    from tmsp.evaluate import evaluate_counterfactuals
    from tmsp.predictor import TMSPPredictor

    make_dataset(tmp_path, frame_size=128)
    _, rows, _ = make_counterfactuals(tmp_path)
    result = evaluate_counterfactuals(tmp_path, "test", None)
    ds = TMSPDataset(tmp_path, "test")  # one scene, with three alternatives
    successes = [i for i in range(len(ds)) if ds.labels()[i]]
    texts = [f"alt {k} of {s}" for s, k in rows if s == ds.scenes[0].seed]
    assert len(texts) == 3 and result["overall"]["n"] == len(successes) > 0
    assert set(result["per_kind"]) == {"other_object"}
    predictor = TMSPPredictor.from_pretrained(None)
    items = [ds[i] for i in successes]
    cams = [(it["intrinsics"], it["extrinsics"]) for it in items]
    args = (np.stack([it["image"] for it in items]),)
    trajs = [it["trajectory"] for it in items]
    p_alt = predictor.predict_proba(*args, [texts[j % 3] for j in range(len(items))], trajs, cameras=cams)
    p_own = predictor.predict_proba(*args, [it["instruction"] for it in items], trajs, cameras=cams)
    assert result["overall"]["mean_p"] == pytest.approx(float(p_alt.mean()), abs=1e-5)
    assert result["overall"]["rejected"] == pytest.approx(float((p_alt < predictor.threshold).mean()))
    # The words were swapped, not the samples' own scored (relative: on these random frames and
    # trajectories the shipped head's p can be near 0, under allclose's absolute tolerance).
    assert not np.allclose(p_alt, p_own, rtol=1e-3, atol=0)
    assert result["overall"]["own"]["mean_p"] == pytest.approx(float(p_own.mean()), abs=1e-5)


@pytest.mark.sim
def test_the_script_writes_and_verifies_the_alternatives_of_a_real_collection(place_collection, tmp_path, capsys):
    import shutil

    out = tmp_path / "ds"
    shutil.copytree(place_collection, out)  # the script adds a features folder to the dataset
    stdout = main_output("counterfactual_instructions", ["--data", str(out)], capsys)
    report_line, summary_line = stdout.strip().splitlines()  # the dataset's report, then the run's summary
    summary = json.loads(report_line)
    assert summary["scenes"] == 2 and summary["alternatives"] >= 2 and summary["scenes_without"] == 0
    assert summary_line == f"counterfactual_instructions: {summary['alternatives']} alternatives for 2 scenes in 1 dataset"
    with np.load(out / "features" / COUNTERFACTUAL_FILE) as z:
        assert z["text"].shape == (summary["alternatives"], WIDTH, DIM) and z["text_mask"][:, 0].all()
    report = tmp_path / "verify.json"
    stdout = main_output("counterfactual_instructions", ["--data", str(out), "--verify", "10", "--json", str(report)], capsys)
    (got,) = json.loads(report.read_text())
    successes = sum(s.label for name in load_manifest(out)["shards"] for s in _samples(out / name))
    assert got["replayed"] == got["label_reproduced"] == successes > 0
    assert sum(got["alternatives"].values()) >= successes and got["wrong"] == []
    assert last_line(stdout) == (f"counterfactual_instructions: {successes} successes replayed in 1 dataset, "
                                 f"{successes} reproduced; 0 alternatives succeed too -> {report}")


def _samples(path):
    from tmsp.storage import read_shard

    return [s for scene in read_shard(path) for s in scene.samples]
