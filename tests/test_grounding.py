"""Grounding maps and their labels: the label projection, the maps and their loss, the locator's scenes."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from tests.script_output import main_output
from tmsp.config import ModelConfig
from tmsp.data import load_manifest
from tmsp.grounding_maps import GroundingMaps, grounding_label_count, grounding_loss, label_distribution
from tmsp.model import TMSPModel
from tmsp_gym.grounding import project_uv, task_positions

K = np.array([[100.0, 0.0, 64.0], [0.0, 100.0, 64.0], [0.0, 0.0, 1.0]])
E = np.eye(3, 4)  # world = camera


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


@pytest.mark.parametrize("family, has_destination", [("place", True), ("push", True), ("pick", False)])
def test_task_positions_and_pick_has_no_destination(family, has_destination):
    target, dest = task_positions(fake_env(family))
    np.testing.assert_allclose(target, [0.1, -0.2, 1.0])
    if has_destination:
        np.testing.assert_allclose(dest, [0.0, 0.0, 2.0])
        np.testing.assert_allclose(project_uv(dest, K, E, 128), [0.5, 0.5], rtol=1e-6)
    else:
        assert dest is None and np.isnan(project_uv(dest, K, E, 128)).all()


def test_an_env_without_known_positions_is_refused_naming_the_ones_that_have_them():
    env = SimpleNamespace(unwrapped=SimpleNamespace(spec=SimpleNamespace(id="PokeCube-v1")))
    with pytest.raises(ValueError) as error:
        task_positions(env)
    assert str(error.value) == (
        "grounding scenes need where the task's target and destination are: the TMSP tasks and ['LiftPegUpright-v1', "
        "'PickCube-v1', 'PullCube-v1', 'PushCube-v1', 'StackCube-v1'] have them, PokeCube-v1 does not")


# ----- the maps and their loss -------------------------------------------------------------------
def map_inputs(b=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(b, 40, 16, 16, generator=g), torch.randn(b, 112, 8, 8, generator=g),
            torch.rand(b, 3, 32, 32, generator=g), torch.randn(b, 7, 384, generator=g),
            torch.arange(7)[None].repeat(b, 1) < torch.tensor([[7], [5], [3], [1]])[:b])


def test_grounding_maps_shapes_and_text_dependence():
    maps = GroundingMaps(32).eval()
    fine, mid, rgb, text, mask = map_inputs()
    logits = maps(fine, mid, rgb, text, mask)
    assert logits.shape == (4, 2, 16, 16) and torch.isfinite(logits).all()
    assert not torch.allclose(logits, maps(fine, mid, rgb, text.flip(0), mask.flip(0)))
    padded = text.clone()
    padded[3, 1:] = 1e3  # beyond sample 3's mask
    torch.testing.assert_close(logits, maps(fine, mid, rgb, padded, mask))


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


def test_a_map_that_learns_the_label_distribution_reads_the_position_off_the_cell_centres():
    from tmsp.locator import map_positions

    uv = torch.tensor([[[0.5, 0.5], [0.31, 0.77]], [[0.044, 0.952], [0.03, 0.97]]])
    target = label_distribution(uv, 16, 16)  # (B, K, 256)
    assert target.shape == (2, 2, 256) and (target >= 0).all()
    torch.testing.assert_close(target.sum(-1), torch.ones(2, 2))
    assert int((target[0, 1] > 0).sum()) == 4  # off-centre: spread over the 4 surrounding cells
    read, _ = map_positions(torch.log(target.view(2, 2, 16, 16) + 1e-12))
    torch.testing.assert_close(read[:, :2][[0, 0, 1], [0, 1, 0]], uv[[0, 0, 1], [0, 1, 0]])  # inside the centres' span
    torch.testing.assert_close(read[1, 1], torch.tensor([0.5 / 16, 15.5 / 16]))  # the outer half cell: its centre
    cell_only = torch.zeros(2, 2, 256)
    cell_only[0, 1, int(0.77 * 16) * 16 + int(0.31 * 16)] = 1.0  # what a one-cell label would ask for
    assert grounding_loss(torch.log(target.view(2, 2, 16, 16) + 1e-12), uv) < grounding_loss(
        torch.log(cell_only.view(2, 2, 16, 16) + 1e-12), uv)


def test_the_grounding_loss_decreases_where_the_label_cell_is_learnable():
    torch.manual_seed(0)
    maps = GroundingMaps(32)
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


def test_the_glimpses_read_the_image_levels_and_the_trajectory():
    model = TMSPModel(ModelConfig.for_variant("traj_in_image"))
    assert model.glimpses is not None and model.glimpses.embed[0].in_features == 40 + 112 + 3 + 11


# ----- the real simulator ------------------------------------------------------------------------
@pytest.mark.sim
def test_the_locators_scenes_are_the_collected_frames(place_collection):
    out = place_collection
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
def test_stock_scenes_show_the_goal_their_words_name_in_the_planners_frame():
    from agents.factories import MotionPlannerFactory
    from tmsp_gym.grounding import collect_grounding_scenes
    from tmsp_gym.make import make_env
    from tmsp_gym.sim import render_frame

    scenes = collect_grounding_scenes(["PickCube-v1", "LiftPegUpright-v1"], [11, 12])
    assert list(scenes["families"]) == ["carry", "pick"] and np.isfinite(scenes["target_uv"]).all()
    assert np.isfinite(scenes["dest_uv"][0]).all() and np.isnan(scenes["dest_uv"][1]).all()  # the peg has no goal
    u, v = (scenes["dest_uv"][0] * 128).astype(int)
    r, g, b = scenes["frames"][0][v, u].astype(int)
    assert g > r + 40 and g > b + 40  # PickCube's green goal, which it hides from its own cameras, is shown
    env = make_env("PickCube-v1", camera_size=128, **MotionPlannerFactory.env_kwargs)
    try:
        env.reset(seed=11)
        np.testing.assert_array_equal(render_frame(env)[0], scenes["frames"][0])  # the collector's frame
    finally:
        env.close()


def collected_scene(out, capsys, env_id: str, seed: int, *options: str):
    """The one scene of a 1-scene, 1-candidate (expert) collection made with collect_dataset.py's ``options``."""
    from tmsp.storage import read_shard

    main_output("collect_dataset", ["--out", str(out), "--scenes", "1", "--seed", str(seed), "--scenes-per-shard", "1",
                                    "--no-progress", "--env-ids", env_id, "--candidates", "expert", *options], capsys)
    (scene,) = [s for name in load_manifest(out)["shards"] for s in read_shard(out / name)]
    return scene


