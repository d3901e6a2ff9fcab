"""The editing engine (affviz.core.editing): what a user painting labels would notice."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from affviz.core.editing import (
    Camera, UndoStack, PointIndex, apply_to_selection, binarize, box_select, brush, falloff_weights,
    fill_region, grow, pick_ray, project, ray_to_frame, select_region, shrink, smooth, visible_mask,
)
from affviz.core.errors import LabelError


def sphere(n, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.standard_normal((n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def line(n):
    return np.stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)], axis=1)


@pytest.fixture(scope="module")
def ball_index():
    return PointIndex(sphere(2048))


# ---------------------------------------------------------------- index

def test_index_scale_and_neighbours():
    pts = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [2, 0, 0], [10, 2, 1]], dtype=np.float32)  # a duplicate
    idx = PointIndex(pts, k=2)
    assert idx.size == pytest.approx(np.linalg.norm([10, 2, 1]))
    assert idx.radius == pytest.approx(idx.size / 2)
    nb = idx.neighbors
    assert nb.shape == (5, 2)
    assert not (nb == np.arange(5)[:, None]).any()                      # never itself, duplicates included
    assert set(nb[2]) == {3, 1} and set(nb[3]) == {2, 1}
    g = idx.graph
    assert (g != g.T).nnz == 0 and g.diagonal().sum() == 0
    assert PointIndex(np.zeros((1, 3))).neighbors.shape == (1, 0)


def test_index_rejects_bad_points():
    with pytest.raises(ValueError, match="shape"):
        PointIndex(np.zeros((4, 2)))
    bad = np.zeros((4, 3))
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"points\[2\]"):
        PointIndex(bad)


# ---------------------------------------------------------------- brush

def test_falloffs():
    x = np.array([0.0, 0.25, 0.5, 1.0, 1.5])
    assert np.allclose(falloff_weights(x, "constant"), [1, 1, 1, 1, 1])
    assert np.allclose(falloff_weights(x, "linear"), [1, 0.75, 0.5, 0, 0])
    s = falloff_weights(x, "smooth")
    assert np.allclose(s[[0, 2, 3, 4]], [1, 0.5, 0, 0])
    assert s[1] > 0.75                                                   # flatter centre than linear
    xs = np.linspace(0, 1, 101)
    assert (np.diff(falloff_weights(xs, "smooth")) <= 0).all()
    with pytest.raises(ValueError, match="smooth, linear, constant"):
        falloff_weights(x, "gaussian")


def test_radius_is_exact():
    rng = np.random.default_rng(1)
    pts = rng.random((3000, 3))
    idx = PointIndex(pts)
    c = np.array([0.5, 0.5, 0.5])
    r = 0.2
    d = np.linalg.norm(pts - c, axis=1)
    assert np.abs(d - r).min() > 1e-9                                    # no point sits on the boundary
    v = rng.random(3000).astype(np.float32)
    new, touched = brush(v, idx, c, radius=r, falloff="constant", mode="set", value=1.0)
    assert set(touched) == set(np.flatnonzero(d <= r))
    assert (new[d <= r] == 1).all()
    assert new[d > r].tobytes() == v[d > r].tobytes()                    # outside: bit-identical
    assert new.dtype == np.float32 and v.max() < 1                       # input not modified
    # Smooth/linear falloff: nothing outside, weight falls off with distance.
    new, touched = brush(np.zeros(3000, np.float32), idx, c, radius=r, falloff="linear")
    assert (new[d > r] == 0).all() and (d[touched] < r).all()
    inside = np.flatnonzero(d <= r)
    assert np.allclose(new[inside], 1 - d[inside] / r, atol=1e-6)


def test_brush_modes():
    pts = line(5) * 0.1
    idx = PointIndex(pts, k=2)
    v = np.array([0.2, 0.4, 0.6, 0.8, 1.0], dtype=np.float64)
    kw = dict(radius=0.25, strength=0.5, falloff="constant")            # reaches points 0..4 from point 2
    new, t = brush(v, idx, 2, mode="set", value=1.0, **kw)
    assert list(t) == [0, 1, 2, 3, 4]
    assert np.allclose(new, v + 0.5 * (1 - v))
    new, _ = brush(v, idx, 2, mode="set", value=0.0, **kw)
    assert np.allclose(new, v * 0.5)
    new, _ = brush(v, idx, 2, mode="add", value=0.4, **kw)
    assert np.allclose(new, np.minimum(v + 0.2, 1))
    new, _ = brush(v, idx, 2, mode="subtract", value=1.0, **kw)
    assert np.allclose(new, np.maximum(v - 0.5, 0))
    new, _ = brush(v, idx, 2, mode="erase", **kw)
    assert np.allclose(new, v * 0.5)
    new, _ = brush(v, idx, 2, mode="erase", radius=0.25, strength=1.0, falloff="constant")
    assert (new == 0).all()
    new, _ = brush(v, idx, 2, mode="smooth", **kw)
    mean = v[idx.neighbors].mean(axis=1)
    assert np.allclose(new, v + 0.5 * (mean - v))
    # Full strength "set" at the centre gives exactly the target.
    new, _ = brush(v, idx, 2, mode="set", value=0.3, radius=0.05, falloff="smooth")
    assert new[2] == pytest.approx(0.3) and new[[0, 1, 3, 4]].tolist() == v[[0, 1, 3, 4]].tolist()


def test_brush_mask_and_arguments(ball_index):
    v = np.zeros(ball_index.n, np.float32)
    allowed = ball_index.points[:, 2] > 0.99
    new, t = brush(v, ball_index, (0, 0, 1), radius=0.5, falloff="constant", mask=allowed)
    assert allowed[t].all() and (new[~allowed] == 0).all() and (new[allowed] == 1).all()
    with pytest.raises(ValueError, match="mode"):
        brush(v, ball_index, 0, radius=0.1, mode="paint")
    with pytest.raises(ValueError, match="strength"):
        brush(v, ball_index, 0, radius=0.1, strength=2)
    with pytest.raises(ValueError, match="radius"):
        brush(v, ball_index, 0, radius=0)
    with pytest.raises(ValueError, match="2048 points"):
        brush(v[:10], ball_index, 0, radius=0.1)
    with pytest.raises(IndexError):
        brush(v, ball_index, 5000, radius=0.1)
    new, t = brush(v, ball_index, (5, 5, 5), radius=0.1)                 # nowhere near the object
    assert t.size == 0 and (new == v).all()


ops = st.lists(st.tuples(st.sampled_from(["set", "add", "subtract", "erase", "smooth"]),
                         st.sampled_from(["smooth", "linear", "constant"]),
                         st.integers(0, 2047), st.floats(0.01, 1.0), st.floats(0, 1), st.floats(0, 1)),
               min_size=1, max_size=12)


@settings(max_examples=60, deadline=None)
@given(ops)
def test_values_stay_in_unit_interval_and_undo_is_exact(ball_index, seq):
    rng = np.random.default_rng(len(seq))
    start = rng.random(ball_index.n).astype(np.float32)
    session = UndoStack(start)
    finals = []
    for mode, fall, center, radius, strength, value in seq:
        new, touched = brush(session.values, ball_index, center, radius=radius, strength=strength, value=value,
                             falloff=fall, mode=mode)
        assert new.dtype == np.float32 and (new >= 0).all() and (new <= 1).all()
        session.apply(new, tool=mode, indices=touched)
        assert session.values.tobytes() == new.tobytes()
        finals.append(new.copy())
    while session.undo():
        pass
    assert session.values.tobytes() == start.tobytes() and not session.dirty
    while session.redo():
        pass
    assert session.values.tobytes() == finals[-1].tobytes()


# ---------------------------------------------------------------- selections and whole-channel tools

def test_apply_to_selection():
    v = np.array([0.0, 0.5, 0.9, 0.2], np.float32)
    sel = np.array([True, True, True, False])
    assert apply_to_selection(v, sel, mode="set", value=0.7)[0].tolist() == pytest.approx([0.7, 0.7, 0.7, 0.2])
    new, idx = apply_to_selection(v, [0, 2], mode="add", value=0.3)
    assert idx.tolist() == [0, 2] and new.tolist() == pytest.approx([0.3, 0.5, 1.0, 0.2])
    assert apply_to_selection(v, sel, mode="subtract", value=0.6)[0].tolist() == pytest.approx([0, 0, 0.3, 0.2])
    assert apply_to_selection(v, sel, mode="clear")[0].tolist() == pytest.approx([0, 0, 0, 0.2])


def test_grow_and_shrink_on_a_line():
    idx = PointIndex(line(20), k=2)
    sel = np.zeros(20, bool)
    sel[10] = True
    assert np.flatnonzero(grow(sel, idx)).tolist() == [9, 10, 11]
    assert np.flatnonzero(grow(sel, idx, steps=3)).tolist() == list(range(7, 14))
    assert np.flatnonzero(grow([10], idx, steps=0)).tolist() == [10]
    band = np.zeros(20, bool)
    band[5:15] = True
    assert np.flatnonzero(shrink(band, idx)).tolist() == list(range(6, 14))
    assert np.flatnonzero(shrink(band, idx, steps=4)).tolist() == [9, 10]
    assert not shrink(band, idx, steps=5).any()
    assert (shrink(grow(band, idx, steps=2), idx, steps=2) == band).all()   # a band on a line: exact inverse


def test_smooth_preserves_constants_and_flattens_noise(ball_index):
    for c in (0.0, 0.3, 1.0):
        v = np.full(ball_index.n, c, np.float32)
        assert smooth(v, ball_index, iterations=5).tobytes() == v.tobytes()
    rng = np.random.default_rng(2)
    v = rng.random(ball_index.n).astype(np.float32)
    s = smooth(v, ball_index, iterations=3)
    assert s.std() < 0.5 * v.std() and abs(s.mean() - v.mean()) < 0.02
    m = ball_index.points[:, 0] > 0
    sm = smooth(v, ball_index, iterations=3, mask=m)
    assert (sm[~m] == v[~m]).all() and not (sm[m] == v[m]).all()


def test_binarize():
    v = np.array([0.0, 0.49, 0.5, 0.51, 1.0], np.float32)
    assert binarize(v).tolist() == [0, 0, 1, 1, 1]
    assert binarize(v, threshold=0.9).tolist() == [0, 0, 0, 0, 1]


def test_fill_stays_inside_its_component():
    # A line of 30 points: high values on 3..8 and 15..25, low elsewhere.
    idx = PointIndex(line(30), k=2)
    v = np.zeros(30, np.float32)
    v[3:9] = 0.6
    v[15:26] = 0.8
    region = select_region(v, idx, 5)
    assert np.flatnonzero(region).tolist() == list(range(3, 9))
    new, touched = fill_region(v, idx, 5, value=1.0)
    assert touched.tolist() == list(range(3, 9)) and (new[3:9] == 1).all()
    assert (new[15:26] == 0.8).all() and (new[:3] == 0).all()
    low = select_region(v, idx, 11)                                      # the low gap between the two
    assert np.flatnonzero(low).tolist() == list(range(9, 15))
    new, _ = fill_region(v, idx, 11, value=0.5)
    assert (new[9:15] == 0.5).all() and new[20] == np.float32(0.8) and new[0] == 0
    # Two separate blobs in space stay separate even with the same values.
    blobs = np.vstack([sphere(300, 1) * 0.1, sphere(300, 2) * 0.1 + [1, 0, 0]])
    bi = PointIndex(blobs)
    r = select_region(np.ones(600, np.float32), bi, 0)
    assert r[:300].all() and not r[300:].any()
    assert not select_region(v, idx, 5, mask=np.arange(30) != 5).any()


# ---------------------------------------------------------------- visibility, picking

def test_visible_mask_hides_what_a_nearer_part_occludes():
    rng = np.random.default_rng(9)
    n = 3000
    front = np.c_[rng.uniform(-1, 1, (n, 2)), np.zeros(n)]               # a plate at z = 0 ...
    back = np.c_[rng.uniform(-2, 2, (n, 2)), np.full(n, -0.5)]           # ... in front of a larger one at z = -0.5
    vis = visible_mask(np.vstack([front, back]), (0, 0, 3))
    shadow = back[:, :2] * 3 / 3.5                                       # where a back point appears on the front plane
    assert vis[:n].all()
    assert not vis[n:][(np.abs(shadow) < 0.9).all(axis=1)].any()
    assert vis[n:][(np.abs(shadow) > 1.1).any(axis=1)].mean() > 0.95


def test_visible_only_on_a_sphere():
    pts = sphere(4000, 3)
    cam = np.array([0.0, 0.0, 3.0])
    vis = visible_mask(pts, cam)
    cos = pts @ (cam / 3)
    assert not vis[cos < 0].any()                                        # the far half is hidden
    assert not vis[cos < 0.2].any()                                      # and what is well past the horizon (1/3)
    assert vis[cos > 1 / 3 + 0.05].mean() > 0.99                         # the visible cap is visible
    idx = PointIndex(pts)
    c = Camera.look_at(cam, (0, 0, 0), up=(0, 1, 0))
    assert (idx.visible(c) == vis).all() and idx.visible(c) is idx.visible(c)   # cached
    assert visible_mask(pts[:3], cam).all()                              # degenerate input: all visible


def test_pick_ray_takes_the_front_surface(ball_index):
    p = ball_index.points
    i = pick_ray(ball_index, (0, 0, 5), (0, 0, -1))
    assert i is not None and p[i, 2] > 0.99                              # the near pole, not the far one
    j = pick_ray(ball_index, (0, 0, -5), (0, 0, 2))
    assert p[j, 2] < -0.99
    assert pick_ray(ball_index, (0, 0, 5), (0, 1, 0)) is None            # misses the object
    assert pick_ray(ball_index, (3, 3, 5), (0, 0, -1)) is None
    assert pick_ray(ball_index, (0, 0, 5), (0, 0, -1), max_distance=3.5) is None
    k = pick_ray(ball_index, (0, 0, 5), (0, 0, -1), mask=p[:, 2] < 0)    # only the back half is pickable
    assert p[k, 2] < -0.99
    # The picked point is the one nearest the ray among the front layer.
    d = np.array([0.3, 0.2, -1.0])
    o = np.array([0.0, 0.0, 0.0]) - 5 * d / np.linalg.norm(d)
    i = pick_ray(ball_index, o, d)
    hit = o + d / np.linalg.norm(d) * (np.linalg.norm(o) - 1)            # about where the ray meets the sphere
    assert np.linalg.norm(p[i] - hit) < 3 * ball_index.spacing + 0.05


# ---------------------------------------------------------------- camera and projection

def opengl_screen(points, position, target, up, fov, aspect, near=0.01, far=100.0):
    """Brute force, three.js style: view matrix (camera looks down -z, +y up) and a perspective matrix."""
    position, target, up = (np.asarray(a, float) for a in (position, target, up))
    back = position - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    true_up = np.cross(back, right)
    cam_to_world = np.eye(4)
    cam_to_world[:3, 0], cam_to_world[:3, 1], cam_to_world[:3, 2], cam_to_world[:3, 3] = right, true_up, back, position
    view = np.linalg.inv(cam_to_world)
    f = 1 / np.tan(fov / 2)
    proj = np.array([[f / aspect, 0, 0, 0], [0, f, 0, 0],
                     [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)], [0, 0, -1, 0]])
    h = np.hstack([points, np.ones((len(points), 1))]) @ (proj @ view).T
    ndc = h[:, :3] / h[:, 3:4]
    return np.stack([(ndc[:, 0] + 1) / 2, (1 - ndc[:, 1]) / 2], axis=1), h[:, 3]


CAMERAS = [((3, -2, 1.5), (0, 0, 0), (0, 0, 1), 1.0, 16 / 9),
           ((0.2, 4, -1), (0.1, -0.2, 0.3), (0, 0, 1), 0.6, 0.75),
           ((-1, -1, -3), (0.5, 0, 0), (0, 1, 0), 1.3, 1.0)]


@pytest.mark.parametrize("position,target,up,fov,aspect", CAMERAS)
def test_project_matches_a_view_projection_matrix(position, target, up, fov, aspect):
    pts = np.random.default_rng(4).uniform(-1, 1, (500, 3))
    cam = Camera.look_at(position, target, up=up, fov=fov, aspect=aspect)
    screen, depth = project(pts, cam)
    want, w = opengl_screen(pts, position, target, up, fov, aspect)
    assert np.allclose(screen, want, atol=1e-9) and np.allclose(depth, w)


def test_screen_orientation_is_viser_s():
    cam = Camera.look_at((0, -5, 0), (0, 0, 0), up=(0, 0, 1), fov=np.pi / 2, aspect=2.0)
    (centre, above, right, top_edge, right_edge), depth = project(
        np.array([[0, 0, 0], [0, 0, 1], [1, 0, 0], [0, 0, 5], [10, 0, 0]]), cam)
    assert np.allclose(centre, [0.5, 0.5]) and depth[0] == pytest.approx(5)
    assert above[1] < 0.5 and above[0] == pytest.approx(0.5)            # world up is screen top: v = 0 at the top
    assert right[0] > 0.5 and right[1] == pytest.approx(0.5)            # +x is on the right looking along +y
    assert top_edge[1] == pytest.approx(0.0) and right_edge[0] == pytest.approx(1.0)   # vertical fov; aspect = w / h
    r = cam.rotation
    assert np.allclose(r[:, 2], [0, 1, 0]) and np.allclose(r[:, 1], [0, 0, -1])          # +z forward, +y down
    s, d = project(np.array([[0, -10, 0]]), cam)                         # behind the camera
    assert np.isnan(s).all() and d[0] < 0


def test_look_at_matches_viser():
    viser = pytest.importorskip("viser")
    from types import SimpleNamespace
    import viser.transforms as tf
    for position, target, up, _, _ in CAMERAS:
        state = SimpleNamespace(position=np.array(position, float), look_at=np.array(target, float),
                                up_direction=np.array(up, float), wxyz=np.array([1.0, 0, 0, 0]))
        viser.CameraHandle._update_wxyz(SimpleNamespace(_state=state))
        cam = Camera.look_at(position, target, up=up)
        assert np.allclose(cam.rotation, tf.SO3(state.wxyz).as_matrix(), atol=1e-12)
        assert np.allclose(Camera(position, state.wxyz, 1.0, 1.0).rotation, cam.rotation, atol=1e-12)


def test_ray_through_screen_hits_what_projects_there(ball_index):
    cam = Camera.look_at((2, 3, 1), (0, 0, 0), up=(0, 0, 1), fov=0.9, aspect=1.6)
    for uv in [(0.5, 0.5), (0.1, 0.8), (0.95, 0.05)]:
        o, d = cam.ray(uv)
        s, depth = project((o + 4 * d)[None], cam)
        assert np.allclose(s[0], uv) and depth[0] > 0
    o, d = cam.ray((0.5, 0.5))
    i = pick_ray(ball_index, o, d)
    s, _ = project(ball_index.points[i:i + 1], cam)
    assert np.allclose(s[0], [0.5, 0.5], atol=0.03)


def test_box_select_against_brute_force():
    pts = sphere(3000, 5)
    idx = PointIndex(pts)
    position, target, up, fov, aspect = CAMERAS[0]
    cam = Camera.look_at(position, target, up=up, fov=fov, aspect=aspect)
    want_s, w = opengl_screen(pts, position, target, up, fov, aspect)
    lo, hi = np.array([0.3, 0.2]), np.array([0.6, 0.7])
    want = (w > 0) & (want_s >= lo).all(1) & (want_s <= hi).all(1)
    got = box_select(pts, lo, hi, camera=cam)
    assert want.sum() > 100 and (got == want).all()
    assert (box_select(idx, hi, lo, camera=cam) == want).all()           # corners in any order, index accepted
    full = box_select(idx, (0, 0), (1, 1), camera=cam, visible_only=True)
    assert full.sum() > 500 and (pts[full] @ cam.position > 0).all()     # only the side facing the camera
    assert (box_select(pts, (0, 0), (1, 1), camera=cam, visible_only=True) == full).all()
    m = pts[:, 0] > 0
    assert not box_select(pts, lo, hi, camera=cam, mask=m)[~m].any()


def test_frames_for_panes():
    pts = np.random.default_rng(6).uniform(-1, 1, (200, 3))
    offset = np.array([3.0, 0.0, 0.5])
    node_wxyz = np.array([np.cos(0.3), 0, 0, np.sin(0.3)])               # rotated 0.6 rad about z
    from affviz.core.editing import _quat_to_matrix
    world = pts @ _quat_to_matrix(node_wxyz).T + offset
    cam = Camera.look_at((6, -5, 3), offset, fov=0.8, aspect=1.2)
    assert np.allclose(project(world, cam)[0], project(pts, cam.relative_to(offset, node_wxyz))[0])
    o, d = cam.ray((0.4, 0.55))
    lo, ld = ray_to_frame(o, d, position=offset, wxyz=node_wxyz)
    assert np.allclose(_quat_to_matrix(node_wxyz) @ lo + offset, o)
    assert np.allclose(_quat_to_matrix(node_wxyz) @ ld, d)


# ---------------------------------------------------------------- edit session

def test_session_undo_redo_dirty_history(ball_index):
    start = np.random.default_rng(7).random(ball_index.n).astype(np.float32)
    s = UndoStack(start)
    assert not s.dirty and not s.can_undo and s.history == []
    a, ta = brush(s.values, ball_index, 10, radius=0.3)
    e = s.apply(a, tool="brush", indices=ta)
    assert e.count == len(ta) and s.dirty and s.history == ["brush"]
    b = binarize(s.values)
    s.apply(b, tool="binarize")
    assert s.history == ["brush", "binarize"]
    assert s.undo().tool == "binarize" and s.values.tobytes() == a.tobytes()
    assert s.redo_history == ["binarize"]
    assert s.redo().tool == "binarize" and s.values.tobytes() == b.tobytes()
    s.undo()
    s.undo()
    assert s.values.tobytes() == start.tobytes() and not s.dirty and s.undo() is None
    s.redo()
    c, tc = brush(s.values, ball_index, 500, radius=0.2, mode="erase")
    s.apply(c, tool="erase", indices=tc)
    assert not s.can_redo and s.redo() is None and s.history == ["brush", "erase"]   # a new edit clears redo
    s.mark_saved()
    assert not s.dirty
    s.undo()
    assert s.dirty
    s.redo()
    assert not s.dirty
    assert s.apply(s.values.copy(), tool="noop") is None and s.history == ["brush", "erase"]
    with pytest.raises(ValueError):
        s.values[0] = 0.5                                                # read-only view


def test_session_groups_a_stroke(ball_index):
    start = np.zeros(ball_index.n, np.float32)
    s = UndoStack(start)
    with s.group("brush", note="stroke"):
        for c in (0, 1, 2, 3, 4):
            new, t = brush(s.values, ball_index, c, radius=0.2, strength=0.3)
            s.apply(new, tool="dab", indices=t)
    assert s.history == ["brush"]
    after = s.values.copy()
    e = s.undo()
    assert e.note == "stroke" and (s.values == 0).all()
    s.redo()
    assert s.values.tobytes() == after.tobytes()
    s.begin_group("brush")
    new, t = brush(s.values, ball_index, 0, radius=0.2)
    s.apply(new, tool="dab", indices=t)
    s.undo()                                                             # closes the open group, then undoes it
    assert s.values.tobytes() == after.tobytes() and s.history == ["brush"]
    s.begin_group("brush")
    assert s.end_group() is None and s.history == ["brush"]              # an empty stroke leaves no step


def test_session_stores_diffs_not_copies():
    n = 100_000
    idx = PointIndex(sphere(n, 8))
    s = UndoStack(np.zeros(n, np.float32))
    for c in range(20):
        new, t = brush(s.values, idx, c * 997, radius=0.05 * idx.size)
        s.apply(new, tool="brush", indices=t)
    assert s.nbytes < 20 * n * 4 / 10                                    # far below 20 full copies
    s.apply(np.full(n, 0.5, np.float32), tool="fill all")
    assert s.undo().indices is None                                      # whole-channel record
    assert s.redo().count > 0.9 * n


def test_session_rejects_bad_values():
    s = UndoStack(np.zeros(10, np.float32))
    bad = np.zeros(10, np.float32)
    bad[3] = np.nan
    with pytest.raises(LabelError, match="point 3"):
        s.apply(bad, tool="import")
    bad[3] = 1.5
    with pytest.raises(LabelError, match="point 3"):
        s.apply(bad, tool="import", indices=[3])
    with pytest.raises(LabelError, match="shape"):
        s.apply(np.zeros(9), tool="import")
    assert (s.values == 0).all() and s.history == []
