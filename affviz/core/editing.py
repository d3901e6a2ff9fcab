"""The editing engine behind the viewer's Editing mode: Blender-style weight painting of soft labels (numpy + scipy).

Everything works on one channel at a time — ``values`` (N,) floats in [0, 1], one per point — and on the object's
points (N, 3) in the *points' own frame* (the frame the values were stored with; see :meth:`Camera.relative_to` and
:func:`ray_to_frame` when a pane places the object somewhere else in the scene).

- :class:`PointIndex` — the KD-tree, a lazily built kNN graph and the object's scale, shared by every tool.
- Picking: :func:`pick_ray` (click ray → point), :func:`visible_mask` (hidden-point removal),
  :class:`Camera` + :func:`project` + :func:`box_select` (viser's rectangle select) + :func:`polygon_select`.
- Painting: :func:`brush` (one dab), :func:`apply_to_selection`, :func:`fill_region`.
- Selections: :func:`grow`, :func:`shrink`, :func:`select_region`, :func:`grow_region` (region growing that stops at
  creases — normals and curvature by PCA of the neighbours, :attr:`PointIndex.normals` — or at a label edge).
- Pictures (a 2D sample: its points are its pixels, :class:`~affviz.core.sample.ImageGrid`): the magic wand
  :func:`select_similar_color` / :func:`fill_similar_color` (RGB or CIELAB distance, contiguous or anywhere).
- Whole channel: :func:`smooth`, :func:`binarize`.
- :class:`UndoStack` — undo/redo as per-edit diffs, strokes grouped into one step, ``dirty`` against the saved values.

Tools never modify their input: they return new values (same dtype as the input, clipped to [0, 1]) and, for local
tools, the indices they touched, which :meth:`UndoStack.apply` takes to keep a dab O(points touched).

Camera conventions are viser's (checked in viser 1.1.1's ``_viser.py`` ``CameraHandle`` and the client's
``CameraControls.tsx`` / ``utils/pointerCoords.ts``): ``position``/``wxyz`` are ``T_world_camera`` ("P_world = [R | t]
p_camera") with an OpenCV camera frame — +x right, +y down, +z forward —, ``fov`` is the *vertical* field of view in
radians, ``aspect`` is width / height, and screen coordinates are normalised to [0, 1] with (0, 0) the top-left corner
and (1, 1) the bottom-right one (the rect-select ``screen_min``/``screen_max``, click ``screen_pos`` and drag
``end_screen_pos``).
"""
from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import breadth_first_order
from scipy.spatial import ConvexHull, QhullError, cKDTree

from affviz.core.arrays import outside_unit, unit_range_problem
from affviz.core.errors import LabelError

__all__ = [
    "PointIndex", "Camera", "pick_ray", "visible_mask", "project", "box_select", "polygon_select", "depth_visible",
    "ray_to_frame",
    "brush", "falloff_weights", "apply_to_selection", "grow", "shrink", "select_region", "fill_region",
    "grow_region", "estimate_normals", "REGION_BOUNDS",
    "smooth", "binarize", "Step", "UndoStack", "FALLOFFS", "BRUSH_MODES", "SELECTION_MODES",
    "rgb_to_lab", "select_similar_color", "fill_similar_color", "COLOR_DISTANCES",
]

FALLOFFS = ("smooth", "linear", "constant")
BRUSH_MODES = ("set", "add", "subtract", "erase", "smooth")
SELECTION_MODES = ("set", "add", "subtract", "clear")
REGION_BOUNDS = ("creases", "label edge", "creases + label edge")   # what stops grow_region

Falloff = Literal["smooth", "linear", "constant"]
BrushMode = Literal["set", "add", "subtract", "erase", "smooth"]
SelectionMode = Literal["set", "add", "subtract", "clear"]


# --------------------------------------------------------------------------------------------------------------
# Index


