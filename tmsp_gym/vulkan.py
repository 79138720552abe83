"""Find a software Vulkan driver, so SAPIEN can start without user set-up.

SAPIEN needs a Vulkan device even for state-only simulation. Debian 12's stock lavapipe lacks
``descriptorBindingPartiallyBound`` and is rejected; ``fetch_vulkan.sh`` (shipped in this package)
fetches a newer one. ``configure_vulkan`` points ``VK_ICD_FILENAMES`` at the first driver found:
the user's own setting, else the ``.vulkan/`` of a repository checkout (``make setup``), else the
per-user one of an installed package (``tmsp-setup-vulkan``, in ``$XDG_CACHE_HOME/tmsp-gym/vulkan``).
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Sequence
from importlib import resources
from pathlib import Path

ICD_FILE = "lvp_icd.json"
# Where `make setup` puts it; inside site-packages there is no such folder, so an install skips it.
CHECKOUT_DRIVER_DIR = Path(__file__).resolve().parent.parent / ".vulkan"
HOW_TO_GET_ONE = (
    "SAPIEN needs a Vulkan driver with descriptorBindingPartiallyBound (e.g. Mesa >= 24 lavapipe). "
    "Run `tmsp-setup-vulkan` (fetches one into $XDG_CACHE_HOME/tmsp-gym/vulkan), or `make setup` in a "
    "tmsp-gym repository checkout, or set VK_ICD_FILENAMES to a working ICD JSON file."
)


def user_driver_dir() -> Path:
    """The per-user driver folder: ``$XDG_CACHE_HOME/tmsp-gym/vulkan`` (``~/.cache`` when unset)."""
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "tmsp-gym" / "vulkan"


def driver_candidates() -> list[Path]:
    """ICD files looked for, in order: a repository checkout's, then the per-user one."""
    return [CHECKOUT_DRIVER_DIR / ICD_FILE, user_driver_dir() / ICD_FILE]


def configure_vulkan(candidates: Sequence[str | Path] | None = None) -> str | None:
    """Set ``VK_ICD_FILENAMES`` to the first existing file of ``candidates`` (default:
    ``driver_candidates()``) if the user has not set it.

    Returns the ICD file in use, or None when neither the user nor a candidate provides one.
    """
    if os.environ.get("VK_ICD_FILENAMES"):
        return os.environ["VK_ICD_FILENAMES"]
    for icd in map(Path, driver_candidates() if candidates is None else candidates):
        if icd.is_file():
            os.environ["VK_ICD_FILENAMES"] = str(icd)
            return str(icd)
    return None


def fetch_driver(dest: str | Path | None = None) -> int:
    """Run the shipped ``fetch_vulkan.sh`` into ``dest`` (default: ``user_driver_dir()``); its exit
    status (0 also when the driver is already there). It prints its own progress and errors."""
    folder = Path(dest) if dest is not None else user_driver_dir()
    with resources.as_file(resources.files("tmsp_gym") / "fetch_vulkan.sh") as script:
        return subprocess.run(["bash", str(script), str(folder)], stdin=subprocess.DEVNULL).returncode


def explain_vulkan_error(error: BaseException) -> RuntimeError:
    """Wrap SAPIEN's terse Vulkan failure in an error that says how to fix it."""
    return RuntimeError(f"{error}\n{HOW_TO_GET_ONE} (VK_ICD_FILENAMES={os.environ.get('VK_ICD_FILENAMES')!r})")
