"""Build the articulated demo objects (``static/articulated/``) as PartNet-Mobility-style folders, by hand.

Sources — real assets that ship, with their joints, in registry packages (none is a project dependency)::

    pip download --no-deps metaworld==3.1.1 gymnasium-robotics==1.4.2 -d SRC/   # the wheels: MIT / Apache-2.0
    pip install mujoco                                                          # to compile their MuJoCo XML
    apt-get download sweethome3d-furniture && dpkg-deb -x sweethome3d-furniture_*.deb SRC/sh3d   # CC-BY-3.0
    python scripts/make_articulated_demo.py --metaworld SRC/metaworld-3.1.1-py3-none-any.whl \\
        --gymnasium-robotics SRC/gymnasium_robotics-1.4.2-py3-none-any.whl --sh3d SRC/sh3d --out static/articulated

About 10 s. The build is written beside ``--out`` and swapped in at the end; two builds are byte-identical.

Each object is one MuJoCo model of metaworld (``assets/objects``) or of gymnasium-robotics' Franka kitchen
(``kitchen_assets/item_assets``), compiled by ``mujoco`` at its rest pose (every joint at 0). From the compiled
model, not from a reading of the XML: every geom's world pose and shape (meshes as MuJoCo loaded them, boxes,
capsules, cylinders, spheres meshed by trimesh), every joint's world anchor, axis and range. So the joints are
MuJoCo's own — hinges where the XML puts them, slide axes and limits as the task environments use them. One
change: where a range ends at the rest pose (the microwave's -2.094..0), the axis is reversed and the range negated
(0..2.094), so that, as in PartNet-Mobility, the lower limit is the closed pose the simulator starts from.

What is written, per object ``D/<id>/``:

- ``mobility.urdf``: an empty ``base`` link; ``link_0``, the object's fixed body (every body no joint moves), fixed
  to it; one link per MuJoCo joint (revolute for a hinge, prismatic for a slide, limits = MuJoCo's ``range``), its
  frame at the joint's anchor, axes unrotated, so the joint origin is the anchor's offset from the parent's; and a
  ``handle`` link fixed to its part where the part has a handle (the handle's geoms are named per object below).
  Visuals: one OBJ per link of its visual geoms; collisions: one OBJ per MuJoCo collision geom (boxes, capsules,
  cylinders, convex hulls of meshes: each convex, as SAPIEN builds one hull per collision mesh).
- ``textured_objs/*.obj``, ``semantics.txt`` (``link_1 hinge door``), ``meta.json`` (``model_cat``, the source),
- ``D/split.json`` (train vs test categories, as MAAL's tables) and ``D/ATTRIBUTION.md``.

Four Sweet Home 3D models (a door, a small oven, a laptop, a sliding window) name their moving parts
themselves: see ``SH3D_SPECS`` for how their joints are placed, their ranges chosen and their collisions cut into
convex pieces.

Frames: metres, z up, every object turned (90 degrees about z) so that its front faces +x, centred on the origin in
x and y, standing on z = 0. Deterministic: no timestamps, fixed order, vertices rounded to 0.01 mm.
"""
from __future__ import annotations

import argparse
import json
import math
import re
import shutil
import sys
import tempfile
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

METAWORLD = "metaworld"
KITCHEN = "gymnasium-robotics"
MW_ROOT = "metaworld/assets/objects"
KITCHEN_ROOT = "gymnasium_robotics/envs/assets/kitchen_franka/kitchen_assets/item_assets"
TURN = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])   # +90 deg about z: the -y front to +x
DIGITS = 5


@dataclass(frozen=True)
class Part:
    """One MuJoCo joint's part: its semantic name, and which geoms of its body (indices in the XML's order) are a
    handle, split off as a fixed ``handle`` link (the part the gripper grasps)."""

    semantic: str
    handle: tuple[int, ...] = ()


@dataclass(frozen=True)
class ObjectSpec:
    id: str
    category: str                   # meta.json model_cat, PartNet-Mobility's category names
    source: str                     # METAWORLD or KITCHEN
    files: tuple[str, ...]          # includes: asset dependencies, then the body (in the worldbody)
    title: str                      # the asset's name in its package
    body: str                       # the fixed body's semantic name
    parts: tuple[Part, ...]         # one per MuJoCo joint, in the model's joint order
    notes: str = ""
    limits: dict[int, tuple[float, float]] = field(default_factory=dict)   # joint index -> range, where changed


