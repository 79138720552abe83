"""What every script in scripts/ shares: ``--help`` that lists each option's default, logging that is
quiet (WARNING) unless ``-v``, and known failures reported as one ``error:`` line with exit status 2.

For entry points only: a script's ``main`` calls these; library code never configures logging or
writes to the terminal. Importing this module is cheap (no torch), so ``--help`` stays fast.

    from tmsp.cli import make_parser, run_main, setup_logging

    def main(argv=None) -> int:
        p = make_parser(__doc__)
        p.add_argument("--data", required=True, help="dataset folder")
        a = p.parse_args(argv)
        setup_logging(a.verbose)
        ...
        print("one-line summary")
        return 0

    if __name__ == "__main__":
        sys.exit(run_main(main))

Exit status: 0 done, 1 the work failed (an uncaught exception, or a check the script makes), 2 bad
arguments or inputs (argparse's status for a bad option; here also a missing path or a bad value),
130 interrupted (Ctrl-C).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130  # the shell's status for Ctrl-C (128 + SIGINT)
# Failures a user causes and can fix from the message alone: a path that is not there, a value the
# library refuses (its messages show the value). Anything else is a bug and keeps its traceback.
KNOWN_ERRORS: tuple[type[BaseException], ...] = (
    FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError, PermissionError, ValueError,
)

log = logging.getLogger(__name__)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Each option's default appended to its help; the description (the script's docstring, with its
    example commands) kept as written.

    Flags (``store_true``) and options whose default is None (required ones, or "the shipped one"
    resolved later, which their help text describes) get no "(default: ...)"; a list default is
    shown as it would be typed (``a b c``).
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.nargs == 0 or action.help is None or "%(default)" in action.help:
            return action.help
        if isinstance(action.default, (list, tuple)):
            shown = " ".join(str(v) for v in action.default).replace("%", "%%")
            return f"{action.help} (default: {shown})"
        return super()._get_help_string(action)


def make_parser(description: str | None, **kwargs) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` with ``HelpFormatter`` and ``-v/--verbose``."""
    p = argparse.ArgumentParser(description=description, formatter_class=HelpFormatter, **kwargs)
    p.add_argument("-v", "--verbose", action="store_true",
                   help="log progress messages (INFO), and the traceback of a reported error")
    return p


def setup_logging(verbose: bool = False) -> None:
    """Root logging for a script run: WARNING and above, or INFO with ``--verbose``."""
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


def prepare_outputs(*paths: str | Path | None) -> None:
    """Create the folders the given output files go in, before the work rather than after it (an
    unwritable place fails in a second, not at the end of an hour). None entries are skipped."""
    for path in paths:
        if path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)


def require_files(paths: Sequence[str | Path], what: str, how: str) -> None:
    """Raise FileNotFoundError naming the first of ``paths`` that is not a file, ``what`` it is and
    ``how`` to make one; checked before the heavy imports, so a typo fails in a second."""
    for path in paths:
        if not Path(path).is_file():
            raise FileNotFoundError(f"{what} {path} not found ({how})")


def run_main(main: Callable[[Sequence[str] | None], int], argv: Sequence[str] | None = None) -> int:
    """``main(argv)``, with a known failure (``KNOWN_ERRORS``) turned into ``error: <message>`` on
    stderr and exit status 2 instead of a traceback (which ``--verbose`` logs as well)."""
    try:
        return main(argv)
    except KNOWN_ERRORS as error:
        log.info("traceback of the error reported below", exc_info=True)  # shown with --verbose only
        sys.stderr.write(f"error: {error}\n")
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        return EXIT_INTERRUPTED
