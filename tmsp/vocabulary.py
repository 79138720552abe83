"""Words the predictor never saw, read as the concepts it knows.

A checkpoint records its training vocabulary (``vocabulary.json``: every word of its training
instructions). ``Canonicalizer`` rewrites each word or phrase of an instruction that lies outside it
and that the lexicon (``tmsp.lexicon``) ties to a concept into that concept's canonical word. A word
outside both is read by where it stands: a modifier before a noun is read as a colour by the thing
it names where that is a thing known for one colour (``tmsp.things``: "shrek"), else by its RGB
value where a colour table names it (``tmsp.colour_names``), else as a heraldic tincture, else by
the colour its WordNet definitions name (``tmsp.wordnet``), else by a Latin or Greek colour root,
else, for a word WordNet lacks or knows only as a noun of no material, by a larger named-colour
list (``tmsp.colour_names.named_colour``), else by the basic colour a closed compound starts with
("bluejean"), else as the nearest known colour word by the text
encoder's word vectors, or dropped when none is near; a modifier of a known colour word ("sky
blue") is dropped; a lexicon verb is read as a verb only before its object; an unknown noun is read
as the shape of the thing it names (``tmsp.things``: "dice"), or the shape a shape adjective in it,
its first WordNet definition or its last part ("giftbox") names, else as the nearest known shape
word by those vectors, or "object" when none is near ("square" for a destination); an unknown
relation is told by the noun after it; an unknown verb (before its object, with the "of" of "avail
yourself of", or after "and" before "it") is read as a push where it starts with "send" ("send
tumbling"), else from its WordNet definitions where they name a lexicon verb, or from its particle
("dig out", "reel closer"), or past an adverb before it ("gingerly perch"), where that fits the
instruction (a pick has no destination, a place is not slid into a region), else as the verb the
instruction's frame implies (no destination: a pick; a region: a push). An instruction of training
words only comes back unchanged, so the predictor scores it exactly as before.
"""

from __future__ import annotations

import functools
import json
import re
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from tmsp.checkpoint import read_versioned_json
from tmsp.colour_names import colour_concept, named_colour
from tmsp.lexicon import LEXICON, SHAPE_ADJECTIVES, TINCTURES, canonical_word, entries, root_colour
from tmsp.storage import write_json_atomic
from tmsp.things import thing_colour, thing_shape
from tmsp.wordnet import ALL_PARTS, definitions, sense_kinds

VOCABULARY_FILE = "vocabulary.json"
VOCABULARY_VERSION = 1
MAX_PHRASE_WORDS = 4  # the longest lexicon phrase, in words
# Endings that make a colour word of a colour word ("cherry-toned", "bluish", "greeny") and of a noun its plural.
COLOUR_ENDINGS = ("-coloured", "-colored", "-colour", "-color", "-toned", "-tinted", "-hued", "-ish", "ish", "-like",
                  "like", "ey", "y")
PLURAL_ENDINGS = ("es", "s")
ARTICLES = ("the", "a", "an")
VERB_OBJECTS = (*ARTICLES, "it")  # what follows a verb in an instruction: its object
BASIC_COLOURS = {canonical_word("colour", c): c for c in LEXICON["colour"]}  # "red" -> "red", the words definitions use
# Lexicon words that definitions mostly use in another sense ("dark green leaves", "something that
# can be ...", "rows and columns").
AMBIGUOUS_IN_DEFINITIONS = ("dark", "can", "die", "column")
# Words after which a definition describes a part of the thing, whose colour is not the thing's.
PART_MARKERS = ("having", "bearing")
ALTERNATIVES = ("or", "to", "and")  # between two colour words: no one colour ("blue or green", "yellow to red")
# Lexicon verbs that WordNet's definitions use for any motion ("jolt": "move or cause to move with a
# sudden jerky motion"); on the dev lists they read pushes as places.
GENERIC_VERBS = ("move", "take", "carry", "bring", "drive", "draw")
# WordNet kinds of noun that name what an object is made of or is, not its colour ("rubber", "fabric").
NOT_COLOUR_KINDS = ("noun.substance", "noun.artifact")
VERB_DEFINITIONS_READ = 2  # on the dev lists' verbs: 39 of 91 read right and 5 wrong (first only: 27, 4)
VERB_ENDINGS = ("ing", "ed", "es", "s", "d")
# What the particle of a phrasal verb says it does to the object, where WordNet does not define the
# phrase: up and out of its place is a pick, towards the robot a pull, onwards a push.
PARTICLE_CONCEPTS: dict[str | tuple[str, ...], str] = {
    "up": "pick", "aloft": "pick", "high": "pick", "out": "pick", ("hold", "of"): "pick",
    "upward": "pick", "upwards": "pick", "skyward": "pick", "skywards": "pick", "airborne": "pick",
    "in": "pull", "back": "pull", "closer": "pull", "nearer": "pull", "inward": "pull", "inwards": "pull",
    "backward": "pull", "backwards": "pull", "rearward": "pull", "rearwards": "pull",
    "along": "push", "forward": "push", "onward": "push", "onwards": "push", "ahead": "push", "forwards": "push",
    "overhead": "pick"}
