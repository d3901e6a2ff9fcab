"""From a mesh's named parts to soft per-point affordance labels.

1. **Parts.** Every surface point gets a part name from an ordered list of :class:`PartRule` s: a rule matches
   points whose triangle's ``"object|material"`` key matches ``names`` (a regex) and where the geometric expression
   ``where`` is true; the first rule that matches wins, the rest get the model's default part. Geometric rules are
   how parts are found where a mesh has no usable names (a mug moulded in one piece: its handle is what sticks
   out of the body of revolution, its interior what faces the axis). The expression variables are listed in
   :data:`FEATURES`; they are evaluated per point (not per triangle: some triangles span a whole side).
2. **Seeds.** The points on an affordance's parts are its seeds (1, others 0), like the keypoints annotators
   click in 3D AffordanceNet. A part that covers fewer than ``min_seeds`` of the points (a door handle, a
   microwave button) is seeded with the ``min_seeds`` points nearest to its surface instead.
3. **Propagation.** As 3D AffordanceNet turns its keypoints into soft labels: label propagation (Zhou et al.,
   "Learning with local and global consistency", 2004) on a k-nearest-neighbour graph of the points,
   ``F = (I - alpha S)^-1 Y`` with ``S = D^-1/2 W D^-1/2`` and Gaussian edge weights; edges between points whose
   normals face apart (the two sides of a thin wall) are cut, so a mug's inside does not leak to its outside.
   ``F`` is divided by the propagation of an all-ones labelling: each score is the seeds' weighted share of the
   point's graph neighbourhood, ~1 inside a part, ~0.5 on its border, falling off smoothly over a few point
   spacings outside it (a small part is scaled up so that its centre reaches 1; a seed never scores below 0.5, so
   the label binarised at 0.5 always contains the whole part).
"""
from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from affviz.core.surface import sample_surface

# The variables a PartRule.where expression can use (all per point; "axis" is the vertical axis of the body).
FEATURES = {
    "x": "0..1 across the part-filtered model's bounding box, left to right",
    "y": "0..1 front (y = 0) to back",
    "z": "0..1 floor to top",
    "nx, ny, nz": "the unit normal of the point's triangle (flipped as a whole if a vessel's outer wall faces in)",
    "r": "distance from the vertical axis / the body's largest radius",
    "out": "the point lies outside the body of revolution at its height (handles, spouts)",
    "inward": "the normal faces the axis, or up from an inner bottom (a vessel's interior)",
    "side": "signed position along the longer horizontal axis, in body radii (handle on one side, spout on the other)",
    "L": "knives only: 0 at the handle end, 1 at the tip (principal axis)",
    "E": "knives only: 0 at the spine, 1 at the cutting edge (per slice across the blade)",
}


@dataclass(frozen=True)
class PartRule:
    """Points on triangles whose key matches ``names`` (case-insensitive regex search), where ``where`` holds."""

    part: str
    names: str | None = None
    where: str | None = None


# --- sampling and per-triangle geometry --------------------------------------------------------------------
def triangle_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (F, 3) and areas (F,) of the triangles (normals of zero-area triangles are 0)."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1)
    return n / np.maximum(length, 1e-300)[:, None], 0.5 * length


