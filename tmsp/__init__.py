"""TMSP: predict whether a proposed end-effector trajectory will accomplish a language instruction.

This package knows nothing of Gymnasium or ManiSkill: it reads datasets, trains and evaluates the
model, and serves it as ``TMSPPredictor``.
"""

from tmsp.data import TMSPDataset, collate_padded
from tmsp.predictor import TMSPPredictor
from tmsp.storage import SampleRecord, SceneRecord, read_shard, write_shard

__all__ = ["TMSPPredictor", "TMSPDataset", "collate_padded", "SampleRecord", "SceneRecord", "read_shard", "write_shard"]
