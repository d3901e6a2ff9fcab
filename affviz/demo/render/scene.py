"""The scene a planner builds: the object and its contact points, the viewpoint, the agent's capsules and props.

A planner (``planners``) chooses the viewpoint (``viewpoint.choose_view``), may re-pose the object, adds the agent
and props, and lists extra points the final picture must frame; ``compose`` then draws it."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from .camera import Camera
from .look import Look
from .meshes import Mesh
from .geometry import unit
from .raster import Capsules, rasterise_triangles


@dataclass
class Scene:
    mesh: Mesh
    contact: np.ndarray             # the labelled points (moved with the object when it is re-posed)
    affordance: str
    rng: np.random.Generator
    look: Look
    view: int                        # which of the good viewpoints
    view_dir: np.ndarray | None = None   # unit direction from the object toward the camera
    view_camera: Camera | None = None    # low-resolution camera of ``view_dir`` for visibility tests
    view_depth: np.ndarray | None = None  # its inverse-depth map of the object (3x3 minimum filtered)
    capsules: Capsules = field(default_factory=Capsules)
    props: list = field(default_factory=list)   # (vertices, faces, colour)
    floor: float | None = None       # floor height, or None for a studio background
    frame_points: list = field(default_factory=list)   # point sets the picture must show besides the object
    n_groups: int = 0

    def new_group(self):
        """A fresh block of capsule group ids (20 per agent part)."""
        self.n_groups += 20
        return self.n_groups

    def stand_on_floor(self):
        """The floor under the object as it stands."""
        self.floor = float(self.mesh.lo[2])

    def look_from(self, direction):
        """Set the viewpoint direction and the object's depth map seen from there."""
        self.view_dir = unit(direction)
        m = self.mesh
        R = m.diagonal / 2
        self.view_camera = Camera(m.centre + self.view_dir * 3 * R, m.centre, 72).fit(m.corners(), 0.04)
        zb, _, _ = rasterise_triangles(self.view_camera, m.vertices, m.faces)
        self.view_depth = ndimage.minimum_filter(zb, 3)

    def visible(self, points, tol=None):
        """Which ``points`` the object does not hide from the viewpoint (outside the view counts as visible)."""
        cam, depth = self.view_camera, self.view_depth
        assert cam is not None and depth is not None, "choose the viewpoint (look_from) first"
        Q = np.asarray(points, np.float64).reshape(-1, 3)
        x, y, z = cam.project(Q)
        S = cam.size
        xi, yi = np.clip(x.astype(int), 0, S - 1), np.clip(y.astype(int), 0, S - 1)
        inside = (x >= 0) & (x < S) & (y >= 0) & (y < S)
        iz = depth[yi, xi]
        zs = np.where(iz > 0, 1.0 / np.maximum(iz, 1e-9), np.inf)
        tol = 0.02 * self.mesh.diagonal if tol is None else tol
        return ~inside | (z <= zs + tol)

    @property
    def visible_contact(self):
        """The contact points seen from the viewpoint (all of them when fewer than 3 are)."""
        v = self.visible(self.contact)
        return self.contact[v] if v.sum() >= 3 else self.contact

    def normal_at(self, p, k=12):
        """Surface normal near ``p``, turned toward the camera."""
        m = self.mesh
        d, i = m.sample_tree.query(p, k=min(k, len(m.samples)))
        N = m.sample_normals[np.atleast_1d(i)]
        N = N * np.sign(N @ N[0] + 1e-9)[:, None]
        n = unit(N.mean(0))
        return n if n @ self.view_dir >= 0 else -n

    def with_contact(self, points):
        """A scene with the same object, look and viewpoint but other contact points (to place a hand there)."""
        other = Scene(self.mesh, points, self.affordance, self.rng, self.look, self.view)
        other.view_dir, other.view_camera, other.view_depth = self.view_dir, self.view_camera, self.view_depth
        return other

    def shift(self, t, hands=()):
        """Translate the object, its contact points and the given hands by ``t``."""
        self.mesh = self.mesh.moved(np.eye(3), t)
        self.contact = self.contact + t
        for hand in hands:
            hand.origin = hand.origin + t

    def repose(self, rotation, translation):
        """Move the object and its contact points rigidly (p -> rotation p + translation)."""
        self.mesh = self.mesh.moved(rotation, translation)
        self.contact = self.contact @ rotation.T + translation
