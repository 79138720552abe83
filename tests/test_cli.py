"""tmsp.cli: the help formatter, the error wrapper, output folders, options from a config dataclass
(no torch)."""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from tmsp.cli import (
    EXIT_BAD_INPUT,
    KNOWN_ERRORS,
    HelpFormatter,
    add_config_options,
    config_from_args,
    field_comments,
    make_parser,
    prepare_outputs,
    require_files,
    run_main,
)
from tmsp.config import ModelConfig, TrainConfig


@dataclass
class Toy:
    """A config with one field of each kind the options support."""

    out: str  # where to write
    seed: int = 0  # the seed
    # Share of the scenes, in % of all,
    # over two lines.
    rate: float = 0.5
    limit: int | None = None  # no limit when None
    steps: int | None = 10
    env_ids: tuple[str, ...] = ("a", "b")
    size: tuple[int, int] = (4, 5)
    render: bool = True  # draw frames
    mode: Literal["reject", "replan"] = "reject"

    split: str = field(default="val", metadata={"help": "the split", "choices": ("val", "test")})  # not this
    folder: Path = Path("runs")
    tags: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")


@dataclass
class BiggerToy(Toy):
    extra: int = 1  # one more


@dataclass
class Nested:
    model: Toy
    items: list[int] = field(default_factory=list)
    name: str = "n"


def toy_parser(config=Toy, **kwargs) -> argparse.ArgumentParser:
    p = make_parser(None)
    add_config_options(p, config, **kwargs)
    return p


def help_text(**options) -> str:
    p = make_parser("Title.\n\n    example --keep   this   layout\n")
    for name, kwargs in options.items():
        p.add_argument(f"--{name}", **kwargs)
    return p.format_help()


def test_defaults_are_shown_and_the_description_kept_as_written():
    text = help_text(seed=dict(type=int, default=3, help="the seed"), ids=dict(nargs="+", default=["a", "b"], help="ids"))
    assert "the seed (default: 3)" in text
    assert "ids (default: a b)" in text  # as typed, not ['a', 'b']
    assert "    example --keep   this   layout" in text
    assert isinstance(make_parser(None).formatter_class(prog="x"), HelpFormatter)


def test_no_default_shown_for_flags_none_or_a_help_that_names_it():
    text = help_text(
        out=dict(required=True, help="output folder"),
        ckpt=dict(default=None, help="checkpoint (default: the shipped one)"),
        fast=dict(action="store_true", help="go fast"),
        rate=dict(type=float, default=0.5, help="rate, %(default)s unless set"),
    )
    assert "default: None" not in text and "default: False" not in text
    assert text.count("default") == 1 and "rate, 0.5 unless set" in text  # once: the ckpt help's own


def test_verbose_flag():
    assert make_parser(None).parse_args(["-v"]).verbose and not make_parser(None).parse_args([]).verbose


@pytest.mark.parametrize("error", [FileNotFoundError("x.json not found"), ValueError("threshold must be in (0, 1), got 2")])
def test_known_errors_are_one_line_and_status_2(capsys, error):
    def main(argv):
        raise error

    assert run_main(main, []) == EXIT_BAD_INPUT
    assert capsys.readouterr().err == f"error: {error}\n"


def test_other_errors_keep_their_traceback_and_status_passes_through():
    def broken(argv):
        raise KeyError("a bug")

    assert not isinstance(KeyError(), KNOWN_ERRORS)
    with pytest.raises(KeyError):
        run_main(broken, [])
    assert run_main(lambda argv: 1, []) == 1 and run_main(lambda argv: 0, []) == 0


def test_verbose_logs_the_traceback_of_a_known_error(caplog):
    def main(argv):
        raise FileNotFoundError("nope")

    with caplog.at_level(logging.INFO, logger="tmsp.cli"):
        run_main(main, [])
    assert caplog.records[0].exc_info[0] is FileNotFoundError


def test_prepare_outputs_makes_parent_folders(tmp_path):
    prepare_outputs(tmp_path / "a" / "b" / "x.json", None, tmp_path / "c.png")
    assert (tmp_path / "a" / "b").is_dir() and not (tmp_path / "a" / "b" / "x.json").exists()


def test_require_files_names_the_missing_one_and_how_to_make_it(tmp_path):
    (tmp_path / "a.npz").write_bytes(b"")
    require_files([tmp_path / "a.npz"], "scene file", "unused")
    with pytest.raises(FileNotFoundError, match=r"scene file .*b.npz not found \(run the collector\)"):
        require_files([tmp_path / "a.npz", tmp_path / "b.npz"], "scene file", "run the collector")
    repo = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, "scripts/eval_locator.py", "--locator", str(tmp_path), "--scenes",
                           str(tmp_path / "b.npz")], cwd=repo, capture_output=True, text=True, stdin=subprocess.DEVNULL)
    assert done.returncode == EXIT_BAD_INPUT and "b.npz not found (write it with scripts/collect_grounding.py)" in done.stderr


