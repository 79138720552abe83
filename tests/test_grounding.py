"""Grounding maps and their labels: the label projection, the sidecar, the maps and their loss."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from tests.test_data import make_dataset
from tmsp.config import ModelConfig
from tmsp.data import load_manifest
from tmsp.features import GROUNDING_FILE, load_grounding, save_grounding
from tmsp.model import GroundingMaps, TMSPModel, grounding_glimpse_maps, grounding_label_count, grounding_loss
from tmsp.storage import SampleRecord, SceneRecord, shard_scene_seeds
from tmsp_gym.grounding import expert_grasps, project_uv, scene_labels, task_positions

REPO = Path(__file__).resolve().parent.parent
K = np.array([[100.0, 0.0, 64.0], [0.0, 100.0, 64.0], [0.0, 0.0, 1.0]])
E = np.eye(3, 4)  # world = camera


def make_grounding(root: Path, seed: int = 0) -> dict[int, np.ndarray]:
    """A synthetic sidecar for a synthetic dataset: random positions, every third scene without a
    destination; returns seed -> (2, 2) positions."""
    rng = np.random.default_rng(seed)
    seeds = np.concatenate([shard_scene_seeds(root / n) for n in load_manifest(root)["shards"]])
    target, dest = rng.random((len(seeds), 2)), rng.random((len(seeds), 2))
    dest[::3] = np.nan
    save_grounding(root, seeds, target, dest)
    return {int(s): np.stack([t, d]).astype(np.float32) for s, t, d in zip(seeds, target, dest)}


# ----- labels ------------------------------------------------------------------------------------
def test_project_uv_with_a_known_camera():
    np.testing.assert_allclose(project_uv(np.array([0.1, -0.2, 1.0]), K, E, 128), [74 / 128, 44 / 128], rtol=1e-6)
    np.testing.assert_allclose(project_uv(np.array([0.0, 0.0, 2.0]), K, E, 128), [0.5, 0.5], rtol=1e-6)
    assert np.isnan(project_uv(None, K, E, 128)).all()
    assert np.isnan(project_uv(np.array([0.0, 0.0, -1.0]), K, E, 128)).all()  # behind the camera


def fake_env(family: str, target=(0.1, -0.2, 1.0), destination=(0.0, 0.0, 2.0)):
    pose = SimpleNamespace(p=torch.tensor([target]))
    spec = SimpleNamespace(family=family, target_actor=SimpleNamespace(pose=pose), destination=np.array(destination))
    resets = []
    unwrapped = SimpleNamespace(task_spec=lambda: spec)
    return SimpleNamespace(unwrapped=unwrapped, reset=lambda seed: resets.append(seed), resets=resets)


def scene(seed=7, samples=()):
    return SceneRecord(seed, "TMSPPlace-v1", "place", "put it there", np.zeros((128, 128, 3), np.uint8), K, E,
                       list(samples))


@pytest.mark.parametrize("family, has_destination", [("place", True), ("push", True), ("pick", False)])
def test_scene_labels_reset_to_the_seed_and_pick_has_no_destination(family, has_destination):
    env = fake_env(family)
    target_uv, dest_uv = scene_labels(env, scene(seed=7))
    assert env.resets == [7]
    np.testing.assert_allclose(target_uv, [74 / 128, 44 / 128], rtol=1e-6)
    if has_destination:
        np.testing.assert_allclose(dest_uv, [0.5, 0.5], rtol=1e-6)
    else:
        assert np.isnan(dest_uv).all() and task_positions(env)[1] is None


def test_expert_grasps_find_where_the_gripper_closes_and_opens():
    t = np.zeros((6, 8), np.float32)
    t[:, 0] = np.arange(6)
    t[:, 7] = [1, 1, 0, 0, 1, 1]  # closes at step 2, opens at step 4
    hold = t.copy()
    hold[:, 7] = [1, 1, 1, 0, 0, 0]
    rec = lambda traj, mode: SampleRecord(traj, traj, traj[:, :7], True, mode, 0)  # noqa: E731
    found = expert_grasps(scene(samples=[rec(t, "expert"), rec(hold, "expert"), rec(t, "noise")]))
    assert [g[0] for g, _ in found] == [2.0, 3.0]
    assert found[0][1] is not None and found[0][1][0] == 4.0 and found[1][1] is None


# ----- the sidecar -------------------------------------------------------------------------------
def test_sidecar_round_trip_in_feature_order(tmp_path):
    make_dataset(tmp_path)
    want = make_grounding(tmp_path)
    for split in ("train", "val", "test"):
        seeds = np.concatenate([shard_scene_seeds(tmp_path / n) for n in load_manifest(tmp_path)["shards"]
                                if n.startswith(split + "-")])
        got = load_grounding(tmp_path, split)
        assert got.shape == (len(seeds), 2, 2) and got.dtype == torch.float32
        np.testing.assert_array_equal(got.numpy(), np.stack([want[int(s)] for s in seeds]))
    assert not list((tmp_path / "features").glob("*.tmp*"))  # written atomically


def test_missing_stale_or_incomplete_sidecar_is_a_clear_error(tmp_path):
    make_dataset(tmp_path)
    with pytest.raises(FileNotFoundError, match="grounding_labels.py"):
        load_grounding(tmp_path, "train")
    make_grounding(tmp_path)
    manifest = load_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({**manifest, "note": "changed"}))
    with pytest.raises(ValueError, match="stale"):
        load_grounding(tmp_path, "train")
    seeds = np.concatenate([shard_scene_seeds(tmp_path / n) for n in manifest["shards"]])[1:]  # one scene short
    save_grounding(tmp_path, seeds, np.zeros((len(seeds), 2)), np.zeros((len(seeds), 2)))
    with pytest.raises(ValueError, match="no labels for 1"):
        load_grounding(tmp_path, "train")
    with pytest.raises(ValueError, match="unique seeds"):
        save_grounding(tmp_path, [1, 1], np.zeros((2, 2)), np.zeros((2, 2)))


# ----- the maps and their loss -------------------------------------------------------------------
def map_inputs(b=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(b, 40, 16, 16, generator=g), torch.randn(b, 112, 8, 8, generator=g),
            torch.rand(b, 3, 32, 32, generator=g), torch.randn(b, 7, 384, generator=g),
            torch.arange(7)[None].repeat(b, 1) < torch.tensor([[7], [5], [3], [1]])[:b])


def test_grounding_maps_shapes_and_text_dependence():
    maps = GroundingMaps(ModelConfig.for_variant("grounded")).eval()
    fine, mid, rgb, text, mask = map_inputs()
    logits = maps(fine, mid, rgb, text, mask)
    assert logits.shape == (4, 2, 16, 16) and torch.isfinite(logits).all()
    assert not torch.allclose(logits, maps(fine, mid, rgb, text.flip(0), mask.flip(0)))
    padded = text.clone()
    padded[3, 1:] = 1e3  # beyond sample 3's mask
    torch.testing.assert_close(logits, maps(fine, mid, rgb, padded, mask))
    glimpse = grounding_glimpse_maps(logits)
    assert glimpse.shape == logits.shape and (glimpse >= 0).all()
    torch.testing.assert_close(grounding_glimpse_maps(torch.zeros(1, 2, 16, 16)), torch.full((1, 2, 16, 16), np.log(2.0)))


def test_grounding_loss_values_and_skipped_labels():
    logits = torch.zeros(2, 2, 16, 16, requires_grad=True)
    uv = torch.tensor([[[0.5, 0.5], [float("nan"), float("nan")]], [[1.2, 0.5], [0.03, 0.97]]])
    assert grounding_label_count(uv) == 2  # a NaN and an out-of-frame label are skipped
    torch.testing.assert_close(grounding_loss(logits, uv), torch.tensor(np.log(256.0), dtype=torch.float32))
    torch.testing.assert_close(grounding_loss(logits, uv, "sum"), torch.tensor(2 * np.log(256.0), dtype=torch.float32))
    sharp = torch.zeros(1, 2, 16, 16)
    sharp[0, 1, 15, 0] = 20.0  # row of v = 0.97, column of u = 0.03
    assert grounding_loss(sharp, uv[1:]) < grounding_loss(torch.zeros(1, 2, 16, 16), uv[1:]) / 2 + 0.1
    none = grounding_loss(logits, torch.full((2, 2, 2), float("nan")))
    assert none.item() == 0.0
    none.backward()  # still in the graph: a batch of picks trains nothing, and fails nothing
    assert logits.grad is not None


def test_the_grounding_loss_decreases_where_the_label_cell_is_learnable():
    torch.manual_seed(0)
    maps = GroundingMaps(ModelConfig.for_variant("grounded"))
    fine, mid, rgb, text, mask = map_inputs(b=4, seed=1)
    rows, cols = torch.tensor([2, 7, 11, 14]), torch.tensor([3, 12, 5, 9])
    rgb = rgb * 0.1
    for b in range(4):  # a red object at the target's cell, a blue pad at the destination's
        rgb[b, 0, 2 * rows[b] : 2 * rows[b] + 2, 2 * cols[b] : 2 * cols[b] + 2] = 1.0
        rgb[b, 2, 2 * (15 - rows[b]) : 2 * (15 - rows[b]) + 2, 2 * cols[b] : 2 * cols[b] + 2] = 1.0
    uv = torch.stack([torch.stack([(cols + 0.5) / 16, (rows + 0.5) / 16], -1),
                      torch.stack([(cols + 0.5) / 16, (15 - rows + 0.5) / 16], -1)], dim=1)  # (B, 2, 2)
    opt = torch.optim.Adam(maps.parameters(), lr=1e-2)
    losses = []
    for _ in range(20):
        loss = grounding_loss(maps(fine, mid, rgb, text, mask), uv)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.isfinite(losses).all() and losses[0] > 4.0 and losses[-1] < 0.5 * losses[0]


def test_the_grounded_model_needs_no_labels_and_its_glimpses_read_the_maps():
    from tests.test_model import fake_batch

    model = TMSPModel(ModelConfig.for_variant("grounded")).eval()
    batch = fake_batch(channels=11)
    logits, ground = model.forward_with_grounding(batch)
    assert logits.shape == (3,) and ground is not None and ground.shape == (3, 2, 16, 16)
    torch.testing.assert_close(model(batch), logits, rtol=0, atol=0)
    assert model.glimpses is not None
    assert model.glimpses.embed[0].in_features == 40 + 112 + 3 + 2 + 11
    # The glimpse width of the existing variant is unchanged, so its checkpoints still load.
    assert TMSPModel(ModelConfig.for_variant("traj_in_image")).glimpses.embed[0].in_features == 40 + 112 + 3 + 11
    with pytest.raises(ValueError, match="grounding_maps needs"):
        ModelConfig(grounding_maps=True)


# ----- the real simulator ------------------------------------------------------------------------
@pytest.mark.sim
def test_labels_of_a_real_collection_are_where_the_expert_grasps(tmp_path):
    out = tmp_path / "ds"
    collect = [sys.executable, str(REPO / "scripts" / "collect_dataset.py"), "--out", str(out), "--scenes", "2",
               "--seed", "7", "--scenes-per-shard", "1", "--no-progress", "--env-ids", "TMSPPlace-v1",
               "--candidates", "expert", "failure"]
    done = subprocess.run(collect, cwd=REPO, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    done = subprocess.run([sys.executable, str(REPO / "scripts" / "grounding_labels.py"), "--data", str(out)],
                          cwd=REPO, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["scenes"] == 2 and summary["instruction_mismatch"] == []
    assert summary["expert_grasp_cm"]["n"] == 2 and summary["expert_grasp_cm"]["max"] < 2.0
    assert (out / "features" / GROUNDING_FILE).is_file()
    for split in ("train", "val", "test"):
        if load_manifest(out)["splits"].get(split, {}).get("scenes"):
            assert torch.isfinite(load_grounding(out, split)).all()  # place: a target and a destination
    # The locator's training scenes come from the same reset and render as the collector's frames.
    from tmsp.storage import read_shard
    from tmsp_gym.grounding import grounding_scene
    from tmsp_gym.make import make_env

    env = make_env("TMSPPlace-v1", camera_size=128)
    try:
        for name in load_manifest(out)["shards"]:
            for scene in read_shard(out / name):
                row = grounding_scene(env, scene.seed)
                np.testing.assert_array_equal(row["frame"], scene.frame)
                assert row["instruction"] == scene.instruction and row["family"] == "place"
                assert np.isfinite(row["target_uv"]).all() and np.isfinite(row["dest_uv"]).all()
    finally:
        env.close()


@pytest.mark.sim
def test_a_lead_in_scene_is_the_collected_frame_after_a_failure(tmp_path):
    out = tmp_path / "ds"
    collect = [sys.executable, str(REPO / "scripts" / "collect_dataset.py"), "--out", str(out), "--scenes", "1",
               "--seed", "8", "--scenes-per-shard", "1", "--no-progress", "--env-ids", "TMSPPlace-v1",
               "--candidates", "expert", "--lead-in", "noisy_expert"]
    done = subprocess.run(collect, cwd=REPO, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    from agents.factories import LeadInFactory
    from tmsp.storage import read_shard
    from tmsp_gym.grounding import grounding_scene
    from tmsp_gym.make import make_env

    (scene,) = [s for name in load_manifest(out)["shards"] for s in read_shard(out / name)]
    env = make_env("TMSPPlace-v1", camera_size=128)  # fresh, as a collector's shard is
    try:
        row = grounding_scene(env, scene.seed, lead_in=LeadInFactory("noisy_expert"))
        at_reset = grounding_scene(env, scene.seed)
    finally:
        env.close()
    np.testing.assert_array_equal(row["frame"], scene.frame)  # the same failure, the same state
    assert row["instruction"] == scene.instruction
    assert np.isfinite(row["target_uv"]).all() and np.isfinite(row["dest_uv"]).all()
    assert not np.array_equal(row["frame"], at_reset["frame"])  # the arm left its rest pose
    np.testing.assert_array_equal(row["dest_uv"], at_reset["dest_uv"])  # a destination does not move