SPECS: tuple[ObjectSpec, ...] = (
    ObjectSpec("mw_drawer", "StorageFurniture", METAWORLD,
               ("assets/drawer_dependencies.xml", "assets/drawer.xml"), "drawer", "drawer_case",
               (Part("drawer", handle=(1, 7, 8, 9)),)),
    ObjectSpec("mw_door", "Door", METAWORLD,
               ("assets/doorlock_dependencies.xml", "assets/doorlockB.xml"), "doorlockB (door pull)", "door_frame",
               (Part("door", handle=(1, 2, 5, 6, 7, 8)),),
               notes="the door of metaworld's door-pull task, hung in its frame box"),
    ObjectSpec("mw_faucet", "Faucet", METAWORLD,
               ("assets/faucet_dependencies.xml", "assets/faucet.xml"), "faucet", "faucet_base",
               (Part("switch"),), notes="the lever and head turn together about the upright axis"),
    ObjectSpec("mw_laptop", "Laptop", METAWORLD,
               ("assets/laptop_dependencies.xml", "assets/laptop.xml"), "laptop", "base_frame",
               (Part("screen"),), notes="q = 0 is open (lid upright), 1.57 closed, as in metaworld"),
    ObjectSpec("mw_window", "Window", METAWORLD,
               ("assets/window_dependencies.xml", "assets/window.xml"), "window (sliding up)", "window_frame",
               (Part("window", handle=(0, 1, 2, 3, 4, 13, 14, 15, 16, 17)),)),
    ObjectSpec("kitchen_microwave", "Microwave", KITCHEN,
               ("microwave_asset.xml", "microwave_chain.xml"), "microwave", "microwave_body",
               (Part("door", handle=(2, 3, 4, 5, 6, 7)),)),
    ObjectSpec("kitchen_hinge_cabinet", "StorageFurniture", KITCHEN,
               ("hingecabinet_asset.xml", "hingecabinet_chain.xml"), "hinge cabinet", "cabinet_frame",
               (Part("door", handle=(0, 1, 2, 5, 6, 7)), Part("door", handle=(1, 2, 3, 4, 5, 6)))),
    ObjectSpec("kitchen_slide_cabinet", "StorageFurniture", KITCHEN,
               ("slidecabinet_asset.xml", "slidecabinet_chain.xml"), "slide cabinet", "cabinet_frame",
               (Part("door", handle=(0, 1, 2, 5, 6, 7)),), notes="a sliding door"),
)
TEST_CATEGORIES = ("Faucet", "Laptop", "Window")    # held out, as MAAL's novel categories

# Sweet Home 3D models name their moving parts themselves (the convention its 3D view animates doors and windows
# with): an object ``sweethome3d_hinge_N`` is the pin of hinge N, ``sweethome3d_opening_on_hinge_N_*`` the parts
# that turn about it; ``sweethome3d_opening_on_rail_N_*`` slide along ``sweethome3d_rail_N`` (or along the one
# ``sweethome3d_unique_rail_*`` of the model). A hinge's axis is its pin's longest bounding-box edge, through the
# pin's centre, its sign chosen so that +q moves the part's centre to the front (out: doors and ovens open, a lid
# closes); a rail's axis is its longest edge, signed towards the model's centre (sliding panes close over each
# other). The models give no range: ``limit`` below (radians or metres) is ours, and for a laptop, ``None``: the
# angle from the modelled, open lid down to the base (between the lid's reach from the hinge and the front).
# A cut: (axis 0/1/2, "<" or ">", value in metres, model frame before the turn): a face whose centre passes goes to
# that piece (the first cut that matches). Faces no cut takes (a frame's rim, triangles that span its opening) are
# visual only; without cuts the whole part is one piece.
Cut = tuple[int, str, float]
INSET = 0.0005                 # collision hulls are shrunk this much per side: parts modelled touching slide freely


@dataclass(frozen=True)
class Sh3dPart:
    n: int                          # the N of sweethome3d_*_N
    kind: str                       # "hinge" or "rail"
    semantic: str
    limit: tuple[float, float] | None
    cuts: tuple[Cut, ...] = ()      # splits the part's collision into convex pieces
    handle_cuts: tuple[Cut, ...] = ()
    mass: float | None = None       # kg, written as <inertial>; None: SAPIEN's default (water's density)


@dataclass(frozen=True)
class Sh3dSpec:
    id: str
    category: str
    catalogue: str
    model: str                      # the OBJ's stem
    body: str                       # the fixed body's semantic name
    parts: tuple[Sh3dPart, ...]
    body_cuts: tuple[Cut, ...] = ()     # splits the fixed body (concave: a frame, a shell) into convex pieces
    body_skip: str = ""                 # groups of the body left out of its collision (inside the walls)
    notes: str = ""


