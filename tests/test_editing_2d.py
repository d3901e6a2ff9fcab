"""The editing engine on a picture (a 2D sample: its points are its pixels, ``ImageGrid.points()``): the magic wand
(fill by colour similarity), and the brush, box and lasso measured in pixels on the grid."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from affviz.core.editing import (
    Camera, PointIndex, UndoStack, apply_to_selection, box_select, brush, fill_similar_color, polygon_select,
    rgb_to_lab, select_similar_color, smooth, visible_mask,
)
from affviz.core.sample import ImageGrid

H, W = 30, 40
RED, BLUE = (200, 30, 30), (20, 40, 220)


def grid_points(h: int = H, w: int = W) -> np.ndarray:
    return ImageGrid(Path("picture.png"), h, w).points()


def rows_cols(h: int = H, w: int = W) -> tuple[np.ndarray, np.ndarray]:
    return np.divmod(np.arange(h * w), w)


def two_colour_image() -> np.ndarray:
    """Red left part (cols < 15) and a red island (rows 10-14, cols 30-34) inside blue."""
    img = np.empty((H, W, 3), np.uint8)
    img[:] = BLUE
    img[:, :15] = RED
    img[10:15, 30:35] = RED
    return img


# --- fill by colour similarity -------------------------------------------------------------------------------
def test_fill_selects_exactly_the_seeds_connected_region():
    img = two_colour_image()
    sel = select_similar_color(img, (5, 3), tolerance=10)
    r, c = rows_cols()
    assert sel.shape == (H * W,) and sel.dtype == bool
    np.testing.assert_array_equal(sel, c < 15)                   # not the island: not connected
    island = select_similar_color(img, 12 * W + 31, tolerance=10)   # a seed given as a point index
    np.testing.assert_array_equal(island, (r >= 10) & (r < 15) & (c >= 30) & (c < 35))
    blue = select_similar_color(img, (0, 39), tolerance=10)
    np.testing.assert_array_equal(blue, ~(sel | island))


def test_anywhere_mode_takes_every_similar_pixel():
    img = two_colour_image()
    everywhere = select_similar_color(img, (5, 3), tolerance=10, contiguous=False)
    np.testing.assert_array_equal(everywhere, img.reshape(-1, 3)[:, 0] == RED[0])
    assert everywhere.sum() == H * 15 + 25


def test_tolerance_is_an_inclusive_rgb_distance():
    img = np.zeros((H, W, 3), np.uint8)
    img[:] = BLUE
    img[:, :10] = (100, 100, 100)
    img[:, 10:20] = (103, 104, 100)          # RGB distance 5 from the seed's colour
    r, c = rows_cols()
    np.testing.assert_array_equal(select_similar_color(img, (0, 0), tolerance=0), c < 10)
    np.testing.assert_array_equal(select_similar_color(img, (0, 0), tolerance=4.99), c < 10)
    np.testing.assert_array_equal(select_similar_color(img, (0, 0), tolerance=5), c < 20)
    # Blue is ~173 away: even a large tolerance stops short of it; 441.7 (black to white) takes all.
    np.testing.assert_array_equal(select_similar_color(img, (0, 0), tolerance=150), c < 20)
    assert select_similar_color(img, (0, 0), tolerance=442).all()


def test_lab_distance_is_delta_e_76():
    lab = rgb_to_lab(np.array([[[255, 255, 255], [0, 0, 0], [255, 0, 0]]], np.uint8))[0]
    np.testing.assert_allclose(lab[0], [100.0, 0.0, 0.0], atol=0.01)
    np.testing.assert_allclose(lab[1], [0.0, 0.0, 0.0], atol=0.01)
    np.testing.assert_allclose(lab[2], [53.24, 80.09, 67.20], atol=0.02)   # sRGB red's published CIELAB
    # Two greys one L* step apart: ΔE decides, independently of the RGB step.
    img = np.zeros((H, W, 3), np.uint8)
    img[:, :20] = 118
    img[:, 20:] = 121
    step = float(np.linalg.norm(rgb_to_lab(img)[0, 0] - rgb_to_lab(img)[0, 39]))
    _, c = rows_cols()
    np.testing.assert_array_equal(select_similar_color(img, (0, 0), tolerance=step * 0.99, distance="lab"), c < 20)
    assert select_similar_color(img, (0, 0), tolerance=step * 1.01, distance="lab").all()
    same = select_similar_color(img, (0, 0), tolerance=step * 1.01, distance="lab", lab=rgb_to_lab(img))
    assert same.all()


def test_four_and_eight_connected():
    img = np.zeros((H, W, 3), np.uint8)
    img[:] = BLUE
    img[5, 5] = RED
    img[6, 6] = RED                          # touches (5, 5) at a corner only
    four = select_similar_color(img, (5, 5), tolerance=0)
    eight = select_similar_color(img, (5, 5), tolerance=0, connectivity=8)
    assert np.flatnonzero(four).tolist() == [5 * W + 5]
    assert np.flatnonzero(eight).tolist() == [5 * W + 5, 6 * W + 6]


def test_fill_limited_to_a_selection():
    img = two_colour_image()
    r, c = rows_cols()
    limit = (r < 20) & (c >= 5)                  # the current selection, e.g. a box
    sel = select_similar_color(img, (5, 8), tolerance=10, mask=limit)
    np.testing.assert_array_equal(sel, (c < 15) & limit)
    # The region does not cross unselected pixels: a wall at col 10 cuts it.
    wall = c != 10
    cut = select_similar_color(img, (5, 3), tolerance=10, mask=wall)
    np.testing.assert_array_equal(cut, c < 10)
    # A seed outside the selection selects nothing; indices work as a mask too.
    assert not select_similar_color(img, (25, 8), tolerance=10, mask=limit).any()
    by_index = select_similar_color(img, (5, 8), tolerance=10, mask=np.flatnonzero(limit))
    np.testing.assert_array_equal(by_index, sel)


def test_the_region_feeds_the_selection_ops_and_undo():
    img = two_colour_image()
    values = np.full(H * W, 0.25, np.float32)
    region = select_similar_color(img, (5, 3), tolerance=10)
    new, idx = apply_to_selection(values, region, mode="set", value=1.0)
    np.testing.assert_array_equal(idx, np.flatnonzero(region))
    np.testing.assert_array_equal(new, np.where(region, 1.0, 0.25).astype(np.float32))
    filled, idx2 = fill_similar_color(values, img, (5, 3), tolerance=10, mode="add", value=0.5)
    np.testing.assert_array_equal(filled, np.where(region, 0.75, 0.25).astype(np.float32))
    for mode, inside in (("subtract", 0.0), ("clear", 0.0), ("set", 0.5)):
        out, _ = fill_similar_color(values, img, (5, 3), tolerance=10, mode=mode, value=0.5)
        np.testing.assert_array_equal(out, np.where(region, inside, 0.25).astype(np.float32))
    stack = UndoStack(values)
    stack.apply(filled, tool="fill", indices=idx2)
    stack.undo()
    np.testing.assert_array_equal(stack.values, values)
    # smooth and grow take it as a mask: only the region's pixels change.
    index = PointIndex(grid_points(), k=8)
    ramp = (np.arange(H * W) % W / (W - 1)).astype(np.float32)
    smoothed = smooth(ramp, index, iterations=3, mask=region)
    assert np.array_equal(smoothed[~region], ramp[~region]) and not np.array_equal(smoothed[region], ramp[region])


def test_fill_rejects_bad_input():
    img = two_colour_image()
    with pytest.raises(IndexError, match="outside a 40 x 30 image"):
        select_similar_color(img, (30, 0), tolerance=5)
    with pytest.raises(IndexError, match="out of range"):
        select_similar_color(img, H * W, tolerance=5)
    with pytest.raises(ValueError, match="tolerance"):
        select_similar_color(img, 0, tolerance=-1)
    with pytest.raises(ValueError, match="shape"):
        select_similar_color(np.zeros((4, 4, 2), np.uint8), 0, tolerance=5)
    with pytest.raises(ValueError, match="pixels"):
        fill_similar_color(np.zeros(10, np.float32), img, 0, tolerance=5)


# --- brush, box and lasso on the pixel grid ------------------------------------------------------------------
def test_brush_radius_is_in_pixels_on_the_grid():
    index = PointIndex(grid_points())
    r, c = rows_cols()
    values = np.zeros(H * W, np.float32)
    centre = 12 * W + 20                                  # pixel (12, 20)
    new, touched = brush(values, index, centre, radius=5.5, falloff="constant")
    d = np.hypot(r - 12, c - 20)
    np.testing.assert_array_equal(touched, np.flatnonzero(d <= 5.5))
    np.testing.assert_array_equal(new, (d <= 5.5).astype(np.float32))
    # Linear falloff from a click position between pixels: 1 - d / radius, nothing at or beyond the radius.
    at = (20.0, 12.0, 0.0)                                # the corner between pixels (11, 19) and (12, 20)
    d = np.hypot(r + 0.5 - 12.0, c + 0.5 - 20.0)
    lin, touched = brush(values, index, at, radius=4.0, falloff="linear")
    np.testing.assert_allclose(lin, np.clip(1.0 - d / 4.0, 0.0, None), atol=1e-6)
    np.testing.assert_array_equal(touched, np.flatnonzero(d < 4.0))
    sm, _ = brush(values, index, at, radius=4.0, falloff="smooth", strength=0.5)
    x = np.clip(d / 4.0, 0.0, 1.0)
    np.testing.assert_allclose(sm, 0.5 * (1 - 3 * x**2 + 2 * x**3), atol=1e-6)
    erased, _ = brush(np.ones(H * W, np.float32), index, centre, radius=2.0, falloff="constant", mode="erase")
    assert erased.sum() == H * W - np.sum(np.hypot(r - 12, c - 20) <= 2.0)


def face_on(h: int = H, w: int = W, distance: float = 100.0, fov: float = 0.6) -> Camera:
    """The viewer's picture camera: looking along +z at the image, -y up on screen (rows go down)."""
    return Camera.look_at((w / 2, h / 2, -distance), (w / 2, h / 2, 0.0), up=(0.0, -1.0, 0.0), fov=fov, aspect=w / h)


