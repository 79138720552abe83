"""The grounding locator: reading positions off maps, training on labelled scenes, checkpoint I/O."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tests.script_output import last_json, last_line, main_output
from tmsp.locator import (
    FAMILIES,
    GroundingLocator,
    LocatorConfig,
    LocatorTrainConfig,
    load_locator,
    locator_metrics,
    map_positions,
    save_locator,
    scene_features,
    train_locator,
)


def peaked(cells: dict[tuple[int, int], float], size: int = 16) -> torch.Tensor:
    """(1, 1, size, size) logits: log of the given cell masses, -inf-ish elsewhere."""
    p = torch.full((size, size), 1e-9)
    for (row, col), mass in cells.items():
        p[row, col] = mass
    return p.log()[None, None]


def test_a_single_peak_reads_as_its_cell_centre():
    uv, mass = map_positions(peaked({(3, 10): 1.0}))
    torch.testing.assert_close(uv[0, 0], torch.tensor([10.5 / 16, 3.5 / 16]))
    assert mass[0, 0] == pytest.approx(1.0)


def test_neighbouring_mass_moves_the_position_and_a_far_peak_does_not():
    uv, mass = map_positions(peaked({(3, 10): 0.5, (3, 11): 0.2, (12, 1): 0.3}))
    u = (0.5 * 10.5 + 0.2 * 11.5) / 0.7 / 16
    torch.testing.assert_close(uv[0, 0], torch.tensor([u, 3.5 / 16]))
    assert mass[0, 0] == pytest.approx(0.7, abs=1e-6)


def fake_scenes(n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Scenes whose target sits where the colour map is bright, the destination where it is dark."""
    g = torch.Generator().manual_seed(seed)
    rgb = torch.zeros(n, 3, 32, 32)
    uv = torch.zeros(n, 2, 2)
    for i in range(n):
        cells = torch.randperm(256, generator=g)[:2]
        for k, c in enumerate(cells.tolist()):
            row, col = divmod(c, 16)
            rgb[i, k, 2 * row : 2 * row + 2, 2 * col : 2 * col + 2] = 5.0
            uv[i, k] = torch.tensor([(col + 0.5) / 16, (row + 0.5) / 16])
    return dict(img_fine=torch.zeros(n, 40, 16, 16), img_mid=torch.zeros(n, 112, 8, 8), img_rgb=rgb,
                text=torch.randn(n, 4, 384, generator=g), text_mask=torch.ones(n, 4, dtype=torch.bool), uv=uv,
                family=torch.arange(n) % 3)


def test_training_learns_where_learnable_labels_are():
    feats = fake_scenes(300)
    model, metrics = train_locator(feats, LocatorTrainConfig(epochs=8, batch_size=32, lr=5e-3), LocatorConfig(16))
    assert metrics["train_scenes"] == 270 and metrics["val_scenes"] == 30
    assert metrics["val"]["target"]["cell_accuracy"] > 0.3  # chance: 1 / 256
    assert metrics["val"]["destination"]["cell_accuracy"] > 0.3
    assert not model.training


def test_metrics_skip_missing_destinations():
    feats = fake_scenes(20)
    feats["uv"][::2, 1] = float("nan")  # a pick names no destination
    metrics = locator_metrics(GroundingLocator(LocatorConfig(8)), feats, torch.arange(20))
    assert metrics["target"]["labels"] == 20 and metrics["destination"]["labels"] == 10
    feats["uv"][:, 1] = float("nan")  # only picks
    metrics = locator_metrics(GroundingLocator(LocatorConfig(8)), feats, torch.arange(20))
    assert metrics["destination"] == {"labels": 0} and metrics["target"]["labels"] == 20


def test_save_load_round_trip_is_exact(tmp_path):
    torch.manual_seed(0)
    model = GroundingLocator(LocatorConfig(12))
    save_locator(tmp_path / "loc", model, dict(note="x"))
    loaded, meta = load_locator(tmp_path / "loc")
    for k, v in model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[k], v, rtol=0, atol=0)
    assert meta["note"] == "x" and meta["config"] == {"grounding_dim": 12} and not loaded.training


