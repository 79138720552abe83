"""TMSP: predict whether a proposed end-effector trajectory will accomplish a language instruction.

This package knows nothing of Gymnasium or ManiSkill: it reads datasets and (from issue 3 on)
holds the predictor.
"""

from tmsp.data import TMSPDataset, collate_padded
from tmsp.storage import SampleRecord, SceneRecord, read_shard, write_shard

__all__ = ["TMSPDataset", "collate_padded", "SampleRecord", "SceneRecord", "read_shard", "write_shard"]
