"""Where2Act primitives in SAPIEN (issue 13, acceptance 2): on the cabinet of test_articulated_partnet.py, pulling
the drawer's handle outward opens the drawer, pulling the door's handle swings the door open, pushing into the fixed
body moves nothing; the success rule's thresholds; the record reads back identically; bad actions are named.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from affviz.articulated.sim import ABS_MOTION, PRIMITIVES, ArticulationSim, Interaction, where2act_success
from affviz.core.errors import AffvizError, FormatError
from tests.test_articulated_partnet import (DOOR, DOOR_HANDLE_POINT, DRAWER_HANDLE_POINT, HINGE, SIDE_POINT, link_xml,
                                            cabinet_urdf, write_cabinet)

INTO_FRONT = (-1.0, 0.0, 0.0)           # the cabinet's front faces +x: approach along -x
I_DRAWER, I_DOOR = 0, 1                  # qpos index of joint_0 (drawer) and joint_1 (door)


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    return ArticulationSim(write_cabinet(tmp_path_factory.mktemp("partnet") / "40417"))


def test_pulling_the_drawer_handle_outward_opens_the_drawer(sim):
    # The handle is a horizontal bar: the fingers close vertically (up = +z) around it.
    r = sim.interact(DRAWER_HANDLE_POINT, INTO_FRONT, (0, 0, 1), "pulling")
    assert sim.joint_names == ("joint_0", "joint_1")
    assert (r.target_link, r.target_joint, r.valid, r.success) == ("link_0", "joint_0", True, True)
    opened = r.qpos_after[I_DRAWER] - r.qpos_before[I_DRAWER]
    assert opened > 0.03 and r.part_motion == pytest.approx(opened)    # outward is +q: the drawer came out
    assert abs(r.qpos_after[I_DOOR] - r.qpos_before[I_DOOR]) < 1e-3
    assert r.touch_after[0] - r.touch_before[0] == pytest.approx(opened, abs=1e-4)


def test_pulling_the_door_handle_swings_the_door_open(sim):
    # An upright bar: the fingers close sideways (up = +y).
    r = sim.interact(DOOR_HANDLE_POINT, INTO_FRONT, (0, 1, 0), "pulling")
    assert (r.target_link, r.target_joint, r.success) == ("link_1", "joint_1", True)
    assert r.qpos_after[I_DOOR] - r.qpos_before[I_DOOR] > 0.05             # radians, opening (+q swings it out)
    assert r.touch_after[0] > r.touch_before[0] + 0.02
    assert abs(r.qpos_after[I_DRAWER] - r.qpos_before[I_DRAWER]) < 1e-3


def test_pushing_into_the_fixed_body_moves_nothing_and_fails(sim):
    r = sim.interact(SIDE_POINT, (0, -1, 0), (0, 0, 1), "pushing")
    assert (r.target_link, r.target_joint, r.part_motion, r.success) == ("link_2", None, 0.0, False)
    assert np.allclose(r.qpos_after, r.qpos_before, atol=1e-4)


def test_what_cannot_be_grasped_or_does_not_move_that_way_fails(sim):
    flat = sim.interact((0.2, 0.15, 0.7), INTO_FRONT, (0, 0, 1), "pulling")     # the drawer's flat front
    assert flat.target_link == "link_0" and not flat.success and abs(flat.part_motion) < ABS_MOTION
    sideways = sim.interact(DRAWER_HANDLE_POINT, INTO_FRONT, (0, 0, 1), "pulling-left")   # a drawer only slides out
    assert not sideways.success and abs(sideways.part_motion) < ABS_MOTION
    pushed = sim.interact((0.3, 0.15, 0.7), INTO_FRONT, (0, 0, 1), "pushing", qpos={"joint_0": 0.1})
    assert pushed.qpos_before[I_DRAWER] == pytest.approx(0.1) and pushed.part_motion < -ABS_MOTION and pushed.success


def test_a_sideways_primitive_moves_along_left(sim):
    # From above, onto the open drawer's bottom plate, then 5 cm along left = up x direction = +x: the gripper drags
    # and shoves the drawer further out.
    r = sim.interact((0.35, 0.0, 0.54), (0, 0, -1), (0, -1, 0), "pushing-left", qpos={"joint_0": 0.2})
    assert (r.target_link, r.valid, r.success) == ("link_0", True, True)
    assert r.part_motion > 0.03 and r.touch_after[0] > r.touch_before[0] + 0.03


def test_a_gripper_that_starts_inside_the_object_is_an_invalid_trial(sim):
    # Approaching the right side panel from inside: the start pose, 15 cm back, cuts through the shelf.
    r = sim.interact(SIDE_POINT, (0, 1, 0), (0, 0, 1), "pushing")
    assert (r.valid, r.success) == (False, False)


def test_a_convex_decomposed_urdf_beside_mobility_urdf_is_what_the_gripper_touches(tmp_path):
    folder = write_cabinet(tmp_path / "vhacd")
    text = (folder / "mobility.urdf").read_text()
    handle = ('<collision name="drawer_handle"><origin xyz="-0 -0 -0"/><geometry>'
              '<mesh filename="textured_objs/drawer_handle.obj"/></geometry></collision>')
    assert handle in text
    (folder / "mobility_vhacd.urdf").write_text(text.replace(handle, ""))    # no handle bar to grasp
    r = ArticulationSim(folder).interact(DRAWER_HANDLE_POINT, INTO_FRONT, (0, 0, 1), "pulling", target_link="link_0")
    assert not r.success and abs(r.part_motion) < ABS_MOTION


def test_a_handle_that_is_its_own_link_fixed_to_the_door_moves_with_the_doors_joint(tmp_path):
    door = link_xml("link_1", DOOR, HINGE)
    panel = {"door_panel": DOOR["door_panel"]}
    handle = {k: v for k, v in DOOR.items() if k != "door_panel"}
    urdf = cabinet_urdf().replace(door, link_xml("link_1", panel, HINGE) + link_xml("link_3", handle, HINGE)
                                  + '<joint name="joint_3" type="fixed"><parent link="link_1"/><child link="link_3"/>'
                                  "</joint>")
    assert "link_3" in urdf
    sim = ArticulationSim(write_cabinet(tmp_path / "handle_link", urdf=urdf))
    r = sim.interact(DOOR_HANDLE_POINT, INTO_FRONT, (0, 1, 0), "pulling")
    assert (r.target_link, r.target_joint, r.success) == ("link_3", "joint_1", True) and r.part_motion > 0.05


def test_the_recorded_interaction_reads_back_identically_and_reruns_the_same(sim):
    r = sim.interact(DRAWER_HANDLE_POINT, INTO_FRONT, (0, 0, 1), "pulling")
    back = Interaction.from_dict(json.loads(json.dumps(r.to_dict())))
    assert back == r and isinstance(back.point, tuple)
    again = sim.interact(DRAWER_HANDLE_POINT, INTO_FRONT, (0, 0, 1), "pulling")
    assert again.qpos_after == pytest.approx(r.qpos_after, abs=1e-6)


@pytest.mark.parametrize("primitive, motion, joint_range, touch, want", [
    ("pulling", 0.011, 0.3, (1, 0, 0), True),           # more than 0.01 (m or rad), towards -direction
    ("pulling", 0.009, 0.3, (1, 0, 0), False),          # too little ...
    ("pulling", 0.009, 0.015, (1, 0, 0), True),         # ... unless more than half the joint's range
    ("pulling", 0.05, 0.3, (-1, 0, 0), False),          # moved, but into the object
    ("pulling", 0.05, 0.3, (0.4, 0.0, 1.0), False),     # 68 degrees off -direction: cos 0.37 < 0.5
    ("pushing", -0.05, 0.3, (-1, 0, 0), True),          # pushing has no direction test
    ("pulling-up", 0.05, None, (0, 0, 1), True),        # along up
    ("pushing-left", 0.05, None, (0, -1, 0), True),     # along left = up x direction = (0, -1, 0)
    ("pushing-left", 0.05, None, (0, 1, 0), False),
])
def test_the_success_rule_is_where2acts(primitive, motion, joint_range, touch, want):
    got = where2act_success(primitive, valid=True, part_motion=motion, joint_range=joint_range,
                            touch_motion=touch, direction=INTO_FRONT, up=(0, 0, 1))
    assert got is want
    assert not where2act_success(primitive, valid=False, part_motion=motion, joint_range=joint_range,
                                 touch_motion=touch, direction=INTO_FRONT, up=(0, 0, 1))


def test_a_bad_action_says_what_is_wrong(sim):
    with pytest.raises(AffvizError, match="no primitive 'shoving' — use one of " + ", ".join(PRIMITIVES)):
        sim.interact(DRAWER_HANDLE_POINT, INTO_FRONT, (0, 0, 1), "shoving")
    with pytest.raises(AffvizError, match="40417: the gripper's up vector is parallel to its direction"):
        sim.interact(DRAWER_HANDLE_POINT, INTO_FRONT, (2, 0, 0), "pulling")
    with pytest.raises(AffvizError, match=r"joint_0=0.5 is outside its limits \[0, 0.3\]"):
        sim.interact(DRAWER_HANDLE_POINT, INTO_FRONT, (0, 0, 1), "pulling", qpos={"joint_0": 0.5})
    with pytest.raises(AffvizError, match="from every part's surface"):
        sim.interact((2.0, 0.0, 0.5), INTO_FRONT, (0, 0, 1), "pulling")
    with pytest.raises(AffvizError, match="no link 'lid'"):
        sim.interact(DRAWER_HANDLE_POINT, INTO_FRONT, (0, 0, 1), "pulling", target_link="lid")


def test_a_mesh_sapien_cannot_read_names_the_urdf(tmp_path):
    folder = write_cabinet(tmp_path / "broken")
    (folder / "textured_objs" / "drawer_handle.obj").write_text("garbage\n")    # SAPIEN only logs, and skips it
    with pytest.raises(FormatError, match=r"mobility.urdf entry link 'link_0': SAPIEN made only 4 of its 5 "
                                          r"collision shapes; textured_objs/drawer_handle.obj \(fewer than 4"):
        ArticulationSim(folder)


def test_a_traced_pull_is_the_same_interaction_with_its_motion_frame_by_frame(sim):
    """interact_traced (the viewer's Try it) records the drawer coming out steadily, from the start state to the
    Interaction's end state, and changes nothing of the Interaction itself (recorded results stay identical)."""
    plain = sim.interact(DRAWER_HANDLE_POINT, INTO_FRONT, (0, 0, 1), "pulling")
    traced, trace = sim.interact_traced(DRAWER_HANDLE_POINT, INTO_FRONT, (0, 0, 1), "pulling", every=25)
    assert traced == plain and traced.success
    assert trace.joint_names == sim.joint_names and trace.steps[0] == 0 and trace.steps[-1] == plain.steps
    assert all(b - a == 25 for a, b in zip(trace.steps, trace.steps[1:-1]))
    drawer = [q[I_DRAWER] for q in trace.qpos]
    assert trace.qpos[0] == plain.qpos_before and trace.qpos[-1] == plain.qpos_after
    assert all(b >= a - 1e-4 for a, b in zip(drawer, drawer[1:])) and drawer[-1] - drawer[0] > 0.03
    tips = np.asarray(trace.tips)
    # the fingertips start 3.8 cm before the handle (palm 15 cm back, tips 11.2 cm ahead of it), reach 1.2 cm past
    # it, and come back out with the drawer
    assert np.allclose(tips[0], np.add(DRAWER_HANDLE_POINT, (0.038, 0, 0)), atol=2e-3)
    assert tips[:, 0].min() < DRAWER_HANDLE_POINT[0] - 0.005 and tips[-1, 0] > DRAWER_HANDLE_POINT[0] + 0.03
    with pytest.raises(AffvizError, match="every"):
        sim.interact_traced(DRAWER_HANDLE_POINT, INTO_FRONT, (0, 0, 1), "pulling", every=0)
