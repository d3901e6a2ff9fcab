"""The labelling tools of affviz.core.editing added for issue 11: polygon select, normals by PCA, region growing that
stops at creases, and the depth test that decides what a dab may paint."""
import numpy as np
import pytest

from affviz.core.editing import (
    Camera, PointIndex, depth_visible, estimate_normals, grow_region, polygon_select, project,
)
from tests.fixtures.boxes import box_surface


def front_camera(target=(0.5, 0.5, 0.5), distance: float = 4.0) -> Camera:
    """Looking at the box's z = 1 face from +z (y up)."""
    t = np.asarray(target, dtype=np.float64)
    return Camera.look_at(t + [0, 0, distance], t, up=(0, 1, 0), fov=np.radians(40), aspect=1.5)


# ---------------------------------------------------------------- normals

def test_pca_normals_are_the_face_normals_away_from_the_edges():
    pts, face = box_surface(6000)
    idx = PointIndex(pts)
    normals, curv = estimate_normals(idx)
    inner = (np.abs(pts - 0.5) < 0.4).sum(axis=1) == 2        # far from every edge of its face
    axis = face // 2
    along = np.abs(normals[np.arange(len(pts)), axis])
    assert np.all(along[inner] > 0.99)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)
    # Flat inside a face, bent at the edges.
    assert np.median(curv[inner]) < 1e-6
    edge = (np.abs(pts - 0.5) > 0.49).sum(axis=1) >= 2
    assert np.median(curv[edge]) > 0.02
    assert idx.normals is idx.normals and idx.curvature.shape == (len(pts),)   # cached on the index
    with pytest.raises(ValueError):
        idx.normals[0, 0] = 1.0                                              # read-only


