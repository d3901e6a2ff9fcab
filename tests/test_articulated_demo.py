"""The articulated demo objects (issue 13, Deliver 7) as shipped in ``static/articulated/``, built by
``scripts/make_articulated_demo.py``: every object reads as a PartNet-Mobility folder with movable, limited,
named parts; meshes are in metres and collisions convex; split and attribution name what ships; and in SAPIEN a
pull at a drawer's, a door's and a microwave's handle opens it, while a pull at the flat front of the fixed body
does nothing.
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import trimesh

from affviz.articulated import read_partnet
from affviz.articulated.partnet import ArticulatedObject, Joint

DEMO = Path(__file__).resolve().parents[1] / "static" / "articulated"
OBJECT_IDS = sorted(p.name for p in DEMO.iterdir() if (p / "mobility.urdf").is_file()) if DEMO.is_dir() else []
MAX_BYTES = 6_000_000
INTO_FRONT = (-1.0, 0.0, 0.0)           # every demo object is turned to face +x


def _read(object_id: str) -> ArticulatedObject:
    return read_partnet(DEMO / object_id)


def _concat(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    out = trimesh.util.concatenate(meshes)
    assert isinstance(out, trimesh.Trimesh)
    return out


def _part_joint(obj: ArticulatedObject, handle: str) -> Joint:
    """The movable joint of the part a handle is fixed to."""
    fixed = obj.joint_to(handle)
    assert fixed is not None
    joint = obj.joint_to(fixed.parent)
    assert joint is not None and joint.movable
    return joint


def _meshes(obj: ArticulatedObject, link: str, kind: str = "collisions") -> list[trimesh.Trimesh]:
    """A link's meshes in the object frame, at rest."""
    pose = obj.link_poses()[link]
    out = []
    for shape in getattr(obj.link(link), kind):
        assert shape.kind == "mesh" and shape.path is not None and shape.xyz == (0.0, 0.0, 0.0)
        m = trimesh.load(shape.path, force="mesh")
        assert isinstance(m, trimesh.Trimesh)
        m.apply_transform(pose)
        out.append(m)
    return out


def test_at_least_eight_objects_of_the_asked_categories_ship():
    cats = {_read(i).category for i in OBJECT_IDS}
    assert len(OBJECT_IDS) >= 8
    assert {"StorageFurniture", "Door", "Laptop", "Faucet", "Microwave", "Window"} <= cats


@pytest.mark.parametrize("object_id", OBJECT_IDS)
def test_each_object_has_movable_limited_named_parts(object_id):
    obj = _read(object_id)
    assert obj.category and len(obj.links) >= 3 and obj.movable_joints
    for j in obj.movable_joints:
        assert j.kind in ("revolute", "prismatic")
        assert j.range is not None and j.range > 0.05, j          # radians or metres: a real range
        if j.kind == "revolute":
            assert j.range <= 2 * math.pi
        assert j.semantic and re.fullmatch(r"[a-z_]+", j.semantic), j
        assert obj.link(j.child).semantic_joint == ("hinge" if j.kind == "revolute" else "slider")
    assert all(lk.semantic for lk in obj.links if lk.name != obj.root_link)
    assert all(lk.collisions and lk.visuals for lk in obj.links if lk.name != obj.root_link)


@pytest.mark.parametrize("object_id", OBJECT_IDS)
def test_each_hinge_is_at_its_part(object_id):
    # A hinge's axis runs along the part's edge (or through it: a faucet's lever turns about its stem), never off
    # in the air. (Where a slider's axis passes does not change its motion.)
    obj = _read(object_id)
    for j in (j for j in obj.movable_joints if j.kind == "revolute"):
        part = _concat(_meshes(obj, j.child))
        pose = obj.link_poses()[j.child]
        anchor, axis = pose[:3, 3], pose[:3, :3] @ np.asarray(j.axis)
        rel = np.asarray(part.vertices) - anchor
        off_axis = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)
        assert off_axis.min() < 0.03, (j.name, off_axis.min())
        along = rel @ axis
        assert along.min() - 0.03 < 0.0 < along.max() + 0.03, j.name       # the anchor is level with the part
        assert off_axis.max() > 0.05             # the part reaches away from its hinge: it swings
        if obj.category != "Faucet":
            # A door, lid or flap hangs off one side of its hinge: nothing of it lies behind the axis.
            perp = rel - np.outer(along, axis)
            side = perp.mean(0) / np.linalg.norm(perp.mean(0))
            assert np.linalg.norm(perp.mean(0)) > 0.25 * off_axis.max(), j.name
            assert (perp @ side).min() > -0.03, j.name


