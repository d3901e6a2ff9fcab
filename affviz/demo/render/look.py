"""What varies with the seed: colours of the object, wall, floor, skin, clothes, props; the light; handedness."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import unit

SKIN = [(0.93, 0.76, 0.64), (0.87, 0.66, 0.52), (0.76, 0.55, 0.40), (0.58, 0.40, 0.28), (0.45, 0.30, 0.21),
        (0.96, 0.80, 0.70)]
CLOTH = [(0.20, 0.33, 0.62), (0.68, 0.18, 0.18), (0.22, 0.50, 0.33), (0.30, 0.30, 0.34), (0.85, 0.62, 0.18),
         (0.45, 0.25, 0.55), (0.15, 0.45, 0.60), (0.80, 0.40, 0.30), (0.95, 0.95, 0.93)]
PANTS = [(0.18, 0.20, 0.28), (0.25, 0.25, 0.25), (0.35, 0.28, 0.20), (0.20, 0.25, 0.40)]
HAIR = [(0.12, 0.09, 0.07), (0.30, 0.19, 0.10), (0.55, 0.40, 0.22), (0.08, 0.08, 0.08), (0.62, 0.60, 0.58)]
WALL = [((0.93, 0.93, 0.95), (0.80, 0.82, 0.86)), ((0.95, 0.92, 0.86), (0.84, 0.80, 0.72)),
        ((0.90, 0.94, 0.92), (0.76, 0.82, 0.79)), ((0.94, 0.90, 0.90), (0.82, 0.76, 0.76))]   # (top, bottom)
FLOOR = [(0.62, 0.50, 0.38), (0.55, 0.56, 0.58), (0.72, 0.66, 0.56), (0.48, 0.40, 0.34), (0.66, 0.68, 0.66)]
LIQUID = [(0.36, 0.20, 0.10), (0.55, 0.75, 0.92), (0.80, 0.45, 0.10), (0.92, 0.90, 0.84)]
PROP = [(0.80, 0.25, 0.22), (0.25, 0.45, 0.75), (0.30, 0.62, 0.40), (0.90, 0.75, 0.25)]
WATER = LIQUID[1]


@dataclass
class Look:
    object: np.ndarray
    wall: tuple            # (top colour, bottom colour) of the gradient
    floor: np.ndarray
    light: np.ndarray      # direction toward the light, camera coordinates
    skin: np.ndarray
    cloth: np.ndarray
    pants: np.ndarray
    hair: np.ndarray
    liquid: np.ndarray
    prop: np.ndarray
    right_handed: bool

    @staticmethod
    def draw(rng):
        """A look drawn from ``rng`` (the draws' order is part of the output: do not reorder)."""
        grey = rng.uniform(0.68, 0.86)
        obj = np.clip(grey + rng.normal(0, 0.025, 3), 0, 1)

        def pick(palette):
            return np.array(palette[int(rng.integers(len(palette)))], np.float64)

        wall = WALL[int(rng.integers(len(WALL)))]
        light = unit([rng.uniform(-0.7, 0.1), rng.uniform(0.45, 0.8), -rng.uniform(0.55, 0.8)])
        floor = pick(FLOOR)
        skin = pick(SKIN)
        cloth = pick(CLOTH)
        pants = pick(PANTS)
        hair = pick(HAIR)
        liquid = pick(LIQUID)
        prop = pick(PROP)
        return Look(obj, (np.array(wall[0]), np.array(wall[1])), floor, light, skin, cloth, pants, hair, liquid,
                    prop, bool(rng.random() < 0.8))
