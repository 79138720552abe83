"""scripts/eval_filter.py end to end with a tiny budget (real sim, shipped checkpoints)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.sim


def test_eval_filter_smoke(tmp_path):
    out, curve = tmp_path / "bench.json", tmp_path / "curve.png"
    cmd = [sys.executable, "scripts/eval_filter.py", "--env-ids", "TMSPPick-v1", "--policies", "noisy_expert", "bc",
           "--episodes", "2", "--budget", "2", "--max-proposals", "3", "--json", str(out), "--curve", str(curve),
           "--no-progress"]
    run = subprocess.run(cmd, capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=900)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "| task / policy | mode |" in run.stdout and "eval_filter:" in run.stdout
    result = json.loads(out.read_text())
    assert curve.stat().st_size > 1000
    for mode in ("reject", "replan"):
        vs = result["pooled"][mode]["vs_off"]
        assert set(vs) >= {"wasted_execution_reduction", "false_rejection_rate"}
    off = result["pooled"]["off"]["summary"]
    assert off["rejected"] == 0 and off["executed"] >= 4  # filter off: every proposal runs
    for cell in result["cells"].values():  # the same seeds in every mode
        seeds = {m: [e["seed"] for e in cell[m]["episodes"]] for m in ("off", "reject", "replan")}
        assert seeds["off"] == seeds["reject"] == seeds["replan"]
