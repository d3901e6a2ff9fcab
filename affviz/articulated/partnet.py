"""Reading PartNet-Mobility object folders, as SAPIEN publishes them, into plain dataclasses.

A folder (named by the model id, e.g. ``45162/``) holds:

- ``mobility.urdf`` — the kinematic tree. ``<link name=...>`` with ``<visual>`` / ``<collision>`` elements whose
  ``<geometry><mesh filename="textured_objs/original-3.obj"/>`` name meshes relative to the folder (``package://`` is
  stripped; boxes, cylinders and spheres are read too); ``<joint name=... type=...>`` of type revolute, prismatic,
  continuous or fixed with ``<parent link>``, ``<child link>``, ``<origin xyz rpy>`` (the child's frame in the
  parent's, roll-pitch-yaw about fixed axes as URDF defines), ``<axis xyz>`` (default 1 0 0) and, for revolute and
  prismatic joints, ``<limit lower upper>`` (radians / metres). ``mobility_vhacd.urdf`` (convex-decomposed
  collisions, as Where2Act ships) may sit beside it; the reader reads ``mobility.urdf``.
- ``semantics.txt`` — one line per link: ``link_name joint_type semantic_name``, e.g. ``link_0 slider drawer``
  (joint types as published: hinge, slider, static, free).
- ``meta.json`` — ``model_cat`` (the category, e.g. ``StorageFurniture``), ``anno_id`` and more; kept whole.
- ``result.json`` — PartNet's part hierarchy; optional, kept as parsed JSON.

``read_partnet(folder)`` returns an ``ArticulatedObject``; anything it cannot use raises ``FormatError`` naming the
file, the entry (link, joint or line) and what to do. Nothing here imports more than numpy and the standard library.
"""
from __future__ import annotations

import json
import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from affviz.core.errors import FormatError

__all__ = ["JOINT_KINDS", "ArticulatedObject", "Joint", "Link", "Shape", "is_partnet_folder", "read_partnet",
           "rpy_matrix"]

URDF = "mobility.urdf"
SEMANTICS = "semantics.txt"
META = "meta.json"
RESULT = "result.json"

JOINT_KINDS = ("revolute", "prismatic", "continuous", "fixed")
_LIMITED = ("revolute", "prismatic")
Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Shape:
    """One ``<visual>`` or ``<collision>`` of a link. ``kind``: mesh, box, cylinder or sphere. ``filename``: the mesh
    as the URDF names it, ``path``: that file inside the object folder (None for primitives). ``size``: the mesh's
    scale (3), a box's edge lengths (3), a cylinder's (radius, length), a sphere's (radius,). ``xyz`` / ``rpy``: the
    shape's pose in its link's frame."""

    kind: str
    xyz: Vec3 = (0.0, 0.0, 0.0)
    rpy: Vec3 = (0.0, 0.0, 0.0)
    size: tuple[float, ...] = (1.0, 1.0, 1.0)
    filename: str | None = None
    path: Path | None = None
    name: str | None = None


@dataclass(frozen=True)
class Link:
    """A rigid part. ``semantic``: its part name from semantics.txt (``drawer``, ``door``, ``handle`` ...) and
    ``semantic_joint`` that line's joint type (``slider``, ``hinge``, ``static``, ``free``); None without a line."""

    name: str
    visuals: tuple[Shape, ...] = ()
    collisions: tuple[Shape, ...] = ()
    semantic: str | None = None
    semantic_joint: str | None = None


