"""Every script's command line, as a user meets it: ``--help`` exits 0 and shows the defaults; known
failures (a missing folder, a nonexistent checkpoint, a bad value) end in one ``error:`` line on
stderr with exit status 2, never a traceback.

New scripts in scripts/ are covered by the glob. The scripts whose options take their defaults from
the packages' config dataclasses import ManiSkill for --help (seconds each on two cores): their
--help runs go one after another in one process.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import json
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from tmsp import cli

REPO = Path(__file__).resolve().parent.parent
SCRIPTS = sorted(p for p in (REPO / "scripts").glob("*.py") if not p.name.startswith("_"))
TIMEOUT_S = 120  # per process; far above what any takes, so only a hang fails on it
# Scripts whose --help must stay fast: their work imports torch or ManiSkill, their parser does not.
FAST_HELP = {
    "bench_collect.py", "bench_predictor.py", "calibrate_checkpoint.py", "dataset_report.py", "evaluate_tmsp.py",
    "results_figures.py", "results_table.py", "compare_evals.py",
}
HEAVY_MODULES = ("torch", "mani_skill", "sapien")


def run(args: list[str], importtime: bool = False) -> subprocess.CompletedProcess:
    cmd = [sys.executable, *(["-X", "importtime"] if importtime else []), *args]
    return subprocess.run(cmd, cwd=REPO, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=TIMEOUT_S)


def has_defaults(script: Path) -> bool:
    """Whether the script declares an option with a default other than None (then --help shows it),
    by hand or from a config dataclass (``add_config_options``; every converted config has one)."""
    for node in ast.walk(ast.parse(script.read_text())):
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "add_config_options":
            return True
        if isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "add_argument":
            for kw in node.keywords:
                if kw.arg == "default" and not (isinstance(kw.value, ast.Constant) and kw.value.value is None):
                    return True
    return False


@pytest.fixture(scope="module")
def help_runs() -> dict[str, subprocess.CompletedProcess]:
    """Each FAST_HELP script's --help in a process of its own (to see what it imports); the others'
    one after another in one process (tests/help_all.py), so torch and ManiSkill are imported once."""
    with ThreadPoolExecutor(max_workers=2) as pool:
        fast = [p for p in SCRIPTS if p.name in FAST_HELP]
        runs = dict(zip((p.name for p in fast), pool.map(lambda p: run([rel(p), "--help"], importtime=True), fast)))
    heavy = [p for p in SCRIPTS if p.name not in FAST_HELP]
    together = run([rel(REPO / "tests" / "help_all.py"), *map(rel, heavy)])
    assert together.returncode == 0 and not together.stderr, together.stderr[-2000:]
    for p, r in zip(heavy, json.loads(together.stdout).values()):
        runs[p.name] = subprocess.CompletedProcess([rel(p), "--help"], r["returncode"], r["stdout"], r["stderr"])
    return runs


def rel(path: Path) -> str:
    return str(path.relative_to(REPO))


def split_importtime(stderr: str) -> tuple[set[str], list[str]]:
    """(top-level packages imported, the other stderr lines) from a ``-X importtime`` run."""
    imported, other = set(), []
    for line in stderr.splitlines():
        if line.startswith("import time:"):
            imported.add(line.rsplit("|", 1)[-1].strip().split(".")[0])
        elif line.strip():
            other.append(line)
    return imported, other


def test_the_glob_finds_the_scripts():
    assert {"eval_filter.py", "collect_dataset.py", "results_table.py"} <= {p.name for p in SCRIPTS}


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_help_exits_0_and_shows_defaults(help_runs, script):
    r = help_runs[script.name]
    imported, stderr = split_importtime(r.stderr)
    assert r.returncode == 0, "\n".join(stderr)[-2000:]
    assert r.stdout.startswith("usage:") and not stderr, stderr  # no warnings on --help either
    if has_defaults(script):
        assert "default" in r.stdout
    if script.name in FAST_HELP:
        assert not imported & set(HEAVY_MODULES), f"--help imports {sorted(imported & set(HEAVY_MODULES))}"


def parser_of(script: Path, monkeypatch) -> argparse.ArgumentParser:
    """The parser ``script``'s main builds (through ``tmsp.cli.make_parser``, captured as it is made)."""
    module = importlib.import_module(f"scripts.{script.stem}")
    made = []

    def capture(*args, **kwargs):
        made.append(cli.make_parser(*args, **kwargs))
        return made[-1]

    assert getattr(module, "make_parser", None) is cli.make_parser, f"{script.name} must build its parser with tmsp.cli.make_parser"
    monkeypatch.setattr(module, "make_parser", capture)
    with pytest.raises(SystemExit):
        module.main(["--help"])
    return made[-1]


def shows_its_default(action: argparse.Action, help_text: str) -> bool:
    """Whether the formatted help names ``action``'s default, where it has one a user can type."""
    flag = action.nargs == 0 and not isinstance(action, argparse.BooleanOptionalAction)
    if action.default in (None, argparse.SUPPRESS) or flag or action.default in ((), []):
        return True
    if "default" in (action.help or ""):  # a help that describes its default itself (the shipped one, ...)
        return True
    shown = cli.shown_default(action.default).replace("%%", "%")
    return f"(default: {shown})" in help_text


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_help_names_the_default_of_every_option_that_has_one(script, monkeypatch, capsys):
    parser = parser_of(script, monkeypatch)
    capsys.readouterr()
    help_text = re.sub(r"-\s+", "-", " ".join(parser.format_help().split()))  # argparse wraps at spaces and hyphens
    assert [a.dest for a in parser._actions if not shows_its_default(a, help_text)] == []


