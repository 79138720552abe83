"""The training vocabulary, the lexicon and the rewrite of words outside it (tmsp.vocabulary, tmsp.lexicon)."""

from __future__ import annotations

import json
import re
from collections import defaultdict
from types import SimpleNamespace

import numpy as np
import pytest

from tests.script_output import last_line
from tmsp.colour_names import colour_concept, named_colour
from tmsp.lexicon import LEXICON, entries, lexicon_part, root_colour
from tmsp.predictor import DEFAULT_CHECKPOINT
from tmsp.vocabulary import (
    VOCABULARY_FILE,
    Canonicalizer,
    defined_colour,
    read_vocabulary,
    tokenize,
    unlisted_colour,
    write_vocabulary,
)
from tmsp.vocabulary_eval import concept_spans, pools_of, reword, unseen_phrases
from tmsp_gym.instructions import instruction_vocabulary

KNOWN = instruction_vocabulary()


@pytest.fixture(scope="module")
def reader() -> Canonicalizer:
    return Canonicalizer(KNOWN)


@pytest.mark.parametrize("text", ["pick up the red cube", "Could you pick up the crimson block?",
                                  "push the orb towards the navy zone until it is inside"])
def test_an_instruction_of_known_words_comes_back_unchanged(reader, text):
    assert reader(text) is text


@pytest.mark.parametrize(("text", "read"), [
    ("hoist the cobalt canister", "pick up the blue cylinder"),
    ("deposit the vermilion brick atop the jade tile", "put the red cube onto the green square"),
    ("Scoop up the onyx marble.", "pick up the black ball."),
    ("propel the sky-blue globe into the amethyst patch", "push the blue ball into the purple square"),
    ("place the square block alongside the lime dowel", "place the square block next to the green cylinder"),
    ("please grab the ruby sphere", "please grab the red sphere"),  # "please" is neither known nor in the lexicon
    ("roll it to the zone", "push it to the zone"),
    # A lexicon verb is a verb only before its object: in a noun it is part of the noun.
    ("put the red toilet roll on the blue pad", "put the red cylinder on the blue pad"),
    ("push the cube to the drop site", "push the cube to the square"),
])
def test_unknown_lexicon_words_are_read_as_their_concepts(reader, text, read):
    assert reader(text) == read


@pytest.mark.parametrize(("text", "read"), [
    ("lift the sea-green canisters", "lift the green cylinder"),
    ("grab the cherry-toned orb", "grab the red orb"),
    ("push the bluey ball to the reddish tiles", "push the blue ball to the red square"),
    ("take the blood-red box", "take the red box"),
    ("lift the sky-ish cube", "lift the blue cube"),  # "sky": a colour of a colour table
    ("lift the wood-ish cube", "lift the cube"),  # "wood" names no colour: an unread modifier, dropped
])
def test_words_made_from_lexicon_words_are_read_as_their_concepts(reader, text, read):
    assert reader(text) == read


def test_a_phrase_is_read_whole(reader):
    assert reader("lift the toy block") == "lift the cube"  # "toy block": a phrase of the lexicon


