from __future__ import annotations

import numpy as np
import pytest

from tmsp_gym.envs.objects import COLORS, SHAPES, ObjectSpec
from tmsp_gym.instructions import (
    BUILTIN_INSTRUCTIONS,
    builtin_instruction,
    pick_instruction,
    place_instruction,
    push_instruction,
    refer_to,
)


def fits(phrase: str, spec: ObjectSpec) -> bool:
    """Does a referring phrase describe ``spec``? (colour words and shape words, any synonym)"""
    words = phrase.split()
    color_ok = not any(w in syn for w in words for c, (_, syn) in COLORS.items() if c != spec.color)
    shape_ok = not any(w in syn for w in words for s, syn in SHAPES.items() if s != spec.shape)
    return color_ok and shape_ok


@pytest.mark.parametrize("seed", range(40))
def test_referring_expression_singles_out_the_target(seed):
    rng = np.random.default_rng(seed)
    target = ObjectSpec("cube", "red")
    others = [ObjectSpec("cube", "blue"), ObjectSpec("ball", "red"), ObjectSpec("cylinder", "green")]
    phrase = refer_to(target, others, rng)
    assert fits(phrase, target)
    assert not any(fits(phrase, o) for o in others), phrase


def test_unique_colour_or_shape_allows_shorter_phrases():
    target = ObjectSpec("ball", "purple")
    others = [ObjectSpec("cube", "red"), ObjectSpec("cylinder", "blue")]
    phrases = {refer_to(target, others, np.random.default_rng(s)) for s in range(200)}
    assert any(p in SHAPES["ball"] for p in phrases)  # "the ball"
    assert any(p.endswith(" one") or p.endswith(" object") for p in phrases)  # "the purple one"
    assert any(len(p.split()) == 2 and p.split()[1] in SHAPES["ball"] for p in phrases)


def test_paraphrases_and_synonyms_vary():
    target, others = ObjectSpec("cube", "red"), [ObjectSpec("cube", "blue")]
    texts = {pick_instruction(target, others, np.random.default_rng(s)) for s in range(100)}
    assert len(texts) > 10
    assert any("crimson" in t or "scarlet" in t for t in texts)
    assert any("block" in t or "box" in t for t in texts)


def test_place_and_push_name_the_reference():
    rng = np.random.default_rng(0)
    target, ref = ObjectSpec("cube", "red"), ObjectSpec("ball", "blue")
    on = place_instruction(target, "green", "on", [ref], rng)
    assert any(w in on for w in COLORS["green"][1]) and any(w in on for w in ("pad", "mat", "square"))
    nxt = place_instruction(target, ref, "next_to", [ref], rng)
    assert fits(nxt.split(" the ")[-1], ref)
    push = push_instruction(target, "yellow", [ref], rng)
    assert any(w in push for w in COLORS["yellow"][1])
    with pytest.raises(ValueError, match="relation"):
        place_instruction(target, ref, "under", [ref], rng)


def test_object_spec_rejects_unknown_words():
    with pytest.raises(ValueError, match="shape must be one of"):
        ObjectSpec("pyramid", "red")
    with pytest.raises(ValueError, match="color must be one of"):
        ObjectSpec("cube", "magenta")


@pytest.mark.parametrize("env_id", sorted(BUILTIN_INSTRUCTIONS))
def test_builtin_tasks_have_paraphrases(env_id):
    texts = {builtin_instruction(env_id, np.random.default_rng(s)) for s in range(50)}
    assert len(texts) >= 3


def test_unknown_builtin_is_a_clear_error():
    with pytest.raises(KeyError, match="no instructions for"):
        builtin_instruction("TurnFaucet-v1", np.random.default_rng(0))