HALF_PI = math.pi / 2
SH3D_SPECS: tuple[Sh3dSpec, ...] = (
    Sh3dSpec("sh3d_door", "Door", "Scopia", "door", "door_frame",
             (Sh3dPart(1, "hinge", "door", (0.0, HALF_PI), mass=15.0,    # a hollow-core door, not 60 kg of water
                       handle_cuts=((1, "<", -0.045), (1, "<", 0.0), (1, ">", 0.045), (1, ">", 0.0))),),
             body_cuts=((0, "<", -0.4), (0, ">", 0.4), (2, ">", 2.0)),
             notes="a lever handle on each side, each split into its rose and its lever"),
    Sh3dSpec("sh3d_small_oven", "Oven", "Scopia", "small-oven", "oven_body",
             (Sh3dPart(1, "hinge", "door", (0.0, HALF_PI)),),
             body_cuts=((1, ">", 0.2), (0, "<", -0.255), (0, ">", 0.163), (2, ">", 0.336), (2, "<", 0.045)),
             body_skip="metal-inside|grill", notes="a drop-down door hinged along its bottom edge"),
    Sh3dSpec("sh3d_ibook", "Laptop", "KatorLegaz", "apple-ibook-2001", "base_frame",
             (Sh3dPart(1, "hinge", "screen", None),), notes="q = 0 is the lid as modelled (open), +q closes it"),
    Sh3dSpec("sh3d_sliding_window", "Window", "Scopia", "window_2x1_with_sliders", "window_frame",
             (Sh3dPart(1, "rail", "window", (0.0, 0.8)), Sh3dPart(2, "rail", "window", (0.0, 0.8))),
             body_cuts=((0, "<", -0.89), (0, ">", 0.89), (2, ">", 2.13), (2, "<", 0.05)),
             body_skip="sweethome3d_unique_rail",
             notes="two panes, each sliding 0.8 m (of its 0.92 m) over the other"),
)
MAX_VISUAL_FACES = 3000        # per link, after quadric decimation


# --- sources ------------------------------------------------------------------------------------------------
def unpack(source: Path, into: Path) -> Path:
    """A wheel is unzipped into ``into``; a folder (an unpacked wheel or site-packages) is copied there (a wrapper
    XML is written beside the package's own)."""
    if source.is_dir():
        shutil.copytree(source, into)
        return into
    with zipfile.ZipFile(source) as z:
        z.extractall(into)
    return into


def licence_of(root: Path, package: str) -> str:
    meta = next(root.glob(f"{package.replace('-', '_')}-*.dist-info/METADATA"), None)
    if meta is None:
        return ""
    for line in meta.read_text(encoding="utf-8").splitlines():
        if line.startswith("License:"):
            return line.split(":", 1)[1].strip()
    return ""


def version_of(root: Path, package: str) -> str:
    d = next(root.glob(f"{package.replace('-', '_')}-*.dist-info"), None)
    return d.name.removesuffix(".dist-info").split("-")[1] if d is not None else "?"


# --- MuJoCo -> parts ----------------------------------------------------------------------------------------
@dataclass
class Geom:
    body: int
    index: int                      # within its body, in the XML's order
    collision: bool
    mesh: trimesh.Trimesh           # world frame, rest pose


@dataclass
class MjJoint:
    kind: str                       # revolute / prismatic
    body: int
    anchor: np.ndarray
    axis: np.ndarray
    limit: tuple[float, float]


def compile_model(folder: Path, files: Sequence[str]):  # -> mujoco.MjModel
    import mujoco  # type: ignore[import-untyped]  # a build-time tool only, no py.typed

    deps = "".join(f'<include file="{f}"/>' for f in files[:-1])
    xml = (f'<mujoco model="affviz">{deps}<compiler texturedir="../textures"/>'
           f'<worldbody><include file="{files[-1]}"/></worldbody></mujoco>')
    wrapper = folder / "_affviz_wrapper.xml"       # includes resolve relative to the main file
    wrapper.write_text(xml, encoding="utf-8")
    try:
        return mujoco.MjModel.from_xml_path(str(wrapper))
    finally:
        wrapper.unlink()


def geom_mesh(model, data, g: int) -> trimesh.Trimesh:
    import mujoco

    kind, size = int(model.geom_type[g]), model.geom_size[g]
    if kind == mujoco.mjtGeom.mjGEOM_MESH:
        m = int(model.geom_dataid[g])
        v0, nv = model.mesh_vertadr[m], model.mesh_vertnum[m]
        f0, nf = model.mesh_faceadr[m], model.mesh_facenum[m]
        mesh = trimesh.Trimesh(np.array(model.mesh_vert[v0:v0 + nv], float), np.array(model.mesh_face[f0:f0 + nf]),
                               process=True)
    elif kind == mujoco.mjtGeom.mjGEOM_BOX:
        mesh = trimesh.creation.box(extents=2 * size[:3])
    elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        mesh = trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=[8, 8])
    elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
        mesh = trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=16)
    elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        mesh = trimesh.creation.icosphere(subdivisions=1, radius=size[0])
    else:
        raise SystemExit(f"geom {g}: type {kind} is not handled")
    t = np.eye(4)
    t[:3, :3] = np.array(data.geom_xmat[g]).reshape(3, 3)
    t[:3, 3] = data.geom_xpos[g]
    mesh.apply_transform(t)
    return mesh