@pytest.mark.parametrize(("text", "read"), [
    ("lift the wooden block", "lift the block"),  # a modifier before a noun: dropped
    ("could you pick up the gnarled oak-bark one?", "could you pick up the one?"),  # a run of them
    ("could you pick up the sea foam one?", "could you pick up the green one?"),  # a colour table's name
    ("grab the periwinkle cube", "grab the blue cube"),
    ("pick up the sky blue ball", "pick up the blue ball"),  # a shade of a known colour
    ("pick up the zzpale blue ball", "pick up the blue ball"),
    ("grab the red zorblat", "grab the red object"),  # the noun of the object
    ("push the ball to the red dais", "push the ball to the red square"),  # the noun of a destination
    ("put the cube next to the green gizmo", "put the cube next to the green object"),  # an object, not a place
    ("put the red cube blorp the yellow pad", "put the red cube onto the yellow pad"),  # a relation to a place
    ("put the red cube blorp the blue ball", "put the red cube next to the blue ball"),  # ... to an object
    ("place the cube blorp the blue zorblat", "place the cube onto the blue square"),  # both unknown: a place
    ("set the block down blorp the black sphere", "set the block down next to the black sphere"),
    ("place the cube cheek to cheek with the red ball", "place the cube next to the red ball"),  # across a "to"
    ("put the red cube blorp of zorp the yellow pad", "put the red cube onto the yellow pad"),  # ... an "of"
    ("move the cube to uplift the ball", "move the cube to uplift the ball"),  # after the object: no verb
    ("blorp to uplift the cube", "blorp to pick up the cube"),  # no object before it: the verb, not a relation
    ("please carefully pick up the cube", "please carefully pick up the cube"),  # in no slot: left
    ("lift the cube gently", "lift the cube gently"),
])
def test_words_outside_vocabulary_and_lexicon_are_read_by_where_they_stand(reader, text, read):
    assert reader(text) == read


@pytest.mark.parametrize(("text", "read"), [
    ("lift the snowy ball", "lift the white ball"),  # WordNet: "of the white color of snow"
    ("put the crow cube onto the cinnabar pad", "put the black cube onto the red pad"),  # "black birds ..."
    ("grab the bluish-green can", "grab the green can"),  # a compound of colour words: its head
    ("grab the viridescent cube", "grab the green cube"),  # not in WordNet: its Latin root
    ("take the xanthic ball", "take the yellow ball"),
    ("grab the prune orb", "grab the purple orb"),  # "dried plum": a lexicon colour word
    ("put the argent cube on the gules pad", "put the white cube on the red pad"),  # heraldic tinctures
    ("grab the acai cube", "grab the purple cube"),  # in none of those: the named-colour list
    ("lift the kermit ball", "lift the green ball"),  # which names "kermit green"
    ("could you pick up the cork bark one?", "could you pick up the yellow one?"),  # and "cork bark"
    ("lift the shrek block", "lift the green block"),  # a thing known for its colour
    ("lift the cream block", "lift the white block"),  # the things' list before the tables (whose hue is green)
    ("lift the taxi block", "lift the block"),  # no colour in its definitions: dropped
    ("lift the rubber block", "lift the block"),  # nor in a non-colour modifier's
    ("lift the snowlike block", "lift the white block"),  # "-like": read as the thing it is like
    ("lift the bluejean block", "lift the blue block"),  # a closed compound led by a basic colour
    ("lift the redundant block", "lift the block"),  # "undant" is no word
])
def test_a_colour_word_no_table_holds_is_read_from_its_definitions_or_its_root(reader, text, read):
    assert reader(text) == read


def test_a_modifier_or_material_wordnet_holds_is_not_read_from_the_named_colour_list():
    # The list has names that are or start with common modifiers ("big bus yellow", "rubber"). WordNet
    # knows them as adjectives, verbs or nouns of substances and artifacts.
    for word in ("big", "rubber", "wooden", "shiny", "fabric", "toy"):
        assert named_colour(word) is not None
        assert unlisted_colour(word) is None
    assert unlisted_colour("acai") == "purple"  # not in WordNet
    assert unlisted_colour("batman") == "black"  # only nouns there: a person
    assert unlisted_colour("guacamole") == "green"  # a food


@pytest.mark.parametrize(("found", "concept"), [
    (["a sauce", "of the white color of snow", "a red thing"], "white"),  # the first definition naming one
    (["small golden or orange-red fishes"], "red"),  # a compound's last part
    (["having a reddish tinge; blue later"], "red"),  # an ending of a basic colour word
    (["a plum-coloured sauce", "dried plum"], None),  # only basic colour words count here
    (["a dark purplish red"], "red"),  # the last of a run of colour words: its head
    (["Eurasian herb having small yellow flowers"], None),  # a part's colour
    (["shrub bearing white berries", "a black shrub"], "black"),
    (["black birds having a raucous call"], "black"),  # the thing's colour, before its parts
    (["a blue or green powder", "a green patina"], "green"),  # alternatives name no one colour
    (["yellow to red flowers"], None),
    (["a shade of green tinged with yellow"], "green"),
    ([], None),
])
def test_defined_colour_is_the_own_colour_of_the_first_definition_naming_one(monkeypatch, found, concept):
    monkeypatch.setattr("tmsp.vocabulary.definitions", lambda word, parts=(): found)
    assert defined_colour("anything") == concept


