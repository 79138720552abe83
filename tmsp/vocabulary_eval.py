"""Held-out words: the same samples scored under their own instructions and under instructions whose
words of one class (colour, shape, verb, place) are replaced by lexicon words the predictor never saw.

The lexicon is cut in two fixed halves (``tmsp.lexicon.lexicon_part``). A measurement rewords with
words of one half only, all of whose words lie outside the training vocabulary, and lets the
vocabulary read with the other half only: what it shows is how the predictor does on words that
neither its training nor its lexicon held. A word list written apart from the lexicon
(``read_test_words``) is read with the whole lexicon, as the shipped predictor reads.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from tmsp.data import TMSPDataset
from tmsp.evaluate import predict_split
from tmsp.lexicon import CLASSES, LEXICON, entries, lexicon_part
from tmsp.predictor import TMSPPredictor
from tmsp.vocabulary import MAX_PHRASE_WORDS, Canonicalizer, tokenize

Pools = dict[str, dict[str, list[str]]]  # class -> concept -> phrases
CONNECTIVES = ("the", "to", "of")  # training words a held-out place phrase may hold ("to the left of")


def unseen_phrases(known_words: Iterable[str], part: str) -> dict[str, tuple[str, str]]:
    """Lexicon phrases of half ``part`` none of whose words is known: phrase -> (class, concept)."""
    known = set(known_words)
    return {p: (cls, concept) for p, cls, concept in entries()
            if lexicon_part(p) == part and not any(t in known for t in tokenize(p))}


def pools_of(phrases: dict[str, tuple[str, str]]) -> Pools:
    """The phrases grouped by class and concept."""
    pools: Pools = {}
    for p, (cls, concept) in sorted(phrases.items()):
        pools.setdefault(cls, {}).setdefault(concept, []).append(p)
    return pools


def concept_spans(tokens: list[str]) -> list[tuple[int, int, str, str]]:
    """(start, length, class, concept) of the longest lexicon phrases in ``tokens``, left to right."""
    index = _phrase_index()
    spans, i = [], 0
    while i < len(tokens):
        for n in range(min(MAX_PHRASE_WORDS, len(tokens) - i), 0, -1):
            hit = index.get(tuple(tokens[i : i + n]))
            if hit:
                spans.append((i, n, *hit))
                i += n
                break
        else:
            i += 1
    return spans


@functools.cache
def _phrase_index() -> dict[tuple[str, ...], tuple[str, str]]:
    """The lexicon's phrases as token tuples -> (class, concept), built once."""
    return {tuple(tokenize(p)): (cls, concept) for p, cls, concept in entries()}


def reword(text: str, cls: str, pools: Pools, rng: np.random.Generator) -> str | None:
    """``text`` with every phrase of class ``cls`` replaced by a phrase of ``pools`` naming the same
    concept; None if it has no such phrase or the pools lack one of its concepts."""
    tokens = tokenize(text)
    spans = [s for s in concept_spans(tokens) if s[2] == cls]
    if not spans or any(concept not in pools.get(cls, {}) for *_, concept in spans):
        return None
    for start, n, _, concept in reversed(spans):
        options = pools[cls][concept]
        tokens[start : start + n] = [options[int(rng.integers(len(options)))]]
    return " ".join(tokens)


def read_test_words(path: str | Path, known_words: Iterable[str]) -> Pools:
    """A held-out word list, ``{class: {concept: [phrases]}}`` in a JSON file, checked to lie outside
    the lexicon and the training vocabulary: no phrase of the lexicon, no known word but ``CONNECTIVES``."""
    known = set(known_words) - set(CONNECTIVES)
    lexicon_phrases = {p for p, _, _ in entries()}
    words = json.loads(Path(path).read_text())
    if not isinstance(words, dict) or not words:
        raise ValueError(f"{path}: expected {{class: {{concept: [phrases]}}}}, got {json.dumps(words)[:80]}")
    for cls, concepts in words.items():
        if cls not in LEXICON or not isinstance(concepts, dict) or not set(concepts) <= set(LEXICON[cls]):
            raise ValueError(f"{path}: {cls!r} must be one of {list(LEXICON)} mapping some of its concepts "
                             f"to phrases, got {json.dumps(concepts)[:80]}")
        for concept, phrases in concepts.items():
            if not isinstance(phrases, list) or not all(isinstance(p, str) and tokenize(p) for p in phrases):
                raise ValueError(f"{path}: {cls}/{concept} must list phrases, got {json.dumps(phrases)[:80]}")
            for phrase in phrases:
                if phrase in lexicon_phrases or set(tokenize(phrase)) & known:
                    raise ValueError(f"{path}: {cls}/{concept} phrase {phrase!r} is not held out: "
                                     "it is a lexicon phrase or has a training word")
    return {cls: {concept: list(phrases) for concept, phrases in concepts.items()} for cls, concepts in words.items()}


