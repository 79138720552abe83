"""Words the predictor never saw, read as the concepts it knows.

A checkpoint records its training vocabulary (``vocabulary.json``: every word of its training
instructions). ``Canonicalizer`` rewrites each word or phrase of an instruction that lies outside it
and that the lexicon (``tmsp.lexicon``) ties to a concept into that concept's canonical word; words it
knows, and words neither it nor the lexicon knows, are left as they are. An instruction of training
words only comes back unchanged, so the predictor scores it exactly as before. The rewrite is
context-free: it trusts the lexicon, and a word outside both stays a word the model never saw.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from pathlib import Path

from tmsp.checkpoint import read_versioned_json
from tmsp.lexicon import canonical_word, entries
from tmsp.storage import write_json_atomic

VOCABULARY_FILE = "vocabulary.json"
VOCABULARY_VERSION = 1
MAX_PHRASE_WORDS = 4  # the longest lexicon phrase, in words
# Endings that make a colour word of a colour word ("cherry-toned", "bluish", "greeny") and of a noun its plural.
COLOUR_ENDINGS = ("-coloured", "-colored", "-colour", "-color", "-toned", "-tinted", "-hued", "-ish", "ish", "ey", "y")
PLURAL_ENDINGS = ("es", "s")
_TOKEN = re.compile(r"[a-z]+(?:[-'][a-z]+)*|\S")


def tokenize(text: str) -> list[str]:
    """Lower-cased words (hyphenated and apostrophe words kept whole) and single punctuation marks."""
    return _TOKEN.findall(text.lower())


def words_of(texts: Iterable[str]) -> set[str]:
    """Every word (no punctuation) of ``texts``."""
    return {t for text in texts for t in tokenize(text) if t[0].isalpha()}


class Canonicalizer:
    """Rewrites lexicon words outside ``known_words`` into the canonical words of their concepts.

    ``phrases`` maps a lexicon phrase to its (class, concept); None: the whole of ``tmsp.lexicon``
    (a held-out measurement passes one part of it).
    """

    def __init__(self, known_words: Iterable[str], phrases: dict[str, tuple[str, str]] | None = None):
        self.known_words = frozenset(known_words)
        if not self.known_words:
            raise ValueError("known_words must hold the training vocabulary, got none")
        if phrases is None:
            phrases = {phrase: (cls, concept) for phrase, cls, concept in entries()}
        self.phrases = {tuple(tokenize(p)): canonical_word(cls, concept) for p, (cls, concept) in phrases.items()}
        self.words = {p: c for p, c in phrases.items() if len(tokenize(p)) == 1}  # one-word phrase -> (class, concept)

    def __call__(self, text: str) -> str:
        """``text`` with each unknown lexicon phrase replaced; unchanged if every word is known."""
        tokens = tokenize(text)
        if all(t in self.known_words or not t[0].isalpha() for t in tokens):
            return text
        out, i = [], 0
        while i < len(tokens):
            span, word = self._match(tokens, i)
            out.append(word if span else tokens[i])
            i += max(span, 1)
        return _join(out)

    def _match(self, tokens: list[str], start: int) -> tuple[int, str]:
        """(length, canonical word) of the longest lexicon phrase at ``start`` holding an unknown word; (0, "") if none."""
        for n in range(min(MAX_PHRASE_WORDS, len(tokens) - start), 0, -1):
            span = tuple(tokens[start : start + n])
            if span in self.phrases and any(t not in self.known_words for t in span):
                return n, self.phrases[span]
        derived = None if tokens[start] in self.known_words else self._derive(tokens[start])
        return (1, derived) if derived else (0, "")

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