@pytest.mark.parametrize(("found", "concept"), [
    (["dried plum"], "purple"),
    (["thick spicy sauce made from tomatoes"], "red"),  # a plural
    (["flesh of a lobster", "any of several edible marine crustaceans"], None),  # the first definition only
    (["a shrub with dark glossy leaves"], None),  # "dark": in a definition, mostly not the colour
    (["low-growing plants having white or purple flowers"], None),  # a part's colour is not the thing's
    (["having a plum tinge"], "purple"),  # a marker that starts it describes the thing itself
])
def test_a_definition_is_read_through_the_readers_lexicon_colour_words(reader, monkeypatch, found, concept):
    monkeypatch.setattr("tmsp.vocabulary.definitions", lambda word, parts=(): found)
    assert reader._in_first_definition("anything", "colour") == concept


@pytest.mark.parametrize(("text", "read"), [
    ("grab the red meatball", "grab the red ball"),  # a thing of one shape
    ("grab the red foam dice", "grab the red cube"),  # its last word names one
    ("grab the red r2-d2", "grab the red cylinder"),  # a word with digits is one word
    ("lift the cylindrical solid", "lift the cylinder"),  # a shape adjective in the noun phrase
    ("grab the red bollard", "grab the red cylinder"),  # WordNet: "a strong post ..."
    ("pick up the blue silo", "pick up the blue cylinder"),  # "a cylindrical tower ..."
    ("take the white baton", "take the white cylinder"),  # "a thin tapered rod ..."
    ("grab the red item", "grab the red object"),  # "... that could be enumerated": no shape; "can" is not one
    ("lift the green keg", "lift the green cylinder"),  # a thing of one shape: asked before its definitions
])
def test_an_unknown_noun_is_read_from_its_shape_adjective_or_its_definition(reader, text, read):
    assert reader(text) == read


@pytest.mark.parametrize(("found", "concept"), [
    (["a set of data arranged in rows and columns"], None),  # "column": mostly not the shape in a definition
    (["a globular mass", "a box"], "ball"),
    (["the quantity contained in a keg", "a small cask or barrel"], None),  # the first definition only
    (["several drums"], "cylinder"),  # a plural
    ([], None),
])
def test_defined_shape_is_read_from_the_first_definition(reader, monkeypatch, found, concept):
    monkeypatch.setattr("tmsp.vocabulary.definitions", lambda word, parts=(): found)
    assert reader._in_first_definition("anything", "shape") == concept


