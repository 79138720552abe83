"""What a script printed last: every script ends a successful run with one summary line on stdout."""

from __future__ import annotations

import json
from typing import Any


def last_line(stdout: str) -> str:
    """The last non-blank line of ``stdout`` (a script's summary)."""
    lines = [line for line in stdout.splitlines() if line.strip()]
    assert lines, "nothing on stdout"
    return lines[-1]


def last_json(stdout: str) -> dict[str, Any]:
    """The last line of ``stdout``, a summary written as one JSON object."""
    line = last_line(stdout)
    assert line.startswith("{"), line
    return json.loads(line)


def main_output(script: str, argv: list[str], capsys) -> str:
    """What ``scripts/SCRIPT.py``'s main(argv) prints on stdout, run in this process (its imports are
    already paid), as the command line runs it (``tmsp.cli.run_main``); it must exit 0. A script's
    ``--threads`` sets torch's threads for the process: they are put back after."""
    import importlib

    import torch

    from tmsp.cli import run_main

    threads = torch.get_num_threads()
    capsys.readouterr()
    try:
        status = run_main(importlib.import_module(f"scripts.{script}").main, argv)
    finally:
        torch.set_num_threads(threads)
    out = capsys.readouterr()
    assert status == 0, out.err[-3000:]
    return out.out
