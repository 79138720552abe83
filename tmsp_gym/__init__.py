"""tmsp-gym: ManiSkill tasks with language instructions, and success prediction for trajectory chunks.

Importing this package points SAPIEN at the project's software Vulkan driver (when the user has not
set ``VK_ICD_FILENAMES``), quietens ManiSkill messages that are harmless here (``known_warnings``,
which lists each one and why) and registers the instructed tasks with ManiSkill.
"""

from tmsp_gym.vulkan import configure_vulkan

configure_vulkan()

from tmsp_gym import known_warnings  # noqa: E402

known_warnings.install()

from tmsp_gym import envs  # noqa: E402  (registers TMSPPick-v1, TMSPPlace-v1, TMSPPush-v1)
from tmsp_gym.batched_filter import TMSPBatchedSafetyFilter  # noqa: E402
from tmsp_gym.filter import TMSPSafetyFilter  # noqa: E402
from tmsp_gym.filter_core import FilterConfig  # noqa: E402
from tmsp_gym.flatten import FlattenChunkActions  # noqa: E402
from tmsp_gym.make import make_env  # noqa: E402
from tmsp_gym.policy import Chunk, ChunkPolicy, PolicyFactory, load_policy_factory  # noqa: E402
from tmsp_gym.protocol import SuccessPredictor  # noqa: E402

__all__ = ["envs", "make_env", "configure_vulkan", "TMSPSafetyFilter", "TMSPBatchedSafetyFilter", "FilterConfig",
           "SuccessPredictor", "FlattenChunkActions", "Chunk", "ChunkPolicy", "PolicyFactory", "load_policy_factory"]