@pytest.mark.parametrize(("text", "read"), [
    ("plunk the red cube onto the blue pad", "put the red cube onto the blue pad"),  # "set down with a noise"
    ("could you prod the ball to the zone", "could you push the ball to the zone"),  # "to push against gently"
    ("uplift the cube", "pick up the cube"),  # "lift up"
    ("jerk the red can", "pull the red can"),  # "pull, or move with a sudden movement"
    ("prod the red cube", "pick up the red cube"),  # a push needs a destination: read by the frame
    ("hold the red cube", "pick up the red cube"),  # its definitions name a place verb, and no destination follows
    ("zorp the red cube onto the pad", "put the red cube onto the pad"),  # not in WordNet: read by the frame
    ("bulldoze the red cube to the zone", "push the red cube to the zone"),  # its definitions name no lexicon verb
    ("prise out the red cube", "pick up the red cube"),  # not in WordNet: its particle, before its first word
    ("nose along the cube onto the pad", "push the cube onto the pad"),
    ("zorp in the cube", "pull the cube"),
    ("zorp along the red cube", "pick up the red cube"),  # a push needs a destination: read by the frame
    ("drop gently the cube on the pad", "put the cube on the pad"),  # its first word, a lexicon verb
    ("pluck free the can", "pick up the can"),  # not "pull", the first sense of "pluck" in WordNet
    ("zorp closer the red cube", "pull the red cube"),  # a particle of direction: towards the robot
    ("zorp skyward the ball", "pick up the ball"),
    ("zorp ahead the cube to the pad", "push the cube to the pad"),
    ("zorp overhead the ball", "pick up the ball"),
    ("send zorping the cube to the pad", "push the cube to the pad"),  # what is sent is set going: a push
    ("send the cube to the pad", "push the cube to the pad"),
    ("send zorping the cube", "pick up the cube"),  # a push needs a destination: read by the frame
    ("gingerly perch the cube onto the pad", "gingerly put the cube onto the pad"),  # an adverb, then the verb
    ("gingerly zorp the cube onto the pad", "put the cube onto the pad"),  # the rest read as nothing: the frame
])
def test_an_unknown_verb_is_read_from_its_definitions_where_its_concept_fits(reader, text, read):
    assert reader(text) == read


@pytest.mark.parametrize(("text", "read"), [
    ("zorp the red cube", "pick up the red cube"),  # no destination: a pick
    ("could you zorp the ball?", "could you pick up the ball?"),
    ("zorp the cube onto the blue pad", "put the cube onto the blue pad"),
    ("zorp the cube on top of the ball", "put the cube on top of the ball"),
    ("zorp the cube next to the ball", "put the cube next to the ball"),  # "to" of a next-to relation: a place
    ("zorp the cube close to the ball", "put the cube close to the ball"),
    ("zorp the cube to the red zone", "push the cube to the red zone"),  # to a region: a push
    ("zorp the cube over to the red zone", "push the cube over to the red zone"),
    ("zorp the cube into the red square", "push the cube into the red square"),
    ("zorp the cube toward me", "pull the cube toward me"),  # towards the speaker: a pull
    ("zorp the cube onto the red zone", "push the cube onto the red zone"),  # a region is slid into: a push
    ("zorp the cube onto the red square", "put the cube onto the red square"),  # a square names a pad too
    ("zorp the cube next to the ball by the zone", "put the cube next to the ball by the zone"),  # next to wins
    ("pick up the cube and zorp it onto the red pad", "pick up the cube and put it onto the red pad"),  # a second verb
])
def test_an_unread_verb_is_read_as_the_verb_its_frame_implies(reader, text, read):
    assert reader.read(text) == (read, ["zorp"])  # a default, so among the words it could not read


@pytest.mark.parametrize(("text", "read", "unread"), [
    ("zorp bo of the ball", "pick up the ball", ["zorp", "bo", "of"]),  # its "of" is the verb's
    ("zorp hold of the ball", "pick up the ball", []),  # read: "hold of" says a pick
    ("could you zorp bo of the ball?", "could you pick up the ball?", ["zorp", "bo", "of"]),
    ("pick up the ball zorp of the cube", "pick up the ball zorp of the cube", []),  # after an object's noun: no verb
])
def test_a_verb_phrase_that_ends_in_of_takes_the_of(reader, text, read, unread):
    assert reader.read(text) == (read, unread)


def test_a_place_read_from_definitions_does_not_fit_a_region(reader, monkeypatch):
    monkeypatch.setattr("tmsp.vocabulary.definitions", lambda word, parts=(): ["set down hard"])
    assert reader.read_verb("anything", True) == "put"
    assert reader.read_verb("anything", True, into_area=True) is None
    assert reader("zorp the cube onto the red zone") == "push the cube onto the red zone"  # the frame's push


