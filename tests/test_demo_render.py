"""affviz.demo.render: interaction images from small procedural meshes (z up, metres)."""
import numpy as np
import pytest
import trimesh
from PIL import Image

from affviz.demo.render import render_debug, render_interaction


def _join(*meshes):
    return trimesh.util.concatenate(list(meshes))


def _sample(mesh, n=2048, seed=0):
    return np.asarray(trimesh.sample.sample_surface(mesh, n, seed=seed)[0])


def _mug():
    body = trimesh.creation.cylinder(radius=0.04, height=0.10, sections=32)
    body.apply_translation([0, 0, 0.05])
    handle = trimesh.creation.torus(major_radius=0.026, minor_radius=0.0065, major_sections=32, minor_sections=12)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))  # ring in the x-z plane
    handle.apply_translation([0.045, 0, 0.055])
    mesh = _join(body, handle)
    P = _sample(mesh)
    contact = P[(P[:, 0] > 0.043) & (np.hypot(P[:, 0], P[:, 1]) > 0.041)]   # the handle outside the body
    return mesh, P, contact


def _cabinet():
    box = trimesh.creation.box(extents=[0.5, 0.4, 0.8])
    box.apply_translation([0, 0, 0.4])
    knob = trimesh.creation.box(extents=[0.12, 0.03, 0.02])
    knob.apply_translation([0.0, -0.215, 0.65])
    mesh = _join(box, knob)
    P = _sample(mesh)
    return mesh, P


def _chair():
    parts = []
    seat = trimesh.creation.box(extents=[0.45, 0.45, 0.05])
    seat.apply_translation([0, 0, 0.45])
    back = trimesh.creation.box(extents=[0.45, 0.04, 0.45])
    back.apply_translation([0, 0.205, 0.7])
    parts += [seat, back]
    for x in (-0.2, 0.2):
        for y in (-0.2, 0.2):
            leg = trimesh.creation.box(extents=[0.04, 0.04, 0.43])
            leg.apply_translation([x, y, 0.215])
            parts.append(leg)
    mesh = _join(*parts)
    P = _sample(mesh)
    return mesh, P


@pytest.fixture(scope="module")
def mug():
    return _mug()


def test_returns_rgb_image_of_the_size_and_is_deterministic(mug):
    mesh, _, contact = mug
    a = render_interaction(mesh.vertices, mesh.faces, contact, "grasp", view=0, size=160, seed=3)
    b = render_interaction(mesh.vertices, mesh.faces, contact, "grasp", view=0, size=160, seed=3)
    img, sb, ob = a
    assert isinstance(img, Image.Image) and img.mode == "RGB" and img.size == (160, 160)
    assert np.array_equal(np.asarray(img), np.asarray(b[0]))
    assert sb == b[1] and ob == b[2]
    c = render_interaction(mesh.vertices, mesh.faces, contact, "grasp", view=0, size=160, seed=4)
    assert not np.array_equal(np.asarray(img), np.asarray(c[0]))   # the seed changes colours


def _inside(box, size):
    x1, y1, x2, y2 = box
    return 0 <= x1 < x2 <= size and 0 <= y1 < y2 <= size


def _bbox(mask):
    ys, xs = np.nonzero(mask)
    return xs.min(), ys.min(), xs.max() + 1, ys.max() + 1


def test_boxes_are_tight(mug):
    mesh, _, contact = mug
    size = 192
    full = render_debug(mesh.vertices, mesh.faces, contact, "grasp", view=1, size=size, seed=5)
    bare = render_debug(mesh.vertices, mesh.faces, contact, "grasp", view=1, size=size, seed=5, agent=False)
    for r in (full, bare):
        assert _inside(r["subject_box"], size) and _inside(r["object_box"], size)
    # object box: tight around what differs from the background in an object-only picture
    diff = np.abs(np.asarray(bare["image"], np.int16) - np.asarray(bare["background"], np.int16)).max(-1) > 24
    got = np.array(bare["object_box"])
    assert np.abs(np.array(_bbox(diff)) - got).max() <= 2
    # subject box: covers the agent's pixels; outside it the agent changes nothing but its soft floor shadow
    a = np.asarray(full["image"], np.int16)
    b = np.asarray(bare["image"], np.int16)
    changed = np.abs(a - b).max(-1) > 30
    x1, y1, x2, y2 = full["subject_box"]
    ys, xs = np.nonzero(changed)
    inside = (xs >= x1 - 1) & (xs < x2 + 1) & (ys >= y1 - 1) & (ys < y2 + 1)
    out_y, out_x = ys[~inside], xs[~inside]
    assert np.all(a[out_y, out_x] <= b[out_y, out_x] + 3)                 # darker only: shadow
    assert inside.sum() > 200
    assert (x2 - x1) * (y2 - y1) <= 1.3 * (np.ptp(xs[inside]) + 1) * (np.ptp(ys[inside]) + 1) + 50
    cov = full["agent_cov"] > 0.25
    assert _bbox(cov) == tuple(int(v) for v in full["subject_box"])


