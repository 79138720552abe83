"""Find the software Vulkan driver the project fetched, so SAPIEN can start without user set-up.

SAPIEN needs a Vulkan device even for state-only simulation. Debian 12's stock lavapipe lacks
``descriptorBindingPartiallyBound`` and is rejected; ``tools/fetch_vulkan.sh`` fetches a newer one
into ``.vulkan/`` of the repository. This module points ``VK_ICD_FILENAMES`` at it when unset.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_ICD = REPO_ROOT / ".vulkan" / "lvp_icd.json"
HOW_TO_GET_ONE = (
    "SAPIEN needs a Vulkan driver with descriptorBindingPartiallyBound (e.g. Mesa >= 24 lavapipe). "
    "Run `make setup` (or `bash tools/fetch_vulkan.sh .vulkan`) in the tmsp-gym repository, "
    "or set VK_ICD_FILENAMES to a working ICD JSON file."
)


def configure_vulkan(icd_path: Path | None = None) -> str | None:
    """Set ``VK_ICD_FILENAMES`` to the project's driver if the user has not set it.

    Returns the ICD file in use, or None when neither the user nor the project provides one.
    """
    if os.environ.get("VK_ICD_FILENAMES"):
        return os.environ["VK_ICD_FILENAMES"]
    icd = Path(icd_path) if icd_path is not None else DEFAULT_ICD
    if not icd.is_file():
        return None
    os.environ["VK_ICD_FILENAMES"] = str(icd)
    return str(icd)


def explain_vulkan_error(error: BaseException) -> RuntimeError:
    """Wrap SAPIEN's terse Vulkan failure in an error that says how to fix it."""
    return RuntimeError(f"{error}\n{HOW_TO_GET_ONE} (VK_ICD_FILENAMES={os.environ.get('VK_ICD_FILENAMES')!r})")
