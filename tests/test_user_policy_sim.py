"""A user's policy (tests/user_policy.py, not the project's) through the command lines with tiny
budgets: the benchmark and the collector run it from its "package.module:factory" spec and record it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.script_output import main_output
from tmsp.storage import read_shard

pytestmark = pytest.mark.sim
REPO = Path(__file__).resolve().parent.parent
SPEC = "tests.user_policy:make_policy"


def test_eval_filter_runs_a_user_policy_beside_a_project_one(tmp_path, capsys):
    out = tmp_path / "bench.json"
    main_output("eval_filter", ["--env-ids", "TMSPPick-v1", "--policies", "expert", "--policy", SPEC, "--episodes", "1",
                                "--budget", "1", "--max-proposals", "2", "--modes", "off", "reject", "--role", "dev",
                                "--blocks", "0", "--json", str(out), "--no-progress"], capsys)
    result = json.loads(out.read_text())
    assert result["config"]["policies"] == ["expert", SPEC]
    cell = result["cells"][f"TMSPPick-v1/{SPEC}"]
    off = cell["off"]["summary"]
    assert off["executed"] == 1 and off["rejected"] == 0  # filter off, budget 1: its one proposal ran
    assert len(cell["proposals"]["off"]["p"]) == 1 and 0.0 <= cell["proposals"]["off"]["p"][0] <= 1.0


def test_collect_dataset_collects_a_user_policys_candidates(tmp_path, capsys):
    out = tmp_path / "ds"
    main_output("collect_dataset", ["--out", str(out), "--scenes", "1", "--env-ids", "TMSPPick-v1",
                                    "--policy", SPEC, "--num-candidates", "2", "--no-progress"], capsys)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] and manifest["policy"] == SPEC and manifest["config"]["candidates"] == [SPEC, SPEC]
    (scene,) = [s for name in manifest["shards"] for s in read_shard(out / name)]
    # The sample's mode is the chunk's: asked first ("reach"), then again with feedback.
    assert [s.mode for s in scene.samples] == ["reach", "reach_again"]
    assert len(scene.samples[0].planned) == 12 and scene.samples[0].planned.shape == (12, 8)
    assert not (scene.samples[0].planned == scene.samples[1].planned).all()  # a new jitter per ask


def test_the_soak_runs_a_user_policy_and_records_its_spec(tmp_path):
    out = tmp_path / "soak.json"
    done = subprocess.run([sys.executable, "scripts/soak.py", "--policy", SPEC, "--decisions", "10", "--episodes", "1",
                           "--sample-every", "5", "--warmup", "5", "--no-progress", "--json", str(out)],
                          cwd=REPO, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=600)
    assert done.returncode in (0, 1), done.stderr[-3000:]  # 1: not flat, which 10 decisions cannot tell
    result = json.loads(out.read_text())
    assert result["config"]["policy"] == SPEC and result["decisions"][-1]["decisions"] == 10


@pytest.mark.parametrize("args, message", [
    (["scripts/eval_filter.py", "--policies", "--policy", "tests.user_policy"],
     "error: a policy factory is named 'package.module:factory', got 'tests.user_policy'"),
    (["scripts/collect_dataset.py", "--out", "unused", "--policy", "tests.user_policy:nope"],
     "error: policy factory 'tests.user_policy:nope': module 'tests.user_policy' has no attribute 'nope'; "
     "expected a callable (env, rng) -> ChunkPolicy"),
])
def test_a_bad_policy_spec_is_an_argparse_error(args, message, capsys):
    import importlib

    from tmsp.cli import run_main

    script = importlib.import_module(f"scripts.{Path(args[0]).stem}")
    with pytest.raises(SystemExit) as exit_:  # the parser's error, before any work
        run_main(script.main, args[1:])
    assert exit_.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].endswith(message)