@pytest.mark.parametrize("view", [0, 1, 2])
def test_the_hand_is_at_the_contact_region(mug, view):
    mesh, _, contact = mug
    size = 160
    r = render_debug(mesh.vertices, mesh.faces, contact, "grasp", view=view, size=size, seed=view)
    px = r["contact_px"][r["contact_visible"]]
    assert len(px) > 10
    ys, xs = np.nonzero(r["agent_cov"] > 0.5)
    agent = np.stack([xs + 0.5, ys + 0.5], 1)
    d = np.linalg.norm(px[:, None] - agent[None], axis=-1).min(1)
    assert np.median(d) < 0.05 * size           # the hand overlaps / touches the handle
    x1, y1, x2, y2 = r["subject_box"]
    cx, cy = px.mean(0)
    m = 0.1 * size
    assert x1 - m <= cx <= x2 + m and y1 - m <= cy <= y2 + m


def test_views_differ(mug):
    mesh, _, contact = mug
    imgs = [np.asarray(render_interaction(mesh.vertices, mesh.faces, contact, "grasp", view=v, size=128, seed=1)[0],
                       np.float64) for v in range(3)]
    for i in range(3):
        for j in range(i + 1, 3):
            assert np.abs(imgs[i] - imgs[j]).mean() > 8


def _front(P, eps=0.005):
    return P[P[:, 1] < P[:, 1].min() + eps]


def _cases():
    mesh, P, handle = _mug()
    cab, cP = _cabinet()
    chair, hP = _chair()
    body = P[np.hypot(P[:, 0], P[:, 1]) < 0.0405]
    rim = body[body[:, 2] > 0.095]
    knob = cP[(cP[:, 1] < -0.2) & (cP[:, 2] > 0.63)]
    seat = hP[(hP[:, 2] > 0.47) & (hP[:, 2] < 0.48) & (hP[:, 1] < 0.18)]
    backrest = hP[(hP[:, 1] > 0.18) & (hP[:, 2] > 0.5)]
    return [
        ("wrap_grasp", mesh, body), ("pour", mesh, rim), ("contain", mesh, rim), ("lift", mesh, handle),
        ("press", cab, knob), ("push", cab, _front(cP)), ("pull", cab, knob), ("open", cab, knob),
        ("support", chair, backrest), ("sit", chair, seat), ("move", chair, hP[hP[:, 2] < 0.4]),
        ("display", cab, _front(cP)), ("wear", mesh, body), ("cut", cab, cP[cP[:, 2] < 0.01]),
        ("something-new", mesh, handle),
    ]


@pytest.mark.parametrize("aff,mesh,contact", _cases(), ids=[c[0] for c in _cases()])
def test_every_affordance_draws_an_agent(aff, mesh, contact):
    size = 128
    r = render_debug(mesh.vertices, mesh.faces, contact, aff, view=0, size=size, seed=2)
    assert r["image"].size == (size, size)
    for box in (r["subject_box"], r["object_box"]):
        assert _inside(box, size)
    assert (r["agent_cov"] > 0.5).sum() > 30          # something of the agent is seen
    assert (r["obj_cov"] > 0.5).sum() > 100           # and of the object
    img, sb, ob = render_interaction(mesh.vertices, mesh.faces, contact, aff, view=0, size=size, seed=2)
    assert sb == r["subject_box"] and ob == r["object_box"]


def test_empty_contact_still_renders(mug):
    mesh, _, _ = mug
    img, sb, ob = render_interaction(mesh.vertices, mesh.faces, np.zeros((0, 3)), "grasp", view=0, size=96)
    assert img.size == (96, 96) and _inside(sb, 96) and _inside(ob, 96)


# ------------------------------------------------------------------------------------------ the planner table
def test_every_affordance_word_names_a_planner_and_the_demo_needs_no_fallback():
    from affviz.demo.render.planners import PLANNER_OF, PLANNERS
    from affviz.demo.specs import SELECTION

    assert set(PLANNER_OF.values()) <= set(PLANNERS)
    assert set(PLANNERS) <= set(PLANNER_OF.values())      # no planner unreachable
    demo = {a for spec in SELECTION for a in spec.affordances}
    assert demo and demo <= set(PLANNER_OF), demo - set(PLANNER_OF)


def test_the_table_decides_who_stages_an_affordance(mug, monkeypatch):
    from affviz.demo.render import planners

    mesh, _, contact = mug
    staged = []

    def plan_wave(scene):      # a new action: a flat palm, recorded
        staged.append(scene.affordance)
        planners.plan_palm(scene)

    monkeypatch.setitem(planners.PLANNERS, "wave", plan_wave)
    monkeypatch.setitem(planners.PLANNER_OF, "wave", "wave")
    r = render_debug(mesh.vertices, mesh.faces, contact, " Wave", view=0, size=96, seed=1)
    assert staged == [" Wave"] and (r["agent_cov"] > 0.5).sum() > 30
    assert planners.planner_for("never-heard-of") is planners.plan_fallback
