"""Language instructions: templates with paraphrases and synonyms for every task family.

An instruction must single out its target among the distractors. A referring expression names the
colour and the shape by default; it may drop one of them when the other alone is unique in the scene
("the ball", "the red one"), which is what people do and what an open-vocabulary model must read.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tmsp.vocabulary import words_of
from tmsp_gym.envs.objects import COLORS, SHAPES, ObjectSpec

PICK_TEMPLATES = (
    "pick up the {obj}",
    "grab the {obj}",
    "lift the {obj}",
    "grasp the {obj} and raise it",
    "take the {obj} off the table",
    "could you pick up the {obj}?",
)
PLACE_ON_TEMPLATES = (
    "put the {obj} on the {ref}",
    "place the {obj} onto the {ref}",
    "set the {obj} down on top of the {ref}",
    "move the {obj} onto the {ref}",
    "stack the {obj} on the {ref}",
)
PLACE_NEXT_TO_TEMPLATES = (
    "put the {obj} next to the {ref}",
    "place the {obj} beside the {ref}",
    "set the {obj} down by the {ref}",
    "move the {obj} close to the {ref}",
)
PUSH_TEMPLATES = (
    "push the {obj} to the {ref}",
    "slide the {obj} into the {ref}",
    "shove the {obj} onto the {ref}",
    "nudge the {obj} over to the {ref}",
    "push the {obj} towards the {ref} until it is inside",
)
PAD_WORDS = ("pad", "mat", "square")
REGION_WORDS = ("region", "zone", "square", "target area")

# Stock ManiSkill tasks: their objects are fixed, so the paraphrases carry the variety.
BUILTIN_INSTRUCTIONS: dict[str, tuple[str, ...]] = {
    "PickCube-v1": (
        "pick up the red cube and move it to the goal",
        "grab the red block and bring it to the target position",
        "lift the red cube to the green marker",
    ),
    "StackCube-v1": (
        "stack the red cube on the green cube",
        "put the red block on top of the green block",
        "place the red cube onto the green one",
    ),
    "PushCube-v1": (
        "push the cube to the red and white target",
        "slide the blue cube onto the goal region",
        "shove the cube forward onto the target",
    ),
    "PullCube-v1": (
        "pull the cube back to the red and white target",
        "drag the blue cube towards the robot onto the goal",
        "pull the cube onto the target region",
    ),
    "LiftPegUpright-v1": (
        "lift the peg and stand it upright",
        "turn the peg so that it stands up",
        "set the lying peg upright on the table",
    ),
}


def _choice(rng: np.random.Generator, options: Sequence[str]) -> str:
    return options[int(rng.integers(len(options)))]


def refer_to(target: ObjectSpec, others: Sequence[ObjectSpec], rng: np.random.Generator) -> str:
    """A phrase naming ``target`` that no object in ``others`` also fits."""
    color_word = _choice(rng, COLORS[target.color][1])
    shape_word = _choice(rng, SHAPES[target.shape])
    styles = ["color+shape"]
    if all(o.color != target.color for o in others):
        styles.append("color")
    if all(o.shape != target.shape for o in others):
        styles.append("shape")
    style = _choice(rng, styles) if rng.random() < 0.4 else "color+shape"
    if style == "color":
        return f"{color_word} one" if rng.random() < 0.5 else f"{color_word} object"
    if style == "shape":
        return shape_word
    return f"{color_word} {shape_word}"


def _region_phrase(color: str, words: Sequence[str], rng: np.random.Generator) -> str:
    return f"{_choice(rng, COLORS[color][1])} {_choice(rng, words)}"


def pick_instruction(target: ObjectSpec, distractors: Sequence[ObjectSpec], rng: np.random.Generator) -> str:
    """A pick instruction naming ``target`` so that no distractor fits the description."""
    return _choice(rng, PICK_TEMPLATES).format(obj=refer_to(target, distractors, rng))


def place_instruction(
    target: ObjectSpec,
    reference: ObjectSpec | str,
    relation: str,
    distractors: Sequence[ObjectSpec],
    rng: np.random.Generator,
) -> str:
    """``relation`` is "on" (``reference`` is a pad colour) or "next_to" (``reference`` is an object)."""
    obj = refer_to(target, distractors, rng)
    if relation == "on":
        ref = _region_phrase(str(reference), PAD_WORDS, rng)
        return _choice(rng, PLACE_ON_TEMPLATES).format(obj=obj, ref=ref)
    if relation == "next_to":
        assert isinstance(reference, ObjectSpec)
        others = [d for d in distractors if d != reference] + [target]
        ref = refer_to(reference, others, rng)
        return _choice(rng, PLACE_NEXT_TO_TEMPLATES).format(obj=obj, ref=ref)
    raise ValueError(f"relation must be 'on' or 'next_to', got {relation!r}")


def push_instruction(
    target: ObjectSpec, region_color: str, distractors: Sequence[ObjectSpec], rng: np.random.Generator
) -> str:
    """A push instruction: ``target`` (told apart from distractors) into the ``region_color`` region."""
    obj = refer_to(target, distractors, rng)
    return _choice(rng, PUSH_TEMPLATES).format(obj=obj, ref=_region_phrase(region_color, REGION_WORDS, rng))


def choose_instruction(options: Sequence[str], rng: np.random.Generator) -> str:
    """One of ``options``, drawn from ``rng`` (one draw, as for the stock tasks' paraphrases)."""
    return _choice(rng, options)


def builtin_instruction(env_id: str, rng: np.random.Generator) -> str:
    """An instruction for one of ManiSkill's stock tasks (see ``BUILTIN_INSTRUCTIONS``)."""
    if env_id not in BUILTIN_INSTRUCTIONS:
        raise KeyError(f"no instructions for {env_id!r}; known: {sorted(BUILTIN_INSTRUCTIONS)}")
    return choose_instruction(BUILTIN_INSTRUCTIONS[env_id], rng)


def instruction_vocabulary() -> set[str]:
    """Every word these templates, synonyms and stock paraphrases can produce: the training
    vocabulary of a predictor trained on instructions made here (``tmsp.vocabulary``)."""
    texts = [*PICK_TEMPLATES, *PLACE_ON_TEMPLATES, *PLACE_NEXT_TO_TEMPLATES, *PUSH_TEMPLATES, *PAD_WORDS,
             *REGION_WORDS, *(t for paraphrases in BUILTIN_INSTRUCTIONS.values() for t in paraphrases),
             *(w for _, words in COLORS.values() for w in words), *(w for words in SHAPES.values() for w in words),
             "one object"]  # refer_to's colour-only phrases
    return words_of(t.replace("{obj}", "").replace("{ref}", "") for t in texts)
