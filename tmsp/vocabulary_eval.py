"""Held-out words: the same samples scored under their own instructions and under instructions whose
words of one class (colour, shape, verb, place) are replaced by lexicon words the predictor never saw.

The lexicon is cut in two fixed halves (``tmsp.lexicon.lexicon_part``). A measurement rewords with
words of one half only, all of whose words lie outside the training vocabulary, and lets the
vocabulary read with the other half only: what it shows is how the predictor does on words that
neither its training nor its lexicon held.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable
from typing import Any

import numpy as np

from tmsp.data import TMSPDataset
from tmsp.evaluate import predict_split
from tmsp.lexicon import CLASSES, entries, lexicon_part
from tmsp.predictor import TMSPPredictor
from tmsp.vocabulary import MAX_PHRASE_WORDS, Canonicalizer, tokenize

Pools = dict[str, dict[str, list[str]]]  # class -> concept -> phrases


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


def heldout_scores(predictor: TMSPPredictor, ds: TMSPDataset, known_words: Iterable[str], *,
                   test_part: str = "b", seed: int = 0, batch: int = 64) -> dict[str, Any]:
    """Per class, the samples whose instruction has a word of it, reworded with half ``test_part``.

    Returns ``{"labels", "scene", "in_vocabulary"}`` (arrays over all samples) and per class
    ``{"samples", "instructions", "as_given", "read", "read_whole_lexicon"}``: the reworded
    instructions and p under them with the vocabulary switched off, with one built from the other
    half only (the held-out measurement), and with the whole lexicon (which holds the test words).
    """
    known = set(known_words)
    build_part = "a" if test_part == "b" else "b"
    pools = pools_of(unseen_phrases(known, test_part))
    # The reader knows the training vocabulary's concepts and the other half of the lexicon.
    embed = predictor.text_encoder.embed_words
    reader = Canonicalizer(known, {p: (c, k) for p, c, k in entries()
                                   if lexicon_part(p) == build_part or all(t in known for t in tokenize(p))}, embed)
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
                    "read": _scores(predictor, ds, samples, texts, reader, batch),
                    "read_whole_lexicon": _scores(predictor, ds, samples, texts, Canonicalizer(known, embed=embed), batch)}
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
