"""Colour names read by their RGB value (tmsp.colour_names)."""

from __future__ import annotations

import numpy as np
import pytest

from tmsp.colour_names import ACHROMATIC_CHROMA, basic_colour, cielab, colour_concept, named_colour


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