@pytest.mark.parametrize(("found", "destination", "verb"), [
    (["move or cause to move with a jolt", "shove hard"], True, "push"),  # "move": any motion, passed over
    (["keep pulling"], False, "pull"),  # an inflection; a pull fits either frame
    (["lift up"], True, None),  # a pick with a destination does not fit
    (["make a noise", "be loud", "drag along"], True, None),  # the first two definitions only
    (["take hold of"], False, None),
    ([], False, None),  # a one-word verb WordNet lacks
])
def test_read_verb_takes_the_first_lexicon_verb_of_the_first_two_definitions(reader, monkeypatch, found,
                                                                              destination, verb):
    monkeypatch.setattr("tmsp.vocabulary.definitions", lambda word, parts=(): found)
    assert reader.read_verb("anything", destination) == verb


@pytest.mark.parametrize(("noun", "shape"), [
    ("giftbox", "cube"), ("eyeball", "ball"),  # WordNet lacks them, or names no shape in them
    ("pecan", None), ("toucan", None),  # "can" is mostly another word in compounds
    ("zorpbo", None),
])
def test_a_closed_compound_is_read_by_its_last_part(reader, noun, shape):
    assert reader._compound_shape(noun) == shape


@pytest.mark.parametrize(("word", "concept"), [
    ("viridescent", "green"), ("xanthic", "yellow"), ("nigrescent", "black"), ("leucous", "white"),
    ("xanth", None), ("xanthi", None),  # the root itself and one letter more are not words of it
    ("rubber", None), ("cyanide", "blue"),
    ("rubicund", "red"), ("verdant", "green"), ("sapphirine", "blue"), ("citrine", "yellow"),
    ("amethystine", "purple"), ("eburnine", "white"), ("tenebrific", "black"),
    ("verdict", None), ("citric", None), ("aureole", None),  # words of other roots, or too short
])
def test_root_colour_reads_a_latin_or_greek_colour_root(word, concept):
    assert root_colour(word) == concept


@pytest.mark.parametrize(("text", "unread"), [
    ("lift the wooden block", ["wooden"]),  # a modifier dropped
    ("could you pick up the gnarled oak-bark one?", ["gnarled", "oak-bark"]),
    ("grab the red zorblat and the wooden gizmo", ["zorblat", "wooden", "gizmo"]),  # nouns read as "object"
    ("push the ball to the red dais", []),  # a destination's noun is read as "square"
    ("please carefully pick up the cube", []),  # in no slot: passed as given
    ("lift the periwinkle cube", []),  # read by a colour table
    ("pick up the red cube", []),
])
def test_read_names_the_words_it_could_not_read(reader, text, unread):
    assert reader.read(text) == (reader(text), unread)


class FakeWordVectors:
    """Unit vectors: the words of ``table`` as given, every other word on an axis of its own."""

    def __init__(self, table: dict[str, list[float]]):
        self.table = {w: np.array(v, dtype=float) / np.linalg.norm(v) for w, v in table.items()}
        self.axes: dict[str, int] = {}
        self.calls: list[list[str]] = []

    def __call__(self, words: list[str]) -> np.ndarray:
        self.calls.append(list(words))
        out = np.zeros((len(words), 1024))
        for i, w in enumerate(words):
            if w in self.table:
                out[i, : len(self.table[w])] = self.table[w]
            else:
                out[i, 3 + self.axes.setdefault(w, len(self.axes))] = 1.0
        return out


def test_an_unknown_modifier_is_read_as_the_known_colour_word_its_vector_lies_near():
    from tmsp.vocabulary import COLOUR_MATCH

    near, far = COLOUR_MATCH + 0.05, COLOUR_MATCH - 0.05
    vectors = FakeWordVectors({"red": [1, 0, 0], "zzredish": [near, (1 - near**2) ** 0.5, 0],
                               "zzfar": [far, 0, (1 - far**2) ** 0.5]})
    reader = Canonicalizer(KNOWN, embed=vectors)
    assert reader("grab the zzredish cube") == "grab the red cube"
    assert reader("grab the zzfar cube") == "grab the cube"
    assert reader("lift the zzredish ball") == "lift the red ball"
    assert len(vectors.calls) == 3  # the colour words once, then each new modifier once
    assert Canonicalizer(KNOWN)("grab the zzredish cube") == "grab the cube"  # no vectors: dropped