def read_mujoco(folder: Path, files: Sequence[str]) -> tuple[list[Geom], list[MjJoint], np.ndarray]:
    """Geoms and joints of the compiled model at rest, in world coordinates; and each body's parent."""
    import mujoco

    model = compile_model(folder, files)
    data = mujoco.MjData(model)
    data.qpos[:] = 0.0
    mujoco.mj_forward(model, data)
    geoms = []
    for g in range(model.ngeom):
        b = int(model.geom_bodyid[g])
        collision = bool(model.geom_contype[g] or model.geom_conaffinity[g])
        geoms.append(Geom(b, g - int(model.body_geomadr[b]), collision, geom_mesh(model, data, g)))
    joints = []
    for j in range(model.njnt):
        kind = {mujoco.mjtJoint.mjJNT_HINGE: "revolute", mujoco.mjtJoint.mjJNT_SLIDE: "prismatic"}.get(
            int(model.jnt_type[j]))
        if kind is None:
            raise SystemExit(f"joint {j} of {files[-1]}: only hinges and slides are articulated parts")
        if not model.jnt_limited[j]:
            raise SystemExit(f"joint {j} of {files[-1]} has no range")
        lo, hi = (float(v) for v in model.jnt_range[j])
        joints.append(MjJoint(kind, int(model.jnt_bodyid[j]), np.array(data.xanchor[j], float),
                              np.array(data.xaxis[j], float), (lo, hi)))
    return geoms, joints, np.array(model.body_parentid, int)


def concat(meshes: Sequence[trimesh.Trimesh]) -> trimesh.Trimesh:
    out = trimesh.util.concatenate(list(meshes))
    assert isinstance(out, trimesh.Trimesh)
    return out


def submesh(mesh: trimesh.Trimesh, faces: np.ndarray) -> trimesh.Trimesh:
    out = mesh.submesh([faces], append=True)
    assert isinstance(out, trimesh.Trimesh)
    return out


# --- writing ------------------------------------------------------------------------------------------------
@dataclass
class OutLink:
    name: str
    origin: np.ndarray              # frame origin, object frame (axes are the object's)
    visual: list[trimesh.Trimesh] = field(default_factory=list)
    collision: list[trimesh.Trimesh] = field(default_factory=list)
    mass: float | None = None


def inertial_xml(lk: OutLink) -> str:
    """``<inertial>`` of ``lk.mass`` spread uniformly over its collision pieces (link frame)."""
    body = concat(lk.collision)
    assert lk.mass is not None
    body.density = lk.mass / float(body.volume)
    com, inertia = body.center_mass, body.moment_inertia
    i = {k: float(inertia[a, b]) for k, (a, b) in
         {"ixx": (0, 0), "ixy": (0, 1), "ixz": (0, 2), "iyy": (1, 1), "iyz": (1, 2), "izz": (2, 2)}.items()}
    return (f'    <inertial><origin xyz="{_fmt(com)}"/><mass value="{lk.mass:g}"/>'
            f'<inertia {" ".join(f"{k}={chr(34)}{v:.6g}{chr(34)}" for k, v in i.items())}/></inertial>')


def _fmt(v: Sequence[float] | np.ndarray) -> str:
    return " ".join(f"{round(float(x), 6) + 0.0:g}" for x in v)   # + 0.0: no "-0"


