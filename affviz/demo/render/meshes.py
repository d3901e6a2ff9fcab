"""Triangle meshes ready to draw (normals, bounds, a fixed surface sample) and the props' simple meshes."""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from .geometry import unit


class Mesh:
    """A triangle mesh ready to draw: face and corner normals, bounds and fixed surface samples.

    ``samples`` (2500 points, with ``sample_normals`` and a KD-tree) stand for the surface in every geometric test;
    ``dense_samples`` (9000 points plus the vertices) are splatted for coarse depth maps. Degenerate faces are
    dropped. The samples use their own seeded generator, so the same mesh always gives the same samples."""

    def __init__(self, vertices, faces, n_samples=2500):
        vertices = np.asarray(vertices, np.float64)
        faces = np.asarray(faces, np.int64).reshape(-1, 3)
        self.lo, self.hi = vertices.min(0), vertices.max(0)
        self.diagonal = float(np.linalg.norm(self.hi - self.lo)) or 1e-3
        tri = vertices[faces]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area = 0.5 * np.linalg.norm(cross, axis=1)
        good = area > (self.diagonal * 1e-7) ** 2
        self.vertices, self.faces, self.face_areas = vertices, faces[good], area[good]
        self.face_normals = unit(cross[good])
        self.centre = (self.lo + self.hi) / 2
        self.corner_normals = corner_normals(vertices, self.faces, self.face_normals, self.face_areas,
                                             self.diagonal)
        rng = np.random.default_rng(12345)
        p = self.face_areas / self.face_areas.sum() if self.face_areas.sum() > 0 else None
        self.samples, face_index = _sample_surface(rng, vertices, self.faces, p, n_samples)
        self.sample_normals = self.face_normals[face_index]
        self.sample_tree = cKDTree(self.samples)
        dense, _ = _sample_surface(rng, vertices, self.faces, p, 9000)
        self.dense_samples = np.concatenate([dense, vertices[np.unique(self.faces)]])

    @property
    def height(self):
        return float(self.hi[2] - self.lo[2])

    def corners(self):
        """The 8 corners of the bounding box."""
        lo, hi = self.lo, self.hi
        return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])

    def moved(self, rotation, translation):
        """The mesh after p -> rotation p + translation (rigid); samples and normals move with it."""
        out = Mesh.__new__(Mesh)
        out.__dict__.update(self.__dict__)
        out.vertices = self.vertices @ rotation.T + translation
        out.samples = self.samples @ rotation.T + translation
        out.dense_samples = self.dense_samples @ rotation.T + translation
        out.face_normals = self.face_normals @ rotation.T
        out.sample_normals = self.sample_normals @ rotation.T
        out.corner_normals = self.corner_normals @ rotation.T
        out.lo, out.hi = out.vertices.min(0), out.vertices.max(0)
        out.centre = (out.lo + out.hi) / 2
        out.sample_tree = cKDTree(out.samples)
        return out


def _sample_surface(rng, vertices, faces, p, n):
    """``n`` points uniform on the surface (faces drawn with probability ``p``) and the face of each."""
    face_index = rng.choice(len(faces), size=n, p=p) if len(faces) else np.zeros(0, int)
    r1, r2 = np.sqrt(rng.random(len(face_index))), rng.random(len(face_index))
    t = vertices[faces[face_index]]
    points = (1 - r1)[:, None] * t[:, 0] + (r1 * (1 - r2))[:, None] * t[:, 1] + (r1 * r2)[:, None] * t[:, 2]
    return points, face_index


CREASE = math.radians(38)   # faces meeting at a sharper angle keep a hard edge


def corner_normals(vertices, faces, face_normals, face_areas, diagonal, crease=CREASE):
    """Per-corner normals averaged over the faces around each (welded) vertex within the crease angle.

    Winding-agnostic (neighbours are sign-aligned), so inconsistently oriented meshes shade smoothly too."""
    n_faces = len(faces)
    if n_faces == 0:
        return np.zeros((0, 3, 3))
    quantised = np.round(vertices / (diagonal * 2e-5)).astype(np.int64)
    _, weld = np.unique(quantised, axis=0, return_inverse=True)
    weld = weld.ravel()
    corner_vertex = weld[faces].ravel()
    corner_face = np.repeat(np.arange(n_faces), 3)
    n_vertices = int(corner_vertex.max()) + 1
    order = np.argsort(corner_vertex, kind="stable")
    faces_by_vertex = corner_face[order]
    count = np.bincount(corner_vertex, minlength=n_vertices)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    degree = count[corner_vertex]
    total = int(degree.sum())
    if total > 4_000_000:
        return np.repeat(face_normals[:, None, :], 3, axis=1)
    # one row per (corner, face sharing the corner's vertex)
    corner = np.repeat(np.arange(3 * n_faces), degree)
    offset = np.arange(total) - np.repeat(np.cumsum(degree) - degree, degree)
    other = faces_by_vertex[start[corner_vertex][corner] + offset]
    own = corner_face[corner]
    d = np.einsum("ij,ij->i", face_normals[own], face_normals[other])
    w = np.where(np.abs(d) >= math.cos(crease), np.sign(d) * face_areas[other], 0.0)
    acc = np.stack([np.bincount(corner, weights=w * face_normals[other][:, k], minlength=3 * n_faces)
                    for k in range(3)], 1)
    bad = np.linalg.norm(acc, axis=1) < 1e-12
    acc[bad] = np.repeat(face_normals, 3, axis=0)[bad]
    return unit(acc).reshape(n_faces, 3, 3)


def box_mesh(centre, extents, rotation=None):
    """Box (centre, full extents) rotated by ``rotation`` (default none): (vertices, faces)."""
    rotation = np.eye(3) if rotation is None else rotation
    corners = np.array([[x, y, z] for x in (-.5, .5) for y in (-.5, .5) for z in (-.5, .5)]) * extents
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return corners @ rotation.T + centre, faces


def cup_mesh(base, radius, height, n=28, wall=0.004):
    """Open cylinder cup standing on z = base[2]: outer wall, inner wall, rim, bottom."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a), np.zeros(n)], 1)
    inner = radius - wall
    vertices = np.concatenate([base + ring * radius, base + ring * radius + [0, 0, height],
                               base + ring * inner + [0, 0, height], base + ring * inner + [0, 0, wall],
                               [base], [base + [0, 0, wall]]])
    faces = []
    for k in range(n):
        k1 = (k + 1) % n
        for s in (0, n, 2 * n):          # outer wall, rim, inner wall
            faces += [[s + k, s + k1, s + n + k1], [s + k, s + n + k1, s + n + k]]
        faces += [[4 * n, k1, k], [4 * n + 1, 3 * n + k, 3 * n + k1]]
    return vertices, np.array(faces)


def disc_mesh(centre, radius, n=28):
    """Horizontal disc (a liquid surface): (vertices, faces)."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    vertices = np.concatenate([[centre], centre + np.stack([np.cos(a) * radius, np.sin(a) * radius, np.zeros(n)], 1)])
    faces = np.array([[0, 1 + k, 1 + (k + 1) % n] for k in range(n)])
    return vertices, faces
