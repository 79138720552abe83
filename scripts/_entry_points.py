"""The installed command lines (``[project.scripts]`` in pyproject.toml name ``tmsp_scripts._entry_points:X``).

Each attribute ``X`` is the command of ``scripts/X.py``: its ``main`` through ``tmsp.cli.run_main``, so
``tmsp-eval-filter`` exits as ``python scripts/eval_filter.py`` does (2 for a known error). The
attributes are made on access (PEP 562) from the scripts that exist, so pyproject.toml is the one list
of commands, and the script is imported only when its command runs (``--help`` stays as fast).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path

from tmsp.cli import run_main


def command(script: str) -> Callable[[], int]:
    """The console-script function of ``scripts/<script>.py``; AttributeError if there is none."""
    if script.startswith("_") or not (Path(__file__).parent / f"{script}.py").is_file():
        raise AttributeError(f"module {__name__!r} has no attribute {script!r} (no script {script}.py)")

    def run() -> int:
        return run_main(importlib.import_module(f"{__package__}.{script}").main)

    run.__name__ = run.__qualname__ = script
    return run


def __getattr__(name: str) -> Callable[[], int]:
    return command(name)
