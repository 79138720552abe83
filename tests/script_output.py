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
