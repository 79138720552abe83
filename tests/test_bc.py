"""The BC policy's geometry, training loop and checkpoint round trip (fast), and its chunks on the sim."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from agents.bc import (
    GRID,
    BCConfig,
    BCNet,
    load_bc,
    local_soft_argmax,
    pixel_to_plane,
    project,
    save_bc,
    train_bc,
    untried_cells,
)
from tests.script_output import last_line

K = np.array([[110.0, 0, 64], [0, 110.0, 64], [0, 0, 1]])
E = np.array([[0.0, -1, 0, 0.1], [-0.6, 0, -0.8, 0.2], [0.8, 0, -0.6, 0.6]])  # a camera looking down at the table


def test_pixel_to_plane_inverts_the_projection():
    for xyz in ([0.05, -0.1, 0.02], [-0.12, 0.08, 0.02], [0.0, 0.0, 0.0]):
        uv = project(np.array(xyz), K, E)
        np.testing.assert_allclose(pixel_to_plane(uv, xyz[2], K, E), xyz, atol=1e-9)


def test_local_soft_argmax_stays_at_the_chosen_peak():
    logits = np.full((GRID, GRID), -10.0)
    logits[3, 4], logits[12, 12] = 5.0, 5.0  # two objects: never averaged between
    x, y = local_soft_argmax(logits, 3 * GRID + 4)
    assert abs(x - 4.5) < 0.01 and abs(y - 3.5) < 0.01


def fake_data(n=6, seed=0):
    rng = np.random.default_rng(seed)
    return dict(
        frame=rng.integers(0, 255, (n, 128, 128, 3), dtype=np.uint8),
        target_uv=rng.uniform(0.1, 0.9, (n, 2)), dest_uv=rng.uniform(0.1, 0.9, (n, 2)),
        yaw=rng.uniform(-0.7, 0.7, n), dest_z=rng.uniform(0.0, 0.05, n),
        instruction=["pick up the red cube"] * n, family=["pick"] * n,
    )


def test_training_lowers_the_loss_and_the_checkpoint_round_trips(tmp_path):
    net, log = train_bc(fake_data(), BCConfig(epochs=8, batch_size=3))
    assert np.isfinite(log["train_loss"]).all() and log["train_loss"][-1] < log["train_loss"][0]
    save_bc(tmp_path / "bc", net, dict(note="test"))
    loaded = load_bc(tmp_path / "bc")
    for k, v in net.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[k], v, rtol=0, atol=0)
    with pytest.raises(FileNotFoundError, match="no BC checkpoint"):
        load_bc(tmp_path / "missing")


def test_the_script_ends_with_its_held_out_summary(tmp_path, monkeypatch, capsys):
    import agents.bc
    import scripts.train_bc

    held_out = {"TMSPPick-v1": dict(success_rate=0.5, target_error_m_median=0.0123, scenes=2)}
    monkeypatch.setattr(agents.bc, "collect_bc_data", lambda env_ids, seeds, progress: fake_data())  # no simulator
    monkeypatch.setattr(scripts.train_bc, "evaluate_bc", lambda net, env_ids, seeds, progress: held_out)
    out = tmp_path / "bc"
    assert scripts.train_bc.main(["--out", str(out), "--scenes", "1", "--eval-scenes", "1", "--epochs", "1",
                                  "--batch-size", "3", "--no-progress"]) == 0
    seconds = json.loads((out / "metrics.json").read_text())["seconds"]
    assert last_line(capsys.readouterr().out) == (f"BC policy -> {out} ({seconds:.0f} s); "
                                                  "held out: TMSPPick-v1: 0.50 success, 1.2 cm")
    load_bc(out)


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="lr > 0"):
        BCConfig(lr=0)
    assert isinstance(BCNet(BCConfig()), torch.nn.Module)


@pytest.mark.sim
def test_shipped_bc_policy_proposes_pd_ee_pose_chunks(sim_env_factory):
    from agents.bc import BCPolicy

    env = sim_env_factory("TMSPPlace-v1")
    env.reset(seed=600_001)
    policy = BCPolicy.from_pretrained(env, rng=np.random.default_rng(0))
    first = policy.propose()
    again = [policy.propose(feedback=dict(reason="below_threshold")) for _ in range(3)]
    for chunk in (first, *again):
        assert chunk.actions.shape[1] == 7 and chunk.ee_trajectory.shape == (len(chunk), 8)
        assert np.isfinite(chunk.actions).all() and chunk.control_mode == "pd_ee_pose"
    truth = env.unwrapped.task_spec().target_actor.pose.p[0].cpu().numpy()
    assert np.linalg.norm(np.asarray(first.info["target"])[:2] - truth[:2]) < 0.05  # it found the object
    cells = [first.info["cells"]] + [c.info["cells"] for c in again]
    for i, (t, d) in enumerate(cells):  # re-asked for the same frame, never where it already went
        assert not any(near(t, t0) and near(d, d0) for t0, d0 in cells[:i])
    env.reset(seed=600_002)  # a new frame: what was proposed for the old one no longer counts
    chunk = policy.propose(feedback=dict(reason="below_threshold"))
    assert policy._tried == [chunk.info["cells"]]


def peaked_logits(target=(3, 4), dest=(12, 12)) -> np.ndarray:
    logits = np.full((2, GRID, GRID), -30.0)
    logits[0][target], logits[1][dest] = 30.0, 30.0  # a plain draw is the peak every time
    return logits


def near(a: int, b: int) -> bool:
    return max(abs(a // GRID - b // GRID), abs(a % GRID - b % GRID)) <= 1


def test_untried_cells_never_land_where_a_tried_pair_did():
    rng, logits = np.random.default_rng(0), peaked_logits()
    peak = (3 * GRID + 4, 12 * GRID + 12)
    tried = [peak]
    for _ in range(5):
        cells = untried_cells(logits, tried, 1.0, rng)
        assert not any(near(cells[0], t) and near(cells[1], d) for t, d in tried)
        tried.append(cells)
    # The next most likely pairs keep one of the two peaks.
    assert all(t == peak[0] or d == peak[1] for t, d in tried[1:])


def test_untried_cells_without_a_destination_leave_out_the_tried_target_window():
    rng, logits = np.random.default_rng(0), peaked_logits()
    peak_target = 3 * GRID + 4
    for _ in range(5):
        target, _ = untried_cells(logits, [(peak_target, 0)], 1.0, rng, uses_destination=False)
        assert not near(target, peak_target)


def test_untried_cells_refuse_when_every_pair_was_tried():
    logits = np.zeros((2, 1, 1))
    with pytest.raises(ValueError, match="every one of the 1 cell pairs"):
        untried_cells(logits, [(0, 0)], 1.0, np.random.default_rng(0))
