"""The open vocabulary of the tabletop tasks: colours, shapes, and the words that name them."""

from __future__ import annotations

from dataclasses import dataclass

# name -> (RGBA, synonyms). Colours are far apart in RGB so a 128x128 frame tells them apart.
COLORS: dict[str, tuple[tuple[float, float, float, float], tuple[str, ...]]] = {
    "red": ((0.85, 0.08, 0.08, 1.0), ("red", "crimson", "scarlet")),
    "green": ((0.10, 0.70, 0.15, 1.0), ("green", "emerald", "grass-green")),
    "blue": ((0.10, 0.25, 0.90, 1.0), ("blue", "navy", "azure")),
    "yellow": ((0.95, 0.85, 0.10, 1.0), ("yellow", "golden", "lemon-coloured")),
    "orange": ((1.00, 0.50, 0.05, 1.0), ("orange", "amber", "tangerine")),
    "purple": ((0.55, 0.15, 0.75, 1.0), ("purple", "violet", "lilac")),
    "white": ((0.95, 0.95, 0.95, 1.0), ("white", "snow-white", "ivory")),
    "black": ((0.05, 0.05, 0.05, 1.0), ("black", "dark", "jet-black")),
}

# shape -> synonyms. Every shape has the same footprint (4 cm) so one gripper plan fits all.
SHAPES: dict[str, tuple[str, ...]] = {
    "cube": ("cube", "block", "box"),
    "ball": ("ball", "sphere", "orb"),
    "cylinder": ("cylinder", "can", "tube"),
}

OBJECT_HALF_SIZE = 0.02  # half the edge / radius / half height of every manipulable object, metres


@dataclass(frozen=True)
class ObjectSpec:
    """What an object on the table looks like: the words an instruction can use for it."""

    shape: str
    color: str

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f"shape must be one of {sorted(SHAPES)}, got {self.shape!r}")
        if self.color not in COLORS:
            raise ValueError(f"color must be one of {sorted(COLORS)}, got {self.color!r}")

    @property
    def rgba(self) -> tuple[float, float, float, float]:
        """RGBA colour of the object."""
        return COLORS[self.color][0]

    @property
    def canonical_name(self) -> str:
        """"<color> <shape>", e.g. "red cube"."""
        return f"{self.color} {self.shape}"