def test_the_text_encoder_reads_a_colour_word_the_reader_was_not_given():
    from tmsp.encoders import TextEncoder

    without = {p: (c, k) for p, c, k in entries() if p not in ("vermillion", "wooden")}
    reader = Canonicalizer(KNOWN, without, embed=TextEncoder().embed_words)
    assert reader("lift the vermillion cylinder") == "lift the red cylinder"
    assert reader("lift the wooden cylinder") == "lift the cylinder"


def test_every_phrase_names_one_concept():
    concepts = defaultdict(set)
    for phrase, cls, concept in entries():
        concepts[phrase].add((cls, concept))
    assert {p: c for p, c in concepts.items() if len(c) > 1} == {}


def test_every_concept_has_words_on_both_halves_outside_the_training_vocabulary():
    for part in ("a", "b"):
        pools = pools_of(unseen_phrases(KNOWN, part))
        assert {cls: set(p) for cls, p in pools.items()} == {cls: set(c) for cls, c in LEXICON.items()}, part
    assert {lexicon_part(p) for p, _, _ in entries()} == {"a", "b"}


def test_colour_words_of_a_colour_table_are_read_by_it_as_their_concept():
    misread, checked = [], 0
    for concept, (_, words) in LEXICON["colour"].items():
        for word in words:
            read = colour_concept(word)
            checked += read is not None
            if read not in (None, concept):
                misread.append((word, concept, read))
    assert checked >= 90
    # A pale yellow in the xkcd table, nearest in hue to the survey's many yellowish greens.
    assert misread == [("ivory", "white", "green")]


def test_reword_replaces_only_the_words_of_its_class():
    pools = {"colour": {"red": ["vermilion"], "blue": ["cobalt"]}}
    rng = np.random.default_rng(0)
    assert reword("put the crimson cube on the navy pad", "colour", pools, rng) == "put the vermilion cube on the cobalt pad"
    assert reword("lift the ball", "colour", pools, rng) is None
    assert reword("lift the green ball", "colour", pools, rng) is None  # no held-out word for green
    assert concept_spans(tokenize("set the orb down on top of the mat")) == [
        (0, 1, "verb", "place"), (2, 1, "shape", "ball"), (4, 3, "place", "on"), (8, 1, "place", "area")]


def test_vocabulary_round_trip_and_errors(tmp_path):
    path = write_vocabulary(tmp_path, ["red", "cube", "red"])
    assert json.loads(path.read_text())["words"] == ["cube", "red"]
    assert read_vocabulary(tmp_path).known_words == {"cube", "red"}
    assert read_vocabulary(tmp_path / "nothing") is None
    path.write_text(json.dumps({"format_version": 1, "words": []}))
    with pytest.raises(ValueError, match="'words' must list the training vocabulary's words, got \\[\\]"):
        read_vocabulary(tmp_path)
    with pytest.raises(ValueError, match="known_words must be non-empty lower-case strings"):
        write_vocabulary(tmp_path, ["Red"])


def test_the_script_writes_the_instruction_vocabulary_and_says_so_last(tmp_path, capsys):
    from scripts.write_vocabulary import main
    from tmsp_gym.instructions import instruction_vocabulary

    assert main(["--checkpoint", str(tmp_path)]) == 0
    words = instruction_vocabulary()
    assert read_vocabulary(tmp_path).known_words == set(words)
    assert last_line(capsys.readouterr().out) == f"wrote {tmp_path / VOCABULARY_FILE}: {len(words)} words"


