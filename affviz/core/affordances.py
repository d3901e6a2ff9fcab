"""Canonical affordance names and the per-format spellings that map to them (docs/formats.md §5)."""
from __future__ import annotations

# LASO's 18 in its index order, then the extra PIADv2 ones, then the 2D datasets' (UMD, IIT-AFF) extra ones.
CANONICAL: tuple[str, ...] = (
    "lay", "sit", "support", "grasp", "lift", "contain", "open", "wrap_grasp", "pour", "move", "display",
    "push", "pull", "listen", "wear", "press", "cut", "stab",
    "carry", "ride", "clean", "play", "beat", "speak",
    "scoop", "pound", "hit", "engine",
)

ALIASES: dict[str, str] = {
    "openable": "open",
    "layable": "lay",
    "sittable": "sit",
    "pourable": "pour",
    "display": "display",
    "pushable": "push",
    "wrapgrasp": "wrap_grasp",
    "wrap-grasp": "wrap_grasp",
    "wrap grasp": "wrap_grasp",
    "w-grasp": "wrap_grasp",   # IIT-AFF
}


def canonical(name: str) -> str | None:
    """The canonical spelling of a format's affordance name, or None if it is unknown.

    Matching ignores case and surrounding space (3D AffordanceNet stores ``displaY``).
    """
    key = name.strip().lower()
    if key in ALIASES:
        return ALIASES[key]
    return key if key in CANONICAL else None
