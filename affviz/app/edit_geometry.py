"""The geometry of the editing tools' scene nodes, without viser: the invisible mesh that receives brush strokes
and the outline of a polygon being clicked (both in the frame the ground-truth pane draws the points in)."""
from __future__ import annotations

import itertools
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from affviz.core.sample import Sample

__all__ = ["hit_geometry", "polygon_segments"]


def hit_geometry(sample: Sample, shown: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces, in the displayed frame, of what receives ctrl-drags: the sample's mesh if it has one,
    else the convex hull of the displayed points ``shown`` (slightly inflated so the points lie just inside)."""
    from affviz.app.panes import centre_radius

    if sample.mesh is not None and len(sample.mesh.faces):
        centre, radius = centre_radius(sample.points)
        v = ((np.asarray(sample.mesh.vertices, np.float64) - centre) / radius).astype(np.float32)
        return v, np.asarray(sample.mesh.faces, np.int32)
    from scipy.spatial import ConvexHull, QhullError

    pts = shown.astype(np.float64)
    try:
        hull = ConvexHull(pts)
        faces = hull.simplices.astype(np.int32)
        # Orient every face outwards (qhull's simplices are unordered).
        c = pts.mean(axis=0)
        tri = pts[faces]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        flip = np.einsum("ij,ij->i", normal, tri.mean(axis=1) - c) < 0
        faces[flip] = faces[flip][:, ::-1]
        verts = c + (pts - c) * 1.02
        return verts.astype(np.float32), faces
    except (QhullError, ValueError):
        # Degenerate (flat) object: a box around it.
        lo, hi = pts.min(axis=0) - 0.05, pts.max(axis=0) + 0.05
        corners = np.array(list(itertools.product(*zip(lo, hi))), dtype=np.float32)
        faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                          [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], dtype=np.int32)
        return corners, faces


def polygon_segments(corners: list[np.ndarray], size: float) -> np.ndarray:
    """(S, 2, 3) line segments outlining a polygon being clicked: closed from 3 corners, one edge for 2, a small
    cross (``size``: the object's size) for 1."""
    pts = np.array(corners, dtype=np.float32)
    if len(pts) == 1:
        e = 0.02 * size
        return np.array([[pts[0] - [e, 0, 0], pts[0] + [e, 0, 0]], [pts[0] - [0, 0, e], pts[0] + [0, 0, e]],
                         [pts[0] - [0, e, 0], pts[0] + [0, e, 0]]], dtype=np.float32)
    ends = np.roll(pts, -1, axis=0) if len(pts) > 2 else pts[[1]]
    return np.stack([pts[:len(ends)], ends], axis=1)
