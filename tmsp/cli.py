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

Options from a config dataclass, so its defaults and the comments on its fields live once:

    p = make_parser(__doc__)
    add_config_options(p, TrainConfig, skip=("model",))     # --data, --out, --extra-data, ...
    config = config_from_args(TrainConfig, p.parse_args(argv), model=ModelConfig())  # checked by it

Exit status: 0 done, 1 the work failed (an uncaught exception, or a check the script makes), 2 bad
arguments or inputs (argparse's status for a bad option; here also a missing path or a bad value),
130 interrupted (Ctrl-C).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import io
import logging
import sys
import textwrap
import tokenize
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130  # the shell's status for Ctrl-C (128 + SIGINT)
# Failures a user causes and can fix from the message alone: a path that is not there, a value the
# library refuses (its messages show the value). Anything else is a bug and keeps its traceback.
KNOWN_ERRORS: tuple[type[BaseException], ...] = (
    FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError, PermissionError, ValueError,
)

log = logging.getLogger(__name__)
ConfigT = TypeVar("ConfigT")
SCALARS = (int, float, str, Path)  # the field types an option converts with ``type=``


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Each option's default appended to its help; the description (the script's docstring, with its
    example commands) kept as written.

    Flags (``store_true``; a ``--flag/--no-flag`` pair does show its default), options whose default
    is None or empty (required ones, or "the shipped one" resolved later, which their help text
    describes) and a help that already names its default get no "(default: ...)"; a list default is
    shown as it would be typed (``a b c``).
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        flag = action.nargs == 0 and not isinstance(action, argparse.BooleanOptionalAction)
        empty = isinstance(action.default, (list, tuple)) and not action.default
        if action.default is None or empty or flag or action.help is None or "%(default)" in action.help \
                or "(default:" in action.help:
            return action.help
        if isinstance(action.default, (list, tuple)):
            return f"{action.help} (default: {shown_default(action.default)})"
        return super()._get_help_string(action)


def shown_default(value: Any) -> str:
    """A default as it would be typed (a list as ``a b c``), escaped for argparse's %-formatting."""
    shown = " ".join(str(v) for v in value) if isinstance(value, (list, tuple)) else str(value)
    return shown.replace("%", "%%")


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


# ----- options from a config dataclass -------------------------------------------------------------
def add_config_options(parser: argparse.ArgumentParser, config_class: type, skip: Sequence[str] = (),
                       title: str | None = None, options: Mapping[str, Mapping[str, Any]] | None = None,
                       only_given: bool = False) -> argparse._ArgumentGroup:
    """Add one option per field of the dataclass ``config_class``, in a group (``title``, default the
    class name): ``--field-name``, its default the field's (a field without one: a required option).

    Types: int, float, str, Path; ``X | None`` (the word ``None`` sets None); ``bool`` as
    ``--flag/--no-flag``; ``tuple[X, ...]`` as one or more values, ``tuple[X, X]`` as exactly two;
    ``Literal[...]`` or ``metadata={"choices": ...}`` as choices. The help is
    ``metadata={"help": ...}``, else the field's comment as tyro reads it (on its line, else the comment
    lines right above it). ``metadata={"flag": "threads"}`` names the option ``--threads`` (the value
    still lands in the field's name), ``metadata={"metavar": ...}`` its value. ``options`` maps a field
    to ``add_argument`` keywords that only the script knows (e.g. ``choices`` from a layer the config's
    package must not import, or ``nargs="*"``); they replace the generated ones. With ``only_given``
    the namespace holds only the options given on the command line (the help still shows the field
    defaults), so a script can lay them over values of its own (e.g. a model variant's). A field of
    another type raises TypeError unless it is in ``skip``.
    """
    if not dataclasses.is_dataclass(config_class):
        raise TypeError(f"add_config_options needs a dataclass, got {config_class!r}")
    hints = typing.get_type_hints(config_class)
    comments = field_comments(config_class)
    options = options or {}
    unknown = sorted(set(options) - {f.name for f in dataclasses.fields(config_class)})
    if unknown:
        raise TypeError(f"options names no field of {config_class.__name__}: {unknown}")
    group = parser.add_argument_group(title or config_class.__name__)
    for field in dataclasses.fields(config_class):
        if field.init and field.name not in skip:
            from_script = dict(options.get(field.name, {}))
            option = _option(field, hints[field.name], comments.get(field.name, ""), config_class.__name__)
            if only_given:
                option.update(_shown_in_help(option), default=argparse.SUPPRESS)
            flag = "--" + str(field.metadata.get("flag", field.name.replace("_", "-")))
            group.add_argument(flag, dest=field.name, **{**option, **from_script})
    return group