def write_obj(path: Path, mesh: trimesh.Trimesh) -> None:
    v = np.round(np.asarray(mesh.vertices, float), DIGITS) + 0.0
    lines = [f"v {x:g} {y:g} {z:g}" for x, y, z in v] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def build_object(spec: ObjectSpec, folder: Path) -> tuple[list[OutLink], list[dict], dict[str, tuple[str, str]]]:
    geoms, joints, parent = read_mujoco(folder, spec.files)
    if len(joints) != len(spec.parts):
        raise SystemExit(f"{spec.id}: the model has {len(joints)} joints, the spec names {len(spec.parts)} parts")
    # Object frame: turned front-to-+x, centred in x, y, standing on z = 0.
    world = concat([g.mesh for g in geoms])
    lo, hi = (np.asarray(world.vertices) @ TURN.T).min(0), (np.asarray(world.vertices) @ TURN.T).max(0)
    shift = -np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    to_obj = np.eye(4)
    to_obj[:3, :3], to_obj[:3, 3] = TURN, shift

    joint_of_body = {jt.body: k for k, jt in enumerate(joints)}

    def owner(b: int) -> int | None:        # the joint that moves body b (None: the fixed body)
        while b > 0:
            if b in joint_of_body:
                return joint_of_body[b]
            b = int(parent[b])
        return None

    links = [OutLink("base", np.zeros(3)), OutLink("link_0", np.zeros(3))]
    urdf_joints = [{"name": "joint_0", "type": "fixed", "parent": "base", "child": "link_0", "xyz": np.zeros(3)}]
    semantics = {"link_0": ("static", spec.body)}
    part_link: dict[int, OutLink] = {}
    handle_link: dict[int, OutLink] = {}
    for k, (jt, part) in enumerate(zip(joints, spec.parts)):
        anchor = TURN @ jt.anchor + shift
        up = owner(int(parent[jt.body]))
        parent_link = links[1] if up is None else part_link[up]
        link = OutLink(f"link_{len(links) - 1}", anchor)
        links.append(link)
        part_link[k] = link
        axis, lim = TURN @ jt.axis, spec.limits.get(k, jt.limit)
        if lim[1] <= 0.0 < -lim[0]:     # a range ending at the rest pose: reversed, so the lower limit is the rest
            axis, lim = -axis, (-lim[1] + 0.0, -lim[0])
        urdf_joints.append({"name": f"joint_{len(urdf_joints)}", "type": jt.kind, "parent": parent_link.name,
                            "child": link.name, "xyz": anchor - parent_link.origin, "axis": axis,
                            "limit": lim})
        semantics[link.name] = ("hinge" if jt.kind == "revolute" else "slider", part.semantic)
        if part.handle:
            h = OutLink(f"link_{len(links) - 1}", anchor)
            links.append(h)
            handle_link[k] = h
            urdf_joints.append({"name": f"joint_{len(urdf_joints)}", "type": "fixed", "parent": link.name,
                                "child": h.name, "xyz": np.zeros(3)})
            semantics[h.name] = ("static", "handle")
    for g in geoms:
        ko = owner(g.body)
        if ko is None:
            link = links[1]
        elif g.index in spec.parts[ko].handle and ko in handle_link:
            link = handle_link[ko]
        else:
            link = part_link[ko]
        mesh = g.mesh.copy()
        mesh.apply_transform(to_obj)
        mesh.apply_translation(-link.origin)
        (link.collision if g.collision else link.visual).append(mesh)
    for lk in links[1:]:
        if not lk.collision or not lk.visual:
            raise SystemExit(f"{spec.id}: {lk.name} has {len(lk.visual)} visual and {len(lk.collision)} collision "
                             "geoms; check the spec's handle indices")
    return links, urdf_joints, semantics


def write_object(spec: ObjectSpec | Sh3dSpec, links: list[OutLink], joints: list[dict],
                 semantics: dict[str, tuple[str, str]], out: Path, source_meta: dict) -> None:
    if out.exists():
        shutil.rmtree(out)
    (out / "textured_objs").mkdir(parents=True)
    xml = ['<?xml version="1.0" ?>', f'<robot name="{spec.id}">']
    for lk in links:
        if not lk.visual:
            xml.append(f'  <link name="{lk.name}"/>')
            continue
        xml.append(f'  <link name="{lk.name}">')
        if lk.mass is not None:
            xml.append(inertial_xml(lk))
        vis = concat(lk.visual)
        name = f"textured_objs/{lk.name}.obj"
        write_obj(out / name, vis)
        xml.append(f'    <visual name="{lk.name}"><origin xyz="0 0 0"/><geometry><mesh filename="{name}"/>'
                   '</geometry></visual>')
        for i, c in enumerate(lk.collision):
            name = f"textured_objs/{lk.name}_collision_{i}.obj"
            write_obj(out / name, c.convex_hull)
            xml.append(f'    <collision name="{lk.name}_collision_{i}"><origin xyz="0 0 0"/><geometry>'
                       f'<mesh filename="{name}"/></geometry></collision>')
        xml.append("  </link>")
    for j in joints:
        xml.append(f'  <joint name="{j["name"]}" type="{j["type"]}">')
        xml.append(f'    <origin xyz="{_fmt(j["xyz"])}" rpy="0 0 0"/>')
        if "axis" in j:
            xml.append(f'    <axis xyz="{_fmt(j["axis"])}"/>')
        xml.append(f'    <child link="{j["child"]}"/>\n    <parent link="{j["parent"]}"/>')
        if "limit" in j:
            lo, hi = j["limit"]
            xml.append(f'    <limit lower="{lo:g}" upper="{hi:g}" effort="100" velocity="1"/>')
        xml.append("  </joint>")
    xml.append("</robot>")
    (out / "mobility.urdf").write_text("\n".join(xml) + "\n", encoding="utf-8")
    (out / "semantics.txt").write_text("".join(f"{n} {t} {s}\n" for n, (t, s) in semantics.items()),
                                       encoding="utf-8")
    meta = {"model_cat": spec.category, "anno_id": spec.id, "source": source_meta, "notes": spec.notes}
    (out / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n", encoding="utf-8")


# --- Sweet Home 3D -> parts --------------------------------------------------------------------------------
def simplify(mesh: trimesh.Trimesh, max_faces: int = MAX_VISUAL_FACES) -> trimesh.Trimesh:
    if len(mesh.faces) <= max_faces:
        return mesh
    import open3d as o3d

    om = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(mesh.vertices, float)),
                                   o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)))
    om = om.simplify_quadric_decimation(max_faces)
    return trimesh.Trimesh(np.asarray(om.vertices), np.asarray(om.triangles), process=True)


