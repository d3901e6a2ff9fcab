"""Posing an articulated sample in the viewer (issue 13, Deliver 1): the points of a drawer slide by exactly the
slider's value along its axis, a door's points turn about its hinge, the rest stays; sliders, legend names and axes
come from the object's joints (affviz.app.posing, no viser)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from affviz.app.posing import Articulation, is_articulated, pose_points
from affviz.formats import partnet
from tests.test_articulated_partnet import HINGE, write_cabinet


@pytest.fixture
def sample(tmp_path):
    write_cabinet(tmp_path / "ds" / "40417")
    return partnet.open(tmp_path / "ds", num_points=3000).read_sample("40417")


def test_a_drawer_point_slides_by_q_and_a_door_point_turns_about_the_hinge(sample):
    art = Articulation(sample)
    links, rest = sample.meta["point_links"], sample.points.astype(np.float64)
    moved = art.points({"joint_0": 0.2, "joint_1": math.pi / 2}).astype(np.float64)
    drawer, door, frame = links == "link_0", links == "link_1", links == "link_2"
    assert drawer.sum() > 50 and door.sum() > 50 and frame.sum() > 50
    # the drawer: exactly 0.2 m along +x (its axis), nothing else
    assert np.allclose(moved[drawer] - rest[drawer], (0.2, 0.0, 0.0), atol=1e-5)
    # the door: a quarter turn about the hinge's axis (-z through HINGE): same height and distance to the axis
    h = np.array(HINGE)
    before, after = rest[door] - h, moved[door] - h
    assert np.allclose(after[:, 2], before[:, 2], atol=1e-5)
    assert np.allclose(after[:, 0], before[:, 1], atol=1e-5) and np.allclose(after[:, 1], -before[:, 0], atol=1e-5)
    # the frame does not move; the order (and so each point's labels) is kept
    assert np.array_equal(moved[frame], rest[frame].astype(np.float32))
    assert moved.shape == rest.shape


def test_posing_starts_from_the_joint_state_the_points_were_taken_at(sample):
    """Points recorded with the drawer out 0.1: the slider at 0.25 moves them 0.15 further, at 0.1 not at all."""
    meta = {**sample.meta, "joint_state": {"joint_0": 0.1, "joint_1": 0.0}}
    art = Articulation(dataclasses.replace(sample, meta=meta))
    drawer = sample.meta["point_links"] == "link_0"
    assert np.allclose(art.points({"joint_0": 0.25})[drawer] - sample.points[drawer], (0.15, 0, 0), atol=1e-5)
    assert np.allclose(art.points({"joint_0": 0.1}), sample.points, atol=1e-6)
    assert [s.rest for s in art.sliders] == [0.1, 0.0]


def test_pose_points_of_a_link_without_frames_stays():
    p = np.array([[1.0, 2.0, 3.0]], np.float32)
    t = np.eye(4)
    t[:3, 3] = (1, 0, 0)
    assert np.array_equal(pose_points(p, np.array(["x"]), {}, {"x": t}), p)
    assert np.allclose(pose_points(p, np.array(["x"]), {"x": np.eye(4)}, {"x": t}), [[2, 2, 3]])


def test_sliders_legend_axes_and_mesh_come_from_the_joints(sample):
    art = Articulation(sample)
    assert is_articulated(sample)
    assert [(s.joint, s.label, s.lower, s.upper) for s in art.sliders] == [
        ("joint_0", "drawer (m)", 0.0, 0.3), ("joint_1", "door (rad)", 0.0, pytest.approx(math.pi / 2))]
    colors, legend = art.part_colors()
    names = [n for n, _ in legend]
    assert set(names) == {"drawer", "door", "cabinet_frame"}
    for name, rgb in legend:   # every point of a part has its part's colour, and parts differ
        link = next(k for k, v in art.part_names.items() if v == name)
        assert (colors[sample.meta["point_links"] == link] == rgb).all()
    assert len({rgb for _, rgb in legend}) == len(legend)
    (s0, o0, d0), (s1, o1, d1) = art.axes({"joint_0": 0.1})
    assert s0.joint == "joint_0" and np.allclose(d0, (1, 0, 0)) and np.allclose(o0, (0.1, 0, 0))
    assert np.allclose(o1, HINGE) and np.allclose(d1, (0, 0, -1))
    v = art.mesh_vertices({"joint_0": 0.2})
    assert v is not None and v.shape == sample.mesh.vertices.shape
    assert not np.allclose(v, sample.mesh.vertices) and np.allclose(art.mesh_vertices({}), sample.mesh.vertices,
                                                                    atol=1e-5)


def test_a_sample_without_joints_is_not_articulated(sample):
    assert not is_articulated(dataclasses.replace(sample, meta={}))
    assert not is_articulated(None)
