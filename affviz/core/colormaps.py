"""Colour maps for per-point scores → uint8 RGB. One value range for every pane; NaN shows as the lowest colour.

``viridis``, ``inferno`` and the difference map (``bwr``) are matplotlib's own 256-entry tables
(``_colormap_tables.py``, written once by ``scripts/make_colormap_tables.py``) looked up as matplotlib does, so a pane
matches a matplotlib figure of the same scores; ``grey-red`` (the field's figures: not a matplotlib map) is the
linear ramp those figures use.
"""
from __future__ import annotations

import numpy as np

from affviz.core._colormap_tables import TABLES

# Control points (position in [0, 1], RGB 0..255), interpolated linearly.
_RAMPS: dict[str, np.ndarray] = {
    # The reference colouring of IAG-Net / LASO figures: grey (190, 190, 190) at 0 → red (255, 0, 0) at 1.
    "grey-red": np.array([[0.0, 190, 190, 190], [1.0, 255, 0, 0]]),
}
# matplotlib's 256-entry lookup tables (N, 3) uint8.
_TABLES: dict[str, np.ndarray] = {
    name: np.frombuffer(bytes.fromhex(hexes.replace(" ", "")), dtype=np.uint8).reshape(-1, 3)
    for name, hexes in TABLES.items()
}
# The map for differences (prediction − GT): blue below 0, near-white at 0, red above. Not offered for scores.
DIVERGING_MAP = "bwr"
_DIVERGING = _TABLES[DIVERGING_MAP]
# The perceptually ordered ones, offered for scores.
_LUTS: dict[str, np.ndarray] = {name: lut for name, lut in _TABLES.items() if name != DIVERGING_MAP}
# One colour per affordance for argmax views, distinguishable on grey: matplotlib's tab10, then tab20's light and
# tab20b's colours.
CATEGORICAL = np.array([
    [31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75], [227, 119, 194],
    [188, 189, 34], [23, 190, 207], [174, 199, 232], [255, 187, 120], [152, 223, 138], [255, 152, 150],
    [197, 176, 213], [196, 156, 148], [247, 182, 210], [219, 219, 141], [158, 218, 229], [57, 59, 121],
    [99, 121, 57], [140, 109, 49], [132, 60, 57], [123, 65, 115], [82, 84, 163]], dtype=np.uint8)
BACKGROUND = np.array([190, 190, 190], dtype=np.uint8)  # points with no affordance in argmax views

COLORMAPS = (*_RAMPS, *_LUTS)


def _interp(table: np.ndarray, t: np.ndarray) -> np.ndarray:
    t = np.clip(np.nan_to_num(t, nan=0.0), 0.0, 1.0)
    rgb = np.empty((*t.shape, 3))
    for c in (1, 2, 3):    # column by column into one array: np.stack of the three costs 10x more on an image
        if len(table) == 2 and table[0, 0] == 0.0 and table[1, 0] == 1.0:
            # one segment over [0, 1]: np.interp's own arithmetic, slope * t + fp0, without its search
            np.multiply(t, table[1, c] - table[0, c], out=rgb[..., c - 1])
            rgb[..., c - 1] += table[0, c]
        else:
            rgb[..., c - 1] = np.interp(t, table[:, 0], table[:, c])
    return np.rint(rgb, out=rgb).astype(np.uint8)


def _lookup(lut: np.ndarray, t: np.ndarray) -> np.ndarray:
    # matplotlib's rule for floats: entry floor(t * N), with t == 1 in the last entry.
    t = np.clip(np.nan_to_num(t, nan=0.0), 0.0, 1.0)
    return np.take(lut, np.minimum((t * len(lut)).astype(np.int64), len(lut) - 1), axis=0)


def _map(name: str, t: np.ndarray) -> np.ndarray:
    if name in _LUTS:
        return _lookup(_LUTS[name], t)
    if name in _RAMPS:
        return _interp(_RAMPS[name], t)
    raise ValueError(f"unknown colour map {name!r}; choose one of {', '.join(COLORMAPS)}")


def colorize(values: np.ndarray, name: str = "grey-red", *, vmin: float = 0.0, vmax: float = 1.0) -> np.ndarray:
    """(N,) scores → (N, 3) uint8 through colour map ``name`` over [vmin, vmax] (clipped outside)."""
    v = np.asarray(values, dtype=np.float64)
    return _map(name, (v - vmin) / max(vmax - vmin, 1e-12))


def grey_red(values: np.ndarray) -> np.ndarray:
    return colorize(values, "grey-red")


def diverging(values: np.ndarray, *, span: float = 1.0) -> np.ndarray:
    """(N,) signed differences in [-span, span] → (N, 3) uint8 through matplotlib's bwr, near-white at 0."""
    v = np.asarray(values, dtype=np.float64)
    return _lookup(_DIVERGING, (v / max(span, 1e-12) + 1.0) / 2.0)


def binarized(values: np.ndarray, threshold: float, name: str = "grey-red") -> np.ndarray:
    """What aIoU sees at one threshold: the map's top colour where values >= threshold, its bottom colour elsewhere."""
    return colorize((np.asarray(values) >= threshold).astype(np.float64), name)


def argmax_colors(channels: np.ndarray, *, floor: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """(A, N) scores → ((N, 3) colours of each point's strongest affordance, (N,) its index or -1 below ``floor``)."""
    c = np.asarray(channels, dtype=np.float64)
    if c.size == 0:
        return np.zeros((c.shape[-1] if c.ndim == 2 else 0, 3), np.uint8), np.full(c.shape[-1], -1)
    idx = np.argmax(c, axis=0)
    idx[c.max(axis=0) < floor] = -1
    colors = np.where(idx[:, None] >= 0, CATEGORICAL[idx % len(CATEGORICAL)], BACKGROUND)
    return colors.astype(np.uint8), idx


def colorbar(name: str, *, width: int = 256, height: int = 16, diverging_map: bool = False) -> np.ndarray:
    """An (height, width, 3) uint8 image of a colour map from its low end (left) to its high end (right)."""
    t = np.linspace(0, 1, width)
    row = _lookup(_DIVERGING, t) if diverging_map else _map(name, t)
    return np.repeat(row[None], height, axis=0)