def test_importing_tmsp_cli_does_not_import_torch():
    code = "import sys, tmsp.cli, tmsp.storage, tmsp.config; print(sorted({'torch', 'mani_skill'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stderr


def test_tmsp_names_still_import_from_the_package():
    import tmsp

    assert tmsp.TMSPDataset.__module__ == "tmsp.data" and set(tmsp.__all__) <= set(dir(tmsp))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        tmsp.nope  # noqa: B018


def test_config_options_default_to_the_fields_defaults():
    assert config_from_args(Toy, toy_parser().parse_args(["--out", "x"])) == Toy(out="x")
    assert config_from_args(TrainConfig, toy_parser(TrainConfig, skip=("model",)).parse_args(["--data", "d", "--out", "o"]),
                            model=ModelConfig()) == TrainConfig(data="d", out="o")
    assert config_from_args(ModelConfig, toy_parser(ModelConfig).parse_args([])) == ModelConfig()


def test_config_options_parse_every_kind_of_field():
    args = toy_parser().parse_args([
        "--out", "x", "--seed", "3", "--rate", "0.25", "--limit", "7", "--steps", "None", "--env-ids", "c", "d", "e",
        "--size", "1", "2", "--no-render", "--mode", "replan", "--split", "test", "--folder", "a/b", "--tags", "t",
    ])
    config = config_from_args(Toy, args)
    assert config == Toy(out="x", seed=3, rate=0.25, limit=7, steps=None, env_ids=("c", "d", "e"), size=(1, 2),
                         render=False, mode="replan", split="test", folder=Path("a/b"), tags=("t",))
    assert type(config.env_ids) is tuple and type(config.size) is tuple and isinstance(config.folder, Path)
    assert config_from_args(Toy, toy_parser().parse_args(["--out", "x", "--render"])).render is True


def test_config_options_help_is_the_metadata_or_the_comment_with_the_default():
    text = " ".join(toy_parser(BiggerToy).format_help().split())  # one line: wrapping aside
    assert "--out OUT where to write" in text and "(default: None)" not in text
    assert "--seed SEED the seed (default: 0)" in text
    assert "Share of the scenes, in % of all, over two lines. (default: 0.5)" in text  # lines above, % kept
    assert "--limit LIMIT no limit when None" in text and "--steps STEPS (default: 10)" in text
    assert "--env-ids ENV_IDS [ENV_IDS ...] (default: a b)" in text and "--size SIZE SIZE (default: 4 5)" in text
    assert "--render, --no-render draw frames (default: True)" in text
    assert "--mode {reject,replan} (default: reject)" in text
    assert "--split {val,test} the split (default: val)" in text and "not this" not in text
    assert "--tags TAGS [TAGS ...] --" in text  # an empty default shows none
    assert "--extra EXTRA one more (default: 1)" in text and "BiggerToy:" in text
    assert field_comments(Toy)["mode"] == "" and field_comments(BiggerToy)["seed"] == "the seed"


@pytest.mark.parametrize("args, message", [
    (["--out", "x", "--seed", "one"], "argument --seed: invalid int value: 'one'"),
    (["--out", "x", "--limit", "many"], "argument --limit: invalid int value: 'many'"),
    (["--out", "x", "--mode", "skip"], "argument --mode: invalid choice: 'skip'"),
    (["--out", "x", "--size", "1"], "argument --size: expected 2 arguments"),
    ([], "the following arguments are required: --out"),
])
def test_bad_config_options_are_argparse_errors(capsys, args, message):
    with pytest.raises(SystemExit) as exit_:
        toy_parser().parse_args(args)
    assert exit_.value.code == EXIT_BAD_INPUT and message in capsys.readouterr().err


def test_a_value_the_config_refuses_is_one_error_line_and_status_2(capsys):
    def main(argv):
        a = toy_parser().parse_args(argv)
        assert a.verbose  # -v beside the config's options
        config_from_args(Toy, a)
        return 0

    assert run_main(main, ["-v", "--out", "x", "--seed", "-1"]) == EXIT_BAD_INPUT
    assert capsys.readouterr().err == "error: seed must be >= 0, got -1\n"


def test_skipped_fields_come_from_the_caller_or_their_default():
    p = toy_parser(skip=("seed", "render"))
    assert "--seed" not in p.format_help() and "--render" not in p.format_help()
    config = config_from_args(Toy, p.parse_args(["--out", "x"]), seed=4)
    assert (config.seed, config.render) == (4, True)


