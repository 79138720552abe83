"""The pure parts of scripts/place_failure_report.py: holding, the release step, the summary."""

from __future__ import annotations

import numpy as np

from scripts.place_failure_report import holds_object, release_step, summarise


def _traj(gripper: list[float]) -> np.ndarray:
    t = np.zeros((len(gripper), 8), np.float32)
    t[:, 7] = gripper
    return t


def test_holding_reads_the_middle_third_of_the_executed_gripper():
    assert holds_object(_traj([1, 1, 1, 0.4, 0.4, 0.4, 1, 1, 1]))
    assert not holds_object(_traj([1, 1, 1, 0.0, 0.0, 0.0, 1, 1, 1]))  # closed on nothing
    assert not holds_object(_traj([1, 1]))  # too short to have a middle


def test_release_is_the_first_opening_after_the_first_third():
    assert release_step(_traj([1, 0, 0, 0, 0, 0, 1, 1, 1])) == 6
    assert release_step(_traj([0, 1, 0, 0, 0, 0, 0, 0, 0])) == 8  # an early opening does not count


def test_summary_separates_by_release_distance():
    r = summarise(np.array([True, True, False, False]), np.array([0.01, 0.02, 0.15, 0.3]))
    assert r["samples"] == 4 and r["success"] == 0.5 and r["auroc_of_release_distance"] == 1.0
    assert summarise(np.array([True]), np.array([0.01]))["auroc_of_release_distance"] is None