def screen(x: float, y: float, distance: float = 100.0, fov: float = 0.6) -> tuple[float, float]:
    """Pixel coordinates → the face-on camera's normalised screen coordinates (pinhole, written out here)."""
    t = np.tan(fov / 2)
    return 0.5 + 0.5 * (x - W / 2) / (distance * t * (W / H)), 0.5 + 0.5 * (y - H / 2) / (distance * t)


def test_box_selects_exactly_the_pixels_inside():
    pts, cam = grid_points(), face_on()
    r, c = rows_cols()
    # Rows 5-9, cols 10-24: the box's edges lie between pixel centres.
    lo, hi = screen(10.2, 5.2), screen(24.8, 9.8)
    sel = box_select(pts, lo, hi, camera=cam)
    np.testing.assert_array_equal(sel, (r >= 5) & (r <= 9) & (c >= 10) & (c <= 24))
    # Corners in any order, and the visibility test keeps every pixel of a picture.
    np.testing.assert_array_equal(box_select(PointIndex(pts), hi, lo, camera=cam, visible_only=True), sel)


def test_lasso_selects_the_pixels_inside_the_polygon():
    pts, cam = grid_points(), face_on()
    tri = [(5.0, 3.0), (35.0, 3.0), (5.0, 27.0)]          # a right triangle in pixel coordinates
    sel = polygon_select(pts, [screen(x, y) for x, y in tri], camera=cam)
    x, y = pts[:, 0].astype(np.float64), pts[:, 1].astype(np.float64)
    inside = (x > 5.0) & (y > 3.0) & ((x - 5.0) / 30.0 + (y - 3.0) / 24.0 < 1.0)
    np.testing.assert_array_equal(sel, inside)


def test_a_picture_hides_none_of_its_pixels():
    pts = grid_points()
    for eye in [(W / 2, H / 2, -50.0), (-200.0, H / 2, -3.0), (W / 2, -300.0, -1.0)]:
        assert visible_mask(pts, np.array(eye)).all()
    tilted = pts @ np.array([[1.0, 0.0, 0.0], [0.0, 0.8, 0.6], [0.0, -0.6, 0.8]], dtype=np.float32)
    assert visible_mask(tilted, np.array([10.0, -40.0, 60.0])).all()
