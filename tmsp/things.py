"""Things known for one colour or one shape, read by what everybody calls them: "shrek" is green,
"santa" red, "casper" white; a "dice" is a cube, a "meatball" a ball, a "drainpipe" a cylinder.

Their colour is no RGB value a colour table holds, and their shape is seldom in a dictionary's
definition, so two lists ship beside this module: ``thing_colours.json`` (4,387 characters,
mascots, products, brands, teams, flags, foods, plants, animals, minerals, pigments, materials,
people, household and working things and words that evoke one colour, "moonless", each under one
of the eight basic colours) and ``thing_shapes.json`` (3,052 objects, containers, furniture, foods,
tools and parts, each under cube, ball or cylinder). Both were written for the project from
general knowledge, leaving out what people would name differently (a tabby cat, a rainbow; a pizza
box, an egg). The reader asks them first (``tmsp.vocabulary``).
"""

from __future__ import annotations

import functools
from pathlib import Path

from tmsp.checkpoint import read_versioned_json

THINGS_VERSION = 1
COLOURS_FILE = Path(__file__).with_name("thing_colours.json")
SHAPES_FILE = Path(__file__).with_name("thing_shapes.json")
COLOURS = ("red", "green", "blue", "yellow", "orange", "purple", "white", "black")
SHAPES = ("cube", "ball", "cylinder")


def thing_colour(name: str) -> str | None:
    """The basic colour of the thing ``name`` names, with or without a leading "the" ("the hulk",
    "hulk"); None if the list names no such thing. Hyphens stand for spaces."""
    return _things(COLOURS_FILE, "colours", COLOURS).get(name_key(name))


def thing_shape(name: str) -> str | None:
    """The shape (cube, ball or cylinder) of the thing ``name`` names; None if the list names none."""
    return _things(SHAPES_FILE, "shapes", SHAPES).get(name_key(name))


def name_key(name: str) -> str:
    """``name`` in lower case, hyphens read as spaces, one space between words."""
    return " ".join(name.replace("-", " ").lower().split())


@functools.cache
def _things(path: Path, field: str, classes: tuple[str, ...]) -> dict[str, str]:
    """thing name -> its class, from ``path``'s ``field`` (class -> names); each name also without
    a leading "the". A name listed under two classes is refused."""
    meta = read_versioned_json(path, THINGS_VERSION, f"thing {field}")
    lists = meta.get(field)
    if not isinstance(lists, dict) or set(lists) != set(classes) or not all(isinstance(v, list) for v in lists.values()):
        raise ValueError(f"{path}: {field!r} must map each of {list(classes)} to a list of names, "
                         f"got {sorted(lists) if isinstance(lists, dict) else type(lists).__name__}")
    things: dict[str, str] = {}
    for cls, names in lists.items():
        for name in names:
            if not isinstance(name, str) or not name.strip():
                raise ValueError(f"{path}: the names under {cls} must be non-empty strings, got {name!r}")
            key = name_key(name)
            for form in dict.fromkeys((key, key.removeprefix("the "))):
                if things.setdefault(form, cls) != cls:
                    raise ValueError(f"{path}: {name!r} is listed under {things[form]} and {cls}")
    return things
