"""Fetch the software Vulkan driver SAPIEN needs (Mesa lavapipe) for an installed tmsp-gym.

    tmsp-setup-vulkan                  # into $XDG_CACHE_HOME/tmsp-gym/vulkan (~/.cache when unset)
    python scripts/setup_vulkan.py --dest .vulkan

Debian 12 only: it downloads Mesa from bookworm-backports with apt-get, without touching the
system's apt sources, and names any system library the driver still needs. ``import tmsp_gym`` finds
the per-user folder by itself; a driver elsewhere is used through VK_ICD_FILENAMES. In a repository
checkout, ``make setup`` does the same into .vulkan/. Exit status: the fetch's (0 also when the
driver is already there).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from tmsp.cli import make_parser, run_main, setup_logging


def main(argv: Sequence[str] | None = None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--dest", default=None,
                   help="folder for the driver (default: $XDG_CACHE_HOME/tmsp-gym/vulkan, found by import tmsp_gym)")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    from tmsp_gym.vulkan import fetch_driver  # imports tmsp_gym: ManiSkill, seconds

    return fetch_driver(a.dest)


if __name__ == "__main__":
    sys.exit(run_main(main))