# --- bodies of revolution (vessels, bottles, kettles) -------------------------------------------------------
@dataclass
class _Revolution:
    centre: np.ndarray     # (2,) the vertical axis's x, y
    long_axis: int         # 0 (x) or 1 (y): the horizontal axis handles and spouts stick out along
    radius: np.ndarray     # (bins,) body radius per height slice
    max_radius: float

    @classmethod
    def fit(cls, p: np.ndarray, h: np.ndarray, band: tuple[float, float], bins: int = 24) -> _Revolution:
        """The vertical axis and radius profile of a dense surface sample ``p`` (heights ``h`` in 0..1).

        The axis is the median centre of the slices whose cross-section is round (nothing sticking out); the
        radius of a slice is its extent across the shorter horizontal axis (which handles do not widen).
        """
        ext = np.ptp(p[:, :2], axis=0)
        long_ax = 0 if ext[0] >= ext[1] else 1
        short_ax = 1 - long_ax
        centre = np.zeros(2)
        centre[short_ax] = 0.5 * (p[:, short_ax].min() + p[:, short_ax].max())
        slice_of = np.clip((h * bins).astype(int), 0, bins - 1)
        mids = []
        for i in range(bins):
            s = slice_of == i
            if s.sum() < 20:
                continue
            e_long, e_short = np.ptp(p[s, long_ax]), np.ptp(p[s, short_ax])
            if e_short > 0.5 * ext[short_ax] and e_long < 1.06 * e_short:
                mids.append(0.5 * (p[s, long_ax].min() + p[s, long_ax].max()))
        in_band = (h >= band[0]) & (h <= band[1])
        if not in_band.any():
            in_band = np.ones(len(p), bool)
        fallback = 0.5 * (p[in_band, long_ax].min() + p[in_band, long_ax].max())
        centre[long_ax] = float(np.median(mids)) if mids else fallback
        d_short = np.abs(p[:, short_ax] - centre[short_ax])
        radius = np.array([d_short[slice_of == i].max() if (slice_of == i).any() else 0.0 for i in range(bins)])
        for empty in np.flatnonzero(radius == 0):  # empty slices: the larger neighbour
            nb = [radius[j] for j in (empty - 1, empty + 1) if 0 <= j < bins and radius[j] > 0]
            radius[empty] = max(nb) if nb else radius.max()
        return cls(centre, long_ax, radius, float(radius.max()))

    def features(self, p: np.ndarray, h: np.ndarray) -> dict[str, np.ndarray]:
        d = p[:, :2] - self.centre
        rad = np.hypot(d[:, 0], d[:, 1])
        slice_of = np.clip((h * len(self.radius)).astype(int), 0, len(self.radius) - 1)
        big = max(self.max_radius, 1e-12)
        rhat = np.zeros((len(p), 3))
        rhat[:, :2] = d / np.maximum(rad, 1e-12)[:, None]
        return {"r": rad / big, "out": rad > self.radius[slice_of] * 1.06 + 0.015 * big,
                "side": d[:, self.long_axis] / big, "rhat": rhat}


# --- knives -------------------------------------------------------------------------------------------------
@dataclass
class _KnifeFrame:
    mean: np.ndarray
    along: np.ndarray      # handle end -> tip
    across: np.ndarray     # spine -> edge
    t_range: tuple[float, float]
    lo: np.ndarray         # per slice along the knife: the blade's extent across
    hi: np.ndarray

    @classmethod
    def fit(cls, p: np.ndarray, handle: np.ndarray, bins: int = 20) -> _KnifeFrame:
        """A knife frame from a dense sample ``p``; ``handle`` marks points of a named handle (may be all False).

        The long principal axis points from the handle (or, unnamed, the thicker end) to the tip; the cutting
        edge is the side of the blade that reaches farther from the handle's centre line.
        """
        mean = p.mean(0)
        q = p - mean
        _, vecs = np.linalg.eigh(q.T @ q / len(q))
        along, across, thin = vecs[:, 2], vecs[:, 1], vecs[:, 0]
        t = q @ along
        if handle.any():
            flip = t[handle].mean() > t.mean()
        else:
            th = q @ thin
            flip = np.ptp(th[t > np.quantile(t, 0.85)]) > np.ptp(th[t < np.quantile(t, 0.15)])
        if flip:
            along, t = -along, -t
        t_range = (float(t.min()), float(t.max()))
        length = (t - t_range[0]) / (t_range[1] - t_range[0])
        s = q @ across
        on_handle = handle if handle.any() else length < 0.4
        centre = s[on_handle].mean()
        blade = ~on_handle
        if s[blade].max() - centre < centre - s[blade].min():
            across, s = -across, -s
        slice_of = np.clip((length * bins).astype(int), 0, bins - 1)
        lo, hi = np.zeros(bins), np.ones(bins)
        for i in range(bins):
            m = slice_of == i
            if m.sum() >= 5:
                lo[i], hi[i] = s[m].min(), s[m].max()
        return cls(mean, along, across, t_range, lo, hi)

    def features(self, p: np.ndarray) -> dict[str, np.ndarray]:
        q = p - self.mean
        length = np.clip((q @ self.along - self.t_range[0]) / (self.t_range[1] - self.t_range[0]), 0, 1)
        i = np.clip((length * len(self.lo)).astype(int), 0, len(self.lo) - 1)
        edge = np.clip((q @ self.across - self.lo[i]) / np.maximum(self.hi[i] - self.lo[i], 1e-12), 0, 1)
        return {"L": length, "E": edge}