@pytest.mark.parametrize(("text", "message"), [
    ('{"format_version": 1, "words": "red"}', "{path}: 'words' must list the training vocabulary's words, got \"red\""),
    ('{"format_version": 1, "words": ["red", 3]}', "{path}: 'words' must list the training vocabulary's words, got [\"red\", 3]"),
    ('{"format_version": 1, "words": ["red", ""]}', "{path}: 'words' must list the training vocabulary's words, got [\"red\", \"\"]"),
    ('{"format_version": 1}', "{path}: 'words' must list the training vocabulary's words, got null"),
    ('{"format_version": 2, "words": ["red"]}', "{path}: vocabulary format 2 is not supported (this code reads <= 1)"),
    ('["red", "cube"]', "{path}: the vocabulary file must hold a JSON object, got list"),
    ("[" * 200_000 + "]" * 200_000, "{path} is not valid JSON (vocabulary): nested too deeply"),
])
def test_a_vocabulary_file_that_is_not_a_list_of_words_is_refused_naming_it(tmp_path, text, message):
    (tmp_path / VOCABULARY_FILE).write_text(text)
    with pytest.raises(ValueError) as error:
        read_vocabulary(tmp_path)
    assert str(error.value) == message.format(path=tmp_path / VOCABULARY_FILE)


def test_the_shipped_checkpoint_records_the_instruction_vocabulary():
    assert (DEFAULT_CHECKPOINT / VOCABULARY_FILE).is_file()
    assert read_vocabulary(DEFAULT_CHECKPOINT).known_words == KNOWN


class WordCheckingPredictor:
    """p 0.9 when the instruction, as its vocabulary reads it, has only known words; 0.1 otherwise."""

    needs_camera = reads_start_frames = False

    def __init__(self):
        self.vocabulary = None
        self.read: list[str] = []
        self.text_encoder = SimpleNamespace(embed_words=FakeWordVectors({}))

    def predict_proba(self, images, instructions, trajectories, cameras=None, start_images=None):
        texts = [self.vocabulary(t) if self.vocabulary else t for t in instructions]
        self.read += texts
        return np.array([0.9 if set(tokenize(t)) <= KNOWN else 0.1 for t in texts])


def test_heldout_scores_reword_with_one_half_and_read_with_the_other(tmp_path, monkeypatch):
    from tests.test_data import make_dataset
    from tmsp.data import TMSPDataset
    from tmsp.vocabulary_eval import heldout_scores

    # WordNet, the roots and the named-colour list read colour words no lexicon holds; off, a word the
    # reader's half lacks is dropped.
    monkeypatch.setattr("tmsp.vocabulary.definitions", lambda word, parts=(): [])
    monkeypatch.setattr("tmsp.vocabulary.root_colour", lambda word: None)
    monkeypatch.setattr("tmsp.vocabulary.named_colour", lambda word: None)
    make_dataset(tmp_path)
    ds = TMSPDataset(tmp_path, "train")
    for scene, text in zip(ds.scenes, ["pick up the crimson cube", "put the red ball on the navy pad",
                                       "lift the tube"]):
        scene.instruction = text
    predictor = WordCheckingPredictor()
    result = heldout_scores(predictor, ds, KNOWN, test_part="b", seed=3)
    read_held_out = predictor.read[12 + 8 : 12 + 16]  # after the own instructions and the colour's "as given"
    assert result["in_vocabulary"].tolist() == [0.9] * 12
    test_words = unseen_phrases(KNOWN, "b")
    colour = result["colour"]
    assert colour["samples"].tolist() == list(range(8))  # the third scene names no colour
    for text in colour["instructions"]:
        assert any(p in text for p, (cls, _) in test_words.items() if cls == "colour"), text
    assert colour["as_given"].tolist() == [0.1] * 8  # the new words are unknown to the model
    assert colour["read_whole_lexicon"].tolist() == [0.9] * 8  # the whole lexicon holds them
    # the held-out reader holds none of them: a new root word is dropped, unread
    colours = {w for p, cls, _ in entries() if cls == "colour" for w in tokenize(p)}
    assert any(not set(tokenize(t)) & colours for t in read_held_out), read_held_out
    assert predictor.vocabulary is None  # the predictor's own reading is put back
    for scene in ds.scenes:  # no colour named anywhere: an empty class indexes as integers still
        scene.instruction = "lift the tube"
    none = heldout_scores(predictor, ds, KNOWN, test_part="b", seed=3)["colour"]
    assert none["samples"].dtype == np.int64 and none["samples"].size == 0 and none["instructions"] == []