@pytest.mark.parametrize("object_id", OBJECT_IDS)
def test_meshes_are_in_metres_and_collisions_are_convex(object_id):
    obj = _read(object_id)
    vis = _concat([m for lk in obj.links for m in _meshes(obj, lk.name, "visuals")])
    assert 0.1 <= float(vis.extents.max()) <= 3.0, vis.extents
    assert float(vis.bounds[0, 2]) == pytest.approx(0.0, abs=1e-3)        # standing on z = 0
    for lk in obj.links:
        for m in _meshes(obj, lk.name):
            # SAPIEN takes one convex hull per collision mesh: a concave one would fill its hollows.
            assert m.is_volume and m.volume == pytest.approx(m.convex_hull.volume, rel=1e-2), lk.name


def test_the_folder_is_small():
    assert OBJECT_IDS
    size = sum(p.stat().st_size for p in DEMO.rglob("*") if p.is_file())
    assert size <= MAX_BYTES


def test_split_names_only_shipped_objects_and_holds_out_whole_categories():
    split = json.loads((DEMO / "split.json").read_text())
    assert set(split) == {"train", "test"}
    train, test = set(split["train"]), set(split["test"])
    assert train and test and not train & test and train | test == set(OBJECT_IDS)
    cats = {i: _read(i).category for i in OBJECT_IDS}
    assert not {cats[i] for i in train} & {cats[i] for i in test}


def test_attribution_names_every_object_its_source_and_licence():
    text = (DEMO / "ATTRIBUTION.md").read_text()
    for object_id in OBJECT_IDS:
        line = next((ln for ln in text.splitlines() if ln.startswith(f"- `{object_id}`:")), None)
        assert line is not None, object_id
        source = json.loads((DEMO / object_id / "meta.json").read_text())["source"]
        assert source["package"] in line and source["licence"] in line and " by " in line
        assert re.search(r"Licence: (MIT|Apache-2\.0|CC0|CC-BY)", line), line