# Verbs whose phrase says what is done to the object whatever follows: what is sent is set going away
# ("send tumbling", "send across"); WordNet's "cause to go somewhere" reads as a place. On the dev
# lists all 11 phrases of "send" are pushes.
LEAD_VERB_CONCEPTS = {"send": "push", "sends": "push", "sent": "push"}
OBJECT_WORD = "object"  # the noun of a colour-only reference ("the red object")
OTHER_NOUNS = ("one", "object", "peg")  # nouns of the instructions that name no lexicon concept
DESTINATION_PREPOSITIONS = ("to", "into", "towards", "toward")
SPEAKER_WORDS = ("me", "myself", "us", "you", "yourself")  # a destination that is the speaker: a pull
# Destinations an object is slid into rather than set on: a push's ("shove the cube onto the zone"); a
# pad or a mat is a place's. "square" names both in the templates, so it tells neither.
PUSH_AREAS = ("region", "zone", "area")
# Cosine similarity of the text encoder's word vectors at which an unknown modifier is read as the
# nearest known colour word (below it, it is dropped). Chosen on the lexicon's half "a" read with half
# "b": of its 49 root colour words (none made from another by a rule) 8 came over it, 7 of them right,
# and none of 30 non-colour modifiers ("wooden", "small", ...).
COLOUR_MATCH = 0.6
# The same for an unknown noun and the known shape words (below it, the noun is read as "object").
# Chosen on half "a" read with half "b": of its 20 unknown shape nouns 3 came over it, all right (at
# 0.5, 7 with 1 wrong), and of 12 other nouns and modifiers ("table", "toy", "wooden") none over 0.4.
SHAPE_MATCH = 0.55
MATCH = {"colour": COLOUR_MATCH, "shape": SHAPE_MATCH}
MEMO_SIZE = 4096
RELATION_LEAD_INS = ("down", "over")  # template words between an object and its relation ("set it down by")
# Known words a relation may hold between its unknown words ("shoulder to shoulder with").
RELATION_BRIDGES = ("to", "of")
# A word starts with a letter and may hold digits and hyphens or apostrophes ("r2-d2", "jack-o'-lantern").
_TOKEN = re.compile(r"[a-z][a-z0-9]*(?:[-']+[a-z0-9]+)*|\S")


def tokenize(text: str) -> list[str]:
    """Lower-cased words (hyphenated and apostrophe words, and words with digits, kept whole) and single
    punctuation marks."""
    return _TOKEN.findall(text.lower())


def words_of(texts: Iterable[str]) -> set[str]:
    """Every word (no punctuation) of ``texts``."""
    return {t for text in texts for t in tokenize(text) if t[0].isalpha()}