def test_missing_or_mismatched_locator_files_are_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="locator.safetensors"):
        load_locator(tmp_path)
    save_locator(tmp_path / "loc", GroundingLocator(LocatorConfig(12)), {})
    meta = json.loads((tmp_path / "loc" / "locator.json").read_text())
    meta["config"]["grounding_dim"] = 13
    (tmp_path / "loc" / "locator.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="does not match its config"):
        load_locator(tmp_path / "loc")
    meta["config"] = {"no_such_field": 1}
    (tmp_path / "loc" / "locator.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="'config' must hold the LocatorConfig fields, got \\{'no_such_field': 1\\}"):
        load_locator(tmp_path / "loc")
    save_locator(tmp_path / "loc2", GroundingLocator(LocatorConfig(12)), {})
    (tmp_path / "loc2" / "locator.safetensors").write_bytes(b"\x80\x04 not safetensors")
    with pytest.raises(ValueError, match="locator.safetensors is not a readable safetensors file"):
        load_locator(tmp_path / "loc2")


def test_bad_configs_and_families_are_refused():
    with pytest.raises(ValueError, match="grounding_dim"):
        LocatorConfig(0)
    with pytest.raises(ValueError, match="val_fraction"):
        LocatorTrainConfig(val_fraction=1.0)
    with pytest.raises(ValueError, match="families must be among"):
        scene_features(np.zeros((1, 128, 128, 3), np.uint8), ["x"], ["stack"], np.zeros((1, 2)), np.zeros((1, 2)),
                       None, None)
    assert FAMILIES == ("pick", "place", "push", "carry")


def test_collect_grounding_refuses_a_camera_jitter_it_cannot_read(tmp_path, capsys):
    from scripts.collect_grounding import main

    with pytest.raises(SystemExit) as exit_:
        main(["--out", str(tmp_path / "g.npz"), "--scenes", "1", "--camera-jitter", "15,15"])
    assert exit_.value.code == 2 and "--camera-jitter: camera jitter must be YAW,PITCH,SHIFT" in capsys.readouterr().err
    assert not (tmp_path / "g.npz").exists()


@pytest.mark.sim
def test_collect_and_train_scripts_end_to_end(tmp_path, capsys):
    scenes = tmp_path / "g.npz"
    summary = last_json(main_output("collect_grounding", ["--out", str(scenes), "--scenes", "6"], capsys))
    assert summary.keys() == {"out", "scenes", "lead_in", "camera_jitter", "seconds"} and (summary["out"], summary["scenes"]) == (str(scenes), 6)
    z = np.load(scenes)
    assert z["frames"].shape == (6, 128, 128, 3) and list(z["families"][:3]) == ["pick", "place", "push"]
    assert np.isnan(z["dest_uv"][0]).all() and np.isfinite(z["dest_uv"][1:3]).all()  # a pick names no destination
    train = ["--epochs", "1", "--threads", "1"]
    metrics = last_json(main_output("train_locator", ["--scenes", str(scenes), "--out", str(tmp_path / "loc"), *train], capsys))
    assert metrics.keys() == {"best_epoch", "val_loss", "val", "train_scenes", "val_scenes"}
    assert metrics["train_scenes"] == 6 - metrics["val_scenes"]
    load_locator(tmp_path / "loc")
    assert list(tmp_path.glob("g.features-*.safetensors"))  # the features are cached for the next run
    # Frames after a failed chunk: a second file, trained on beside the first, then measured alone.
    after = tmp_path / "after.npz"
    main_output("collect_grounding", ["--out", str(after), "--scenes", "3", "--seed-offset", "50", "--lead-in", "noisy_expert"],
                capsys)
    assert not np.array_equal(np.load(after)["frames"][0], z["frames"][0])
    both = ["--scenes", str(scenes), str(after), "--out", str(tmp_path / "loc2"), *train]
    assert last_json(main_output("train_locator", both, capsys))["train_scenes"] + 1 == 9  # 6 + 3, one held out
    report_path = tmp_path / "report.json"
    stdout = main_output("eval_locator", ["--locator", str(tmp_path / "loc2"), "--scenes", str(after), "--json",
                                          str(report_path), "--threads", "1"], capsys)
    report = json.loads(report_path.read_text())
    assert report["count"] == 3 and report["all"]["target"]["labels"] == 3
    every = report["all"]
    maps = [f"{name} cell {every[name]['cell_accuracy']:.3f}, median {every[name]['median_px']:.1f} px"
            for name in ("target", "destination")]  # the place scene labels a destination
    assert last_line(stdout) == (f"eval_locator: 3 scenes, family {every['family_accuracy']:.3f}; "
                                      f"{'; '.join(maps)} -> {report_path}")
    assert report["pick"]["destination"] == {"labels": 0} and report["place"]["destination"]["labels"] == 1


def test_scene_files_concatenate_with_their_own_instruction_widths(tmp_path, monkeypatch):
    import tmsp.locator as locator

    def fake_features(frames, instructions, families, target_uv, dest_uv, image_encoder, text_encoder):
        n, width = len(frames), max(len(s.split()) for s in instructions)
        return dict(text=torch.ones(n, width, 2), text_mask=torch.ones(n, width, dtype=torch.bool),
                    uv=torch.zeros(n, 2, 2), family=torch.zeros(n, dtype=torch.int64))

    monkeypatch.setattr(locator, "scene_features", fake_features)
    monkeypatch.setattr("tmsp.encoders.ImageEncoder", lambda: None)
    monkeypatch.setattr("tmsp.encoders.TextEncoder", lambda: None)
    paths = []
    for name, words in (("a", "one two"), ("b", "one two three four")):
        np.savez(tmp_path / f"{name}.npz", frames=np.zeros((2, 4, 4, 3), np.uint8), instructions=np.array([words] * 2),
                 families=np.array(["pick"] * 2), target_uv=np.zeros((2, 2)), dest_uv=np.zeros((2, 2)))
        paths.append(tmp_path / f"{name}.npz")
    feats = locator.cached_scene_features(paths)
    assert feats["text"].shape == (4, 4, 2) and feats["text_mask"].sum(1).tolist() == [2, 2, 4, 4]
    assert len(list(tmp_path.glob("*.features-*.safetensors"))) == 2  # one cache per file
    monkeypatch.setattr(locator, "scene_features", None)  # a second run reads the caches only
    again = locator.cached_scene_features(paths)
    assert all(torch.equal(again[k], feats[k]) for k in feats)
