"""The pane layout's geometry: cells apart, a grid from four panes, and each unit sphere's exact silhouette inside
its square — whatever the zoom (the browser tests check the same on screenshots)."""
import numpy as np
import pytest

from affviz.app import layout as lay


@pytest.mark.parametrize("n", range(1, 9))
def test_cells_do_not_overlap_and_four_or_more_make_a_grid(n):
    g = lay.grid(n, 1600, 900)
    assert len(g.cells) == n and (g.rows >= 2 if n >= 4 else True)
    for i, a in enumerate(g.cells):
        assert a.x1 <= 1600 - lay.PANEL_PX + 1e-6 and a.y1 <= 900
        for b in g.cells[i + 1:]:
            assert a.x1 <= b.x0 + 1e-6 or b.x1 <= a.x0 + 1e-6 or a.y1 <= b.y0 + 1e-6 or b.y1 <= a.y0 + 1e-6


@pytest.mark.parametrize("zoom", [0.3, 1.0, 3.0])
def test_each_sphere_fits_its_square_exactly(zoom):
    rng = np.random.default_rng(0)
    centres = rng.uniform(-0.4, 0.4, (12, 2))
    halves = np.full(12, 0.05 * zoom)
    pos = lay.place(centres, halves)
    # Sample the sphere's silhouette: project many points of each unit sphere and check they stay in the square.
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for c, t, h in zip(pos, centres, halves):
        p = c + d
        uv = p[:, :2] / p[:, 2:3]
        assert np.abs(uv - t).max() <= h * 1.0001
        assert np.abs(uv - t).max() >= 0.97 * h      # ... and fills it (nearest distance that fits)


def test_turn_towards_takes_forward_to_the_ray():
    import viser.transforms as tf

    d = np.array([[0.3, -0.2, 1.0], [0.0, 0.0, 1.0]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for q, want in zip(lay.turn_towards(d), d):
        assert np.allclose(tf.SO3(q) @ np.array([0.0, 0.0, 1.0]), want)
