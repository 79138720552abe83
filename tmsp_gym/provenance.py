"""What produced a result: package versions and the git commit, for every JSON the project writes."""

from __future__ import annotations

import platform
import subprocess
from importlib import metadata
from pathlib import Path

PACKAGES = ("torch", "numpy", "gymnasium", "mani-skill", "sapien", "stable-baselines3", "h5py")


def git_commit() -> str | None:
    """HEAD commit of the repository holding this package, or None outside git."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def package_versions() -> dict[str, str | None]:
    """Installed version of each tracked package (None if not installed)."""
    versions: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def provenance() -> dict:
    """Git commit, package versions and Python version, for result JSONs."""
    return dict(git_commit=git_commit(), packages=package_versions(), python=platform.python_version())