@pytest.mark.sim
def test_a_lead_in_scene_is_the_collected_frame_after_a_failure(tmp_path, capsys):
    scene = collected_scene(tmp_path / "ds", capsys, "TMSPPlace-v1", 8, "--lead-in", "noisy_expert")
    from agents.factories import LeadInFactory
    from tmsp_gym.grounding import grounding_scene
    from tmsp_gym.make import make_env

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


@pytest.mark.sim
def test_a_scene_seen_by_a_moved_camera_is_the_collected_frame_of_that_camera(tmp_path, capsys):
    scene = collected_scene(tmp_path / "cam", capsys, "TMSPPick-v1", 9, "--camera-jitter", "15:20,15:20,0.10:0.13")
    from tmsp_gym.camera import CameraJitter
    from tmsp_gym.grounding import grounding_scene
    from tmsp_gym.make import make_env

    rows = []
    for jitter in (CameraJitter.parse("15:20,15:20,0.10:0.13"), None):  # a fresh env each: the sim keeps a camera pose
        env = make_env("TMSPPick-v1", camera_size=128)
        try:
            rows.append(grounding_scene(env, scene.seed, camera_jitter=jitter))
        finally:
            env.close()
    moved, fixed = rows
    np.testing.assert_array_equal(moved["frame"], scene.frame)
    assert not np.array_equal(moved["frame"], fixed["frame"])
    assert np.isfinite(moved["target_uv"]).all() and np.abs(moved["target_uv"] - fixed["target_uv"]).max() > 0.02
