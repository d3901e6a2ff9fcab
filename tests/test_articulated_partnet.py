"""PartNet-Mobility object folders (issue 13, acceptance 1 and its bad-input list): links, joints, limits and part
names read from a folder written here in the published layout, and each bad input refused with the file named.

``write_cabinet`` is also the fixture of tests/test_articulated_sim.py.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from affviz.articulated import read_partnet
from affviz.core.errors import AffvizError, FormatError

# The cabinet, in its own frame: z up, the front faces +x. Body x [-0.2, 0.2], y [-0.3, 0.3], z [0, 0.8]; a drawer
# (prismatic along +x, 0..0.3 m) above a shelf at z 0.5, a door (hinged at its front-left edge, 0..pi/2) below.
# Each box is one OBJ in textured_objs/, as PartNet-Mobility splits parts into original-*.obj pieces.
BODY = {  # name: (min corner, max corner)
    "bottom": ((-0.2, -0.3, 0.0), (0.2, 0.3, 0.02)),
    "top": ((-0.2, -0.3, 0.78), (0.2, 0.3, 0.8)),
    "side_l": ((-0.2, -0.3, 0.02), (0.2, -0.28, 0.78)),
    "side_r": ((-0.2, 0.28, 0.02), (0.2, 0.3, 0.78)),
    "back": ((-0.2, -0.28, 0.02), (-0.18, 0.28, 0.78)),
    "shelf": ((-0.18, -0.28, 0.49), (0.2, 0.28, 0.51)),
}
DRAWER = {
    "drawer_front": ((0.18, -0.27, 0.52), (0.2, 0.27, 0.77)),
    "drawer_bottom": ((-0.15, -0.26, 0.525), (0.18, 0.26, 0.54)),
    "drawer_handle": ((0.23, -0.08, 0.635), (0.25, 0.08, 0.655)),       # a bar 3 cm in front, on two posts
    "drawer_post_l": ((0.2, -0.08, 0.635), (0.23, -0.06, 0.655)),
    "drawer_post_r": ((0.2, 0.06, 0.635), (0.23, 0.08, 0.655)),
}
DOOR = {
    "door_panel": ((0.202, -0.28, 0.03), (0.222, 0.28, 0.48)),
    "door_handle": ((0.252, 0.2, 0.18), (0.272, 0.22, 0.34)),           # upright bar, far from the hinge
    "door_post_b": ((0.222, 0.2, 0.18), (0.252, 0.22, 0.2)),
    "door_post_t": ((0.222, 0.2, 0.32), (0.252, 0.22, 0.34)),
}
HINGE = (0.212, -0.28, 0.0)        # the door's joint origin; the door opens outwards (+x) for q > 0: axis -z
DRAWER_HANDLE_POINT = (0.25, 0.0, 0.645)       # middle of the drawer handle's front face
DOOR_HANDLE_POINT = (0.272, 0.21, 0.26)
SIDE_POINT = (0.0, 0.3, 0.4)                   # on the right side panel (the fixed body)


def _shapes(tag: str, pieces: dict, origin=(0.0, 0.0, 0.0)) -> str:
    o = " ".join(f"{-c:g}" for c in origin)  # meshes are written in body coordinates: undo the joint's origin
    return "".join(f'<{tag} name="{n}"><origin xyz="{o}"/><geometry><mesh filename="textured_objs/{n}.obj"/>'
                   f'</geometry></{tag}>' for n in pieces)


def link_xml(name: str, pieces: dict, origin=(0.0, 0.0, 0.0)) -> str:
    return f'<link name="{name}">{_shapes("visual", pieces, origin)}{_shapes("collision", pieces, origin)}</link>'


def cabinet_urdf(*, door_limit: str = '<limit lower="0" upper="1.5707963"/>') -> str:
    h = " ".join(f"{c:g}" for c in HINGE)
    return f"""<?xml version="1.0" ?>
<robot name="partnet_test_cabinet">
  <link name="base"/>
  {link_xml("link_0", DRAWER)}
  <joint name="joint_0" type="prismatic">
    <origin rpy="0 0 0" xyz="0 0 0"/><axis xyz="1 0 0"/>
    <child link="link_0"/><parent link="link_2"/>
    <limit lower="0" upper="0.3"/>
  </joint>
  {link_xml("link_1", DOOR, HINGE)}
  <joint name="joint_1" type="revolute">
    <origin xyz="{h}"/><axis xyz="0 0 -1"/>
    <child link="link_1"/><parent link="link_2"/>
    {door_limit}
  </joint>
  {link_xml("link_2", BODY)}
  <joint name="joint_2" type="fixed">
    <origin rpy="0 0 0" xyz="0 0 0"/>
    <child link="link_2"/><parent link="base"/>
  </joint>
