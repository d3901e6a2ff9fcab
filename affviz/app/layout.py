"""Where the panes go: a grid of cells on the canvas, and each object placed so that it fills its cell.

Everything here is in the camera's frame (OpenCV: +x right, +y down, +z forward) and in "tan" units, i.e. image
plane coordinates at depth 1 (x / z, y / z), so a layout does not depend on where the camera is or which way it
looks. ``grid`` chooses the cells from the canvas size in pixels; ``place`` puts one unit sphere (an object shown
normalised) per cell: along the ray through the cell's centre, at the distance where the sphere's silhouette,
projected exactly, fits the cell. Cells never overlap, so neither do the objects, from any direction.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

PANEL_PX = 420       # the floating control panel (control_width="large") covers about this much of the canvas's right
TOP_PX = 8           # margins of the grid, in pixels
BOTTOM_PX = 56       # the axes gizmo sits in the bottom-left corner
LINE_PX = 15         # one line of a pane's title / caption at zoom 1
LABEL_LINES = 6      # lines reserved above each object (title, question (2), two metric lines, latency)
LEGEND_PX = 26       # the colour bar under each object
CHAR_PX = 7.0        # a typical character's width at LINE_PX (for wrapping titles to their cell)


@dataclass(frozen=True)
class Cell:
    """One pane's place, in pixels at zoom 1 (x right, y down from the canvas's top-left corner)."""

    x0: float
    y0: float
    x1: float
    y1: float
    cx: float          # the object's centre
    cy: float
    size: float        # the side of the square the object's silhouette must fit (its unit sphere's diameter)
    half_height: float | None = None   # how far the object reaches above and below cy (None: size / 2)

    @property
    def label_y(self) -> float:
        return self.cy - (self.size / 2 if self.half_height is None else self.half_height)

    @property
    def legend_y(self) -> float:
        return self.cy + (self.size / 2 if self.half_height is None else self.half_height) + 0.5 * LEGEND_PX

    @property
    def chars(self) -> int:
        """How many characters of a title fit on one line of this cell."""
        return max(8, int((self.x1 - self.x0 - 8) / CHAR_PX))


@dataclass(frozen=True)
class Grid:
    width: int          # canvas, pixels
    height: int
    cols: int
    rows: int
    cells: tuple[Cell, ...]

    @property
    def centre(self) -> tuple[float, float]:
        xs = [c.x0 for c in self.cells] + [c.x1 for c in self.cells]
        ys = [c.y0 for c in self.cells] + [c.y1 for c in self.cells]
        return (min(xs) + max(xs)) / 2, (min(ys) + max(ys)) / 2

    @property
    def box(self) -> tuple[float, float, float, float]:
        return (min(c.x0 for c in self.cells), min(c.y0 for c in self.cells),
                max(c.x1 for c in self.cells), max(c.y1 for c in self.cells))


def thumb_px(cell: Cell) -> float:
    """The side of the interaction image shown at the right end of a pane's title lines."""
    return min(0.25 * (cell.x1 - cell.x0), LABEL_LINES * LINE_PX)


def free_width(width: int) -> int:
    """The canvas width the control panel leaves free (a narrow window docks the panel below the canvas)."""
    return width - PANEL_PX if width >= 2 * PANEL_PX else width