# --- parts --------------------------------------------------------------------------------------------------
class PartModel:
    """A triangle mesh with named triangles and part rules: the part of any point on its surface.

    ``vertices`` (V, 3) in metres, z up; ``faces`` (F, 3); ``keys`` (F,) ``"object|material"`` per triangle.
    A dense sample of ``dense`` points (seeded by ``seed``) measures the body of revolution and the knife frame
    and finds small parts' surroundings. ``knife_handle``: a regex for the handle's triangles (``""``: no named
    handle) turns on the knife features; ``axis_band``: the height band (0..1) whose centre is the fallback axis.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, keys: np.ndarray, rules: Sequence[PartRule],
                 default: str, *, knife_handle: str | None = None, axis_band: tuple[float, float] = (0.02, 0.15),
                 dense: int = 40000, seed: int = 1):
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        self.keys = np.asarray(keys, dtype=object)
        self.rules = list(rules)
        self.default = default
        self.normals, self.areas = triangle_normals(self.vertices, self.faces)
        self.lo, self.hi = self.vertices.min(0), self.vertices.max(0)
        self._matches: dict[str, np.ndarray] = {}
        self.dense_points, self.dense_faces = sample_surface(self.vertices, self.faces, dense, seed=seed)
        h = self._unit(self.dense_points)[:, 2]
        self._revolution = _Revolution.fit(self.dense_points, h, axis_band)
        # Vessel rules use normals: make the outer wall face out (some models are wound inside out).
        self.normals_flipped = False
        if any(r.where and "inward" in r.where for r in self.rules):
            f = self._revolution.features(self.dense_points, h)
            n = self.normals[self.dense_faces]
            outer = (f["r"] > 0.85) & ~f["out"] & (np.abs(n[:, 2]) < 0.7)
            if outer.sum() > 5 and np.einsum("ij,ij->i", n[outer], f["rhat"][outer]).sum() < 0:
                self.normals = -self.normals
                self.normals_flipped = True
        self._knife = None
        if knife_handle is not None:
            handle = self.matches(knife_handle)[self.dense_faces] if knife_handle else np.zeros(dense, bool)
            self._knife = _KnifeFrame.fit(self.dense_points, handle)
        self.dense_parts = self.parts(self.dense_points, self.dense_faces)

    @property
    def knife(self) -> _KnifeFrame | None:
        """The knife frame (``along``: handle -> tip, ``across``: spine -> edge), for knife specs."""
        return self._knife

    def _unit(self, p: np.ndarray) -> np.ndarray:
        return (p - self.lo) / np.maximum(self.hi - self.lo, 1e-12)

    def matches(self, names: str) -> np.ndarray:
        """(F,) whether each triangle's key matches the regex ``names``."""
        if names not in self._matches:
            rx = re.compile(names, re.IGNORECASE)
            self._matches[names] = np.array([rx.search(k) is not None for k in self.keys], dtype=bool)
        return self._matches[names]

    def features(self, points: np.ndarray, face_index: np.ndarray) -> dict[str, np.ndarray]:
        """The :data:`FEATURES` of surface points (and ``abs``), for the rules' expressions."""
        u = self._unit(points)
        n = self.normals[face_index]
        rev = self._revolution.features(points, u[:, 2])
        towards_axis = np.einsum("ij,ij->i", n, rev["rhat"])
        inner_bottom = (n[:, 2] > 0.5) & (u[:, 2] > 0.03) & (rev["r"] < 0.85) & (np.abs(towards_axis) < 0.5)
        env = {"x": u[:, 0], "y": u[:, 1], "z": u[:, 2], "nx": n[:, 0], "ny": n[:, 1], "nz": n[:, 2],
               "r": rev["r"], "out": rev["out"], "side": rev["side"], "inward": (towards_axis < -0.3) | inner_bottom,
               "abs": np.abs}
        if self._knife is not None:
            env.update(self._knife.features(points))
        return env

    def parts(self, points: np.ndarray, face_index: np.ndarray) -> np.ndarray:
        """(N,) the part name of each point (``face_index``: its triangle), by the first matching rule."""
        env = self.features(points, face_index)
        part = np.full(len(points), "", dtype=object)
        for rule in self.rules:
            sel = part == ""
            if rule.names:
                sel &= self.matches(rule.names)[face_index]
            if rule.where:
                try:
                    sel &= np.asarray(eval(rule.where, {"__builtins__": {}}, env), dtype=bool)  # our rules, no builtins
                except Exception as exc:  # a typo in a rule of the selection
                    raise ValueError(f"part rule {rule.part!r}: cannot evaluate {rule.where!r} ({exc})") from exc
            part[sel] = rule.part
        part[part == ""] = self.default
        return part