def test_a_field_with_no_option_type_must_be_skipped():
    with pytest.raises(TypeError, match=r"Nested.model: no option for"):
        toy_parser(Nested)
    with pytest.raises(TypeError, match=r"Nested.items: no option for"):
        toy_parser(Nested, skip=("model",))
    p = toy_parser(Nested, skip=("model", "items"))
    assert config_from_args(Nested, p.parse_args([]), model=Toy(out="x")) == Nested(model=Toy(out="x"))
    with pytest.raises(TypeError, match="needs a dataclass"):
        toy_parser(dict)


@dataclass
class Renamed:
    num_threads: int = field(default=2, metadata={"flag": "threads"})  # torch threads
    checkpoint: str | None = field(default=None, metadata={"metavar": "DIR"})  # where the weights are
    policies: tuple[str, ...] = ("a", "b")  # proposing policies
    d_model: int = 64  # token width
    use_image: bool = True  # read the frame


def test_a_flag_in_the_metadata_renames_the_option_not_the_field():
    p = toy_parser(Renamed)
    text = " ".join(p.format_help().split())
    assert "--threads THREADS torch threads (default: 2)" in text and "--num-threads" not in text
    assert "--checkpoint DIR where the weights are" in text
    assert config_from_args(Renamed, p.parse_args(["--threads", "5"])).num_threads == 5
    with pytest.raises(SystemExit):
        p.parse_args(["--num-threads", "5"])


def test_options_given_by_the_script_replace_the_generated_keywords(capsys):
    p = toy_parser(Renamed, options=dict(policies=dict(nargs="*", choices=("a", "b", "c"), help="the project's")))
    text = " ".join(p.format_help().split())
    assert "--policies [{a,b,c} ...] the project's (default: a b)" in text
    assert config_from_args(Renamed, p.parse_args(["--policies"])).policies == ()  # none: nargs="*"
    assert config_from_args(Renamed, p.parse_args(["--policies", "c"])).policies == ("c",)
    with pytest.raises(SystemExit):
        p.parse_args(["--policies", "d"])
    assert "invalid choice: 'd'" in capsys.readouterr().err
    with pytest.raises(TypeError, match=r"options names no field of Renamed: \['nope'\]"):
        toy_parser(Renamed, options=dict(nope=dict(help="x")))


def test_only_given_options_reach_the_namespace_and_the_help_keeps_the_defaults():
    p = make_parser(None)
    add_config_options(p, Toy, skip=("out",))
    add_config_options(p, Renamed, skip=("num_threads", "checkpoint", "policies"), only_given=True)
    text = " ".join(p.format_help().split())
    assert "--d-model D_MODEL token width (default: 64)" in text
    assert "--use-image, --no-use-image read the frame (default: True)" in text
    a = p.parse_args(["--seed", "1", "--no-use-image"])
    assert not hasattr(a, "d_model") and a.use_image is False and a.seed == 1
    assert config_from_args(Renamed, a, d_model=8) == Renamed(d_model=8, use_image=False)  # the rest: defaults


def test_library_code_never_prints_nor_configures_logging():
    """Only scripts talk to the user: no ``print(...)``, ``logging.basicConfig(...)`` or root-logger
    set-up in tmsp, tmsp_gym or agents, except the scripts' own helper ``tmsp.cli.setup_logging``."""
    import ast

    root = Path(__file__).resolve().parents[1]
    found = []
    for path in sorted(p for package in ("tmsp", "tmsp_gym", "agents") for p in (root / package).rglob("*.py")):
        tree = ast.parse(path.read_text())
        allowed = {id(n) for f in ast.walk(tree) if isinstance(f, ast.FunctionDef) and f.name == "setup_logging"
                   and path.name == "cli.py" for n in ast.walk(f)}
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and id(node) not in allowed:
                func = node.func
                name = func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else ""
                if name in ("print", "basicConfig") or (name == "getLogger" and not node.args):
                    found.append(f"{path.relative_to(root)}:{node.lineno} {name}")
    assert found == []


def test_make_test_runs_ruff_over_every_package_and_mypy_before_pytest():
    recipe = Path(__file__).resolve().parents[1].joinpath("Makefile").read_text().split("\ntest:", 1)[1].split("\n\n")[0]
    lines = [line.strip() for line in recipe.splitlines()[1:]]
    assert lines[:2] == ["$(PY) -m ruff check tmsp tmsp_gym agents scripts tests", "$(PY) -m mypy"]
    assert lines[2] == "$(PY) -m compileall -q tmsp tmsp_gym agents scripts tests > /dev/null"
    assert lines[3].startswith("$(PY) -m pytest")
    import tomllib

    mypy = tomllib.loads(Path(__file__).resolve().parents[1].joinpath("pyproject.toml").read_text())["tool"]["mypy"]
    assert mypy["files"] == ["tmsp", "tmsp_gym", "agents", "scripts"]