def cut_pieces(mesh: trimesh.Trimesh, cuts: Sequence[Cut]) -> list[trimesh.Trimesh]:
    """The faces split by ``cuts`` (face centres), each piece's convex hull shrunk by ``INSET``; pieces too flat to
    hull are dropped."""
    centres = np.asarray(mesh.triangles_center)
    piece = np.full(len(centres), len(cuts))
    for k in reversed(range(len(cuts))):          # the first matching cut wins
        axis, op, value = cuts[k]
        hit = centres[:, axis] < value if op == "<" else centres[:, axis] > value
        piece[hit] = k
    out = []
    for k in range(max(1, len(cuts))):
        sub = submesh(mesh, np.flatnonzero(piece == k)) if (piece == k).any() else None
        if sub is None or len(sub.vertices) < 4:
            continue
        hull = sub.convex_hull
        if hull.volume > 1e-8:
            lo, hi = hull.bounds
            centre, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, 2 * INSET)
            hull.vertices = centre + (np.asarray(hull.vertices) - centre) * (1 - INSET / half)
            out.append(hull)
    return out


def separate(piece: trimesh.Trimesh, other: np.ndarray, gap: float = 0.001) -> trimesh.Trimesh | None:
    """``piece`` cut back, along the axis where their boxes overlap least, to clear the box ``other`` ((2, 3) bounds,
    a moving part at rest) by ``gap``: a body modelled touching or overlapping a door (a rebate, a rim) would
    otherwise hold it shut. None if nothing is left."""
    lo, hi = piece.bounds
    overlap = np.minimum(hi, other[1]) - np.maximum(lo, other[0])
    if (overlap <= 0).any():
        return piece
    axis = int(np.argmin(overlap))
    normal = np.eye(3)[axis]
    if (lo[axis] + hi[axis]) > (other[0, axis] + other[1, axis]):
        origin = normal * (other[1, axis] + gap)
    else:
        origin, normal = normal * (other[0, axis] - gap), -normal
    # A convex piece clipped by a half-space: the hull of its kept vertices and of its edges' crossings.
    v = np.asarray(piece.vertices, float)
    side = (v - origin) @ normal
    a, b = piece.edges_unique.T
    cross = (side[a] > 0) != (side[b] > 0)
    t = side[a][cross] / (side[a][cross] - side[b][cross])
    pts = np.vstack([v[side >= 0], v[a][cross] + t[:, None] * (v[b][cross] - v[a][cross])])
    if len(pts) < 4:
        return None
    hull = trimesh.Trimesh(pts).convex_hull
    return hull if hull.volume > 1e-8 else None


