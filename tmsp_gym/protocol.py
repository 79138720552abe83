"""What the safety filters need from a success predictor: ``SuccessPredictor``.

``tmsp.TMSPPredictor`` implements it; any other model that does drops into ``TMSPSafetyFilter``
and ``TMSPBatchedSafetyFilter``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np

Camera = tuple[np.ndarray, np.ndarray]  # (intrinsics (3, 3), extrinsics (3, 4)), OpenCV convention


@runtime_checkable
class SuccessPredictor(Protocol):
    """p(success) of proposed end-effector trajectory chunks, and the settings the filters read.

    ``threshold``: the decision threshold the filter applies when given none. ``raise_per_failure``:
    the logit raise of that threshold per failed execution of the episode (0: none).
    ``image_size``: the side of the square frames it reads (None: any size; the filter refuses a
    camera of another size). ``reads_start_frames``: whether ``predict_proba`` reads
    ``start_images`` (the filter passes them only then).
    """

    @property
    def threshold(self) -> float:
        """The decision threshold."""
        ...

    @property
    def raise_per_failure(self) -> float:
        """The threshold's logit raise per failed execution (0: none)."""
        ...

    @property
    def image_size(self) -> int | None:
        """The side of the square frames read, or None for any."""
        ...

    @property
    def reads_start_frames(self) -> bool:
        """Whether ``predict_proba`` reads ``start_images``."""
        ...

    def predict_proba(
        self,
        images: np.ndarray,
        instructions: Sequence[str],
        trajectories: Sequence[np.ndarray],
        *,
        cameras: Sequence[Camera] | None = None,
        start_images: np.ndarray | None = None,
    ) -> np.ndarray:
        """(B,) probabilities in [0, 1] from uint8 (B, H, W, 3) frames before manipulation, B
        instructions and B (T_i, 8) TCP trajectories (xyz, quaternion wxyz, gripper opening).
        ``cameras``: one per frame, or None (the predictor's own default). ``start_images``: like
        ``images``, each episode's first frame from the same camera (None: the frames' own)."""
        ...
