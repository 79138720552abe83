"""A general lexicon of the words an instruction uses for what the predictor knows: colours, shapes,
verbs and places, each word or phrase tied to the concept it names.

The predictor was trained on a few words per concept (the training vocabulary). ``tmsp.vocabulary``
rewrites a word outside it to the concept's canonical word, so "hoist the cobalt canister" is read
as "pick up the blue cylinder". Concepts are the eight basic colours of the scenes, three shapes,
the task families' verbs and the destination and relation words. A word a human would read as two
concepts (e.g. "teal", "brick", "pearl") is left out, so a rewrite never guesses between them.
Colour words are checked against their RGB value where a colour table has them (``tests``).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator

# class -> concept -> (canonical word, (words and phrases naming it))
LEXICON: dict[str, dict[str, tuple[str, tuple[str, ...]]]] = {
    "colour": {
        "red": ("red", ("red", "crimson", "scarlet", "vermilion", "vermillion", "cherry", "ruby", "cardinal",
                        "carmine", "burgundy", "claret", "garnet", "blood-red", "tomato", "strawberry",
                        "cranberry", "oxblood", "maroon", "wine-red", "fire-engine-red", "reddish", "rouge")),
        "green": ("green", ("green", "emerald", "grass-green", "lime", "jade", "mint", "forest-green", "sage",
                            "viridian", "malachite", "moss", "pine", "fern", "shamrock", "kelly-green",
                            "leaf-green", "clover", "greenish", "verdant", "bottle-green")),
        "blue": ("blue", ("blue", "navy", "azure", "cobalt", "cerulean", "sapphire", "ultramarine", "sky-blue",
                          "royal-blue", "denim", "cornflower", "lapis", "steel-blue", "ocean-blue", "bluish",
                          "prussian-blue", "electric-blue", "baby-blue", "marine", "midnight-blue")),
        "yellow": ("yellow", ("yellow", "golden", "lemon-coloured", "canary", "mustard", "butter-yellow", "banana",
                              "sunflower", "daffodil", "maize", "citrine", "gold", "flaxen", "buttercup", "primrose",
                              "yellowish", "lemon", "sunshine-yellow", "straw-coloured", "honey-coloured")),
        "orange": ("orange", ("orange", "amber", "tangerine", "pumpkin", "carrot", "apricot", "copper", "rust",
                              "persimmon", "mandarin", "clementine", "burnt-orange", "cantaloupe",
                              "orangish", "orangey", "papaya", "saffron", "ginger", "tiger-orange")),
        "purple": ("purple", ("purple", "violet", "lilac", "plum", "grape", "lavender", "amethyst",
                              "orchid", "eggplant", "aubergine", "heliotrope", "wisteria", "purplish",
                              "royal-purple", "indigo", "magenta", "byzantium", "lavender-coloured")),
        "white": ("white", ("white", "snow-white", "ivory", "pearly", "chalk-white", "milky", "alabaster",
                            "porcelain", "bone-white", "linen", "frosty", "off-white", "whitish",
                            "cotton-white", "paper-white", "milk-white", "lily-white")),
        "black": ("black", ("black", "dark", "jet-black", "ebony", "onyx", "coal-black", "charcoal", "jet",
                            "sable", "obsidian", "inky", "pitch-black", "raven", "sooty", "blackish",
                            "ink-black", "coal-coloured", "night-black", "licorice", "tar-black")),
    },
    "shape": {
        "cube": ("cube", ("cube", "block", "box", "brick", "cuboid", "die", "crate", "cubelet", "hexahedron",
                          "square block", "building block", "toy block", "square box", "dice", "chunk",
                          "square piece", "boxy thing", "cube-shaped object")),
        "ball": ("ball", ("ball", "sphere", "orb", "globe", "bead", "marble", "pellet", "spheroid", "bauble",
                          "gumball", "boule", "round ball", "spherule", "ball-shaped object", "round thing",
                          "globule", "pompom", "roundel")),
        "cylinder": ("cylinder", ("cylinder", "can", "tube", "canister", "tin", "pipe", "drum", "barrel",
                                  "roller", "rod", "column", "post", "pillar", "jar", "spool", "tin can",
                                  "cylindroid", "piston", "tubule", "dowel")),
    },
    "verb": {
        "pick": ("pick up", ("pick up", "grab", "lift", "grasp", "raise", "take", "hoist", "elevate", "snatch",
                             "seize", "clutch", "fetch", "pluck", "retrieve", "heft", "scoop up", "hold up",
                             "haul up", "nab", "grip", "pick", "lift up", "get hold of", "collect")),
        "place": ("put", ("put", "place", "set", "move", "stack", "deposit", "position", "lay", "drop", "rest",
                          "plant", "park", "lower", "settle", "situate", "station", "transfer", "relocate",
                          "arrange", "pop", "sit", "bring", "carry", "leave")),
        "push": ("push", ("push", "slide", "shove", "nudge", "propel", "drive", "sweep", "scoot", "bump", "poke",
                          "thrust", "budge", "edge", "jostle", "ram", "press", "knock", "roll", "glide", "punt")),
        "pull": ("pull", ("pull", "drag", "haul", "tug", "draw", "yank", "reel in", "tow", "heave", "lug")),
    },
    "place": {
        "area": ("square", ("pad", "mat", "square", "region", "zone", "target area", "goal", "target", "marker",
                            "tile", "patch", "spot", "coaster", "plate", "field", "section", "rectangle", "panel",
                            "platform", "base", "cell", "footprint", "sheet", "rug", "board", "placemat", "swatch",
                            "plot", "landing spot", "marked area", "area", "location", "square patch", "pad area")),
        "next_to": ("next to", ("next to", "beside", "by", "close to", "alongside", "adjacent to", "near",
                                "nearby", "right by", "close by", "at the side of", "flanking", "near to",
                                "side by side with", "hard by", "at the edge of")),
        "on": ("onto", ("on", "onto", "on top of", "atop", "upon", "on to", "on the surface of",
                        "up on", "on the top of", "aboard")),
    },
}
CLASSES = tuple(LEXICON)

# Latin and Greek roots of colour words ("viridescent", "xanthic", "nigrescent"): a word that starts
# with one, and is at least two letters longer, names its colour. Only roots of four or more letters
# that begin few other words an instruction would put before a noun.
COLOUR_ROOTS = {
    "xanth": "yellow", "flavesc": "yellow", "luteo": "yellow", "lutesc": "yellow", "citri": "yellow",
    "aurea": "yellow", "aureol": "yellow", "vitel": "yellow", "chlor": "green", "virid": "green",
    "viresc": "green", "verda": "green", "verdur": "green", "prasi": "green", "smaragd": "green",
    "cyan": "blue", "caerul": "blue", "cerul": "blue", "lazul": "blue", "lazur": "blue", "sapphir": "blue",
    "erythr": "red", "rubr": "red", "rubesc": "red", "erubesc": "red", "rubicu": "red", "sangui": "red",
    "coccin": "red", "incarnad": "red", "aurant": "orange", "porphyr": "purple", "purpur": "purple",
    "violac": "purple", "ianth": "purple", "amethyst": "purple", "leuc": "white", "leuk": "white",
    "albi": "white", "albe": "white", "nive": "white", "lacteo": "white", "lactesc": "white", "eburn": "white",
    "melan": "black", "nigr": "black", "atram": "black", "aterrim": "black", "fuligin": "black",
    "piceo": "black", "tenebr": "black",
}
# The tinctures of heraldry, a closed set of colour words that are not English colour words
# otherwise ("or", gold, is left out: it is the conjunction).
TINCTURES = {"gules": "red", "vert": "green", "sinople": "green", "sable": "black",
             "argent": "white", "purpure": "purple", "murrey": "purple", "tenne": "orange"}


def entries() -> Iterator[tuple[str, str, str]]:
    """Every (phrase, class, concept) of the lexicon."""
    for cls, concepts in LEXICON.items():
        for concept, (_, phrases) in concepts.items():
            for phrase in phrases:
                yield phrase, cls, concept


def canonical_word(cls: str, concept: str) -> str:
    """The word the training vocabulary uses for ``concept`` of ``cls``."""
    return LEXICON[cls][concept][0]


# Adjectives that name a shape: an unknown noun phrase that holds one ("cylindrical solid"), or whose
# WordNet definition does ("silo": "a cylindrical tower ..."), is read as that shape.
SHAPE_ADJECTIVES = {
    "cubic": "cube", "cubical": "cube", "boxlike": "cube", "boxed": "cube",
    "spherical": "ball", "globular": "ball", "cylindrical": "cylinder", "tubular": "cylinder",
}


def root_colour(word: str) -> str | None:
    """The colour concept of ``word`` by its Latin or Greek root (``COLOUR_ROOTS``); None if it has none."""
    return next((c for root, c in COLOUR_ROOTS.items() if word.startswith(root) and len(word) >= len(root) + 2), None)


def lexicon_part(phrase: str) -> str:
    """"a" or "b": a fixed half of the lexicon, by a hash of the phrase (for held-out measurements)."""
    return "a" if hashlib.sha256(phrase.encode()).digest()[0] % 2 == 0 else "b"
