"""Things known for one colour or one shape (tmsp.things)."""

from __future__ import annotations

import pytest

import tmsp.things as things
from tmsp.things import thing_colour, thing_shape


@pytest.mark.parametrize(("name", "colour"), [
    ("shrek", "green"), ("cookie monster", "blue"), ("cookie-monster", "blue"), ("Big Bird", "yellow"),
    ("hulk", "green"), ("the hulk", "green"), ("santa", "red"), ("casper", "white"), ("darth vader", "black"),
])
def test_a_thing_known_for_one_colour_is_read_as_it(name, colour):
    assert thing_colour(name) == colour


@pytest.mark.parametrize(("name", "shape"), [
    ("dice", "cube"), ("sugar cube", "cube"), ("meatball", "ball"), ("marble", "ball"), ("tin can", "cylinder"),
    ("candle", "cylinder"), ("r2-d2", "cylinder"), ("bb-8", "ball"),
])
def test_a_thing_of_one_shape_is_read_as_it(name, shape):
    assert thing_shape(name) == shape


@pytest.mark.parametrize("name", ["zorblat", "wooden", "big", "rubber", "toy", "red", "tabby cat", ""])
def test_a_word_that_names_no_thing_of_one_colour_is_not_read_as_one(name):
    assert thing_colour(name) is None


@pytest.mark.parametrize("name", ["zorblat", "cube", "ball", "cylinder", "egg", "pizza box", "coin", ""])
def test_a_shape_word_or_a_thing_of_another_shape_is_not_in_the_shape_list(name):
    assert thing_shape(name) is None


@pytest.mark.parametrize(("read", "classes", "least"), [
    (thing_colour, things.COLOURS, 1500), (thing_shape, things.SHAPES, 1200),
])
def test_the_shipped_lists_name_each_thing_under_one_class(read, classes, least):
    path, field = (things.COLOURS_FILE, "colours") if read is thing_colour else (things.SHAPES_FILE, "shapes")
    listed = things._things(path, field, classes)
    assert len(listed) >= least and set(listed.values()) == set(classes)


@pytest.mark.parametrize(("content", "message"), [
    ('{"format_version": 1, "colours": {"red": ["elmo"]}}', "must map each of"),
    ('{"format_version": 1, "colours": {"red": ["elmo"], "green": ["elmo"], "blue": [], "yellow": [], '
     '"orange": [], "purple": [], "white": [], "black": []}}', "'elmo' is listed under red and green"),
    ('{"format_version": 1, "colours": {"red": [""], "green": [], "blue": [], "yellow": [], '
     '"orange": [], "purple": [], "white": [], "black": []}}', "must be non-empty strings"),
    ('{"format_version": 9, "colours": {}}', "format 9 is not supported"),
    ("[1, 2", "is not valid JSON"),
])
def test_a_thing_list_that_is_not_one_class_per_thing_is_refused_naming_it(tmp_path, content, message):
    path = tmp_path / "thing_colours.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=message):
        things._things(path, "colours", things.COLOURS)
