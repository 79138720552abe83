"""Messages from ManiSkill/SAPIEN that are harmless in this project, and why; quietened in one place.

``tmsp_gym`` installs these filters on import. Each one matches a single known message exactly;
anything else ManiSkill, SAPIEN or Python warns about is left alone. What a filtered message meant is
logged once at INFO (shown by the scripts' ``--verbose``).

Known messages:

* ManiSkill's logger, on a machine without CUDA when an env is made without a render backend (a
  plain ``gym.make("TMSPPick-v1")``; ``tmsp_gym.make_env`` asks for ``sapien_cpu`` and never sees it):
  ``Requested to use render device "sapien_cuda", but CUDA device was not found. Falling back to "cpu"
  device. Rendering might be disabled.`` The fallback is SAPIEN's CPU renderer, the backend this
  project runs everywhere, and with a Vulkan driver configured (``tmsp_gym.vulkan``) rendering works;
  "might be disabled" is not true then. Without a driver the message is kept.
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger(__name__)

CUDA_RENDER_FALLBACK = "but CUDA device was not found. Falling back to \"cpu\" device. Rendering might be disabled."


class _KnownManiSkillMessages(logging.Filter):
    """Drops the known harmless records of ManiSkill's logger; explains each kind once."""

    def __init__(self) -> None:
        super().__init__()
        self.explained: set[str] = set()

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if CUDA_RENDER_FALLBACK in message and os.environ.get("VK_ICD_FILENAMES"):
            if "cuda_fallback" not in self.explained:
                self.explained.add("cuda_fallback")
                log.info("no CUDA device: ManiSkill renders with sapien_cpu (as tmsp_gym.make_env does) through "
                         "the Vulkan driver %s; its warning that rendering might be disabled does not apply",
                         os.environ["VK_ICD_FILENAMES"])
            return False
        return True


_FILTER = _KnownManiSkillMessages()


def install() -> None:
    """Attach the filter to ManiSkill's logger (idempotent)."""
    from mani_skill.utils.logging_utils import logger as mani_skill_logger

    if _FILTER not in mani_skill_logger.filters:
        mani_skill_logger.addFilter(_FILTER)
