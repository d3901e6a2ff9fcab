"""The table of planners: which planner stages which affordance.

``PLANNERS`` maps a planner's name to a function ``(scene) -> None``; ``PLANNER_OF`` maps affordance words
(lower case) to planner names, synonyms included. An affordance not in it gets :func:`plan_fallback`. To teach the
renderer a new action: write ``plan_x(scene)`` (choose the view, add the agent, list what must be framed) and add
it to both tables."""
from __future__ import annotations

from collections.abc import Callable
from functools import partial

import numpy as np

from .body_actions import plan_lie, plan_sit, plan_support
from .hand_actions import plan_grip, plan_palm, plan_press
from .head_actions import plan_display, plan_wear
from .scene import Scene
from .tool_actions import plan_beat, plan_cut
from .vessel_actions import plan_contain, plan_pour

Planner = Callable[[Scene], None]

PLANNERS: dict[str, Planner] = {
    **{kind: partial(plan_grip, kind=kind) for kind in ("grasp", "wrap_grasp", "lift", "move", "open", "pull",
                                                        "hold")},
    "press": plan_press,
    "push": plan_palm,
    "support": plan_support,
    "lie": plan_lie,
    "sit": plan_sit,
    "cut": partial(plan_cut, kind="cut"),
    "stab": partial(plan_cut, kind="stab"),
    "beat": plan_beat,
    "pour": plan_pour,
    "contain": plan_contain,
    "wear": plan_wear,
    "listen": plan_wear,      # plan_wear reads ``scene.affordance`` for "listen"
    "display": plan_display,
}

PLANNER_OF: dict[str, str] = {
    "grasp": "grasp", "wrap_grasp": "wrap_grasp", "lift": "lift", "move": "move", "open": "open", "pull": "pull",
    "hold": "hold", "carry": "lift", "twist": "open", "turn": "open",
    "press": "press", "click": "press", "touch": "press", "type": "press",
    "push": "push", "support": "support", "lay": "lie", "lie": "lie", "sleep": "lie",
    "sit": "sit", "cut": "cut", "stab": "stab", "beat": "beat", "hit": "beat", "pound": "beat",
    "pour": "pour", "contain": "contain", "wear": "wear", "listen": "listen",
    "display": "display", "watch": "display",
}


def plan_fallback(scene: Scene) -> None:
    """Anything else: a grip if the region is small (under 15 cm), a flat palm if it is large."""
    if np.ptp(scene.contact, axis=0).max() < 0.15:
        plan_grip(scene, "grasp")
    else:
        plan_palm(scene)


def planner_for(affordance: str) -> Planner:
    """The planner that stages ``affordance`` (case and surrounding spaces ignored)."""
    name = PLANNER_OF.get(affordance.lower().strip())
    return PLANNERS[name] if name is not None else plan_fallback
