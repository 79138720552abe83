"""Instructed tabletop tasks, registered with ManiSkill on import."""

from tmsp_gym.envs.base import InstructedTabletopEnv, TaskSpec
from tmsp_gym.envs.pick import TMSPPickEnv
from tmsp_gym.envs.place import TMSPPlaceEnv
from tmsp_gym.envs.push import TMSPPushEnv

TASK_FAMILIES = {"pick": "TMSPPick-v1", "place": "TMSPPlace-v1", "push": "TMSPPush-v1"}

__all__ = ["InstructedTabletopEnv", "TaskSpec", "TMSPPickEnv", "TMSPPlaceEnv", "TMSPPushEnv", "TASK_FAMILIES"]
