"""The one interface every chunk-proposing policy implements."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass
class Chunk:
    """A proposed trajectory chunk.

    ``actions`` (T, A) float32 are controller actions for ``control_mode``; ``ee_trajectory`` (T, 8)
    float32 is the planned TCP trajectory (xyz, quaternion wxyz, gripper opening, world frame);
    ``mode`` names how it was made ("expert" or a failure mode) and is for analysis only.
    """

    actions: np.ndarray
    ee_trajectory: np.ndarray
    control_mode: str
    mode: str = "expert"
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.actions.ndim != 2 or self.ee_trajectory.shape != (len(self.actions), 8):
            raise ValueError(
                f"expected actions (T, A) and ee_trajectory (T, 8), got {self.actions.shape} and "
                f"{self.ee_trajectory.shape}"
            )

    def __len__(self) -> int:
        return len(self.actions)


@runtime_checkable
class ChunkPolicy(Protocol):
    """Proposes a chunk for the env's current state; asked again after a rejection.

    ``feedback`` carries what the caller learned about earlier proposals in this state (e.g. the
    safety filter's verdict); a policy may ignore it. Privileged policies (scripted experts) are
    bound to their env at construction and read the simulator state; learned ones read ``obs``.
    """

    control_mode: str

    def propose(self, obs: Any, feedback: dict[str, Any] | None = None) -> Chunk:
        """The next chunk to try from the current state; ``feedback`` carries what earlier proposals got."""
        ...