def config_from_args(config_class: Callable[..., ConfigT], namespace: argparse.Namespace, **values: Any) -> ConfigT:
    """``config_class(**values)``, each field not in ``values`` taken from the namespace attribute of
    its name (the options ``add_config_options`` added; a hand-written option for a skipped field needs
    another ``dest``, or its value is taken too), else left to its default. Lists of
    ``nargs`` options become tuples; ``__post_init__`` checks the values (a ValueError ends a script
    run by ``run_main`` with status 2)."""
    hints = typing.get_type_hints(config_class)
    for field in dataclasses.fields(config_class):  # type: ignore[arg-type]
        if field.init and field.name not in values and hasattr(namespace, field.name):
            value = getattr(namespace, field.name)
            is_tuple = typing.get_origin(_without_none(hints[field.name])[0]) is tuple
            values[field.name] = tuple(value) if is_tuple and isinstance(value, list) else value
    return config_class(**values)


def field_comments(config_class: type) -> dict[str, str]:
    """Each field's comment in the class source (and its dataclass bases'): the one on the field's
    lines, else the comment lines right above it, joined; {} where the source cannot be read."""
    comments: dict[str, str] = {}
    for cls in reversed(config_class.__mro__):
        if dataclasses.is_dataclass(cls):
            comments.update(_class_comments(cls))
    return comments


def _class_comments(cls: type) -> dict[str, str]:
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    lines = source.splitlines()
    tokens = tokenize.generate_tokens(io.StringIO(source).readline)
    by_line = {t.start[0]: t.string.lstrip("#").strip() for t in tokens if t.type == tokenize.COMMENT}
    own_line = {n for n in by_line if lines[n - 1].lstrip().startswith("#")}
    found = {}
    for node in typing.cast(ast.ClassDef, ast.parse(source).body[0]).body:
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            end = node.end_lineno or node.lineno
            trailing = [by_line[n] for n in range(node.lineno, end + 1) if n in by_line and n not in own_line]
            above: list[str] = []
            n = node.lineno - 1
            while n in own_line:
                above.insert(0, by_line[n])
                n -= 1
            found[node.target.id] = " ".join(trailing or above)
    return found


def _without_none(annotation: Any) -> tuple[Any, bool]:
    """(``X``, True) for ``X | None`` or ``Optional[X]``; (annotation, False) otherwise."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        rest = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(rest) == 1 and len(typing.get_args(annotation)) == 2:
            return rest[0], True
    return annotation, False


def _option(field: dataclasses.Field, annotation: Any, comment: str, owner: str) -> dict[str, Any]:
    """The ``add_argument`` keywords of one field."""
    option: dict[str, Any] = {"help": str(field.metadata.get("help", comment)).replace("%", "%%") or None}
    if field.default is not dataclasses.MISSING:
        option["default"] = field.default
    elif field.default_factory is not dataclasses.MISSING:
        option["default"] = field.default_factory()
    else:
        option["required"] = True
    if option["help"] is None and option.get("default") not in (None, ()):  # undocumented: the default alone
        option["help"] = f"(default: {shown_default(option['default'])})"
    if "metavar" in field.metadata or "flag" in field.metadata:  # a renamed option's value named after it
        option["metavar"] = field.metadata.get("metavar", str(field.metadata.get("flag")).upper().replace("-", "_"))
    kind, optional = _without_none(annotation)
    if kind is bool:
        return {**option, "action": argparse.BooleanOptionalAction}
    if typing.get_origin(kind) is tuple:
        items = typing.get_args(kind)
        if len(items) == 2 and items[1] is Ellipsis:
            option["nargs"], kind = "+", items[0]
        elif items and all(item == items[0] for item in items):
            option["nargs"], kind = len(items), items[0]
        else:
            raise TypeError(f"{owner}.{field.name}: no option for {annotation!r} (tuples of one type only)")
    choices = field.metadata.get("choices")
    if typing.get_origin(kind) is typing.Literal:
        choices = typing.get_args(kind)
        kind = type(choices[0])
    if kind not in SCALARS:
        raise TypeError(f"{owner}.{field.name}: no option for {annotation!r}; skip it and set it in the script")
    option["type"] = _none_or(kind) if optional else kind
    if choices is not None:
        option["choices"] = (*choices, None) if optional else tuple(choices)
    return option


def _shown_in_help(option: dict[str, Any]) -> dict[str, Any]:
    """``help`` with the default written in (which ``HelpFormatter`` cannot show for a suppressed one)."""
    help_, default = option.get("help"), option.get("default")
    if default in (None, ()) or (help_ and "(default:" in help_):
        return {}
    return {"help": f"{help_ or ''} (default: {shown_default(default)})".strip()}


def _none_or(convert: Callable[[str], Any]) -> Callable[[str], Any]:
    """``convert``, with the word ``None`` read as None (an optional field set back to None)."""
    def parse(text: str) -> Any:
        return None if text == "None" else convert(text)

    parse.__name__ = getattr(convert, "__name__", "value")  # argparse names it in "invalid int value"
    return parse