def test_normals_of_a_sphere_point_outwards_up_to_sign():
    rng = np.random.default_rng(3)
    p = rng.standard_normal((3000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    n = PointIndex(p).normals
    assert np.median(np.abs(np.einsum("ij,ij->i", n, p))) > 0.99


# ---------------------------------------------------------------- region growing

@pytest.mark.parametrize("n", [2048, 20000])
def test_fill_by_creases_stays_on_one_face_of_a_box(n):
    pts, face = box_surface(n, seed=1)
    idx = PointIndex(pts)
    seed = int(np.argmin(np.linalg.norm(pts - [0.5, 0.5, 1.0], axis=1)))    # the middle of the z = 1 face
    region = grow_region(idx, seed, bound="creases")
    mine = face == face[seed]
    assert (region & mine).sum() >= 0.85 * mine.sum()          # nearly the whole face ...
    assert (region & ~mine).sum() <= 0.03 * region.sum()       # ... and at most the crease band of its neighbours
    # Whole connected components would take the whole box: the kNN graph of a box is connected.
    assert grow_region(idx, seed, bound="creases", max_angle=90, max_curvature=1.0).all()


def test_fill_by_creases_grows_over_a_smooth_bend():
    rng = np.random.default_rng(2)
    t, z = rng.random(4000) * 2 * np.pi, rng.random(4000)
    cyl = np.stack([0.3 * np.cos(t), 0.3 * np.sin(t), z], axis=1)                # no crease anywhere
    region = grow_region(PointIndex(cyl), 0, bound="creases")
    assert region.mean() > 0.99


def test_fill_by_label_edge_and_both():
    pts, face = box_surface(4000, seed=4)
    idx = PointIndex(pts)
    values = (pts[:, 0] > 0.5).astype(np.float32)              # labelled: the x > 0.5 half of every face
    seed = int(np.argmin(np.linalg.norm(pts - [0.75, 0.5, 1.0], axis=1)))
    by_label = grow_region(idx, seed, bound="label edge", values=values)
    assert np.all(values[by_label] == 1.0)
    assert by_label.sum() > 0.9 * (values == 1).sum()          # it crosses creases, not the label edge
    both = grow_region(idx, seed, bound="creases + label edge", values=values)
    assert both.sum() < by_label.sum() and np.all(values[both] == 1.0)
    assert (face[both] == face[seed]).mean() > 0.95
    with pytest.raises(ValueError, match="needs the values"):
        grow_region(idx, seed, bound="label edge")
    with pytest.raises(ValueError, match="creases, label edge"):
        grow_region(idx, seed, bound="whole component")


def test_fill_respects_the_mask_and_the_seed():
    pts, _ = box_surface(2000, seed=5)
    idx = PointIndex(pts)
    mask = pts[:, 1] < 0.5
    seed = int(np.flatnonzero(mask)[0])
    region = grow_region(idx, seed, mask=mask)
    assert region[seed] and not region[~mask].any()
    assert not grow_region(idx, int(np.flatnonzero(~mask)[0]), mask=mask).any()
    with pytest.raises(IndexError):
        grow_region(idx, 2000)


# ---------------------------------------------------------------- polygon select

def test_polygon_select_is_the_points_whose_projection_is_inside():
    rng = np.random.default_rng(6)
    pts = np.column_stack([rng.random((5000, 2)), np.zeros(5000)])   # a flat square at z = 0, seen from +z
    cam = Camera.look_at((0.5, 0.5, 3.0), (0.5, 0.5, 0.0), up=(0, 1, 0), fov=np.radians(30), aspect=1.0)
    uv, _ = project(pts, cam)
    # A concave "L": the lower-left square of the screen and the strip along its bottom.
    poly = np.array([[0.3, 0.3], [0.5, 0.3], [0.5, 0.6], [0.7, 0.6], [0.7, 0.7], [0.3, 0.7]])
    sel = polygon_select(pts, poly, camera=cam)
    u, v = uv[:, 0], uv[:, 1]
    inside = (((u > 0.3) & (u < 0.5) & (v > 0.3) & (v < 0.7)) | ((u > 0.5) & (u < 0.7) & (v > 0.6) & (v < 0.7)))
    near_edge = np.zeros(len(pts), dtype=bool)
    for a in (0.3, 0.5, 0.7):
        near_edge |= (np.abs(u - a) < 1e-9) | (np.abs(v - a) < 1e-9)
    assert sel.sum() > 100
    np.testing.assert_array_equal(sel[~near_edge], inside[~near_edge])
    # The corners may come in either turning direction.
    np.testing.assert_array_equal(polygon_select(pts, poly[::-1], camera=cam), sel)
    # A mask narrows it; too few corners is an error.
    assert not polygon_select(pts, poly, camera=cam, mask=pts[:, 0] > 2).any()
    with pytest.raises(ValueError, match="at least 3"):
        polygon_select(pts, poly[:2], camera=cam)


def test_polygon_select_visible_only_drops_the_back_of_a_box():
    pts, face = box_surface(6000, seed=7)
    cam = front_camera()
    square = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]     # the whole screen
    everything = polygon_select(pts, square, camera=cam)
    assert everything.all()
    seen = polygon_select(PointIndex(pts), square, camera=cam, visible_only=True)
    assert not seen[face == 4].any()                                # the far z = 0 face is hidden ...
    assert seen[face == 5].mean() > 0.95                            # ... the near z = 1 face is not


# ---------------------------------------------------------------- depth test

def test_depth_visible_keeps_the_front_face_and_hides_the_back():
    pts, face = box_surface(8000, seed=8)
    cam = front_camera()
    vis = depth_visible(pts, cam, splat=0.05)
    assert vis[face == 5].mean() > 0.98                             # every point of the front face
    assert vis[face == 4].mean() < 0.02                             # none of the back one
    assert not depth_visible(pts, Camera.look_at((0.5, 0.5, -4.0), (0.5, 0.5, -8.0), up=(0, 1, 0)),
                             splat=0.05).any()                      # all behind the camera
