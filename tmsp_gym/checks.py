"""What the safety filters can score: pure checks of a chunk, a frame, an instruction and the
predictor's output. Each returns None when the input is fine, else the reason, ``"kind: detail"``
with what was expected and what came instead, which the filters put in ``info`` when they refuse
to score (and so never execute) a candidate. ``tmsp_gym.filter_core`` applies them for both filters.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_real(dtype: np.dtype) -> bool:
    return np.issubdtype(dtype, np.integer) or np.issubdtype(dtype, np.floating)


def chunk_problem(actions: np.ndarray, low: np.ndarray, high: np.ndarray) -> str | None:
    """Why a (T, A) chunk cannot be scored against (chunk_len, A) bounds, or None if it can."""
    max_len, dim = low.shape
    if actions.ndim != 2 or actions.shape[1] != dim or not 1 <= len(actions) <= max_len:
        return f"bad_shape: expected (1..{max_len}, {dim}), got {actions.shape}"
    if not _is_real(actions.dtype):
        return f"bad_dtype: expected real numbers (integer or float), got {actions.dtype}"
    if not np.isfinite(actions).all():
        return "non_finite: the chunk holds NaN or inf"
    if (actions < low[: len(actions)]).any() or (actions > high[: len(actions)]).any():
        return "out_of_bounds: actions outside the env's action space"
    return None


def frame_problem(frame: Any, size: int | None = None) -> str | None:
    """Why a camera frame cannot be scored, or None. ``size``: the square side the predictor reads
    (None: any size). A frame whose pixels are all the same (all black, typically) is refused as
    blank: the camera or the renderer failed, and the predictor would be scoring a scene it cannot see.
    """
    frame = np.asarray(frame)
    want = f"uint8 ({size}, {size}, 3)" if size else "uint8 (H >= 1, W >= 1, 3)"
    shape_ok = frame.ndim == 3 and frame.shape[2] == 3 and min(frame.shape[:2]) >= 1
    if frame.dtype != np.uint8 or not shape_ok or (size is not None and frame.shape[:2] != (size, size)):
        return f"bad_frame: expected {want}, got {frame.dtype} {frame.shape}"
    if (frame == frame[0, 0]).all():
        return f"blank_frame: every pixel is {tuple(int(v) for v in frame[0, 0])}; the camera likely failed"
    return None


def instruction_problem(text: Any) -> str | None:
    """Why an instruction cannot be scored (not a string, or empty), or None."""
    if not isinstance(text, str):
        return f"bad_instruction: expected a non-empty string, got {type(text).__name__} {_short(text)}"
    if not text.strip():
        return f"bad_instruction: expected a non-empty string, got {_short(text)}"
    return None


def probability_problem(p: np.ndarray, n: int) -> str | None:
    """Why a predictor's output is not (n,) finite probabilities in [0, 1], or None."""
    p = np.asarray(p)
    if p.shape != (n,) or not _is_real(p.dtype):
        return f"expected ({n},) probabilities, got {p.dtype} {p.shape}"
    if not np.isfinite(p).all():
        return f"expected finite probabilities, got {_short(p.tolist())}"
    if (p < 0).any() or (p > 1).any():
        return f"expected probabilities in [0, 1], got {_short(p.tolist())}"
    return None