def build_sh3d(spec: Sh3dSpec, sources: Path) -> tuple[list[OutLink], list[dict], dict[str, tuple[str, str]], dict]:
    from affviz.demo.sh3d import CatalogueFiles, find_catalogues, read_catalogue, read_obj, to_metres_z_up

    path = next((p for p in find_catalogues(sources) if p.stem == spec.catalogue or p.name == spec.catalogue), None)
    if path is None:
        raise SystemExit(f"{spec.id}: no catalogue {spec.catalogue} under {sources}")
    files = CatalogueFiles(path)
    row = next(r for r in read_catalogue(files) if Path(r.model).stem == spec.model)
    obj = read_obj(files.read(row.model), name=row.model)
    verts = to_metres_z_up(obj.vertices, row)
    whole = trimesh.Trimesh(verts, obj.faces, process=False)
    names = np.array([k.split("|")[0] for k in obj.keys], dtype=str)

    def faces_of(mask: np.ndarray) -> trimesh.Trimesh:
        return submesh(whole, np.flatnonzero(mask))

    moving = np.zeros(len(names), bool)
    links = [OutLink("base", np.zeros(3)), OutLink("link_0", np.zeros(3))]
    joints = [{"name": "joint_0", "type": "fixed", "parent": "base", "child": "link_0", "xyz": np.zeros(3)}]
    semantics = {"link_0": ("static", spec.body)}
    front = np.array([0.0, -1.0, 0.0])          # the front of a Sweet Home 3D model, z up
    for part in spec.parts:
        prefix = f"sweethome3d_opening_on_{part.kind}_{part.n}_"
        mine = np.char.startswith(names, prefix)
        handle = mine & (np.char.find(names, "handle") >= 0)
        if not mine.any():
            raise SystemExit(f"{spec.id}: no {prefix}* object in {row.model}")
        moving |= mine
        body = faces_of(mine & ~handle)
        centre = np.asarray(faces_of(mine).vertices).mean(0)
        if part.kind == "hinge":
            pin = faces_of(np.char.startswith(names, f"sweethome3d_hinge_{part.n}"))
            (lo, hi) = pin.bounds
            axis = np.eye(3)[int(np.argmax(hi - lo))]
            anchor = (lo + hi) / 2
            if np.cross(axis, centre - anchor) @ front < 0:      # +q turns the part's centre frontwards
                axis = -axis
            limit = part.limit
            if limit is None:       # a lid: the angle from its modelled pose down onto the base, in front
                reach = centre - anchor
                reach -= (reach @ axis) * axis
                flat = front - (front @ axis) * axis
                angle = math.acos(float(np.clip(reach @ flat / (np.linalg.norm(reach) * np.linalg.norm(flat)), -1, 1)))
                limit = (0.0, round(angle - 0.03, 3))        # 0.03 rad short: the lid's thickness
            kind, sem = "revolute", "hinge"
        else:
            rail = faces_of(np.char.startswith(names, f"sweethome3d_rail_{part.n}")
                            | np.char.startswith(names, "sweethome3d_unique_rail"))
            (lo, hi) = rail.bounds
            axis = np.eye(3)[int(np.argmax(hi - lo))]
            anchor = np.zeros(3)
            if axis @ centre > 0:                                # slides towards the model's centre
                axis = -axis
            limit, kind, sem = part.limit, "prismatic", "slider"
        assert limit is not None
        anchor_t, axis_t = TURN @ anchor, TURN @ axis
        link = OutLink(f"link_{len(links) - 1}", anchor_t, mass=part.mass)
        links.append(link)
        joints.append({"name": f"joint_{len(joints)}", "type": kind, "parent": "link_0", "child": link.name,
                       "xyz": anchor_t, "axis": axis_t, "limit": limit})
        semantics[link.name] = (sem, part.semantic)
        link.visual.append(faces_of(mine & ~handle))
        link.collision += cut_pieces(body, part.cuts)
        if handle.any():
            h = OutLink(f"link_{len(links) - 1}", anchor_t)
            links.append(h)
            joints.append({"name": f"joint_{len(joints)}", "type": "fixed", "parent": link.name, "child": h.name,
                           "xyz": np.zeros(3)})
            semantics[h.name] = ("static", "handle")
            hm = faces_of(handle)
            h.visual.append(hm)
            h.collision += cut_pieces(hm, part.handle_cuts)
    fixed = ~moving
    links[1].visual.append(faces_of(fixed))
    # Hinge pins are visual only: their hull would reach into the turning part's edge.
    skip_groups = "|".join(filter(None, ("sweethome3d_hinge", spec.body_skip)))
    skip = np.array([bool(re.search(skip_groups, k)) for k in obj.keys])
    pieces = cut_pieces(faces_of(fixed & ~skip), spec.body_cuts)
    for lk in links[2:]:
        for m in lk.collision:
            pieces = [p for p in (separate(q, m.bounds) for q in pieces) if p is not None]
    links[1].collision += pieces
    for lk in links[1:]:
        for meshes in (lk.visual, lk.collision):
            for m in meshes:
                m.apply_transform(_turn4())
                m.apply_translation(-lk.origin)
        lk.visual = [simplify(concat(lk.visual))]
    source = {"package": "sweethome3d-furniture", "licence": row.licence, "catalogue": row.catalogue,
              "file": f"{path.name}/{row.model}", "title": row.title or row.name, "author": row.author,
              "url": row.url}
    files.close()
    return links, joints, semantics, source


def _turn4() -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = TURN
    return t


ATTRIBUTION_HEAD = """# Attribution

The articulated objects of this folder were converted to PartNet-Mobility-style folders by
`scripts/make_articulated_demo.py` from MuJoCo models of two Python packages (links, joints, limits and axes as
MuJoCo compiles them; visual geoms merged per link; collision geoms as convex OBJ meshes) and from Sweet Home 3D
models (parts and hinge/rail axes from the models' own `sweethome3d_hinge_N` / `sweethome3d_opening_on_*_N` groups,
rescaled to the catalogue's real size in metres, meshes decimated to at most 3000 triangles per part, collisions
as convex hulls of pieces). All are turned so that the front faces +x. The URDFs, joint ranges of the Sweet Home 3D
models, semantics and split are affviz's own.

"""


