"""tmsp.cli: the help formatter, the error wrapper, output folders (no subprocess, no torch)."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import pytest

from tmsp.cli import (
    EXIT_BAD_INPUT,
    KNOWN_ERRORS,
    HelpFormatter,
    make_parser,
    prepare_outputs,
    require_files,
    run_main,
)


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