def one_error_line(r: subprocess.CompletedProcess) -> str:
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    return lines[0]


def test_missing_runs_folder(tmp_path):
    line = one_error_line(run(["scripts/results_table.py", "--runs", str(tmp_path / "nope"), "--json", str(tmp_path / "t.json")]))
    assert "nope is not a folder" in line


def test_empty_runs_folder(tmp_path):
    line = one_error_line(run(["scripts/results_table.py", "--runs", str(tmp_path), "--json", str(tmp_path / "t.json")]))
    assert "results.json" in line and not (tmp_path / "t.json").exists()


def test_missing_dataset(tmp_path):
    line = one_error_line(run(["scripts/evaluate_tmsp.py", "--data", str(tmp_path / "nope"), "--json", str(tmp_path / "e.json")]))
    assert "manifest.json not found" in line and not (tmp_path / "e.json").exists()


def test_nonexistent_checkpoint(tmp_path):
    line = one_error_line(run(["scripts/calibrate_checkpoint.py", "--checkpoint", str(tmp_path / "ckpt"),
                               "--data", str(tmp_path / "data")]))
    assert "checkpoint file" in line and "ckpt" in line


def test_eval_json_that_is_not_json(tmp_path):
    (tmp_path / "eval.json").write_text("{")
    line = one_error_line(run(["scripts/results_figures.py", "--data", str(tmp_path), "--eval-json", str(tmp_path / "eval.json"),
                               "--out-dir", str(tmp_path / "figures")]))
    assert "eval.json is not valid JSON" in line


@pytest.mark.parametrize("args, message", [
    (["scripts/evaluate_tmsp.py"], "the following arguments are required: --data, --json"),
    (["scripts/results_table.py", "--runs", "r", "--json", "t.json", "--bogus"], "unrecognized arguments: --bogus"),
    (["scripts/bench_collect.py", "--json", "b.json", "--first-frame-repeats", "0"],
     "--scenes, --workers and --first-frame-repeats must be >= 1, got 24, [1, 2] and 0"),
])
def test_bad_arguments_are_argparse_errors(args, message):
    r = run(args)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.startswith("usage:") and r.stderr.strip().splitlines()[-1].endswith(f"error: {message}")


def test_train_table_usage():
    bad = subprocess.run(["bash", "scripts/train_table.sh", "data"], cwd=REPO, stdin=subprocess.DEVNULL,
                         capture_output=True, text=True, timeout=TIMEOUT_S)
    assert bad.returncode == 2 and bad.stderr.startswith("error: expected 4 or 5 arguments, got 1") and "usage:" in bad.stderr
    ok = subprocess.run(["bash", "scripts/train_table.sh", "--help"], cwd=REPO, stdin=subprocess.DEVNULL,
                        capture_output=True, text=True, timeout=TIMEOUT_S)
    assert ok.returncode == 0 and ok.stdout.startswith("usage:") and "default: 40" in ok.stdout


def test_train_table_checks_the_dataset_before_anything(tmp_path):
    runs = tmp_path / "runs"
    r = subprocess.run(["bash", "scripts/train_table.sh", str(tmp_path / "nope"), str(runs), "full", "0"], cwd=REPO,
                       stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=TIMEOUT_S)
    assert r.returncode == 2 and r.stderr.startswith("error: ") and "manifest.json not found" in r.stderr
    assert not runs.exists()


def train_tmsp_config(*args: str):
    from scripts.train_tmsp import build_parser, train_config

    p = build_parser()
    return train_config(p, p.parse_args(["--data", "d", "--out", "o", *args]))


def test_train_tmsp_options_build_the_config_the_flags_always_meant():
    from tmsp.config import ModelConfig, TrainConfig

    assert train_tmsp_config() == TrainConfig(data="d", out="o")  # every default is the dataclass's
    cfg = train_tmsp_config("--variant", "no_traj", "--seed", "2", "--epochs", "3", "--patience", "4", "--lr", "5e-4",
                            "--batch-size", "8", "--threads", "1", "--no-progress", "--no-resume", "--counterfactual",
                            "--extra-data", "e1", "e2", "--select-by", "auroc", "--set", "dropout=0", "--d-model", "32")
    assert cfg == TrainConfig(data="d", out="o", variant="no_traj", seed=2, epochs=3, patience=4, lr=5e-4, batch_size=8,
                              num_threads=1, progress=False, resume=False, counterfactual=True, extra_data=("e1", "e2"),
                              select_by="auroc", model=ModelConfig.for_variant("no_traj", dropout=0.0, d_model=32))
    assert train_tmsp_config("--variant", "no_traj", "--use-traj").model == ModelConfig()  # an option given wins


@pytest.mark.parametrize("args, message", [
    (["--init-from", "ckpt", "--dropout", "0.2"], "leave out --variant, --set and the model's options (given: ['dropout'])"),
    (["--init-from", "ckpt", "--set", "dropout=0"], "leave out --variant, --set and the model's options (given: [])"),
    (["--init-from", "ckpt", "--variant", "no_traj"], "leave out --variant, --set and the model's options (given: [])"),
    (["--variant", "grounded"], "argument --variant: invalid choice: 'grounded'"),
    (["--select-by", "f1"], "argument --select-by: invalid choice: 'f1'"),
])
def test_train_tmsp_refuses_options_before_any_work(args, message):
    r = run(["scripts/train_tmsp.py", "--data", "d", "--out", "o", *args])
    assert r.returncode == 2 and "Traceback" not in r.stderr and message in r.stderr.strip().splitlines()[-1], r.stderr