@dataclass(frozen=True)
class Joint:
    """The joint that attaches ``child`` to ``parent``. ``kind``: revolute, prismatic, continuous or fixed. ``xyz`` /
    ``rpy``: the child frame in the parent frame at joint value 0; ``axis``: unit vector in the child (joint) frame.
    ``limit_lower`` / ``limit_upper``: radians (revolute) or metres (prismatic); None for continuous and fixed.
    ``semantic``: the child link's part name."""

    name: str
    kind: str
    parent: str
    child: str
    xyz: Vec3 = (0.0, 0.0, 0.0)
    rpy: Vec3 = (0.0, 0.0, 0.0)
    axis: Vec3 = (1.0, 0.0, 0.0)
    limit_lower: float | None = None
    limit_upper: float | None = None
    semantic: str | None = None

    @property
    def movable(self) -> bool:
        return self.kind != "fixed"

    @property
    def range(self) -> float | None:
        """upper - lower, or None where the joint has no limits."""
        if self.limit_lower is None or self.limit_upper is None:
            return None
        return self.limit_upper - self.limit_lower


@dataclass(frozen=True)
class ArticulatedObject:
    """One PartNet-Mobility object. ``id``: the folder's name (the model id); ``category``: meta.json's
    ``model_cat``; ``meta``: meta.json whole; ``result``: result.json parsed, or None. ``links`` in the URDF's
    order; ``joints`` likewise; ``root_link``: the link no joint moves."""

    id: str
    folder: Path
    urdf: Path
    name: str
    root_link: str
    links: tuple[Link, ...]
    joints: tuple[Joint, ...]
    category: str | None = None
    meta: dict = field(default_factory=dict)
    result: object = None

    def link(self, name: str) -> Link:
        for lk in self.links:
            if lk.name == name:
                return lk
        raise KeyError(f"{self.id}: no link {name!r} (links: {', '.join(lk.name for lk in self.links)})")

    def joint(self, name: str) -> Joint:
        for j in self.joints:
            if j.name == name:
                return j
        raise KeyError(f"{self.id}: no joint {name!r} (joints: {', '.join(j.name for j in self.joints)})")

    def joint_to(self, link: str) -> Joint | None:
        """The joint whose child is ``link`` (None for the root link)."""
        return next((j for j in self.joints if j.child == link), None)

    @property
    def movable_joints(self) -> tuple[Joint, ...]:
        return tuple(j for j in self.joints if j.movable)

    @property
    def parts(self) -> dict[str, str | None]:
        """link name → its part name from semantics.txt."""
        return {lk.name: lk.semantic for lk in self.links}

    def link_poses(self, qpos: Mapping[str, float] | None = None) -> dict[str, np.ndarray]:
        """Each link's frame in the object's frame, (4, 4) float64, with the movable joints at ``qpos`` (joint name →
        value; missing joints at 0, i.e. as modelled). Forward kinematics as URDF defines it: child = parent ·
        origin · motion(axis, q)."""
        qpos = qpos or {}
        unknown = set(qpos) - {j.name for j in self.movable_joints}
        if unknown:
            raise KeyError(f"{self.id}: no movable joint {sorted(unknown)[0]!r}")
        by_child = {j.child: j for j in self.joints}
        poses: dict[str, np.ndarray] = {self.root_link: np.eye(4)}

        def pose(name: str) -> np.ndarray:
            if name not in poses:
                j = by_child[name]
                poses[name] = pose(j.parent) @ _origin(j.xyz, j.rpy) @ _motion(j, float(qpos.get(j.name, 0.0)))
            return poses[name]

        for lk in self.links:
            pose(lk.name)
        return poses