</robot>
"""


def write_cabinet(folder: Path, *, urdf: str | None = None) -> Path:
    """A PartNet-Mobility-layout folder: mobility.urdf, textured_objs/*.obj, semantics.txt, meta.json,
    result.json."""
    objs = folder / "textured_objs"
    objs.mkdir(parents=True, exist_ok=True)
    for name, (lo, hi) in {**BODY, **DRAWER, **DOOR}.items():
        lo, hi = np.array(lo), np.array(hi)
        box = trimesh.creation.box(extents=hi - lo)
        box.apply_translation((lo + hi) / 2)
        box.export(objs / f"{name}.obj")
    (folder / "mobility.urdf").write_text(urdf if urdf is not None else cabinet_urdf())
    (folder / "semantics.txt").write_text("link_0 slider drawer\nlink_1 hinge door\nlink_2 static cabinet_frame\n")
    (folder / "meta.json").write_text(json.dumps({"model_cat": "StorageFurniture", "anno_id": "test-7",
                                                  "version": "1"}))
    (folder / "result.json").write_text(json.dumps([{"id": 0, "text": "Cabinet", "children": [
        {"id": 1, "text": "drawer"}, {"id": 2, "text": "door"}, {"id": 3, "text": "frame"}]}]))
    return folder


@pytest.fixture
def cabinet(tmp_path):
    return write_cabinet(tmp_path / "40417")


def test_links_joints_limits_and_part_names_read_as_written(cabinet):
    obj = read_partnet(cabinet)
    assert obj.id == "40417" and obj.name == "partnet_test_cabinet"
    assert obj.category == "StorageFurniture" and obj.meta["anno_id"] == "test-7"
    assert obj.result[0]["text"] == "Cabinet"
    assert [lk.name for lk in obj.links] == ["base", "link_0", "link_1", "link_2"] and obj.root_link == "base"
    assert obj.parts == {"base": None, "link_0": "drawer", "link_1": "door", "link_2": "cabinet_frame"}
    assert obj.link("link_1").semantic_joint == "hinge"

    drawer, door, frame = obj.joint("joint_0"), obj.joint("joint_1"), obj.joint("joint_2")
    assert (drawer.kind, drawer.parent, drawer.child, drawer.semantic) == ("prismatic", "link_2", "link_0", "drawer")
    assert drawer.axis == (1.0, 0.0, 0.0) and (drawer.limit_lower, drawer.limit_upper) == (0.0, 0.3)
    assert (door.kind, door.axis, door.xyz, door.semantic) == ("revolute", (0.0, 0.0, -1.0), HINGE, "door")
    assert door.limit_upper == pytest.approx(math.pi / 2) and door.range == pytest.approx(math.pi / 2)
    assert frame.kind == "fixed" and frame.limit_lower is None and not frame.movable
    assert [j.name for j in obj.movable_joints] == ["joint_0", "joint_1"]
    assert obj.joint_to("link_1") is door and obj.joint_to("base") is None

    handle = next(s for s in obj.link("link_0").collisions if s.name == "drawer_handle")
    assert handle.kind == "mesh" and handle.filename == "textured_objs/drawer_handle.obj"
    assert handle.path is not None and handle.path.is_file()
    assert len(obj.link("link_2").visuals) == len(BODY) and obj.link("base").visuals == ()
    assert obj.link("link_1").visuals[0].xyz == tuple(-c for c in HINGE)


def test_forward_kinematics_moves_the_drawer_out_and_swings_the_door_open(cabinet):
    obj = read_partnet(cabinet)
    closed = obj.link_poses()
    assert np.allclose(closed["link_0"], np.eye(4)) and np.allclose(closed["link_1"][:3, 3], HINGE)
    moved = obj.link_poses({"joint_0": 0.1, "joint_1": math.pi / 2})
    assert np.allclose(moved["link_0"][:3, 3], (0.1, 0, 0))
    # The door's handle, (0.06, 0.49) from the hinge, turns a quarter about -z: to (0.49, -0.06), in front (+x).
    handle = np.array([*DOOR_HANDLE_POINT, 1.0])
    opened = moved["link_1"] @ np.linalg.inv(closed["link_1"]) @ handle
    assert np.allclose(opened[:3], (HINGE[0] + 0.49, HINGE[1] - 0.06, DOOR_HANDLE_POINT[2]))
    with pytest.raises(KeyError, match="joint_2"):
        obj.link_poses({"joint_2": 1.0})


def _bad(cabinet: Path, old: str, new: str) -> None:
    urdf = cabinet / "mobility.urdf"
    text = urdf.read_text()
    assert old in text
    urdf.write_text(text.replace(old, new, 1))


@pytest.mark.parametrize("old, new, words", [
    ('filename="textured_objs/drawer_handle.obj"', 'filename="textured_objs/missing-3.obj"',
     ["mobility.urdf", "link 'link_0' visual", "textured_objs/missing-3.obj", "does not exist", "textured_objs/"]),
    ('<limit lower="0" upper="0.3"/>', "", ["mobility.urdf", "joint 'joint_0'", "prismatic joint without <limit",
                                           "metres"]),
    ('<limit lower="0" upper="1.5707963"/>', '<limit upper="1.5707963"/>',
     ["joint 'joint_1'", "revolute joint without <limit", "continuous"]),
    ('<limit lower="0" upper="0.3"/>', '<limit lower="0.5" upper="0.3"/>', ["joint 'joint_0'", "above upper"]),
    ("</joint>", "</joint", ["mobility.urdf", "not well-formed XML", "line"]),
    ('type="prismatic"', 'type="sliding"', ["joint 'joint_0'", "'sliding'", "revolute, prismatic"]),
    ('<child link="link_0"/>', '<child link="link_9"/>', ["joint 'joint_0'", "'link_9'", "not a <link>"]),
    ('<axis xyz="1 0 0"/>', '<axis xyz="0 0 0"/>', ["joint 'joint_0'", "zero vector"]),
    ('<axis xyz="1 0 0"/>', '<axis xyz="1 0"/>', ["joint 'joint_0'", "not 3 finite numbers"]),
    ('filename="textured_objs/drawer_handle.obj"', 'filename="../../etc/passwd"', ["outside the object's folder"]),
    ('<child link="link_2"/><parent link="base"/>', '<child link="link_2"/><parent link="link_0"/>',
     ["the joints form a cycle through link"]),
    ('<joint name="joint_2" type="fixed">', '<joint name="joint_2" type="fixed"><child link="link_1"/>',
     ["link 'link_1' is the child of two joints", "each link has one parent joint"]),
])
def test_a_bad_urdf_names_the_file_the_entry_and_the_problem(cabinet, old, new, words):
    _bad(cabinet, old, new)
    with pytest.raises(FormatError) as err:
        read_partnet(cabinet)
    msg = str(err.value)
    assert str(cabinet / "mobility.urdf") in msg
    for w in words:
        assert w in msg, (w, msg)


def test_a_semantics_line_naming_an_unknown_link_is_refused_with_its_line_number(cabinet):
    (cabinet / "semantics.txt").write_text("link_0 slider drawer\nlink_7 hinge lid\n")
    with pytest.raises(FormatError, match=r"semantics.txt entry line 2: names link 'link_7'.*link_0, link_1") as err:
        read_partnet(cabinet)
    assert err.value.file == str(cabinet / "semantics.txt")
    (cabinet / "semantics.txt").write_text("link_0 drawer\n")
    with pytest.raises(FormatError, match="line 1: 'link_0 drawer' has 2 fields, expected 3"):
        read_partnet(cabinet)


def test_optional_files_may_be_absent_but_broken_json_is_named(cabinet):
    for f in ("semantics.txt", "meta.json", "result.json"):
        (cabinet / f).unlink()
    obj = read_partnet(cabinet)
    assert obj.category is None and obj.result is None and obj.meta == {}
    assert obj.joint("joint_0").semantic is None and len(obj.joints) == 3
    (cabinet / "meta.json").write_text('{"model_cat": ')
    with pytest.raises(FormatError, match=r"meta.json entry line 1: not valid JSON"):
        read_partnet(cabinet)


def test_a_folder_without_mobility_urdf_says_what_to_point_at(tmp_path):
    with pytest.raises(AffvizError, match="there is no mobility.urdf — point at one object's folder"):
        read_partnet(tmp_path)


def test_reading_an_object_loads_no_physics(cabinet):
    """affviz.articulated is data only; sapien comes with affviz.articulated.sim alone (DESIGN: light library use)."""
    import subprocess
    import sys

    from tests.hang import HANG_S

    code = ("import sys; from affviz.articulated import read_partnet; read_partnet(sys.argv[1]); "
            "bad = [m for m in ('sapien', 'torch', 'viser') if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code, str(cabinet)], check=True, timeout=HANG_S)
