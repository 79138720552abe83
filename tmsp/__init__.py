"""TMSP: predict whether a proposed end-effector trajectory will accomplish a language instruction.

This package knows nothing of Gymnasium or ManiSkill: it reads datasets, trains and evaluates the
model, and serves it as ``TMSPPredictor``.

The names below are imported on first use (PEP 562), so ``import tmsp.storage`` or ``tmsp.cli``
does not pay for torch; ``from tmsp import TMSPPredictor`` works as usual.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "TMSPPredictor": "tmsp.predictor",
    "TMSPDataset": "tmsp.data",
    "collate_padded": "tmsp.data",
    "SampleRecord": "tmsp.storage",
    "SceneRecord": "tmsp.storage",
    "read_shard": "tmsp.storage",
    "write_shard": "tmsp.storage",
}
__all__ = ["TMSPPredictor", "TMSPDataset", "collate_padded", "SampleRecord", "SceneRecord", "read_shard", "write_shard"]

if TYPE_CHECKING:
    from tmsp.data import TMSPDataset, collate_padded
    from tmsp.predictor import TMSPPredictor
    from tmsp.storage import SampleRecord, SceneRecord, read_shard, write_shard


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'tmsp' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