def grid(n: int, width: int, height: int, *, extent: tuple[float, float] = (1.0, 1.0)) -> Grid:
    """The grid of ``n`` cells that gives each object the largest square, in the free part of a canvas of
    ``width`` x ``height`` pixels. Four panes or more always get at least two rows.

    ``extent``: the object's half width and half height on screen in units of its sphere's radius (1, 1 for an
    object seen from anywhere; a flat picture seen face-on is as wide as its sphere and less high, or the reverse),
    so a picture gets the largest scale its cell's width and height allow rather than a square."""
    ex, ey = (max(float(e), 1e-6) for e in extent)
    n = max(int(n), 1)
    free = free_width(width)
    avail_h = max(height - TOP_PX - BOTTOM_PX, 60)
    best = None
    for cols in range(1, n + 1):
        rows = math.ceil(n / cols)
        if n >= 4 and rows < 2:
            continue
        cw, ch = free / cols, avail_h / rows
        size = min(0.94 * cw / ex, (ch - LABEL_LINES * LINE_PX - LEGEND_PX - 14) / ey)   # the sphere's diameter
        if best is None or size > best[0] + 1e-9:
            best = (size, cols, rows)
    assert best is not None, "one column always fits"   # (rows = n: never skipped)
    size, cols, rows = best
    size = max(size, 16.0)
    cw, ch = free / cols, avail_h / rows
    cells = []
    for i in range(n):
        r, c = divmod(i, cols)
        in_row = min(cols, n - r * cols)              # a short last row is centred
        x0 = (free - in_row * cw) / 2 + c * cw
        y0 = TOP_PX + r * ch
        cy = y0 + LABEL_LINES * LINE_PX + 8 + (ch - LABEL_LINES * LINE_PX - 8 - LEGEND_PX) / 2
        cells.append(Cell(x0, y0, x0 + cw, y0 + ch, x0 + cw / 2, cy, size,
                          None if (ex, ey) == (1.0, 1.0) else ey * size / 2))
    return Grid(int(width), int(height), cols, rows, tuple(cells))


def to_tan(px: np.ndarray, width: int, height: int, fov: float) -> np.ndarray:
    """Pixel coordinates (..., 2) → image-plane coordinates at depth 1 (x / z, y / z)."""
    t = math.tan(fov / 2) / (height / 2)
    return (np.asarray(px, dtype=np.float64) - np.array([width / 2, height / 2])) * t


def _silhouette(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact image-plane extents (lo (k, 2), hi (k, 2)) of unit spheres centred at ``c`` (k, 3), camera frame: the
    planes x = t z tangent to a sphere satisfy (cx - t cz)^2 = 1 + t^2 (likewise for y)."""
    cz = c[:, 2:3]
    xy = c[:, :2]
    root = np.sqrt(np.maximum(xy ** 2 + cz ** 2 - 1.0, 0.0))
    den = cz ** 2 - 1.0
    return (xy * cz - root) / den, (xy * cz + root) / den


def place(centres: np.ndarray, halves: np.ndarray, *, iterations: int = 40) -> np.ndarray:
    """Centres (k, 3), camera frame, of unit spheres whose silhouettes fit the squares centred at ``centres``
    (k, 2, tan units) with half-sides ``halves`` (k,): each sphere on the ray through its square's centre, at the
    nearest distance where it fits (bisection; the silhouette shrinks as the sphere moves away)."""
    t = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    h = np.asarray(halves, dtype=np.float64).reshape(-1, 1)
    ray = np.concatenate([t, np.ones((len(t), 1))], axis=1)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    lo = np.full(len(t), 1.0 + 1e-6) / ray[:, 2]       # just outside the sphere
    hi = np.maximum(lo * 2, 4.0 / np.maximum(h[:, 0], 1e-6))
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        a, b = _silhouette(ray * mid[:, None])
        fits = (np.maximum(np.abs(a - t), np.abs(b - t)) <= h).all(axis=1)
        hi = np.where(fits, mid, hi)
        lo = np.where(fits, lo, mid)
    return ray * hi[:, None]


def turn_towards(d: np.ndarray) -> np.ndarray:
    """(k, 4) wxyz quaternions of the smallest rotations taking the camera's forward axis (0, 0, 1) to the unit
    directions ``d`` (k, 3): a pane turned by it is seen along its own ray as the view's centre is seen."""
    d = np.asarray(d, dtype=np.float64).reshape(-1, 3)
    w = 1.0 + d[:, 2]
    q = np.stack([w, -d[:, 1], d[:, 0], np.zeros(len(d))], axis=1)   # (1 + z.d, z x d)
    return q / np.linalg.norm(q, axis=1, keepdims=True)