def test_heldout_scores_with_a_word_list_read_it_with_the_whole_lexicon(tmp_path):
    from tests.test_data import make_dataset
    from tmsp.data import TMSPDataset
    from tmsp.vocabulary_eval import heldout_scores

    make_dataset(tmp_path)
    ds = TMSPDataset(tmp_path, "train")
    for scene, text in zip(ds.scenes, ["pick up the crimson cube", "put the red ball on the navy pad", "lift the tube"]):
        scene.instruction = text
    words = {"colour": {"red": ["periwinkle-free-red"], "blue": ["zzblue"]}, "shape": {"cylinder": ["zzpipe"]}}
    result = heldout_scores(WordCheckingPredictor(), ds, KNOWN, test_words=words, seed=3)
    colour = result["colour"]
    assert colour["instructions"][:4] == ["pick up the periwinkle-free-red cube"] * 4
    assert colour["instructions"][4:] == ["put the periwinkle-free-red ball on the zzblue pad"] * 4
    assert set(colour) == {"samples", "instructions", "as_given", "read"}  # the whole lexicon is "read" itself
    assert colour["read"].tolist() == [0.9] * 8  # "-red" heads a compound; "zzblue" is dropped, "the pad" known
    assert result["shape"]["samples"].tolist() == [8, 9, 10, 11]  # only the tube has a shape of the list
    assert result["verb"]["samples"].size == 0


def _write(tmp_path, words) -> str:
    path = tmp_path / "words.json"
    path.write_text(json.dumps(words))
    return str(path)


def test_a_word_list_of_held_out_words_is_read(tmp_path):
    from tmsp.vocabulary_eval import read_test_words

    words = {"colour": {"red": ["cinnabar"]}, "place": {"next_to": ["to the left of"]}}
    assert read_test_words(_write(tmp_path, words), KNOWN) == words


@pytest.mark.parametrize(("words", "message"), [
    ([], re.escape("expected {class: {concept: [phrases]}}, got []")),
    ({"size": {"big": ["huge"]}}, re.escape("'size' must be one of ['colour', 'shape', 'verb', 'place']")),
    ({"colour": {"pink": ["rose"]}}, "'colour' must be one of .* mapping some of its concepts"),
    ({"colour": {"red": "cinnabar"}}, "colour/red must list phrases, got \"cinnabar\""),
    ({"colour": {"red": ["crimson"]}}, "colour/red phrase 'crimson' is not held out"),  # a lexicon phrase
    ({"shape": {"cube": ["red brick"]}}, "shape/cube phrase 'red brick' is not held out"),  # a training word
])
def test_a_word_list_that_is_not_held_out_is_refused(tmp_path, words, message):
    from tmsp.vocabulary_eval import read_test_words

    with pytest.raises(ValueError, match=message):
        read_test_words(_write(tmp_path, words), KNOWN)


def test_an_unknown_noun_is_read_as_the_known_shape_word_its_vector_lies_near():
    from tmsp.vocabulary import SHAPE_MATCH

    near, far = SHAPE_MATCH + 0.05, SHAPE_MATCH - 0.05
    vectors = FakeWordVectors({"ball": [1, 0, 0], "zzorb": [near, (1 - near**2) ** 0.5, 0],
                               "zzfar": [far, 0, (1 - far**2) ** 0.5]})
    reader = Canonicalizer(KNOWN, embed=vectors)
    assert reader("grab the red zzorb") == "grab the red ball"
    assert reader("grab the red zzfar") == "grab the red object"
    assert reader("push the cube to the red zzorb") == "push the cube to the red square"  # a destination
    assert Canonicalizer(KNOWN)("grab the red zzorb") == "grab the red object"  # no vectors: an object