def heldout_scores(predictor: TMSPPredictor, ds: TMSPDataset, known_words: Iterable[str], *,
                   test_part: str = "b", test_words: Pools | None = None, seed: int = 0,
                   batch: int = 64) -> dict[str, Any]:
    """Per class, the samples whose instruction has a word of it, reworded with half ``test_part``
    of the lexicon, or with ``test_words`` (a list outside the lexicon: ``read_test_words``).

    Returns ``{"labels", "scene", "in_vocabulary"}`` (arrays over all samples) and per class
    ``{"samples", "instructions", "as_given", "read", "read_whole_lexicon"}``: the reworded
    instructions and p under them with the vocabulary switched off, with one built from the other
    half only (the held-out measurement), and with the whole lexicon (which holds the test words).
    With ``test_words`` "read" is the whole lexicon's reading (which holds none of them), and
    "read_whole_lexicon" is left out.
    """
    known = set(known_words)
    embed = predictor.text_encoder.embed_words
    if test_words is None:
        build_part = "a" if test_part == "b" else "b"
        pools = pools_of(unseen_phrases(known, test_part))
        # The reader knows the training vocabulary's concepts and the other half of the lexicon.
        reader = Canonicalizer(known, {p: (c, k) for p, c, k in entries()
                                       if lexicon_part(p) == build_part or all(t in known for t in tokenize(p))}, embed)
    else:
        pools, reader = test_words, Canonicalizer(known, embed=embed)
    original = [ds[i]["instruction"] for i in range(len(ds))]
    scene = np.array([ds.index[i][0] for i in range(len(ds))])
    out: dict[str, Any] = {"labels": ds.labels(), "scene": scene,
                           "in_vocabulary": _scores(predictor, ds, None, original, None, batch)}
    rng = np.random.default_rng(seed)
    for cls in CLASSES:
        reworded = _reword_scenes(original, scene, cls, pools, rng)
        samples = [i for i, t in enumerate(reworded) if t is not None]
        texts = [t for t in reworded if t is not None]
        out[cls] = {"samples": np.array(samples, dtype=np.int64), "instructions": texts,
                    "as_given": _scores(predictor, ds, samples, texts, None, batch),
                    "read": _scores(predictor, ds, samples, texts, reader, batch)}
        if test_words is None:
            out[cls]["read_whole_lexicon"] = _scores(predictor, ds, samples, texts, Canonicalizer(known, embed=embed), batch)
    return out


def _reword_scenes(original: list[str], scene: np.ndarray, cls: str, pools: Pools,
                   rng: np.random.Generator) -> list[str | None]:
    """One rewording per scene (its samples share the instruction), drawn in scene order."""
    per_scene: dict[int, str | None] = {}
    for i, s in enumerate(scene):
        if int(s) not in per_scene:
            per_scene[int(s)] = reword(original[i], cls, pools, rng)
    return [per_scene[int(s)] for s in scene]


def _scores(predictor: TMSPPredictor, ds: TMSPDataset, samples: list[int] | None, texts: list[str],
            vocabulary: Canonicalizer | None, batch: int) -> np.ndarray:
    """p of ``samples`` under ``texts``, read with ``vocabulary`` (the predictor's own is put back)."""
    own, predictor.vocabulary = predictor.vocabulary, vocabulary
    try:
        return predict_split(predictor, ds, batch=batch, samples=samples, instructions=texts)
    finally:
        predictor.vocabulary = own