class Canonicalizer:
    """Rewrites lexicon words outside ``known_words`` into the canonical words of their concepts,
    and other unknown words by their slot (the module's docstring).

    ``phrases`` maps a lexicon phrase to its (class, concept); None: the whole of ``tmsp.lexicon``
    (a held-out measurement passes one part of it). ``embed``: words -> (N, d) unit vectors (the
    predictor gives its text encoder's ``embed_words``); None: an unknown modifier no colour table
    names is dropped, and an unknown noun is read as "object".
    """

    def __init__(self, known_words: Iterable[str], phrases: dict[str, tuple[str, str]] | None = None,
                 embed: Callable[[list[str]], np.ndarray] | None = None):
        self.known_words = frozenset(known_words)
        if not self.known_words:
            raise ValueError("known_words must hold the training vocabulary, got none")
        if phrases is None:
            phrases = {phrase: (cls, concept) for phrase, cls, concept in entries()}
        self.phrases = {tuple(tokenize(p)): canonical_word(cls, concept) for p, (cls, concept) in phrases.items()}
        self.verb_phrases = {tuple(tokenize(p)) for p, (cls, _) in phrases.items() if cls == "verb"}
        self.words = {p: c for p, c in phrases.items() if len(tokenize(p)) == 1}  # one-word phrase -> (class, concept)
        self._learn_slots()
        # The colour and shape words it knows, to which an unknown modifier or noun is compared (``nearest``).
        self.anchors = {cls: sorted(({p: c for p, (k, c) in phrases.items() if k == cls} | known).items())
                        for cls, known in (("colour", self._known_colours), ("shape", self._known_shapes))}
        self.embed = embed
        self._anchor_vectors: dict[str, np.ndarray] = {}
        self._memo: dict[tuple[str, str], str | None] = {}

    def _learn_slots(self) -> None:
        """The classes of the known and canonical words, which tell an unknown word's slot."""
        known = {tuple(tokenize(p)): (cls, concept) for p, cls, concept in entries()
                 if all(t in self.known_words for t in tokenize(p))}
        for cls, concepts in LEXICON.items():
            for concept, (word, _) in concepts.items():
                known[tuple(tokenize(word))] = (cls, concept)
        self.canonical = {t for span in known for t in span}
        self.word_class = {span[0]: cls for span, (cls, _) in known.items() if len(span) == 1}
        self._known_colours = {span[0]: c for span, (cls, c) in known.items() if len(span) == 1 and cls == "colour"}
        self._known_shapes = {span[0]: c for span, (cls, c) in known.items() if len(span) == 1 and cls == "shape"}
        self.areas = {span[0] for span, (cls, c) in known.items() if len(span) == 1 and cls == "place" and c == "area"}
        self.nouns = self.areas | {w for w, cls in self.word_class.items() if cls == "shape"} | set(OTHER_NOUNS)
        self.relations = {span: c for span, (cls, c) in known.items() if cls == "place" and c != "area"}
        self.area_word = canonical_word("place", "area")
        self.onto_words, self.next_to_words = canonical_word("place", "on"), canonical_word("place", "next_to")

    def __call__(self, text: str) -> str:
        """``text`` with each unknown lexicon phrase replaced; unchanged if every word is known."""
        return self.read(text)[0]

    def read(self, text: str) -> tuple[str, list[str]]:
        """(``text`` as the model reads it, the words it could not read: modifiers dropped and nouns
        read as "object"). ``text`` itself, and no words, if every word is known."""
        tokens = tokenize(text)
        if all(t in self.known_words or not t[0].isalpha() for t in tokens):
            return text, []
        out, i = [], 0
        while i < len(tokens):
            span, word = self._match(tokens, i)
            out.append(word if span else tokens[i])
            i += max(span, 1)
        unread: list[str] = []
        return _join(self._read_slots(tokenize(_join(out)), unread)), unread

    def _match(self, tokens: list[str], start: int) -> tuple[int, str]:
        """(length, canonical word) of the longest lexicon phrase at ``start`` holding an unknown word; (0, "") if none.
        A verb counts only before its object ("roll the ball"), not in a noun ("the toilet roll")."""
        for n in range(min(MAX_PHRASE_WORDS, len(tokens) - start), 0, -1):
            span = tuple(tokens[start : start + n])
            after = tokens[start + n] if start + n < len(tokens) else ""
            if span in self.verb_phrases and after not in VERB_OBJECTS:
                continue
            if span in self.phrases and any(t not in self.known_words for t in span):
                return n, self.phrases[span]
        derived = None if tokens[start] in self.known_words else self._derive(tokens[start])
        return (1, derived) if derived else (0, "")

    def _read_slots(self, tokens: list[str], unread: list[str]) -> list[str]:
        """``tokens`` with each run of words neither known nor in the lexicon read by where it stands.
        After an article or a colour word it is a modifier if a noun or a colour word follows (read as
        a colour, or dropped); else it is the noun (a shape, "object", or "square" for a destination).
        After an object and before an article it is the relation, told by the noun after it ("onto" a
        place, "next to" an object), and may hold a "to" or "of" ("shoulder to shoulder with"). Before
        an article (or an "of" and an article) and before the object's noun, or after "and" before
        "it", it is the verb (``read_verb``), else left as it is.
        Any other run ("please", "carefully") stays. Nouns are read first, so a relation can be told
        by a noun that was unknown too. The words of a modifier dropped or a noun read as "object" are
        put in ``unread``, in order."""
        out = list(tokens)
        for start, end in reversed(self._unknown_runs(out)):
            if not self._is_relation(out, start, end):
                end += self._verb_of(out, start, end)
                run, (read, guessed) = out[start:end], self._modifier_or_noun(out[:start], out[start:end], out[end:])
                if guessed:
                    unread[:0] = run
                out[start:end] = read
        for start, end in reversed(self._unknown_runs(out)):
            noun = next((t for t in out[end:] if t in self.nouns), None) if self._is_relation(out, start, end) else None
            if noun is not None:
                out[start:end] = tokenize(self.onto_words if noun in self.areas else self.next_to_words)
        return out

    def _modifier_or_noun(self, before: list[str], run: list[str], after: list[str]) -> tuple[list[str], bool]:
        """(what the unknown ``run`` is read as, whether that is a default rather than a reading: a
        modifier dropped, a noun read as "object", a verb read by its instruction's frame)."""
        prev = before[-1] if before else ""
        if not (prev in ARTICLES or self.word_class.get(prev) == "colour"):
            if not self._is_verb_slot(before, after):
                return run, False
            verb = self._verb_run(run, self._has_destination(after), self._into_area(after))
            return (verb, False) if verb is not None else (tokenize(self._frame_verb(after)), True)
        if after and self.word_class.get(after[0]) == "colour":  # a shade of a known colour ("sky blue")
            return [], True
        if after and after[0] in self.nouns:
            colour = self.read_colour(" ".join(run))
            return ([colour], False) if colour else ([], True)
        if self._is_destination(before):
            return [self.area_word], False
        shape = self.read_shape(" ".join(run))
        return ([shape], False) if shape else ([OBJECT_WORD], True)

    def _is_verb_slot(self, before: list[str], after: list[str]) -> bool:
        """Whether a run between ``before`` and ``after`` stands as a verb: before its article with no
        object's noun before it (a verb comes before its object), or after "and" before its object
        ("... and garner it"); never after an article or a colour word (a modifier's or a noun's place)."""
        prev = before[-1] if before else ""
        if prev in ARTICLES or self.word_class.get(prev) == "colour":
            return False
        if prev == "and" and after[:1] and after[0] in VERB_OBJECTS:
            return True
        return bool(after) and after[0] in ARTICLES and not any(t in self.nouns for t in before)

    def _verb_of(self, tokens: list[str], start: int, end: int) -> int:
        """1 where the run ``tokens[start:end]`` is a verb phrase that ends in the "of" after it
        ("avail yourself of the cube", "get a hold of the ball"); else 0."""
        after = tokens[end:]
        return int(after[:1] == ["of"] and self._is_verb_slot(tokens[:start], after[1:]))

    def _verb_run(self, run: list[str], has_destination: bool, into_area: bool) -> list[str] | None:
        """The verb ``run`` read (``read_verb``); one that starts with an adverb ("gingerly perch")
        keeps it and is read by the rest; None where neither reads."""
        verb = self.read_verb(" ".join(run), has_destination, into_area)
        if verb is None and len(run) > 1 and definitions(run[0], ("adv",)):
            rest = self.read_verb(" ".join(run[1:]), has_destination, into_area)
            return [run[0], *tokenize(rest)] if rest else None
        return tokenize(verb) if verb else None

    def _frame_verb(self, after: list[str]) -> str:
        """The canonical verb that what follows an unread verb implies: towards the speaker ("me",
        "you") a pull; no destination a pick; a destination after "to", "into" or "towards", or one
        of ``PUSH_AREAS`` (and no "next to" relation) a push, as a push's target is a region it is
        moved along the table to; any other destination ("onto the pad", "beside") a place."""
        if any(t in SPEAKER_WORDS for t in after):
            return canonical_word("verb", "pull")
        if not self._has_destination(after):
            return canonical_word("verb", "pick")
        slid = any(t in DESTINATION_PREPOSITIONS or t in PUSH_AREAS for t in after)
        push = slid and "next_to" not in self._relations_in(after)
        return canonical_word("verb", "push" if push else "place")

    def _into_area(self, after: list[str]) -> bool:
        """Whether the destination in ``after`` is one of ``PUSH_AREAS`` (and no "next to" relation)."""
        return any(t in PUSH_AREAS for t in after) and "next_to" not in self._relations_in(after)

    def _is_destination(self, before: list[str]) -> bool:
        """Whether the noun after ``before`` ends a destination: past its article and colour words
        comes "to", "into", "towards", a relation of the "on" concept (not "next to"), or a relation
        the reader cannot tell (most destinations in the task families are places)."""
        j = len(before)
        while j and (before[j - 1] in ARTICLES or self.word_class.get(before[j - 1]) == "colour"):
            j -= 1
        for n in range(min(MAX_PHRASE_WORDS, j), 0, -1):
            relation = self.relations.get(tuple(before[j - n : j]))
            if relation is not None:
                return relation == "on"
        start = j
        while start and self._unknown(before[start - 1]):
            start -= 1
        if start < j:  # an unknown run before the phrase: a relation if an object stands before it
            return self._after_an_object(before, start)
        return j > 0 and before[j - 1] in DESTINATION_PREPOSITIONS

    def _unknown_runs(self, tokens: list[str]) -> list[tuple[int, int]]:
        """(start, end) of each run of consecutive words neither known nor canonical; two runs with one
        of ``RELATION_BRIDGES`` between them are one run where together they stand as a relation."""
        runs: list[tuple[int, int]] = []
        i = 0
        while i < len(tokens):
            end = i
            while end < len(tokens) and self._unknown(tokens[end]):
                end += 1
            if end > i:
                bridged = bool(runs) and runs[-1][1] == i - 1 and tokens[i - 1] in RELATION_BRIDGES
                if bridged and self._is_relation(tokens, runs[-1][0], end):
                    runs[-1] = (runs[-1][0], end)
                else:
                    runs.append((i, end))
            i = end + 1
        return runs

    def _is_relation(self, tokens: list[str], start: int, end: int) -> bool:
        """Whether the run ``tokens[start:end]`` stands between an object and an article."""
        return self._after_an_object(tokens, start) and end < len(tokens) and tokens[end] in ARTICLES

    def _after_an_object(self, tokens: list[str], start: int) -> bool:
        """Whether an object's noun, or a word that may follow it ("down"), stands before ``tokens[start]``."""
        prev = tokens[start - 1] if start else ""
        return prev in self.nouns or prev in RELATION_LEAD_INS

    def read_colour(self, phrase: str) -> str | None:
        """The canonical colour word of ``phrase``, from the first of: the colour of the thing it
        names (``thing_colour``: "shrek"); its RGB value, where a colour table names it; a heraldic
        tincture ("gules"); WordNet's definitions of it; its Latin or Greek root; a lexicon colour
        word in its first WordNet definition ("prune": "dried plum"); the named-colour list, for a
        word WordNet lacks or knows only as a noun of no material (``unlisted_colour``: "acai",
        "batman"; "kermit", of "kermit green"); the basic colour a closed compound starts with
        (``leading_colour``: "bluejean"); ``nearest("colour", phrase)``. Each but the last is asked
        of the phrase, then of it less a colour ending ("cinnamon-toned", "snowlike")."""
        names = [phrase, *(stem for ending in COLOUR_ENDINGS for stem in _stems(phrase, ending))]
        in_definition = functools.partial(self._in_first_definition, cls="colour")
        for read in (thing_colour, colour_concept, TINCTURES.get, defined_colour, root_colour, in_definition, unlisted_colour,
                     leading_colour):
            concept = next(filter(None, map(read, names)), None)
            if concept is not None:
                return canonical_word("colour", concept)
        return self.nearest("colour", phrase)

    def read_shape(self, phrase: str) -> str | None:
        """The canonical shape word of the unknown noun ``phrase``, from the first of: the shape of the
        thing it, or its last word, names (``thing_shape``: "dice", "foam dice"); a shape adjective
        in it ("cylindrical solid"); a shape word in the first WordNet definition of it, or of its
        last word ("bollard": "a strong post ..."); the last part of its last word, a closed compound
        ("giftbox", ``_compound_shape``); ``nearest("shape", phrase)``."""
        words = tokenize(phrase)
        heads = list(dict.fromkeys((phrase, words[-1])))
        concept = (next(filter(None, map(thing_shape, heads)), None)
                   or next(filter(None, map(SHAPE_ADJECTIVES.get, words)), None)
                   or next((c for c in (self._in_first_definition(h, "shape") for h in heads) if c), None)
                   or self._compound_shape(words[-1]))
        return canonical_word("shape", concept) if concept is not None else self.nearest("shape", phrase)

    def _compound_shape(self, word: str) -> str | None:
        """The shape concept of a closed compound whose last part is a one-word lexicon shape word
        ("giftbox", "lockbox"), each part at least 3 letters; words definitions misuse do not count."""
        for cut in range(3, len(word) - 2):
            part = word[cut:]
            concept = None if part in AMBIGUOUS_IN_DEFINITIONS else self._lexicon_concept(part, "shape")
            if concept:
                return concept
        return None

    def _lexicon_concept(self, word: str, cls: str) -> str | None:
        """The concept of ``word`` where it is a one-word lexicon phrase of ``cls``; else None."""
        kind, concept = self.words.get(word, ("", ""))
        return concept if kind == cls else None

    def read_verb(self, phrase: str, has_destination: bool, into_area: bool = False) -> str | None:
        """The canonical verb of the unknown verb ``phrase``, from the first of: its first word's
        ``LEAD_VERB_CONCEPTS`` ("send sliding"); its WordNet verb definitions; the concept its last words carry (``PARTICLE_CONCEPTS``: "dig out", "nose
        along"); its first word's, where that is a lexicon verb ("drop gently"); where WordNet lacks
        the phrase, the verb definitions of its first word. Definitions are read for the concept of
        the first lexicon verb, in any inflection, in the first two, leaving out ``GENERIC_VERBS``
        ("plunk": "set down with a noise"). None if there is none, or if its concept does not fit
        the instruction: a pick has no destination, a place or a push has one, and a place's is no
        region (``into_area``: the destination is one of ``PUSH_AREAS``)."""
        words = tokenize(phrase)
        concept = LEAD_VERB_CONCEPTS.get(words[0]) or self._defined_verb(phrase)
        if concept is None and len(words) > 1:
            concept = (PARTICLE_CONCEPTS.get(tuple(words[-2:])) or PARTICLE_CONCEPTS.get(words[-1])
                       or self._lexicon_concept(words[0], "verb")
                       or (None if definitions(phrase, ("verb",)) else self._defined_verb(words[0])))
        if concept is None or (concept != "pull" and (concept == "pick") == has_destination):
            return None
        if concept == "place" and into_area:
            return None
        return canonical_word("verb", concept)

    def _defined_verb(self, word: str) -> str | None:
        """The concept of the first lexicon verb in the first two WordNet verb definitions of ``word``."""
        for definition in definitions(word, ("verb",))[:VERB_DEFINITIONS_READ]:
            concept = self._first_concept(definition, "verb", VERB_ENDINGS, GENERIC_VERBS)
            if concept is not None:
                return concept
        return None

    def _has_destination(self, after: list[str]) -> bool:
        """Whether ``after`` holds a destination: a destination preposition or a known relation."""
        return any(t in DESTINATION_PREPOSITIONS for t in after) or bool(self._relations_in(after))

    def _relations_in(self, tokens: list[str]) -> set[str]:
        """The concepts ("on", "next_to") of the known relations anywhere in ``tokens``."""
        spans = (tuple(tokens[i : i + n]) for i in range(len(tokens)) for n in range(1, MAX_PHRASE_WORDS + 1))
        return {self.relations[span] for span in spans if span in self.relations}

    def _in_first_definition(self, word: str, cls: str) -> str | None:
        """The ``cls`` concept of the first lexicon ``cls`` word (or its plural; for shapes, also a
        shape adjective) in the first WordNet definition of ``word``. Only the first: later senses
        are often other things ("lobster": "any of several edible marine crustaceans", where "marine"
        is a blue; "plate": "... a flat round ...")."""
        definition = next(iter(definitions(word)), "")
        if cls == "colour":  # a part's colour is not the thing's ("plants having ... purple flowers")
            tokens = tokenize(definition)
            definition = " ".join(tokens[: _part_start(tokens)])
        return self._first_concept(definition, cls, PLURAL_ENDINGS, AMBIGUOUS_IN_DEFINITIONS)

    def _first_concept(self, text: str, cls: str, endings: tuple[str, ...], skip: tuple[str, ...]) -> str | None:
        """The ``cls`` concept of the first word of ``text`` that is, or less one of ``endings`` was,
        a one-word lexicon ``cls`` phrase not in ``skip``; for shapes, a shape adjective counts too."""
        for token in tokenize(text):
            for stem in (token, *(s for ending in endings for s in _stems(token, ending))):
                if cls == "shape" and stem in SHAPE_ADJECTIVES:
                    return SHAPE_ADJECTIVES[stem]
                kind, concept = self.words.get(stem, ("", ""))
                if kind == cls and stem not in skip:
                    return concept
        return None

    def nearest(self, cls: str, phrase: str) -> str | None:
        """The canonical word of the ``cls`` concept whose known words ``embed`` puts nearest ``phrase``,
        if the cosine similarity is at least ``MATCH[cls]``; None below it, or without ``embed``."""
        if self.embed is None:
            return None
        if (cls, phrase) not in self._memo:
            if len(self._memo) >= MEMO_SIZE:  # bounded: a long run meets new words
                self._memo.clear()
            if cls not in self._anchor_vectors:
                self._anchor_vectors[cls] = self.embed([w for w, _ in self.anchors[cls]])
            similarity = self._anchor_vectors[cls] @ self.embed([phrase])[0]
            best = int(np.argmax(similarity))
            self._memo[cls, phrase] = (canonical_word(cls, self.anchors[cls][best][1])
                                       if similarity[best] >= MATCH[cls] else None)
        return self._memo[cls, phrase]

    def _unknown(self, token: str) -> bool:
        return token[0].isalpha() and token not in self.known_words and token not in self.canonical

    def _derive(self, word: str) -> str | None:
        """The canonical word of a word made from a lexicon word: a colour compound or ending
        ("sea-green", "cherry-toned", "reddish") or a plural ("canisters"); None if it is not one."""
        head = word.rsplit("-", 1)[-1]
        if "-" in word and self.words.get(head, ("",))[0] == "colour":
            return canonical_word(*self.words[head])
        for ending in COLOUR_ENDINGS:
            for stem in _stems(word, ending):
                if self.words.get(stem, ("",))[0] == "colour":
                    return canonical_word(*self.words[stem])
        for ending in PLURAL_ENDINGS:
            for stem in _stems(word, ending):
                if self.words.get(stem, ("",))[0] in ("shape", "place"):
                    return canonical_word(*self.words[stem])
        return None