# --- soft labels --------------------------------------------------------------------------------------------
def propagation_operator(points: np.ndarray, normals: np.ndarray, *, k: int = 12, alpha: float = 0.95,
                         max_turn: float = -0.5):
    """A solver of ``(I - alpha S) F = Y`` on the k-nearest-neighbour graph of ``points``.

    Edge weights are ``exp(-d^2 / 2 s^2)`` with ``s`` the median neighbour distance; an edge is cut where the two
    normals' dot product is below ``max_turn`` (opposite sides of a thin wall). Returns ``solve(Y) -> F``.
    """
    from scipy import sparse
    from scipy.sparse.linalg import splu
    from scipy.spatial import cKDTree

    n = len(points)
    dist, nb = cKDTree(points).query(points, k=k + 1)
    dist, nb = dist[:, 1:], nb[:, 1:]
    s = float(np.median(dist)) or 1.0
    rows = np.repeat(np.arange(n), k)
    w = np.exp(-(dist.ravel() ** 2) / (2 * s * s))
    w *= np.einsum("ij,ij->i", normals[rows], normals[nb.ravel()]) > max_turn
    graph = sparse.coo_matrix((w, (rows, nb.ravel())), shape=(n, n)).tocsr()
    graph = graph.maximum(graph.T)  # symmetric: i is near j if either has the other among its k nearest
    d = 1.0 / np.sqrt(np.maximum(np.asarray(graph.sum(1)).ravel(), 1e-12))
    s_norm = sparse.diags(d) @ graph @ sparse.diags(d)
    lu = splu((sparse.identity(n, format="csc") - alpha * s_norm).tocsc())
    return lu.solve


def seed_points(part_of_point: np.ndarray, parts: Sequence[str], model: PartModel, points: np.ndarray,
                *, min_seeds: int = 16) -> np.ndarray:
    """(N,) bool: points on ``parts``; a part too small to hold ``min_seeds`` points gives its nearest points.

    Returns all False when none of ``parts`` exists on the model.
    """
    from scipy.spatial import cKDTree

    seeds = np.isin(part_of_point, list(parts))
    on_dense = np.isin(model.dense_parts, list(parts))
    if not on_dense.any() and not seeds.any():
        return seeds
    if seeds.sum() < min_seeds and on_dense.any():
        dist, _ = cKDTree(model.dense_points[on_dense]).query(points)
        seeds[np.argsort(dist, kind="stable")[:min_seeds]] = True
    return seeds


def soft_labels(seeds: Mapping[str, np.ndarray], solve) -> dict[str, np.ndarray]:
    """Soft labels (N,) float32 in [0, 1] per affordance from boolean seeds, through ``solve`` (see above).

    ``F`` is divided by the propagation of an all-ones labelling, which makes each score the seeds' weighted
    share of the point's neighbourhood: ~1 inside a part, ~0.5 on its border, falling off smoothly outside.
    A small part whose best score stays below 1 is scaled up so that its centre reaches 1; seeds never score
    below 0.5, so the binarised label (>= 0.5, as the field evaluates) contains the whole part.
    """
    names = [a for a, s in seeds.items() if s.any()]
    if not names:
        return {}
    y = np.stack([seeds[a].astype(np.float64) for a in names] + [np.ones(len(seeds[names[0]]))], axis=1)
    f = solve(y)
    share = f[:, :-1] / np.maximum(f[:, -1:], 1e-300)
    out = {}
    for j, a in enumerate(names):
        top = float(share[seeds[a], j].max())
        score = np.clip(share[:, j] / min(max(top, 1e-12), 1.0), 0.0, 1.0)
        score[seeds[a]] = np.maximum(score[seeds[a]], 0.5)  # the binarised label (>= 0.5) holds the whole part
        out[a] = score.astype(np.float32)
    return out
