"""Run ``SCRIPT --help`` for each script named, one after another in this one process, as
``python SCRIPT --help`` would (``__main__``, its folder first on ``sys.path``), and print a JSON
object: per script, its exit status, stdout and stderr (warnings included).

The scripts that import torch and ManiSkill pay those imports once here, not once per script.
"""

from __future__ import annotations

import contextlib
import io
import json
import runpy
import sys
from pathlib import Path


def help_of(script: str) -> dict:
    out, err = io.StringIO(), io.StringIO()
    argv, path = sys.argv, sys.path[:]
    sys.argv, sys.path[0] = [script, "--help"], str(Path(script).resolve().parent)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                runpy.run_path(script, run_name="__main__")
                code = 0
            except SystemExit as done:
                code = 0 if done.code is None else done.code
    finally:
        sys.argv, sys.path[:] = argv, path
    return dict(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())


if __name__ == "__main__":
    print(json.dumps({script: help_of(script) for script in sys.argv[1:]}))