def leading_colour(word: str) -> str | None:
    """The basic colour a closed compound starts with, where the rest is a word WordNet knows, of at
    least 3 letters ("bluejean", "whitewashed"); None otherwise ("redundant")."""
    for name, concept in BASIC_COLOURS.items():
        rest = word[len(name):]
        if word.startswith(name) and len(rest) >= 3 and rest.isalpha() and definitions(rest, ALL_PARTS):
            return concept
    return None


def unlisted_colour(word: str) -> str | None:
    """``named_colour`` of a word WordNet lacks, or knows only as a noun of a kind other than
    ``NOT_COLOUR_KINDS`` (a character, a food, a place: "batman", "guacamole"). Everyday modifiers
    ("big", "shiny", "wooden") and materials ("rubber", "glass") name no colour, though the list has
    names that are or start with them: of 77 such modifiers on the dev check, the list read 56 as
    colours when it was asked for every word, none with this rule."""
    word = word.strip("- ")  # a stem cut before an ending keeps its hyphen ("wood-" of "wood-ish")
    kinds = sense_kinds(word)
    if any(not kind.startswith("noun.") or kind in NOT_COLOUR_KINDS for kind in kinds):
        return None
    return named_colour(word)


def defined_colour(word: str) -> str | None:
    """The colour concept that WordNet's definitions of ``word`` name: that of the first definition
    naming one colour of the thing itself (``_own_colour``; "snowy": "of the white color of snow");
    None if none does."""
    return next(filter(None, map(_own_colour, definitions(word))), None)