def rpy_matrix(rpy: Vec3) -> np.ndarray:
    """URDF's roll-pitch-yaw (about fixed x, y, z) as a (3, 3) rotation: Rz(yaw) · Ry(pitch) · Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _origin(xyz: Vec3, rpy: Vec3) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rpy_matrix(rpy)
    t[:3, 3] = xyz
    return t


def _motion(j: Joint, q: float) -> np.ndarray:
    t = np.eye(4)
    a = np.asarray(j.axis)
    if j.kind == "prismatic":
        t[:3, 3] = a * q
    elif j.kind in ("revolute", "continuous"):
        k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        t[:3, :3] = np.eye(3) + math.sin(q) * k + (1 - math.cos(q)) * (k @ k)   # Rodrigues
    return t


def is_partnet_folder(folder: str | os.PathLike) -> bool:
    """Whether ``folder`` looks like a PartNet-Mobility object (it has a mobility.urdf)."""
    return (Path(folder) / URDF).is_file()


def read_partnet(folder: str | os.PathLike) -> ArticulatedObject:
    """Read one PartNet-Mobility object folder. Raises ``FormatError`` naming the file and entry at fault: malformed
    XML, a mesh that is not there, a joint of an unknown type, a revolute/prismatic joint without limits, a joint
    naming a link that does not exist, a semantics line naming an unknown link, JSON that does not parse."""
    folder = Path(folder)
    urdf = folder / URDF
    if not urdf.is_file():
        raise FormatError("not a PartNet-Mobility object folder: there is no mobility.urdf", file=folder,
                          fix="point at one object's folder (e.g. .../45162/), which holds mobility.urdf")
    robot = _parse_xml(urdf)
    links = _read_links(robot, urdf, folder)
    joints = _read_joints(robot, urdf, {lk.name for lk in links})
    root = _root_link(links, joints, urdf)
    semantics = _read_semantics(folder / SEMANTICS, {lk.name for lk in links})
    links = [Link(lk.name, lk.visuals, lk.collisions, *semantics.get(lk.name, (None, None))) for lk in links]
    joints = [Joint(j.name, j.kind, j.parent, j.child, j.xyz, j.rpy, j.axis, j.limit_lower, j.limit_upper,
                    semantics.get(j.child, (None, None))[0]) for j in joints]
    meta = _read_json(folder / META)
    if meta is not None and not isinstance(meta, dict):
        raise FormatError(f"meta.json holds a {type(meta).__name__}, expected an object", file=folder / META,
                          fix='write it as {"model_cat": "...", "anno_id": "..."}')
    meta = meta or {}
    cat = meta.get("model_cat")
    return ArticulatedObject(id=folder.resolve().name, folder=folder, urdf=urdf, name=robot.get("name") or "",
                             root_link=root, links=tuple(links), joints=tuple(joints),
                             category=str(cat) if cat is not None else None, meta=meta,
                             result=_read_json(folder / RESULT))


# --- the parts of read_partnet ------------------------------------------------------------------------------------
def _parse_xml(urdf: Path) -> ET.Element:
    try:
        root = ET.parse(urdf).getroot()
    except ET.ParseError as exc:
        line, col = exc.position
        raise FormatError(f"not well-formed XML ({exc.msg})", file=urdf,
                          entry=f"line {line} column {col}", fix="repair the file, or re-download the object") from exc
    except OSError as exc:
        raise FormatError(f"cannot read: {exc.strerror or exc}", file=urdf) from exc
    if root.tag != "robot":
        raise FormatError(f"the root element is <{root.tag}>, a URDF's is <robot>", file=urdf)
    return root


def _floats(text: str | None, n: int, *, default: tuple[float, ...], file: Path, entry: str,
            what: str) -> tuple[float, ...]:
    if text is None or not text.strip():
        return default
    try:
        vals = tuple(float(v) for v in text.split())
    except ValueError:
        vals = ()
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise FormatError(f"{what}={text!r} is not {n} finite numbers", file=file, entry=entry)
    return vals


def _pose(el: ET.Element, file: Path, entry: str) -> tuple[Vec3, Vec3]:
    o = el.find("origin")
    if o is None:
        return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    xyz = _floats(o.get("xyz"), 3, default=(0.0, 0.0, 0.0), file=file, entry=entry, what="origin xyz")
    rpy = _floats(o.get("rpy"), 3, default=(0.0, 0.0, 0.0), file=file, entry=entry, what="origin rpy")
    return xyz, rpy  # type: ignore[return-value]  # _floats returned n == 3 values


def _shape(el: ET.Element, urdf: Path, folder: Path, entry: str) -> Shape:
    xyz, rpy = _pose(el, urdf, entry)
    geom = el.find("geometry")
    g = None if geom is None else next(iter(geom), None)
    if g is None:
        raise FormatError("has no <geometry> (mesh, box, cylinder or sphere)", file=urdf, entry=entry)
    name = el.get("name")
    if g.tag == "mesh":
        filename = g.get("filename")
        if not filename:
            raise FormatError("<mesh> has no filename", file=urdf, entry=entry)
        scale = _floats(g.get("scale"), 3, default=(1.0, 1.0, 1.0), file=urdf, entry=entry, what="mesh scale")
        return Shape("mesh", xyz, rpy, scale, filename, _mesh_path(filename, urdf, folder, entry), name)
    if g.tag == "box":
        size = _floats(g.get("size"), 3, default=(), file=urdf, entry=entry, what="box size")
    elif g.tag == "cylinder":
        size = tuple(_floats(g.get(k), 1, default=(), file=urdf, entry=entry, what=f"cylinder {k}")[0]
                     for k in ("radius", "length") if g.get(k) is not None)
    elif g.tag == "sphere":
        size = _floats(g.get("radius"), 1, default=(), file=urdf, entry=entry, what="sphere radius")
    else:
        raise FormatError(f"unknown geometry <{g.tag}>", file=urdf, entry=entry,
                          fix="use <mesh filename=...>, <box size>, <cylinder radius length> or <sphere radius>")
    want = {"box": 3, "cylinder": 2, "sphere": 1}[g.tag]
    if len(size) != want:
        raise FormatError(f"<{g.tag}> lacks its size", file=urdf, entry=entry)
    return Shape(g.tag, xyz, rpy, size, name=name)


def _mesh_path(filename: str, urdf: Path, folder: Path, entry: str) -> Path:
    rel = filename[len("package://"):] if filename.startswith("package://") else filename
    # ".." may not climb out of the folder; a symlinked textured_objs/ is fine (normpath, not resolve).
    path = Path(os.path.normpath(urdf.parent / rel))
    if os.path.isabs(rel) or not path.is_relative_to(os.path.normpath(folder)):
        raise FormatError(f"names the mesh {filename!r}, outside the object's folder", file=urdf, entry=entry,
                          fix="meshes are named relative to the folder, e.g. textured_objs/original-1.obj")
    if not path.is_file():
        raise FormatError(f"names the mesh {filename!r}, which does not exist ({path})", file=urdf, entry=entry,
                          fix="copy the object's textured_objs/ folder along with mobility.urdf")
    return path


def _read_links(robot: ET.Element, urdf: Path, folder: Path) -> list[Link]:
    links: list[Link] = []
    seen: set[str] = set()
    for i, el in enumerate(robot.findall("link")):
        name = el.get("name")
        if not name:
            raise FormatError("a <link> without a name", file=urdf, entry=f"link {i}")
        if name in seen:
            raise FormatError(f"two links are named {name!r}", file=urdf, entry=f"link {name!r}")
        seen.add(name)
        shapes = {kind: tuple(_shape(s, urdf, folder, f"link {name!r} {kind} {k}")
                              for k, s in enumerate(el.findall(kind))) for kind in ("visual", "collision")}
        links.append(Link(name, shapes["visual"], shapes["collision"]))
    if not links:
        raise FormatError("has no <link>", file=urdf)
    return links


def _read_joints(robot: ET.Element, urdf: Path, link_names: set[str]) -> list[Joint]:
    joints: list[Joint] = []
    children: dict[str, str] = {}
    for i, el in enumerate(robot.findall("joint")):
        name = el.get("name") or f"#{i}"
        entry = f"joint {name!r}"
        kind = el.get("type")
        if kind not in JOINT_KINDS:
            raise FormatError(f"joint type {kind!r} is not one of {', '.join(JOINT_KINDS)}", file=urdf, entry=entry,
                              fix="PartNet-Mobility objects use revolute, prismatic, continuous and fixed joints")
        ends = {}
        for end in ("parent", "child"):
            e = el.find(end)
            link = None if e is None else e.get("link")
            if link is None:
                raise FormatError(f"has no <{end} link=...>", file=urdf, entry=entry)
            if link not in link_names:
                raise FormatError(f"its {end} link {link!r} is not a <link> of the file", file=urdf, entry=entry)
            ends[end] = link
        if ends["child"] in children:
            raise FormatError(f"link {ends['child']!r} is the child of two joints ({children[ends['child']]!r} too)",
                              file=urdf, entry=entry, fix="a URDF is a tree: each link has one parent joint")
        children[ends["child"]] = name
        xyz, rpy = _pose(el, urdf, entry)
        ax = el.find("axis")
        axis = _floats(None if ax is None else ax.get("xyz"), 3, default=(1.0, 0.0, 0.0), file=urdf, entry=entry,
                       what="axis xyz")
        norm = math.sqrt(sum(a * a for a in axis))
        if kind != "fixed" and norm < 1e-9:
            raise FormatError("its axis is the zero vector", file=urdf, entry=entry,
                              fix="give <axis xyz> the direction the part moves along (prismatic) or turns about")
        axis = tuple(a / norm for a in axis) if norm >= 1e-9 else axis
        lower = upper = None
        if kind in _LIMITED:
            lim = el.find("limit")
            unit = "radians" if kind == "revolute" else "metres"
            if lim is None or lim.get("lower") is None or lim.get("upper") is None:
                raise FormatError(f"a {kind} joint without <limit lower=... upper=...>", file=urdf, entry=entry,
                                  fix=f"add its range in {unit}"
                                  + (", or make it type=\"continuous\" if it turns freely" if kind == "revolute"
                                     else ""))
            lower = _floats(lim.get("lower"), 1, default=(), file=urdf, entry=entry, what="limit lower")[0]
            upper = _floats(lim.get("upper"), 1, default=(), file=urdf, entry=entry, what="limit upper")[0]
            if lower > upper:
                raise FormatError(f"limit lower={lower:g} is above upper={upper:g}", file=urdf, entry=entry,
                                  fix="swap them")
        joints.append(Joint(name, kind, ends["parent"], ends["child"], xyz, rpy, axis,  # type: ignore[arg-type]
                            lower, upper))
    return joints


def _root_link(links: list[Link], joints: list[Joint], urdf: Path) -> str:
    children = {j.child for j in joints}
    roots = [lk.name for lk in links if lk.name not in children]
    if len(roots) != 1:
        raise FormatError(f"{len(roots)} links have no parent joint ({', '.join(roots) or 'none: a cycle'}); a URDF "
                          "has exactly one root", file=urdf, fix="attach every link but the root by one joint")
    parent = {j.child: j.parent for j in joints}
    for lk in links:  # a cycle leaves some link unreachable from the root
        seen, name = set(), lk.name
        while name in parent:
            if name in seen:
                raise FormatError(f"the joints form a cycle through link {name!r}", file=urdf)
            seen.add(name)
            name = parent[name]
    return roots[0]


def _read_semantics(path: Path, link_names: set[str]) -> dict[str, tuple[str, str]]:
    if not path.exists():
        return {}
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(f"cannot read: {exc}", file=path) from exc
    out: dict[str, tuple[str, str]] = {}
    for n, line in enumerate(text.splitlines(), start=1):
        words = line.split()
        if not words:
            continue
        if len(words) != 3:
            raise FormatError(f"{line.strip()!r} has {len(words)} fields, expected 3: link_name joint_type "
                              "semantic_name", file=path, entry=f"line {n}")
        link, jtype, sem = words
        if link not in link_names:
            raise FormatError(f"names link {link!r}, which mobility.urdf does not have", file=path, entry=f"line {n}",
                              fix=f"use one of {', '.join(sorted(link_names))}, or remove the line")
        out[link] = (sem, jtype)
    return out


def _read_json(path: Path) -> object:
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise FormatError(f"not valid JSON ({exc.msg})", file=path, entry=f"line {exc.lineno}") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(f"cannot read: {exc}", file=path) from exc