# --- in SAPIEN ---------------------------------------------------------------------------------------------
def handle_grasp(obj: ArticulatedObject, handle: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The middle of the handle bar's front face (the bar: the handle's longest collision piece across the front),
    and the finger-closing axis across it (vertical for a horizontal bar, sideways for an upright one)."""
    bar = max(_meshes(obj, handle), key=lambda m: float(max(m.extents[1], m.extents[2])))
    (_, y0, z0), (x1, y1, z1) = bar.bounds
    up = (0.0, 0.0, 1.0) if y1 - y0 > z1 - z0 else (0.0, 1.0, 0.0)
    return (float(x1), (y0 + y1) / 2, (z0 + z1) / 2), up


def handles(obj: ArticulatedObject) -> list[str]:
    return [lk.name for lk in obj.links if lk.semantic == "handle"]


@pytest.fixture(scope="module")
def sims():
    from affviz.articulated.sim import ArticulationSim
    cache: dict[str, ArticulationSim] = {}

    def get(object_id: str) -> ArticulationSim:
        if object_id not in cache:
            cache[object_id] = ArticulationSim(DEMO / object_id)
        return cache[object_id]
    return get


OPENS_BY_PULLING = [(i, h) for i in OBJECT_IDS
                    if _read(i).category in ("StorageFurniture", "Door", "Microwave", "Oven")
                    for h in handles(_read(i))
                    if _part_joint(_read(i), h).axis[1] == 0.0]   # not a sideways slider


def test_the_pulled_handles_include_a_drawer_a_door_and_a_microwave():
    kinds = {(_read(i).category, _part_joint(_read(i), h).kind) for i, h in OPENS_BY_PULLING}
    assert {("StorageFurniture", "prismatic"), ("Door", "revolute"), ("Microwave", "revolute")} <= kinds
    assert {i for i, _ in OPENS_BY_PULLING} >= {"mw_drawer", "mw_door", "sh3d_door", "kitchen_microwave"}


@pytest.mark.parametrize("object_id, handle", OPENS_BY_PULLING)
def test_pulling_a_handle_outward_opens_its_part(sims, object_id, handle):
    obj = _read(object_id)
    point, up = handle_grasp(obj, handle)
    r = sims(object_id).interact(point, INTO_FRONT, up, "pulling")
    joint = _part_joint(obj, handle)
    assert (r.target_link, r.target_joint, r.valid, r.success) == (handle, joint.name, True, True)
    # Metres / radians, opening (+q): the gripper pulls 5 cm, up to 35 cm from a hinge.
    assert r.part_motion > 0.03
    assert r.touch_after[0] > r.touch_before[0] + 0.01                       # the handle came out towards us
    others = [k for k, n in enumerate(r.joint_names) if n != joint.name]
    assert all(abs(r.qpos_after[k] - r.qpos_before[k]) < 1e-3 for k in others)


@pytest.mark.parametrize("object_id", [i for i in OBJECT_IDS if _read(i).id in ("mw_drawer", "kitchen_microwave")])
def test_pulling_at_the_fixed_body_opens_nothing(sims, object_id):
    obj = _read(object_id)
    body = _concat(_meshes(obj, "link_0"))
    (x0, y0, z0), (x1, y1, z1) = body.bounds
    top = (float((x0 + x1) / 2), float((y0 + y1) / 2), float(z1))             # the middle of its top
    r = sims(object_id).interact(top, (0.0, 0.0, -1.0), (0.0, 1.0, 0.0), "pulling")
    assert r.target_link == "link_0" and r.target_joint is None and not r.success
    assert np.allclose(r.qpos_after, r.qpos_before, atol=1e-3)


def test_the_window_slides_up_when_its_handle_is_pulled_up_not_out(sims):
    obj = _read("mw_window")
    (handle,) = handles(obj)
    point, up = handle_grasp(obj, handle)
    assert up == (0.0, 0.0, 1.0)
    lifted = sims("mw_window").interact(point, INTO_FRONT, up, "pulling-up")
    assert lifted.success and lifted.part_motion > 0.03
    pulled = sims("mw_window").interact(point, INTO_FRONT, up, "pulling")
    assert not pulled.success and abs(pulled.part_motion) < 0.01


@pytest.mark.parametrize("object_id", [i for i in OBJECT_IDS if _read(i).category == "Laptop"])
def test_pushing_a_laptop_lid_from_behind_closes_it_and_from_the_front_does_not(sims, object_id):
    obj = _read(object_id)
    (joint,) = obj.movable_joints
    lid = _concat(_meshes(obj, joint.child))
    pts = trimesh.sample.sample_surface_even(lid, 3000, seed=0)[0]
    z = lid.bounds[0, 2] + 0.8 * lid.extents[2]
    band = pts[np.abs(pts[:, 2] - z) < 0.01]
    back, front = band[np.argmin(band[:, 0])], band[np.argmax(band[:, 0])]
    closed = sims(object_id).interact(back, (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), "pushing")
    assert (closed.target_joint, closed.valid, closed.success) == (joint.name, True, True)
    assert closed.part_motion > 0.03                        # +q closes the lid (the lid starts open, at q = 0)
    opened = sims(object_id).interact(front, INTO_FRONT, (0.0, 1.0, 0.0), "pushing")
    assert not opened.success and abs(opened.part_motion) < 0.01    # already at its open limit