def _own_colour(definition: str) -> str | None:
    """The colour a definition gives its thing: the last of the first run of basic colour words
    ("a dark purplish red": red), read before any part's description ("herb having small yellow
    flowers", ``PART_MARKERS``, not as the first word); None for none, or for alternatives ("a blue
    or green powder")."""
    tokens = tokenize(definition)
    cut = _part_start(tokens)
    colours = [_basic_colour(t) for t in tokens[:cut]]
    start = next((i for i, c in enumerate(colours) if c), None)
    if start is None:
        return None
    end = start
    while end + 1 < cut and colours[end + 1]:
        end += 1
    joined = end + 2 < cut and tokens[end + 1] in ALTERNATIVES and colours[end + 2] not in (None, colours[end])
    return None if joined else colours[end]


def _part_start(tokens: list[str]) -> int:
    """Where a definition's description of a part begins (``PART_MARKERS``: "having"); its length if
    none does. A marker that starts the definition describes the thing itself ("having a red tinge")."""
    return next((i for i, t in enumerate(tokens) if i and t in PART_MARKERS), len(tokens))


def _basic_colour(token: str) -> str | None:
    """The concept of a basic colour word, its ending ("reddish") or a compound's last part ("blue-green")."""
    for word in dict.fromkeys((token, token.rsplit("-", 1)[-1])):
        for stem in (word, *(s for ending in COLOUR_ENDINGS for s in _stems(word, ending))):
            if stem in BASIC_COLOURS:
                return BASIC_COLOURS[stem]
    return None


