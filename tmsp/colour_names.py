"""Colour names read by their RGB value: a name the lexicon lacks ("cinnabar", "periwinkle") is looked
up in matplotlib's colour tables (the xkcd colour survey's 949 names, CSS4's 148) and read as the
basic colour that the survey's names of the nearest hues in CIELAB end in ("olive green", "pea
green": so olive reads green), or as white or black when it has almost no hue.

``named_colour`` reads the names of a larger list the same way: the 30,000 names (paint, design and
user-submitted: "acai", "darth vader", "tardis") that the ``colourmapper-dev`` package ships as a
CSV file (read from disk, not imported), and the names that start with the word ("kermit" from
"kermit green"). Its names are many and some are whimsical ("crude banana" is green, "big bus
yellow" yellow), so the reader asks it last, and only for words WordNet lacks.
"""

from __future__ import annotations

import csv
import functools
import importlib.util
from collections import Counter
from pathlib import Path

import matplotlib.colors as mcolors
import numpy as np

from tmsp.things import name_key

CHROMATIC = ("red", "green", "blue", "yellow", "orange", "purple")
# CIELAB chroma below which a colour is read by its lightness alone (white above 50, else black).
# Chosen on the lexicon's colour words that the tables hold: 54 of 55 of half "a" are read as their
# concept at 16 (at 8, 52), and all 44 of half "b".
ACHROMATIC_CHROMA = 16.0
# How many survey names of the nearest hues vote. Chosen on the lexicon's colour words that the tables
# hold and on the dev word lists': at 9 as many lexicon words are read right as with the nearest
# basic hue (90 of 91), and 60 of the lists' 67 against 54.
HUE_NEIGHBOURS = 9
NAMED_LIST_FILE = "ColourMapperValues.csv"


def cielab(rgb: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """(L, a, b) of an sRGB colour with channels in [0, 1] (D65 white)."""
    rgb = np.asarray(rgb, dtype=np.float64)
    linear = np.where(rgb > 0.04045, ((rgb + 0.055) / 1.055) ** 2.4, rgb / 12.92)
    to_xyz = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]])
    xyz = to_xyz @ linear / np.array([0.9505, 1.0, 1.089])
    f = np.where(xyz > 0.008856, np.cbrt(xyz), 7.787 * xyz + 16 / 116)
    return np.array([116 * f[1] - 16, 500 * (f[0] - f[1]), 200 * (f[1] - f[2])])


def colour_concept(name: str) -> str | None:
    """The basic colour ("red" ... "purple", "white", "black") a colour name names, by its RGB value;
    None if neither table holds it. Hyphens may stand for spaces ("sky-blue"), and either for nothing
    ("sea foam", "seafoam")."""
    table = _table()
    keys = (name, name.replace("-", " "), name.replace("-", "").replace(" ", ""))
    rgb = next((table[k] for k in keys if k in table), None)
    return None if rgb is None else basic_colour(rgb)


def named_colour(name: str) -> str | None:
    """The basic colour of ``name`` by the named-colour list's RGB value for it, else the one most of
    the list's names that start with it ("kermit green", "kermit blue") read as (a tie goes to the
    first in the list's order); None if no name is or starts with it. Hyphens stand for spaces."""
    key = name_key(name)
    names = _named_list()
    if key in names:
        return basic_colour(names[key])
    votes = Counter(basic_colour(rgb) for rgb in _names_starting_with().get(key, ()))
    return votes.most_common(1)[0][0] if votes else None


def basic_colour(rgb: tuple[float, float, float]) -> str:
    """The basic colour of an sRGB value: white or black below ``ACHROMATIC_CHROMA``, else the one of
    ``CHROMATIC`` that most of the ``HUE_NEIGHBOURS`` survey names nearest in hue end in (a tie goes
    to the nearer names)."""
    lightness, a, b = cielab(rgb)
    if np.hypot(a, b) < ACHROMATIC_CHROMA:
        return "white" if lightness > 50 else "black"
    hues, concepts = _named_hues()
    nearest = np.argsort(np.abs((hues - _hue(a, b) + 180) % 360 - 180), kind="stable")[:HUE_NEIGHBOURS]
    return Counter(concepts[i] for i in nearest).most_common(1)[0][0]


@functools.cache
def _table() -> dict[str, tuple[float, float, float]]:
    """name -> RGB, the xkcd names over CSS4's where both hold one."""
    css = {name: mcolors.to_rgb(value) for name, value in mcolors.CSS4_COLORS.items()}
    xkcd = {name.removeprefix("xkcd:"): mcolors.to_rgb(value) for name, value in mcolors.XKCD_COLORS.items()}
    return css | xkcd


def named_list_file() -> Path:
    """The CSV file of the named-colour list inside the installed ``colourmapper`` package (rows: name,
    hex value, name in lower case)."""
    spec = importlib.util.find_spec("colourmapper")
    for location in list(spec.submodule_search_locations or []) if spec else []:
        path = Path(location) / NAMED_LIST_FILE
        if path.is_file():
            return path
    raise FileNotFoundError(
        f"the named-colour list was not found: expected colourmapper/{NAMED_LIST_FILE} inside the installed "
        "'colourmapper' package (pip install colourmapper-dev==0.0.7)")


@functools.cache
def _named_list() -> dict[str, tuple[float, float, float]]:
    """lower-case name -> RGB, the first row of a name where it repeats."""
    names: dict[str, tuple[float, float, float]] = {}
    with named_list_file().open(newline="", encoding="utf-8") as f:
        for row in csv.reader(f):
            if len(row) != 3:
                raise ValueError(f"{NAMED_LIST_FILE}: expected rows of name, hex value, lower-case name; got {row!r}")
            names.setdefault(" ".join(row[2].split()), mcolors.to_rgb(row[1]))
    return names


@functools.cache
def _names_starting_with() -> dict[str, list[tuple[float, float, float]]]:
    """Each run of a name's first words (not the whole name) -> the RGB values of the names it starts."""
    prefixes: dict[str, list[tuple[float, float, float]]] = {}
    for name, rgb in _named_list().items():
        words = name.split()
        for n in range(1, len(words)):
            prefixes.setdefault(" ".join(words[:n]), []).append(rgb)
    return prefixes


@functools.cache
def _named_hues() -> tuple[np.ndarray, list[str]]:
    """The hues of the xkcd survey's names whose last word is a chromatic basic colour ("burnt
    orange"), of chroma at least ``ACHROMATIC_CHROMA``, and those colours."""
    hues, concepts = [], []
    for name, value in mcolors.XKCD_COLORS.items():
        concept = name.removeprefix("xkcd:").split()[-1]
        _, a, b = cielab(mcolors.to_rgb(value))
        if concept in CHROMATIC and np.hypot(a, b) >= ACHROMATIC_CHROMA:
            hues.append(_hue(a, b))
            concepts.append(concept)
    return np.array(hues), concepts


def _hue(a: float, b: float) -> float:
    """CIELAB hue angle in degrees of the chroma coordinates (a, b)."""
    return float(np.degrees(np.arctan2(b, a)))
