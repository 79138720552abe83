"""Colour names read by their RGB value (tmsp.colour_names)."""

from __future__ import annotations

import numpy as np
import pytest

import tmsp.colour_names as colour_names
from tmsp.colour_names import (
    ACHROMATIC_CHROMA,
    basic_colour,
    cielab,
    colour_concept,
    named_colour,
    thing_colour,
)


@pytest.mark.parametrize(("name", "concept"), [
    ("periwinkle", "blue"), ("maroon", "red"), ("charcoal", "black"), ("off-white", "white"),
    ("sky-blue", "blue"), ("skyblue", "blue"), ("sea foam", "green"), ("lemon", "yellow"),
    ("pumpkin", "orange"), ("lavender", "purple"),
])
def test_a_colour_name_is_read_as_its_basic_colour(name, concept):
    assert colour_concept(name) == concept


def test_a_hue_between_two_basic_colours_is_read_as_the_survey_names_it():
    # Olive and pea lie nearer to yellow's hue than to green's, but the survey calls their hues green
    # ("olive green", "pea green"); cyan lies nearer to green's, but its neighbours are blues.
    assert [colour_concept(n) for n in ("olive", "pea", "avocado", "cyan")] == ["green", "green", "green", "blue"]


@pytest.mark.parametrize("name", ["wooden", "zorblat", "", "small"])
def test_a_word_no_table_holds_is_not_read(name):
    assert colour_concept(name) is None


@pytest.mark.parametrize(("rgb", "concept"), [
    ((1.0, 0.0, 0.0), "red"), ((0.0, 0.6, 0.0), "green"), ((0.0, 0.0, 1.0), "blue"), ((1.0, 1.0, 0.0), "yellow"),
    ((1.0, 0.55, 0.0), "orange"), ((0.5, 0.0, 0.5), "purple"), ((0.9, 0.9, 0.9), "white"), ((0.1, 0.1, 0.1), "black"),
])
def test_basic_colour_of_an_rgb_value(rgb, concept):
    assert basic_colour(rgb) == concept


def test_a_colour_of_little_chroma_is_read_by_its_lightness():
    lab = cielab((0.6, 0.58, 0.55))
    assert np.hypot(lab[1], lab[2]) < ACHROMATIC_CHROMA
    assert basic_colour((0.6, 0.58, 0.55)) == "white"
    assert basic_colour((0.3, 0.29, 0.27)) == "black"


def test_cielab_of_the_white_point_and_of_black():
    np.testing.assert_allclose(cielab((1.0, 1.0, 1.0)), [100.0, 0.0, 0.0], atol=0.05)
    np.testing.assert_allclose(cielab((0.0, 0.0, 0.0)), [0.0, 0.0, 0.0], atol=1e-9)


@pytest.mark.parametrize(("name", "concept"), [
    ("acai", "purple"), ("darth vader", "black"), ("darth-vader", "black"), ("tardis", "blue"), ("icterine", "yellow"),
])
def test_a_name_of_the_named_colour_list_is_read_by_its_rgb_value(name, concept):
    assert colour_concept(name) is None  # not in the survey's or CSS's tables
    assert named_colour(name) == concept


def test_a_word_that_only_starts_names_of_the_list_is_read_as_they_are():
    assert named_colour("kermit") == "green"  # "kermit green"


def test_a_word_the_named_colour_list_lacks_is_not_read():
    assert named_colour("zorblat") is None


@pytest.mark.parametrize(("name", "concept"), [
    ("shrek", "green"), ("cookie monster", "blue"), ("cookie-monster", "blue"), ("Big Bird", "yellow"),
    ("hulk", "green"), ("the hulk", "green"), ("santa", "red"), ("casper", "white"), ("darth vader", "black"),
])
def test_a_thing_known_for_one_colour_is_read_as_it(name, concept):
    assert thing_colour(name) == concept


@pytest.mark.parametrize("name", ["zorblat", "wooden", "big", "rubber", "toy", "red", "tabby cat", ""])
def test_a_word_that_names_no_thing_of_one_colour_is_not_read_as_one(name):
    assert thing_colour(name) is None


def test_the_thing_list_names_each_thing_under_one_basic_colour():
    things = colour_names._thing_colours()
    assert len(things) > 1500
    assert set(things.values()) == set(colour_names.BASIC_COLOURS)


@pytest.mark.parametrize(("content", "message"), [
    ('{"format_version": 1, "colours": {"red": ["elmo"]}}', "must map each of"),
    ('{"format_version": 1, "colours": {"red": ["elmo"], "green": ["elmo"], "blue": [], "yellow": [], '
     '"orange": [], "purple": [], "white": [], "black": []}}', "'elmo' is listed under red and green"),
    ('{"format_version": 9, "colours": {}}', "format 9 is not supported"),
])
def test_a_thing_list_that_is_not_one_colour_per_thing_is_refused_naming_it(tmp_path, monkeypatch, content, message):
    path = tmp_path / "thing_colours.json"
    path.write_text(content)
    monkeypatch.setattr(colour_names, "THING_COLOURS_FILE", path)
    colour_names._thing_colours.cache_clear()
    try:
        with pytest.raises(ValueError, match=message):
            colour_names._thing_colours()
    finally:
        colour_names._thing_colours.cache_clear()
