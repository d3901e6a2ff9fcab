"""Posing an articulated sample (issue 13): its points and mesh at a joint state, its parts and joint axes.

A ``partnet`` sample's meta names each point's link (``point_links``), the joint state its points were taken at
(``joint_state``) and its object folder; the object's forward kinematics (:meth:`ArticulatedObject.link_poses`) give
each link's frame. A point of link ``l`` at joint state ``q`` is ``pose_q(l) · pose_rest(l)⁻¹ · p``: it stays on its
part, and the labels stay with their points (same order, same count). No viser here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from affviz.core import colormaps as cm
from affviz.core.sample import Sample

if TYPE_CHECKING:
    from affviz.articulated.dataset import LinkMeshes


def pose_points(points: np.ndarray, links: np.ndarray, rest: dict[str, np.ndarray],
                posed: dict[str, np.ndarray]) -> np.ndarray:
    """``points`` (N, 3) taken at the link frames ``rest`` (link → (4, 4)), each moved with its link (``links``
    (N,) str) to the frames ``posed``: (N, 3) float32. A link missing from either stays put."""
    out = np.asarray(points, dtype=np.float64).copy()
    links = np.asarray(links)
    for link in np.unique(links):
        if link not in rest or link not in posed:
            continue
        m = posed[link] @ np.linalg.inv(rest[link])
        sel = links == link
        out[sel] = out[sel] @ m[:3, :3].T + m[:3, 3]
    return out.astype(np.float32)


def is_articulated(sample: Sample | None) -> bool:
    """Whether ``sample`` carries movable joints and per-point links (a ``partnet`` sample)."""
    meta = sample.meta if sample is not None else {}
    return bool(meta.get("joints")) and "point_links" in meta and "folder" in meta


@dataclass(frozen=True)
class Slider:
    """One movable joint as a slider: its joint, label, range and the value the points were taken at."""

    joint: str
    label: str
    lower: float
    upper: float
    step: float
    rest: float


class Articulation:
    """A shown articulated sample: its object's kinematics and what posing it needs. Reads the object's URDF (and,
    on the first mesh posing, its link meshes); raises what ``read_partnet`` raises."""

    def __init__(self, sample: Sample):
        from affviz.articulated.partnet import read_partnet

        meta = sample.meta
        self.sample = sample
        self.obj = read_partnet(Path(meta["folder"]))
        self.links = np.asarray(meta["point_links"])
        self.rest_q = {str(k): float(v) for k, v in dict(meta.get("joint_state") or {}).items()}
        self.rest = self.obj.link_poses(self.rest_q)
        self._meshes: LinkMeshes | None = None
        self.sliders = self._sliders()
        self.part_names = self._part_names()

    def _sliders(self) -> list[Slider]:
        joints = self.obj.movable_joints
        parts = [j.semantic or j.name for j in joints]
        out = []
        for j, part in zip(joints, parts):
            if parts.count(part) > 1:
                part = f"{part} {sum(1 for p in parts[:joints.index(j) + 1] if p == part)}"
            lo, hi = j.limit_lower, j.limit_upper
            if lo is None or hi is None:   # continuous: one turn
                lo, hi = -math.pi, math.pi
            unit = "m" if j.kind == "prismatic" else "rad"
            out.append(Slider(j.name, f"{part} ({unit})", float(lo), float(hi), (float(hi) - float(lo)) / 100 or 0.01,
                              min(max(self.rest_q.get(j.name, 0.0), float(lo)), float(hi))))
        return out

    def _part_names(self) -> dict[str, str]:
        """Link → the name its colour carries in the legend (the part name, numbered where parts repeat)."""
        names = [lk.semantic or lk.name for lk in self.obj.links]
        out = {}
        for i, (lk, name) in enumerate(zip(self.obj.links, names)):
            out[lk.name] = f"{name} {names[:i + 1].count(name)}" if names.count(name) > 1 else name
        return out

    def qpos(self, values: dict[str, float]) -> dict[str, float]:
        return {**self.rest_q, **{k: float(v) for k, v in values.items()}}

    def points(self, values: dict[str, float]) -> np.ndarray:
        """The sample's points (as stored) with the joints at ``values`` (joint → rad or m; others at rest)."""
        return pose_points(self.sample.points, self.links, self.rest, self.obj.link_poses(self.qpos(values)))

    def mesh_vertices(self, values: dict[str, float]) -> np.ndarray | None:
        """The sample's mesh vertices at ``values``, or None when the mesh does not match its link meshes."""
        if self.sample.mesh is None:
            return None
        if self._meshes is None:
            from affviz.articulated.dataset import LinkMeshes

            self._meshes = LinkMeshes(self.obj)
        v, _, _ = self._meshes.posed(self.qpos(values))
        return v.astype(np.float32) if v.shape == self.sample.mesh.vertices.shape else None

    def axes(self, values: dict[str, float]) -> list[tuple[Slider, np.ndarray, np.ndarray]]:
        """Each movable joint's axis at ``values``: (its slider, a point on it, its unit direction), object frame."""
        poses = self.obj.link_poses(self.qpos(values))
        out = []
        for s in self.sliders:
            j = self.obj.joint(s.joint)
            t = poses[j.child]
            d = t[:3, :3] @ np.asarray(j.axis, dtype=np.float64)
            out.append((s, t[:3, 3].copy(), d / (np.linalg.norm(d) or 1.0)))
        return out

    def part_colors(self) -> tuple[np.ndarray, tuple[tuple[str, tuple[int, ...]], ...]]:
        """(N, 3) uint8, one colour per link, and the legend ((name, rgb), ...) of the links that have points."""
        colors = np.zeros((len(self.links), 3), np.uint8)
        legend = []
        present = set(np.unique(self.links).tolist())
        k = 0
        for lk in self.obj.links:
            if lk.name not in present:
                continue
            rgb = tuple(int(c) for c in cm.CATEGORICAL[k % len(cm.CATEGORICAL)])
            colors[self.links == lk.name] = rgb
            legend.append((self.part_names[lk.name], rgb))
            k += 1
        return colors, tuple(legend)