def _stems(word: str, ending: str) -> list[str]:
    """What ``word`` less ``ending`` may have been: as cut, with a doubled last letter undone, with an e restored."""
    if not word.endswith(ending) or len(word) <= len(ending) + 2:
        return []
    stem = word[: -len(ending)]
    return [stem, stem[:-1] if stem[-1] == stem[-2] else stem, stem + "e"]


def _join(tokens: list[str]) -> str:
    """Words joined by spaces, punctuation attached to the word before it."""
    text = ""
    for t in tokens:
        text += t if (not t[0].isalnum() and text) else (" " + t if text else t)
    return text


def write_vocabulary(folder: str | Path, known_words: Iterable[str]) -> Path:
    """Write ``folder/vocabulary.json`` (sorted words) atomically; returns its path."""
    words = sorted(set(known_words))
    if not words or not all(isinstance(w, str) and w and w == w.lower() for w in words):
        raise ValueError("known_words must be non-empty lower-case strings")
    return write_json_atomic(Path(folder) / VOCABULARY_FILE,
                             {"format": "tmsp-vocabulary", "format_version": VOCABULARY_VERSION, "words": words})


def read_vocabulary(folder: str | Path) -> Canonicalizer | None:
    """The canonicalizer of ``folder/vocabulary.json``; None if the checkpoint has none."""
    path = Path(folder) / VOCABULARY_FILE
    if not path.is_file():
        return None
    meta = read_versioned_json(path, VOCABULARY_VERSION, "vocabulary")
    words = meta.get("words")
    if not isinstance(words, list) or not words or not all(isinstance(w, str) and w for w in words):
        raise ValueError(f"{path}: 'words' must list the training vocabulary's words, got {json.dumps(words)[:80]}")
    return Canonicalizer(words)
