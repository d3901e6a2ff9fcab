"""Which way a dataset's objects face decides the viewer's Front, Side and default views (docs/formats.md,
*Articulated objects*, Frame): the articulated demo's objects face +x, so its panes look at doors and drawer fronts
from +x, while the plain demo (and every other format) keeps the usual front, −y for z-up, and its exact views."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import affviz
from affviz.app.panes import Panes

STATIC = Path(__file__).resolve().parents[1] / "static"


class _Camera:
    def on_update(self, callback) -> None:
        pass


class _Client:
    camera = _Camera()


def _panes(ds) -> Panes:
    return Panes(_Client(), up=ds.up, front=ds.front, view_turn=ds.view_turn)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def articulated():
    return affviz.open_dataset(STATIC / "articulated")


def test_the_articulated_objects_are_seen_from_their_front(articulated):
    assert articulated.format == "partnet"
    assert (articulated.up, articulated.front) == ("+z", "+x")
    p = _panes(articulated)
    assert np.allclose(p._view_direction("front"), [1.0, 0.0, 0.0])
    assert np.allclose(p._view_direction("side"), [0.0, 1.0, 0.0])   # 90 degrees about up
    d = p._view_direction("default")
    level = d[:2] / np.linalg.norm(d[:2])
    # Mostly the front, a little of the side (a drawer sliding out is seen), a little above.
    assert level[0] > 0.8 and 0.3 < level[1] < 0.6 and d[2] > 0.2


def test_the_plain_demo_keeps_its_views():
    demo = affviz.open_dataset(STATIC / "demo")
    assert demo.up == "+z" and demo.front in ("", "-y")
    p = _panes(demo)
    assert np.allclose(p._view_direction("front"), [0.0, -1.0, 0.0])
    assert np.allclose(p._view_direction("side"), [1.0, 0.0, 0.0])
    d = np.array([0.0, -1.0, 0.36])
    assert np.array_equal(p._view_direction("default"), d / np.linalg.norm(d))


def test_a_front_is_a_level_axis():
    from affviz.formats.base import front_axis

    assert front_axis("x", "+z") == "+x" and front_axis(" -Y", "+z") == "-y"
    assert front_axis("+z", "+z") == "" and front_axis("-z", "+z") == "" and front_axis("sideways", "+z") == ""
    p = Panes(_Client(), up="+y", front="")  # type: ignore[arg-type]
    assert np.allclose(p._view_direction("front"), [0.0, 0.0, 1.0])   # y-up datasets: as before
