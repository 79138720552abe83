"""The filters' input checks on plain arrays: None for good input, else "kind: expected ..., got ..."."""

from __future__ import annotations

import numpy as np
import pytest

from tests.fakes import fake_frame
from tmsp_gym.checks import chunk_problem, frame_problem, instruction_problem, probability_problem

LOW, HIGH = np.full((4, 2), -1.0, np.float32), np.full((4, 2), 1.0, np.float32)


@pytest.mark.parametrize(
    "actions, expected",
    [
        (np.zeros((4, 2)), None),
        (np.ones((1, 2), np.int8), None),
        (np.zeros((5, 2)), "bad_shape: expected (1..4, 2), got (5, 2)"),
        (np.zeros((0, 2)), "bad_shape: expected (1..4, 2), got (0, 2)"),
        (np.zeros((2, 2), np.float16) + np.float16(np.nan), "non_finite: the chunk holds NaN or inf"),
        (np.zeros((2, 2), bool), "bad_dtype: expected real numbers (integer or float), got bool"),
        (np.array([[0.0, 1.5]]), "out_of_bounds: actions outside the env's action space"),
    ],
)
def test_chunk_problem(actions, expected):
    assert chunk_problem(actions, LOW, HIGH) == expected


@pytest.mark.parametrize(
    "frame, size, expected",
    [
        (fake_frame(), None, None),
        (fake_frame(), 8, None),
        (fake_frame(16), 8, "bad_frame: expected uint8 (8, 8, 3), got uint8 (16, 16, 3)"),
        (fake_frame().astype(np.int64), 8, "bad_frame: expected uint8 (8, 8, 3), got int64 (8, 8, 3)"),
        (np.full((8, 8, 3), (255, 0, 0), np.uint8), None, "blank_frame: every pixel is (255, 0, 0); the camera likely failed"),
    ],
)
def test_frame_problem(frame, size, expected):
    assert frame_problem(frame, size) == expected


def test_instruction_problem_shows_what_came_and_cuts_it_short():
    assert instruction_problem("pick up the red cube") is None
    assert instruction_problem("x" * 200) is None  # long is fine here: the text encoder truncates, with a warning
    assert instruction_problem(0.5) == "bad_instruction: expected a non-empty string, got float 0.5"
    assert instruction_problem(["a" * 100]) == f"bad_instruction: expected a non-empty string, got list ['{'a' * 55}..."


@pytest.mark.parametrize(
    "p, expected",
    [
        (np.array([0.0, 1.0]), None),
        (np.array([0.5]), "expected (2,) probabilities, got float64 (1,)"),
        (np.array(["a", "b"]), "expected (2,) probabilities, got <U1 (2,)"),
        (np.array([0.5, np.nan]), "expected finite probabilities, got [0.5, nan]"),
        (np.array([0.5, 3.2]), "expected probabilities in [0, 1], got [0.5, 3.2]"),
    ],
)
def test_probability_problem(p, expected):
    assert probability_problem(p, 2) == expected