def mujoco_line(spec: ObjectSpec, src: dict) -> str:
    files = ", ".join(f"`{src['root']}/{f}`" for f in spec.files)
    return (f"- `{spec.id}`: \"{spec.title}\" by {src['author']}. Source: {src['package']} {src['version']} "
            f"({src['url']}), files {files} and the meshes they name. Licence: {src['licence']}.\n")


def sh3d_line(spec: Sh3dSpec, src: dict) -> str:
    from affviz.demo.sh3d import CATALOGUE_HOLDERS, PACKAGE_URL

    holder = CATALOGUE_HOLDERS.get(src["catalogue"])
    by = f"{src['author']} (copyright {holder})" if holder else src["author"]
    where = src["url"] or f"Sweet Home 3D furniture library {src['catalogue']}, {PACKAGE_URL}"
    return (f"- `{spec.id}`: \"{src['title']}\" by {by}. Source: {where}, as packaged by Debian "
            f"(sweethome3d-furniture). File: `{src['file']}`. Licence: {src['licence']}.\n")


SOURCE_INFO = {
    METAWORLD: {"package": "metaworld", "author": "the Meta-World Team (Copyright (c) 2019 Meta-World Team)",
                "url": "https://pypi.org/project/metaworld/", "root": MW_ROOT},
    KITCHEN: {"package": "gymnasium-robotics", "url": "https://pypi.org/project/gymnasium-robotics/",
              "author": "Google LLC (Copyright 2020; the Franka kitchen of relay-policy-learning, adapted by the "
                        "Farama Foundation)", "root": KITCHEN_ROOT},
}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--metaworld", type=Path, required=True, help="the metaworld wheel, or its unpacked folder")
    ap.add_argument("--gymnasium-robotics", type=Path, required=True, help="the gymnasium-robotics wheel or folder")
    ap.add_argument("--sh3d", type=Path, required=True,
                    help="where sweethome3d-furniture_*.deb was extracted (dpkg-deb -x), or its .sh3f folder")
    ap.add_argument("--out", type=Path, default=Path("static/articulated"))
    args = ap.parse_args(argv)
    final: Path = args.out
    if final.exists() and any(final.iterdir()) and not (final / "split.json").is_file():
        raise SystemExit(f"{final} holds files but no split.json: not an earlier build, left alone")
    # Built beside, then swapped in: a failed build leaves the last good one.
    args.out = final.with_name(final.name + ".partial")
    if args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True)
    lines: list[str] = []
    built: list[ObjectSpec | Sh3dSpec] = []
    with tempfile.TemporaryDirectory() as tmp:
        roots = {METAWORLD: unpack(args.metaworld, Path(tmp) / "mw"),
                 KITCHEN: unpack(args.gymnasium_robotics, Path(tmp) / "gr")}
        licences = {METAWORLD: licence_of(roots[METAWORLD], "metaworld") or "MIT License",
                    KITCHEN: "Apache-2.0 (the kitchen assets' own header; the package is MIT License)"}
        for spec in SPECS:
            root = roots[spec.source]
            folder = root / (MW_ROOT if spec.source == METAWORLD else KITCHEN_ROOT)
            src = dict(SOURCE_INFO[spec.source], licence=licences[spec.source],
                       version=version_of(root, SOURCE_INFO[spec.source]["package"]))
            links, joints, semantics = build_object(spec, folder)
            write_object(spec, links, joints, semantics, args.out / spec.id,
                         {k: src[k] for k in ("package", "version", "licence")} | {"files": list(spec.files)})
            lines.append(mujoco_line(spec, src))
            built.append(spec)
            print(f"{spec.id}: {len(links)} links, {sum(j['type'] != 'fixed' for j in joints)} movable joints")
    for sh in SH3D_SPECS:
        links, joints, semantics, src = build_sh3d(sh, args.sh3d)
        write_object(sh, links, joints, semantics, args.out / sh.id, src)
        lines.append(sh3d_line(sh, src))
        built.append(sh)
        print(f"{sh.id}: {len(links)} links, {sum(j['type'] != 'fixed' for j in joints)} movable joints")
    split = {"train": [s.id for s in built if s.category not in TEST_CATEGORIES],
             "test": [s.id for s in built if s.category in TEST_CATEGORIES]}
    (args.out / "split.json").write_text(json.dumps(split, indent=1) + "\n", encoding="utf-8")
    (args.out / "ATTRIBUTION.md").write_text(ATTRIBUTION_HEAD + "".join(lines), encoding="utf-8")
    if final.exists():
        shutil.rmtree(final)
    args.out.rename(final)
    size = sum(p.stat().st_size for p in final.rglob("*") if p.is_file())
    print(f"{len(built)} objects, {size / 1e6:.2f} MB in {final}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