class PointIndex:
    """Spatial index of one object's points, built once per object and shared by every tool.

    ``points`` (N, 3), any float dtype (kept as a float64 copy). ``k`` is the number of neighbours of the kNN graph
    (capped at N - 1) used by smoothing, grow/shrink and region fill; the graph is built on first use. On a
    picture's pixel grid pass ``k=8``, the 8-neighbourhood: with 10 the tree takes 2 of the 4 pixels at distance 2
    (ties broken by index: above and left), so smoothing would pull towards them.

    Attributes: ``points`` (N, 3) float64 read-only, ``n``, ``k``, ``tree`` (``scipy.spatial.cKDTree``),
    ``center`` (3,) bounding-box centre, ``size`` bounding-box diagonal (the object's scale: give UI radii as a
    fraction of it, ``radius=0.05 * index.size``), ``radius`` = ``size / 2``.
    """

    def __init__(self, points: np.ndarray, *, k: int = 10):
        pts = np.array(points, dtype=np.float64, copy=True)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
            raise ValueError(f"points must have shape (N, 3) with N >= 1, got {pts.shape}")
        if not np.isfinite(pts).all():
            bad = int(np.flatnonzero(~np.isfinite(pts).all(axis=1))[0])
            raise ValueError(f"points[{bad}] is not finite ({pts[bad]}) — drop or repair non-finite points first")
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        pts.setflags(write=False)
        self.points = pts
        self.n = int(pts.shape[0])
        self.k = int(min(k, self.n - 1))
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        self.center = (lo + hi) / 2
        self.size = float(np.linalg.norm(hi - lo))
        self.radius = self.size / 2
        self.tree = cKDTree(pts)
        self._neighbors: np.ndarray | None = None
        self._distances: np.ndarray | None = None
        self._graph: csr_matrix | None = None
        self._spacing: float | None = None
        self._normals: tuple[np.ndarray, np.ndarray] | None = None
        self._visible_cache: tuple[bytes, float, np.ndarray] | None = None
        self._lock = threading.Lock()

    def __repr__(self) -> str:
        return f"PointIndex(n={self.n}, k={self.k}, size={self.size:.4g})"

    def prepare(self) -> PointIndex:
        """Build the kNN graph now (~0.25 s at 100k points) instead of inside the first smooth dab, grow or fill:
        call it when the user enters Editing mode, e.g. off the event loop. Returns self."""
        _ = self.graph  # the property builds the graph on first read
        return self

    def _build_knn(self) -> None:
        with self._lock:
            if self._neighbors is not None:
                return
            n, k = self.n, self.k
            if k == 0:
                self._neighbors = np.zeros((n, 0), dtype=np.intp)
                self._distances = np.zeros((n, 0))
                return
            dist, idx = self.tree.query(self.points, k=k + 1)
            idx = np.asarray(idx, dtype=np.intp).reshape(n, k + 1)
            dist = np.asarray(dist).reshape(n, k + 1)
            # Drop each point itself; with duplicate points it may not come first (or at all: then drop the last).
            keep = idx != np.arange(n)[:, None]
            no_self = keep.all(axis=1)
            keep[no_self, -1] = False
            self._distances = dist[keep].reshape(n, k)
            self._neighbors = idx[keep].reshape(n, k)

    @property
    def neighbors(self) -> np.ndarray:
        """(N, k) intp: each point's k nearest other points, nearest first (built on first use)."""
        if self._neighbors is None:
            self._build_knn()
        assert self._neighbors is not None  # set by _build_knn
        return self._neighbors

    @property
    def neighbor_distances(self) -> np.ndarray:
        """(N, k) float64: distances to :attr:`neighbors`."""
        if self._distances is None:
            self._build_knn()
        assert self._distances is not None  # set by _build_knn
        return self._distances

    @property
    def spacing(self) -> float:
        """Median distance from a point to its nearest other point (the sampling density; estimated from up to 4,096
        points without building the kNN graph); 0 for one point."""
        if self._spacing is None:
            if self.n < 2:
                self._spacing = 0.0
            elif self._distances is not None:
                self._spacing = float(np.median(self._distances[:, 0]))
            else:
                sample = self.points[:: max(1, self.n // 4096)]
                d, _ = self.tree.query(sample, k=2)
                self._spacing = float(np.median(d[:, 1]))
        return self._spacing

    @property
    def graph(self) -> csr_matrix:
        """(N, N) symmetric CSR adjacency (float32 ones) of the kNN graph: i ~ j when either is a kNN of the other."""
        if self._graph is None:
            nb = self.neighbors  # (the lock is not needed: a race builds the same graph twice)
            n, k = nb.shape
            rows = np.repeat(np.arange(n, dtype=np.intp), k)
            a = csr_matrix((np.ones(n * k, dtype=np.float32), (rows, nb.ravel())), shape=(n, n))
            a = (a + a.T).tocsr()
            a.data[:] = 1.0
            self._graph = a
        return self._graph

    @property
    def normals(self) -> np.ndarray:
        """(N, 3) unit surface normals (unsigned: a point cloud has no inside), by :func:`estimate_normals`."""
        if self._normals is None:
            self._normals = estimate_normals(self)
        return self._normals[0]

    @property
    def curvature(self) -> np.ndarray:
        """(N,) surface variation in [0, 1/3]: ~0 on a flat patch, large at creases and corners."""
        if self._normals is None:
            self._normals = estimate_normals(self)
        return self._normals[1]

    def ball(self, center: int | np.ndarray | Sequence[float], radius: float) -> np.ndarray:
        """(M,) intp, sorted: the points at distance <= ``radius`` from ``center`` (a point index or a (3,)
        position)."""
        c = self.position(center)
        if not (np.isfinite(radius) and radius >= 0):
            raise ValueError(f"radius must be a finite number >= 0, got {radius}")
        idx = self.tree.query_ball_point(c, float(radius), return_sorted=True)
        return np.asarray(idx, dtype=np.intp)

    def position(self, center: int | np.ndarray | Sequence[float]) -> np.ndarray:
        """(3,) float64: ``center`` itself when it is a position, the point's position when it is an index."""
        if isinstance(center, (int, np.integer)):
            i = int(center)
            if not -self.n <= i < self.n:
                raise IndexError(f"point index {i} is out of range for an object with {self.n} points")
            return self.points[i]
        c = np.asarray(center, dtype=np.float64).reshape(-1)
        if c.shape != (3,) or not np.isfinite(c).all():
            raise ValueError(f"center must be a point index or a finite (3,) position, got {center!r}")
        return c

    def visible(self, viewpoint: Camera | np.ndarray | Sequence[float], *, radius_factor: float = 100.0
                ) -> np.ndarray:
        """:func:`visible_mask` of these points, cached for the last viewpoint (a stroke or a repeated box select
        from an unmoved camera costs nothing). Returns a read-only (N,) bool array."""
        c = _viewpoint(viewpoint)
        key = c.tobytes()
        cached = self._visible_cache
        if cached is not None and cached[0] == key and cached[1] == radius_factor:
            return cached[2]
        m = visible_mask(self.points, c, radius_factor=radius_factor)
        m.setflags(write=False)
        self._visible_cache = (key, radius_factor, m)
        return m


def _points_of(points: np.ndarray | PointIndex) -> np.ndarray:
    if isinstance(points, PointIndex):
        return points.points
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    return p


def estimate_normals(index: PointIndex) -> tuple[np.ndarray, np.ndarray]:
    """PCA of each point's neighbourhood (itself and its k nearest neighbours): (normals (N, 3), the eigenvector of
    the smallest eigenvalue of the neighbourhood's covariance; curvature (N,), the surface variation
    λ_min / (λ_0 + λ_1 + λ_2) of Pauly et al. 2002). Points with fewer than 2 neighbours get normal (0, 0, 1) and
    curvature 0. Both arrays are read-only."""
    nb = index.neighbors
    n = index.n
    if nb.shape[1] < 2:
        normals, curv = np.tile([0.0, 0.0, 1.0], (n, 1)), np.zeros(n)
    else:
        hood = index.points[np.concatenate([np.arange(n)[:, None], nb], axis=1)]    # (N, k + 1, 3)
        hood = hood - hood.mean(axis=1, keepdims=True)
        cov = np.einsum("nki,nkj->nij", hood, hood)
        eigval, eigvec = np.linalg.eigh(cov)                                         # ascending eigenvalues
        normals = eigvec[:, :, 0]
        total = eigval.sum(axis=1)
        curv = np.divide(np.clip(eigval[:, 0], 0.0, None), total, out=np.zeros(n), where=total > 0)
    normals.setflags(write=False)
    curv.setflags(write=False)
    return normals, curv


# --------------------------------------------------------------------------------------------------------------
# Camera, projection, picking


def _quat_to_matrix(wxyz: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(wxyz, dtype=np.float64) / np.linalg.norm(wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrix → unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    m = np.asarray(r, dtype=np.float64)
    t = np.trace(m)
    if t > 0:
        s = 2 * np.sqrt(1 + t)
        q = [s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2 * np.sqrt(1 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2 * np.sqrt(1 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2 * np.sqrt(1 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4]
    quat = np.array(q)
    quat /= np.linalg.norm(quat)
    return quat if quat[0] >= 0 else -quat


@dataclass(frozen=True)
class Camera:
    """A viewer camera in viser's conventions.

    ``position`` (3,) and ``wxyz`` (4,) are ``T_world_camera`` (``P_world = R @ p_camera + position``) with the
    OpenCV camera frame: +x right, +y down, +z forward (the viewing direction). ``fov`` is the vertical field of view
    in radians; ``aspect`` is width / height. Build one from a viser ``CameraHandle`` (``client.camera``) with
    :meth:`from_viser`, or from a target with :meth:`look_at`.
    """

    position: np.ndarray
    wxyz: np.ndarray
    fov: float
    aspect: float

    def __post_init__(self):
        p = np.asarray(self.position, dtype=np.float64).reshape(3)
        q = np.asarray(self.wxyz, dtype=np.float64).reshape(4)
        if not (np.isfinite(p).all() and np.isfinite(q).all() and np.linalg.norm(q) > 0):
            raise ValueError(f"camera position {p} / wxyz {q} must be finite, with a non-zero quaternion")
        if not (0 < self.fov < np.pi) or not (self.aspect > 0 and np.isfinite(self.aspect)):
            raise ValueError(f"camera fov must be in (0, pi) radians and aspect > 0, got fov={self.fov}, "
                             f"aspect={self.aspect}")
        object.__setattr__(self, "position", p)
        object.__setattr__(self, "wxyz", q / np.linalg.norm(q))
        object.__setattr__(self, "fov", float(self.fov))
        object.__setattr__(self, "aspect", float(self.aspect))

    @classmethod
    def from_viser(cls, handle) -> Camera:
        """From anything with viser ``CameraHandle``'s ``position``, ``wxyz``, ``fov`` and ``aspect``."""
        return cls(position=np.array(handle.position), wxyz=np.array(handle.wxyz), fov=float(handle.fov),
                   aspect=float(handle.aspect))

    @classmethod
    def look_at(cls, position: Sequence[float], target: Sequence[float], *, up: Sequence[float] = (0.0, 0.0, 1.0),
                fov: float = np.deg2rad(75.0), aspect: float = 1.0) -> Camera:
        """A camera at ``position`` looking at ``target`` with ``up`` pointing up on screen (viser's orientation
        rule for ``look_at`` / ``up_direction``; ``up`` must not be parallel to the viewing direction)."""
        p = np.asarray(position, dtype=np.float64)
        z = np.asarray(target, dtype=np.float64) - p
        if np.linalg.norm(z) == 0:
            raise ValueError("camera target must differ from its position")
        z /= np.linalg.norm(z)
        u = np.asarray(up, dtype=np.float64)
        y = -(u - (u @ z) * z)
        if np.linalg.norm(y) < 1e-12:
            raise ValueError(f"camera up {tuple(u)} is parallel to the viewing direction {tuple(z)}")
        y /= np.linalg.norm(y)
        x = np.cross(y, z)
        return cls(position=p, wxyz=_matrix_to_quat(np.stack([x, y, z], axis=1)), fov=fov, aspect=aspect)

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) R_world_camera: its columns are the camera's right, down and forward axes in world coordinates."""
        return _quat_to_matrix(self.wxyz)

    @property
    def forward(self) -> np.ndarray:
        """(3,) unit viewing direction in world coordinates."""
        return self.rotation[:, 2]

    def ray(self, screen_pos: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """The ray through normalised screen coordinates ``screen_pos`` (u, v) ((0, 0) top-left): (origin (3,),
        unit direction (3,)) in world coordinates — what viser's click event sends, for drag ``end_screen_pos``."""
        u, v = (float(s) for s in screen_pos)
        t = np.tan(self.fov / 2)
        d_cam = np.array([(2 * u - 1) * t * self.aspect, (2 * v - 1) * t, 1.0])
        d = self.rotation @ d_cam
        return self.position.copy(), d / np.linalg.norm(d)

    def relative_to(self, position: np.ndarray | Sequence[float],
                    wxyz: np.ndarray | Sequence[float] = (1.0, 0.0, 0.0, 0.0)) -> Camera:
        """This camera expressed in the frame of a scene node at ``position`` / ``wxyz`` (T_world_node), e.g. a pane
        that shows the object offset: project the object's own points with the returned camera."""
        r_node = _quat_to_matrix(np.asarray(wxyz, dtype=np.float64))
        p = r_node.T @ (self.position - np.asarray(position, dtype=np.float64))
        return Camera(position=p, wxyz=_matrix_to_quat(r_node.T @ self.rotation), fov=self.fov, aspect=self.aspect)


def ray_to_frame(origin: np.ndarray | Sequence[float], direction: np.ndarray | Sequence[float], *,
                 position: np.ndarray | Sequence[float],
                 wxyz: np.ndarray | Sequence[float] = (1.0, 0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """A world ray (origin (3,), direction (3,)) expressed in the frame of a scene node at ``position`` / ``wxyz``
    (T_world_node): use it to pick in an object drawn at an offset (a pane)."""
    r = _quat_to_matrix(np.asarray(wxyz, dtype=np.float64))
    o = r.T @ (np.asarray(origin, dtype=np.float64) - np.asarray(position, dtype=np.float64))
    return o, r.T @ np.asarray(direction, dtype=np.float64)


def _viewpoint(viewpoint) -> np.ndarray:
    c = viewpoint.position if isinstance(viewpoint, Camera) else viewpoint
    c = np.asarray(c, dtype=np.float64).reshape(-1)
    if c.shape != (3,) or not np.isfinite(c).all():
        raise ValueError(f"viewpoint must be a Camera or a finite (3,) position, got {viewpoint!r}")
    return c


def project(points: np.ndarray | PointIndex, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Project points (N, 3) with ``camera``: (screen (N, 2) normalised (u, v) with (0, 0) the top-left corner and
    (1, 1) the bottom-right one, like viser's rect select; depth (N,) along the viewing direction, > 0 in front).
    Points at or behind the camera plane get NaN screen coordinates."""
    p = _points_of(points)
    pc = (p - camera.position) @ camera.rotation          # rows: R^T (p - t), camera (OpenCV) coordinates
    z = pc[:, 2]
    t = np.tan(camera.fov / 2)
    screen = np.full((p.shape[0], 2), np.nan)
    front = z > 0
    zf = z[front]
    screen[front, 0] = 0.5 + 0.5 * pc[front, 0] / (zf * t * camera.aspect)
    screen[front, 1] = 0.5 + 0.5 * pc[front, 1] / (zf * t)
    return screen, z


def box_select(points: np.ndarray | PointIndex, screen_min: Sequence[float], screen_max: Sequence[float], *,
               camera: Camera, visible_only: bool = False, mask: np.ndarray | None = None,
               radius_factor: float = 100.0) -> np.ndarray:
    """(N,) bool: the points in front of ``camera`` whose projection falls in the screen rectangle (normalised, (0, 0)
    top-left; corners in any order; edges included). ``visible_only`` also drops the points hidden from the camera
    (:func:`visible_mask`, cached when ``points`` is a :class:`PointIndex`); ``mask`` (N,) bool restricts to some
    points."""
    screen, depth = project(points, camera)
    a, b = np.asarray(screen_min, dtype=np.float64), np.asarray(screen_max, dtype=np.float64)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    with np.errstate(invalid="ignore"):
        sel = (depth > 0) & (screen >= lo).all(axis=1) & (screen <= hi).all(axis=1)
    if mask is not None:
        sel &= _bool_mask(mask, sel.shape[0])
    if visible_only and sel.any():
        sel &= _visible(points, camera, radius_factor)
    return sel


def _visible(points: np.ndarray | PointIndex, camera: Camera, radius_factor: float) -> np.ndarray:
    """The selections' visibility test: cached on a PointIndex, else computed for these points."""
    if isinstance(points, PointIndex):
        return points.visible(camera, radius_factor=radius_factor)
    return visible_mask(points, camera.position, radius_factor=radius_factor)


def depth_visible(points: np.ndarray | PointIndex, camera: Camera, *, splat: float,
                  tolerance: float | None = None) -> np.ndarray:
    """(N,) bool: the points drawn in front, as the viewer's depth test sees them. Each point is drawn as a disc of
    diameter ``splat`` (the rendered point size, in the points' units; taken at the object's median depth); a point
    is visible when no disc drawn over it lies more than ``tolerance`` (default ``splat``) nearer. On a surface seen
    at a slant the depth changes across a disc: with a :class:`PointIndex` its normals widen each point's tolerance
    by that change, so a slanted face is not hidden by itself. Unlike :func:`visible_mask` it keeps every point of a
    front surface, so a dab paints the whole patch under the brush. O(N) on a screen grid of half-splat cells."""
    screen, depth = project(points, camera)
    front = np.flatnonzero(depth > 0)
    out = np.zeros(depth.shape[0], dtype=bool)
    if front.size == 0:
        return out
    if not splat > 0:
        raise ValueError(f"splat must be > 0, got {splat}")
    z = depth[front]
    xy = screen[front] * [camera.aspect, 1.0]                   # square cells: u scaled to v's units
    cell = float(splat) / (4 * np.median(z) * np.tan(camera.fov / 2))   # half the disc's diameter on screen
    cell = max(cell, float(np.ptp(xy, axis=0).max()) / 1024)   # (a bounded grid)
    ij = np.floor((xy - xy.min(axis=0)) / cell).astype(np.int64) + 1
    shape = tuple(ij.max(axis=0) + 2)
    nearest = np.full(shape, np.inf)
    np.minimum.at(nearest, (ij[:, 0], ij[:, 1]), z)
    # A disc covers its cell and the 8 around it: take the nearest depth over each 3 x 3 block.
    covered = nearest.copy()
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            covered[1:-1, 1:-1] = np.minimum(covered[1:-1, 1:-1], nearest[1 + di:shape[0] - 1 + di,
                                                                          1 + dj:shape[1] - 1 + dj])
    tol = np.full(z.shape, float(splat) if tolerance is None else float(tolerance))
    if isinstance(points, PointIndex):
        # Depth change across a disc's reach (0.75 splat) on a plane whose normal makes angle a with the view:
        # reach · tan(a), capped at grazing angles.
        view = points.points[front] - camera.position
        cos = np.abs(np.einsum("ij,ij->i", points.normals[front], view)) / np.linalg.norm(view, axis=1)
        tan = np.sqrt(np.clip(1.0 - cos ** 2, 0.0, 1.0)) / np.maximum(cos, 0.3)
        tol += 0.75 * float(splat) * tan
    out[front] = z <= covered[ij[:, 0], ij[:, 1]] + tol
    return out


def polygon_select(points: np.ndarray | PointIndex, polygon: np.ndarray | Sequence[Sequence[float]], *, camera: Camera,
                   visible_only: bool = False, mask: np.ndarray | None = None,
                   radius_factor: float = 100.0) -> np.ndarray:
    """(N,) bool: the points in front of ``camera`` whose projection falls inside ``polygon`` — (M, 2) screen
    vertices in :func:`project`'s normalised coordinates, in click order, closed implicitly (M >= 3; it may be
    concave or cross itself: the even-odd rule decides). ``visible_only`` and ``mask`` as in :func:`box_select`."""
    poly = np.asarray(polygon, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or poly.shape[0] < 3 or not np.isfinite(poly).all():
        raise ValueError(f"a polygon needs at least 3 finite (u, v) vertices, got shape {poly.shape}")
    screen, depth = project(points, camera)
    sel = depth > 0
    if mask is not None:
        sel &= _bool_mask(mask, sel.shape[0])
    ids = np.flatnonzero(sel)
    inside = _inside_polygon(screen[ids], poly)
    sel[:] = False
    sel[ids[inside]] = True
    if visible_only and sel.any():
        sel &= _visible(points, camera, radius_factor)
    return sel


def _inside_polygon(xy: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(P,) bool, even-odd rule: a horizontal ray from each point crosses the polygon's edges an odd number of
    times. One pass per edge, vectorised over the points."""
    x, y = xy[:, 0], xy[:, 1]
    inside = np.zeros(xy.shape[0], dtype=bool)
    for (x0, y0), (x1, y1) in zip(poly, np.roll(poly, -1, axis=0)):
        if y0 == y1:
            continue                                   # a horizontal edge is never crossed by a horizontal ray
        straddles = (y0 > y) != (y1 > y)
        x_cross = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= straddles & (x < x_cross)
    return inside


def visible_mask(points: np.ndarray | PointIndex, viewpoint: Camera | np.ndarray | Sequence[float], *,
                 radius_factor: float = 100.0) -> np.ndarray:
    """(N,) bool: the points not occluded as seen from ``viewpoint`` (a :class:`Camera` or a (3,) position), by
    hidden-point removal (Katz, Tal & Basri 2007): spherically flip the points about the viewpoint with a sphere of
    radius ``radius_factor`` × the farthest point's distance and keep those on the convex hull of the flipped points
    and the viewpoint. Larger ``radius_factor`` keeps more points (less strict behind nearer parts; 10 already hides
    some unoccluded points at grazing angles, above ~300 precision loss lets occluded points through); 100 follows
    Open3D's example. Approximate at silhouettes: points a few degrees past the horizon of a curved surface can count
    as visible. Needs no camera orientation (points behind the camera count as visible: intersect with the view).
    Falls back to all-visible for degenerate input (fewer than 4 points, all points collinear with the viewpoint),
    and returns all-visible for points on one plane (a picture's pixels: nothing of a plane is hidden by itself)."""
    p = _points_of(points) - _viewpoint(viewpoint)
    n = p.shape[0]
    if n < 4 or _planar(p):
        return np.ones(n, dtype=bool)   # a plane (a picture's pixels) hides none of itself: skip the hull (~10 s)
    norm = np.linalg.norm(p, axis=1)
    at_eye = norm <= 0
    norm[at_eye] = 1.0
    r = norm.max() * float(radius_factor)
    flipped = p + (2 * (r - norm) / norm)[:, None] * p
    try:
        hull = ConvexHull(np.vstack([flipped, np.zeros((1, 3))]))
    except (QhullError, ValueError):
        return np.ones(n, dtype=bool)
    vis = np.zeros(n + 1, dtype=bool)
    vis[hull.vertices] = True
    vis = vis[:n]
    vis |= at_eye
    return vis


def _planar(p: np.ndarray) -> bool:
    """Whether points (N, 3) lie on one plane (to float32 precision of their extent): the smallest principal axis
    of their spread is ~0."""
    centred = p - p.mean(axis=0)
    cov = centred.T @ centred / len(p)
    eig = np.linalg.eigvalsh(cov)
    return bool(eig[-1] > 0 and eig[0] <= 1e-12 * eig[-1])


def pick_ray(index: PointIndex, origin: np.ndarray | Sequence[float], direction: np.ndarray | Sequence[float], *,
             tolerance: float | None = None, max_distance: float | None = None,
             mask: np.ndarray | None = None) -> int | None:
    """The point a click ray hits: among the points within ``tolerance`` of the ray (a tube; default 2 × the point
    spacing — pass about half the rendered ``point_size`` when it is larger), in front of ``origin`` and at most
    ``max_distance`` along it, take the front layer (within ``tolerance`` of the nearest one along the ray) and return
    the one nearest the ray; None when the ray misses. ``origin`` (3,), ``direction`` (3,) in the points' frame
    (viser's click ``ray_origin``/``ray_direction``; see :func:`ray_to_frame`); ``mask`` (N,) bool restricts to some
    points. O(N) vectorised: ~1–3 ms at 100k points."""
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    d = np.asarray(direction, dtype=np.float64).reshape(3)
    dn = np.linalg.norm(d)
    if dn == 0 or not (np.isfinite(o).all() and np.isfinite(d).all()):
        raise ValueError(f"ray origin {o} / direction {d} must be finite with a non-zero direction")
    d = d / dn
    tol = float(tolerance) if tolerance is not None else 2.0 * index.spacing
    if tol <= 0:
        tol = 1e-3 * max(index.size, 1e-12)
    rel = index.points - o
    t = rel @ d
    perp2 = np.einsum("ij,ij->i", rel, rel) - t * t
    cand = (t > 0) & (perp2 <= tol * tol)
    if max_distance is not None:
        cand &= t <= max_distance
    if mask is not None:
        cand &= _bool_mask(mask, index.n)
    ids = np.flatnonzero(cand)
    if ids.size == 0:
        return None
    tc = t[ids]
    front = ids[tc <= tc.min() + tol]
    return int(front[np.argmin(perp2[front])])


# --------------------------------------------------------------------------------------------------------------
# Painting


def _values_of(values: np.ndarray, n: int | None = None) -> np.ndarray:
    v = np.asarray(values)
    if not np.issubdtype(v.dtype, np.floating):
        v = v.astype(np.float32)
    if v.ndim != 1:
        raise ValueError(f"values must have shape (N,), got {v.shape}")
    if n is not None and v.shape[0] != n:
        raise ValueError(f"values has {v.shape[0]} entries but the object has {n} points")
    return v


def _bool_mask(mask, n: int) -> np.ndarray:
    m = np.asarray(mask)
    if m.dtype != bool:
        idx = m.astype(np.intp).reshape(-1)
        m = np.zeros(n, dtype=bool)
        m[idx] = True
        return m
    if m.shape != (n,):
        raise ValueError(f"mask has shape {m.shape}, expected ({n},)")
    return m


def _indices_of(selection, n: int) -> np.ndarray:
    s = np.asarray(selection)
    if s.dtype == bool:
        if s.shape != (n,):
            raise ValueError(f"selection has shape {s.shape}, expected ({n},)")
        return np.flatnonzero(s)
    idx = np.unique(s.astype(np.intp).reshape(-1))
    if idx.size and (idx[0] < 0 or idx[-1] >= n):
        raise IndexError(f"selection holds indices outside [0, {n})")
    return idx


def _unit(name: str, x: float) -> float:
    x = float(x)
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {x}")
    return x


def falloff_weights(x: np.ndarray, falloff: Falloff = "smooth") -> np.ndarray:
    """Brush falloff at normalised distances ``x`` = d / radius (clamped to [0, 1]): "smooth" 1 − 3x² + 2x³
    (smoothstep: flat centre and edge), "linear" 1 − x, "constant" 1."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    if falloff == "smooth":
        return 1.0 - x * x * (3.0 - 2.0 * x)
    if falloff == "linear":
        return 1.0 - x
    if falloff == "constant":
        return np.ones_like(x)
    raise ValueError(f"unknown falloff {falloff!r}; choose one of {', '.join(FALLOFFS)}")


def _finish(v: np.ndarray, idx: np.ndarray, new: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    out = v.copy()
    out[idx] = np.clip(new, 0.0, 1.0) + 0.0      # + 0.0 turns -0.0 into 0.0
    return out, idx


def brush(values: np.ndarray, index: PointIndex, center: int | np.ndarray | Sequence[float], *, radius: float,
          strength: float = 1.0, value: float = 1.0, falloff: Falloff = "smooth", mode: BrushMode = "set",
          mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One dab of the brush at ``center`` (a point index or a (3,) position) over the points within ``radius``
    (world units, inclusive; points farther away are never changed). Returns (new values (N,), touched (M,) intp:
    the points with a non-zero weight, sorted). Costs O(points touched) plus one copy of ``values``.

    Weight per point: w = ``strength`` × falloff(d / radius), in [0, 1]. Modes (then clipped to [0, 1]):

    - "set":      v ← v + w (value − v)       (mix toward ``value``: Blender's Mix; w = 1 sets it exactly)
    - "add":      v ← v + w · value           (raises toward 1; ``value`` is the amount)
    - "subtract": v ← v − w · value           (lowers toward 0)
    - "erase":    v ← v (1 − w)               (lowers to 0: "set" with value 0)
    - "smooth":   v ← v + w (mean_kNN(v) − v) (blends with the mean of the k nearest neighbours, read before the dab)

    ``mask`` (N,) bool, or indices: the points that may change (e.g. :func:`visible_mask`, a selection).
    """
    v = _values_of(values, index.n)
    strength, value = _unit("strength", strength), _unit("value", value)
    if mode not in BRUSH_MODES:
        raise ValueError(f"unknown brush mode {mode!r}; choose one of {', '.join(BRUSH_MODES)}")
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"brush radius must be a finite number > 0, got {radius}")
    c = index.position(center)
    idx = index.ball(c, radius)
    if mask is not None and idx.size:
        idx = idx[_bool_mask(mask, index.n)[idx]]
    if idx.size == 0 or strength == 0:
        return v.copy(), np.zeros(0, dtype=np.intp)
    d = np.sqrt(((index.points[idx] - c) ** 2).sum(axis=1))
    w = strength * falloff_weights(d / radius, falloff)
    keep = w > 0
    idx, w = idx[keep], w[keep]
    old = v[idx].astype(np.float64)
    if mode == "set":
        new = old + w * (value - old)
    elif mode == "add":
        new = old + w * value
    elif mode == "subtract":
        new = old - w * value
    elif mode == "erase":
        new = old * (1.0 - w)
    else:  # smooth
        nb = index.neighbors[idx]
        mean = v[nb].astype(np.float64).mean(axis=1) if nb.shape[1] else old
        new = old + w * (mean - old)
    return _finish(v, idx, new)


def apply_to_selection(values: np.ndarray, selection: np.ndarray, *, mode: SelectionMode = "set",
                       value: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Apply one operation to the selected points ((N,) bool or indices): "set" v ← value, "add" v ← v + value,
    "subtract" v ← v − value, "clear" v ← 0; clipped to [0, 1]. Returns (new values (N,), indices (M,) intp)."""
    v = _values_of(values)
    value = _unit("value", value)
    if mode not in SELECTION_MODES:
        raise ValueError(f"unknown selection mode {mode!r}; choose one of {', '.join(SELECTION_MODES)}")
    idx = _indices_of(selection, v.shape[0])
    old = v[idx].astype(np.float64)
    if mode == "set":
        new = np.full(idx.shape, value)
    elif mode == "add":
        new = old + value
    elif mode == "subtract":
        new = old - value
    else:
        new = np.zeros(idx.shape)
    return _finish(v, idx, new)


# --------------------------------------------------------------------------------------------------------------
# Selections on the kNN graph


def grow(selection: np.ndarray, index: PointIndex, *, steps: int = 1) -> np.ndarray:
    """(N,) bool: ``selection`` ((N,) bool or indices) plus every point within ``steps`` hops on the kNN graph."""
    s = _bool_mask(selection, index.n).copy()
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    a = index.graph
    frontier = s
    for _ in range(steps):
        if not frontier.any():
            break
        reached = (a @ frontier.astype(np.float32)) > 0
        frontier = reached & ~s
        s |= frontier
    return s


def shrink(selection: np.ndarray, index: PointIndex, *, steps: int = 1) -> np.ndarray:
    """(N,) bool: ``selection`` less every point within ``steps`` hops of an unselected point (the dual of
    :func:`grow`)."""
    return ~grow(~_bool_mask(selection, index.n), index, steps=steps)


def select_region(values: np.ndarray, index: PointIndex, seed: int, *, threshold: float = 0.5,
                  mask: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: the connected region of ``seed`` on the kNN graph among the points on the same side of
    ``threshold`` as the seed (>= threshold, or < threshold); ``mask`` restricts the region to some points."""
    v = _values_of(values, index.n)
    seed = int(seed)
    if not 0 <= seed < index.n:
        raise IndexError(f"seed {seed} is out of range for an object with {index.n} points")
    side = v >= threshold
    same = side == side[seed]
    if mask is not None:
        m = _bool_mask(mask, index.n)
        if not m[seed]:
            return np.zeros(index.n, dtype=bool)
        same &= m
    sub = np.flatnonzero(same)
    a = index.graph[sub][:, sub]
    order = breadth_first_order(a, int(np.searchsorted(sub, seed)), directed=True, return_predecessors=False)
    out = np.zeros(index.n, dtype=bool)
    out[sub[order]] = True
    return out


def fill_region(values: np.ndarray, index: PointIndex, seed: int, *, threshold: float = 0.5, value: float = 1.0,
                mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Bucket fill: set the :func:`select_region` of ``seed`` to ``value``. Returns (new values (N,), indices (M,))."""
    region = select_region(values, index, seed, threshold=threshold, mask=mask)
    return apply_to_selection(values, region, mode="set", value=value)


def grow_region(index: PointIndex, seed: int, *, bound: str = "creases", max_angle: float = 30.0,
                max_curvature: float = 0.01, values: np.ndarray | None = None, threshold: float = 0.5,
                mask: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: region growing from ``seed`` over the kNN graph, stopped by ``bound``:

    - "creases": a step i → j needs the normals of i and j within ``max_angle`` degrees, and the region does not
      grow on from points whose :attr:`~PointIndex.curvature` exceeds ``max_curvature``. Both are needed: PCA
      normals turn gradually across a sharp edge, so the angle test alone leaks around it, and the curvature of
      points beside an edge depends on the sampling, so the curvature test alone leaks on dense scans. The crease
      points are kept in the region; their far side is not;
    - "label edge": the points on the seed's side of ``threshold`` in ``values`` (as :func:`select_region`);
    - "creases + label edge": both.

    ``mask`` (N,) bool restricts the region (e.g. to the visible points); an unmasked seed gives an empty region.
    One breadth-first search over the graph's edges the rule keeps: O(edges)."""
    if bound not in REGION_BOUNDS:
        raise ValueError(f"unknown region bound {bound!r}; choose one of {', '.join(REGION_BOUNDS)}")
    seed = int(seed)
    if not 0 <= seed < index.n:
        raise IndexError(f"seed {seed} is out of range for an object with {index.n} points")
    allowed = _bool_mask(mask, index.n) if mask is not None else np.ones(index.n, dtype=bool)
    if not allowed[seed]:
        return np.zeros(index.n, dtype=bool)
    a = index.graph.tocoo()
    src, dst = a.row, a.col
    keep = allowed[src] & allowed[dst]
    if "label edge" in bound:
        if values is None:
            raise ValueError("a region bounded by the label edge needs the values")
        side = _values_of(values, index.n) >= threshold
        keep &= (side[src] == side[seed]) & (side[dst] == side[seed])
    if "creases" in bound:
        if not 0 <= max_angle <= 90:
            raise ValueError(f"max_angle must be in [0, 90] degrees, got {max_angle}")
        if not max_curvature >= 0:
            raise ValueError(f"max_curvature must be >= 0, got {max_curvature}")
        grows_on = index.curvature <= max_curvature
        grows_on[seed] = True                        # a click on a crease still fills its side
        nrm = index.normals
        cos = np.abs(np.einsum("ij,ij->i", nrm[src], nrm[dst]))
        keep &= grows_on[src] & (cos >= np.cos(np.radians(max_angle)) - 1e-12)
    g = csr_matrix((np.ones(int(keep.sum()), dtype=np.float32), (src[keep], dst[keep])), shape=a.shape)
    order = breadth_first_order(g, seed, directed=True, return_predecessors=False)
    out = np.zeros(index.n, dtype=bool)
    out[order] = True
    return out


# --------------------------------------------------------------------------------------------------------------
# Pictures: selection by colour (a 2D sample's points are its pixels, row-major: index row * W + col)


def _rgb_of(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) view of an RGB(A) or grey image; a clear error for anything else."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[:, :, None].repeat(3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4) or img.shape[0] == 0 or img.shape[1] == 0:
        raise ValueError(f"image must have shape (H, W, 3) (RGB), (H, W, 4) or (H, W), got {img.shape}")
    if not (np.issubdtype(img.dtype, np.integer) or np.issubdtype(img.dtype, np.floating)):
        raise ValueError(f"image must hold numbers (RGB 0-255), got dtype {img.dtype}")
    return img[:, :, :3]


def rgb_to_lab(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 CIELAB (L* 0-100, D65 white) of an sRGB image with channels 0-255 (IEC 61966-2-1 transfer
    curve, then the CIE 1976 formulas). Euclidean distance in it is ΔE*ab (CIE76): ~2.3 is a just-noticeable
    difference, ~10 clearly another shade."""
    rgb = _rgb_of(image)

    def linear(c):
        return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)

    if rgb.dtype == np.uint8:    # a 256-entry table instead of a power per channel (~100x faster at 640 x 480)
        lin = np.take(linear(np.arange(256, dtype=np.float32) / 255.0), rgb)
    else:
        lin = linear(rgb.astype(np.float32) / 255.0)
    m = np.array([[0.4124564, 0.3575761, 0.1804375],        # linear sRGB -> XYZ, over the D65 white point
                  [0.2126729, 0.7151522, 0.0721750],
                  [0.0193339, 0.1191920, 0.9503041]], dtype=np.float32)
    xyz = (lin @ m.T) / np.array([0.95047, 1.0, 1.08883], dtype=np.float32)
    d = 6.0 / 29.0
    f = np.where(xyz > d ** 3, np.cbrt(xyz), xyz / (3 * d * d) + 4.0 / 29.0)
    lab = np.stack([116.0 * f[..., 1] - 16.0, 500.0 * (f[..., 0] - f[..., 1]), 200.0 * (f[..., 1] - f[..., 2])],
                   axis=-1)
    return lab.astype(np.float32)


COLOR_DISTANCES = ("rgb", "lab")


def select_similar_color(image: np.ndarray, seed: int | Sequence[int], *, tolerance: float,
                         distance: Literal["rgb", "lab"] = "rgb", contiguous: bool = True,
                         connectivity: Literal[4, 8] = 4, mask: np.ndarray | None = None,
                         lab: np.ndarray | None = None) -> np.ndarray:
    """(H*W,) bool: the magic wand. The pixels whose colour is within ``tolerance`` of the seed pixel's colour —
    and, with ``contiguous`` (the default), connected to the seed through such pixels (``connectivity`` 4: edge
    neighbours, 8: edges and corners) — as a point selection for :func:`apply_to_selection`, :func:`smooth`'s
    ``mask``, :func:`grow`, like a :func:`box_select`. ``contiguous=False``: every similar pixel anywhere.

    ``image`` (H, W, 3) RGB with channels 0-255 (uint8 as read; (H, W, 4) drops alpha, (H, W) is grey). ``seed``:
    the pixel's point index ``row * W + col`` (what :func:`pick_ray` returns on the picture) or ``(row, col)``.
    ``tolerance`` is a Euclidean colour distance, inclusive (0: exactly the seed's colour): ``distance="rgb"`` in
    RGB units (0-255 per channel, so 0 to 441.7 = black to white; 30 ≈ one shade), ``"lab"`` in CIELAB ΔE*ab
    (perceptual: :func:`rgb_to_lab`; pass ``lab`` precomputed to reuse it across clicks on one image). ``mask``
    (H*W,) bool or indices limits the selection to those pixels (e.g. the current selection): the region does not
    cross unmasked pixels, and an unmasked seed gives an empty selection, as :func:`select_region`.
    """
    from scipy import ndimage  # (only pictures need it)

    rgb = _rgb_of(image)
    h, w = rgb.shape[:2]
    n = h * w
    if isinstance(seed, (int, np.integer)):
        s = int(seed)
        if not 0 <= s < n:
            raise IndexError(f"seed pixel {s} is out of range for a {w} x {h} image ({n} pixels)")
    else:
        row, col = (int(x) for x in seed)
        if not (0 <= row < h and 0 <= col < w):
            raise IndexError(f"seed pixel (row {row}, col {col}) is outside a {w} x {h} image")
        s = row * w + col
    tol = float(tolerance)
    if not (np.isfinite(tol) and tol >= 0):
        raise ValueError(f"tolerance must be a finite colour distance >= 0, got {tolerance}")
    if distance not in COLOR_DISTANCES:
        raise ValueError(f"unknown colour distance {distance!r}; choose one of {', '.join(COLOR_DISTANCES)}")
    if connectivity not in (4, 8):
        raise ValueError(f"connectivity must be 4 or 8, got {connectivity}")
    if distance == "lab":
        c = rgb_to_lab(rgb) if lab is None else np.asarray(lab, dtype=np.float32)
        if c.shape != (h, w, 3):
            raise ValueError(f"lab has shape {c.shape}, expected {(h, w, 3)} (rgb_to_lab of this image)")
        c = c.reshape(n, 3)
        d2 = ((c - c[s]) ** 2).sum(axis=1)
        similar = d2 <= tol * tol                          # (equal RGB gives equal Lab: 0 stays exact)
    else:
        flat = rgb.reshape(n, 3)
        seed_rgb = flat[s].astype(np.int64)
        if flat.dtype == np.uint8:   # squared differences from tables per channel: exact, ~30x faster than int math
            table = ((np.arange(256, dtype=np.int64)[:, None] - seed_rgb[None, :]) ** 2).astype(np.int32)
            d2 = sum(np.take(table[:, k], flat[:, k]) for k in range(3))
        else:
            d2 = ((flat.astype(np.float64) - flat[s].astype(np.float64)) ** 2).sum(axis=1)
        similar = d2 <= tol * tol
    if mask is not None:
        m = _bool_mask(mask, n)
        if not m[s]:
            return np.zeros(n, dtype=bool)
        similar &= m
    if not contiguous:
        return similar
    structure = ndimage.generate_binary_structure(2, 1 if connectivity == 4 else 2)
    labels, _ = ndimage.label(similar.reshape(h, w), structure=structure)
    flat = labels.reshape(n)
    return flat == flat[s]


def fill_similar_color(values: np.ndarray, image: np.ndarray, seed: int | Sequence[int], *, tolerance: float,
                       value: float = 1.0, mode: SelectionMode = "set", **options) -> tuple[np.ndarray, np.ndarray]:
    """Bucket fill by colour: :func:`apply_to_selection` (``mode``, ``value``) on the :func:`select_similar_color`
    region of ``seed`` (``options``: its ``distance``, ``contiguous``, ``connectivity``, ``mask``, ``lab``). Returns
    (new values (H*W,), indices (M,))."""
    v = _values_of(values)
    rgb = _rgb_of(image)
    if v.shape[0] != rgb.shape[0] * rgb.shape[1]:
        raise ValueError(f"values has {v.shape[0]} entries but the image has {rgb.shape[0] * rgb.shape[1]} pixels")
    region = select_similar_color(rgb, seed, tolerance=tolerance, **options)
    return apply_to_selection(v, region, mode=mode, value=value)


# --------------------------------------------------------------------------------------------------------------
# Whole-channel tools


def smooth(values: np.ndarray, index: PointIndex, *, iterations: int = 1, alpha: float = 0.5,
           mask: np.ndarray | None = None) -> np.ndarray:
    """(N,) Laplacian smoothing on the kNN graph: ``iterations`` times v ← v + alpha (mean_kNN(v) − v) (Jacobi: all
    points from the previous iterate). Constant fields are unchanged. ``mask`` (N,) bool: only those points change
    (they still read their unmasked neighbours)."""
    v = _values_of(values, index.n)
    alpha = _unit("alpha", alpha)
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    nb = index.neighbors
    m = _bool_mask(mask, index.n) if mask is not None else None
    x = v.astype(np.float64)
    if nb.shape[1] == 0:
        return v.copy()
    for _ in range(iterations):
        step = alpha * (x[nb].mean(axis=1) - x)
        if m is not None:
            step[~m] = 0.0
        x = x + step
    return (np.clip(x, 0.0, 1.0) + 0.0).astype(v.dtype)


def binarize(values: np.ndarray, *, threshold: float = 0.5) -> np.ndarray:
    """(N,) 1 where v >= ``threshold`` (the metrics' positive rule at 0.5), else 0; same dtype."""
    v = _values_of(values)
    return (v >= threshold).astype(v.dtype)


# --------------------------------------------------------------------------------------------------------------
# Undo / redo


@dataclass(frozen=True, eq=False)
class Step:
    """One undoable step. ``indices`` (M,) of the changed points with their ``old`` and ``new`` values (M,), or
    ``indices=None`` with whole-channel ``old``/``new`` (N,) when most points changed."""

    tool: str
    note: str
    indices: np.ndarray | None
    old: np.ndarray
    new: np.ndarray

    @property
    def count(self) -> int:
        """Number of points this edit changed (for a whole-channel record: the points that differ)."""
        if self.indices is not None:
            return int(self.indices.size)
        return int(np.count_nonzero(self.old != self.new))

    @property
    def nbytes(self) -> int:
        return int(self.old.nbytes + self.new.nbytes + (self.indices.nbytes if self.indices is not None else 0))

    def changed(self) -> np.ndarray:
        """(M,) intp: the indices this edit changed (e.g. to recolour only those)."""
        if self.indices is not None:
            return self.indices.astype(np.intp)
        return np.flatnonzero(self.old != self.new)


class UndoStack:
    """Undo/redo for one channel (``values`` (N,) in [0, 1]; a private copy is kept, in its float dtype).

    Each :meth:`apply` stores only what changed (indices + old + new values; a whole-channel pair when that is
    smaller), so undo and redo restore bit-identical arrays and a 100k-point object's brush dabs stay cheap. A brush
    stroke is many dabs: wrap them in :meth:`begin_group` / :meth:`end_group` (or ``with session.group("brush"):``)
    to make one undo step. History is unlimited; :attr:`nbytes` says what it holds. Methods are thread-safe; hold
    :attr:`lock` across "read values → compute → apply" when several threads edit one channel.
    """

    def __init__(self, values: np.ndarray):
        v = np.array(_values_of(values), copy=True)
        _check_range(v, np.arange(v.shape[0]))
        v = v + 0.0  # -0.0 → 0.0
        self._values = v
        self._view = v.view()
        self._view.setflags(write=False)
        self._saved = v.copy()
        self._undo: list[Step] = []
        self._redo: list[Step] = []
        self._group: tuple[str, str, np.ndarray, list[np.ndarray], list[np.ndarray]] | None = None
        self.lock = threading.RLock()

    # -- state
    @property
    def values(self) -> np.ndarray:
        """(N,) the current values: a read-only *live* view (it changes as edits apply — copy it to keep a snapshot)."""
        return self._view

    @property
    def saved(self) -> np.ndarray:
        """(N,) read-only copy of the values last marked saved (the values given at construction until then)."""
        s = self._saved.view()
        s.setflags(write=False)
        return s

    @property
    def n(self) -> int:
        return int(self._values.shape[0])

    @property
    def dirty(self) -> bool:
        """True when the current values differ from the saved ones (painting back to them makes it False again)."""
        with self.lock:
            return not np.array_equal(self._values, self._saved)

    def mark_saved(self) -> None:
        """The current values are now what is on disk."""
        with self.lock:
            self._saved = self._values.copy()

    @property
    def history(self) -> list[str]:
        """Tool names of the undoable steps, oldest first (an open group is not listed until it ends)."""
        return [e.tool for e in self._undo]

    @property
    def redo_history(self) -> list[str]:
        """Tool names of the redoable steps, the next redo first."""
        return [e.tool for e in reversed(self._redo)]

    @property
    def can_undo(self) -> bool:
        return bool(self._undo) or self._group is not None

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)

    @property
    def nbytes(self) -> int:
        """Bytes held by the undo and redo history."""
        return sum(e.nbytes for e in self._undo) + sum(e.nbytes for e in self._redo)

    # -- editing
    def apply(self, new_values: np.ndarray, *, tool: str, note: str = "", indices: np.ndarray | None = None
              ) -> Step | None:
        """Make ``new_values`` (N,) current as one undo step named ``tool`` (clears the redo history). With
        ``indices`` (the ``touched`` a tool returned), only those positions are read from ``new_values`` — O(M) —
        and the rest is kept as it is; without, the whole array is compared. Values must be finite and in [0, 1].
        Inside a group the change joins the group. Returns the step (None when nothing changed, or inside a group).
        """
        nv = np.asarray(new_values)
        if nv.shape != self._values.shape:
            raise LabelError(f"{tool}: new values have shape {nv.shape}, expected {self._values.shape}",
                             fix="pass one value per point of the object")
        with self.lock:
            if indices is None:
                cand = nv.astype(self._values.dtype, copy=False)
                idx = np.flatnonzero(cand != self._values)
                new = cand[idx]
            else:
                idx = _indices_of(indices, self.n)
                new = nv[idx].astype(self._values.dtype)
            _check_range(new, idx, tool=tool)
            new = new + 0.0
            old = self._values[idx]
            diff = old != new
            if not diff.all():
                idx, old, new = idx[diff], old[diff], new[diff]
            if idx.size == 0:
                return None
            self._values[idx] = new
            self._redo.clear()
            if self._group is not None:
                _, _, seen, gidx, gold = self._group
                first = ~seen[idx]
                seen[idx] = True
                gidx.append(idx[first])
                gold.append(old[first])
                return None
            edit = self._record(tool, note, idx, old, new)
            self._undo.append(edit)
            return edit

    def begin_group(self, tool: str, *, note: str = "") -> None:
        """Start a group (a brush stroke): every :meth:`apply` until :meth:`end_group` becomes one undo step."""
        with self.lock:
            if self._group is not None:
                self.end_group()
            self._group = (tool, note, np.zeros(self.n, dtype=bool), [], [])

    def end_group(self) -> Step | None:
        """Close the open group; returns its step (None when it changed nothing, or no group was open)."""
        with self.lock:
            if self._group is None:
                return None
            tool, note, _, gidx, gold = self._group
            self._group = None
            if not gidx:
                return None
            idx = np.concatenate(gidx)
            old = np.concatenate(gold)
            order = np.argsort(idx, kind="stable")
            idx, old = idx[order], old[order]
            new = self._values[idx]
            diff = old != new
            idx, old, new = idx[diff], old[diff], new[diff]
            if idx.size == 0:
                return None
            edit = self._record(tool, note, idx, old, new)
            self._undo.append(edit)
            return edit

    def group(self, tool: str, *, note: str = ""):
        """Context manager around :meth:`begin_group` / :meth:`end_group`."""
        session = self

        class _Group:
            def __enter__(self):
                session.begin_group(tool, note=note)
                return session

            def __exit__(self, *exc):
                session.end_group()
                return False

        return _Group()

    def undo(self) -> Step | None:
        """Revert the last step (closing an open group first); returns it, or None when there is nothing to undo."""
        with self.lock:
            if self._group is not None:
                self.end_group()
            if not self._undo:
                return None
            e = self._undo.pop()
            self._put(e, e.old)
            self._redo.append(e)
            return e

    def redo(self) -> Step | None:
        """Re-apply the last undone step; returns it, or None when there is nothing to redo."""
        with self.lock:
            if self._group is not None:
                self.end_group()
            if not self._redo:
                return None
            e = self._redo.pop()
            self._put(e, e.new)
            self._undo.append(e)
            return e

    def _put(self, e: Step, vals: np.ndarray) -> None:
        if e.indices is None:
            self._values[:] = vals
        else:
            self._values[e.indices] = vals

    def _record(self, tool: str, note: str, idx: np.ndarray, old: np.ndarray, new: np.ndarray) -> Step:
        n, item = self.n, self._values.dtype.itemsize
        idx_dtype = np.int32 if n < 2**31 else np.int64
        if idx.size * (np.dtype(idx_dtype).itemsize + 2 * item) > 2 * n * item:
            full_old = self._values.copy()
            full_old[idx] = old
            e = Step(tool, note, None, full_old, self._values.copy())
        else:
            e = Step(tool, note, idx.astype(idx_dtype), old.copy(), new.copy())
        for a in (e.old, e.new) + ((e.indices,) if e.indices is not None else ()):
            a.setflags(write=False)
        return e


def _check_range(v: np.ndarray, idx: np.ndarray, *, tool: str | None = None) -> None:
    """The readers' rule (core.arrays.unit_range_problem) on the changed values ``v`` at points ``idx``."""
    why = unit_range_problem(v, at=idx) if outside_unit(v) else None
    if why:
        where = f"{tool}: " if tool else ""
        raise LabelError(f"{where}the new values are not soft labels: {why}",
                         fix="clip the values to [0, 1] (the editing tools already do)")
