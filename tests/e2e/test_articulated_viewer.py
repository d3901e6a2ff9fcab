"""Articulated objects in the browser (issue 13, Deliver 1): a copy of the bundled demo ``static/articulated`` (12
PartNet-Mobility-style objects); on its drawer, the Parts folder's slider pulls the drawer out in the page, and
Colour by part adds a pane whose legend names the parts. A dataset without joints has no Parts folder.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from affviz.paths import STATIC
from tests.e2e.browser import FAILURE_PNG, Box, changed
from tests.hang import BROWSER_HANG_S

VIEWPORT = {"width": 1400, "height": 800}
MODEL = "tests.plugin_models:height"   # a quick model (no weights): panes GT and height
SHOTS = Path(os.environ.get("AFFVIZ_E2E_SHOTS", "")) if os.environ.get("AFFVIZ_E2E_SHOTS") else None


@pytest.fixture(scope="module")
def articulated(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("articulated") / "objects"
    shutil.copytree(STATIC / "articulated", root)
    return root


def _save(img: np.ndarray, name: str) -> None:
    if SHOTS is not None:   # to look at by eye (AFFVIZ_E2E_SHOTS=folder)
        SHOTS.mkdir(parents=True, exist_ok=True)
        Image.fromarray(img).save(SHOTS / name)


def _open_drawer(start_server, open_page, articulated):
    page = open_page(start_server(articulated, [MODEL]), viewport=VIEWPORT)
    page.set_checkbox("Only samples labelled for it", False)   # the drawer may not be labelled for the first primitive
    page.type_into("Find sample id", "mw_drawer")
    page.wait_sample_text(r"Sample 1 of 1")
    page.slider("drawer (m)").wait_for(state="visible")
    page.set_checkbox("Difference (prediction − GT)", False)   # panes GT and height, labelled or not
    img, boxes = page.wait_panes(2)
    return page, img, boxes


def test_the_drawer_slider_pulls_the_drawer_out_in_the_page(start_server, open_page, articulated):
    page, before, _ = _open_drawer(start_server, open_page, articulated)
    _save(before, "drawer_closed.png")
    assert page.slider("drawer (m)").get_attribute("aria-valuenow") == "0"
    value = page.drag_slider("drawer (m)", 0.95)
    assert 0.13 <= value <= 0.16
    whole = Box(0, 0, before.shape[1], before.shape[0])
    after = page.wait_change(before, whole, min_pixels=400, timeout=BROWSER_HANG_S)
    _save(after, "drawer_open.png")
    # back to 0: the view is as it was (the points go back where they were; the camera never moved)
    page.drag_slider("drawer (m)", 0.0)
    again = page.wait_change(after, whole, min_pixels=400)
    if changed(before, again) > 200:
        Image.fromarray(again).save(FAILURE_PNG)
    assert changed(before, again) <= 200, f"closed again, the view differs from the first (screenshot {FAILURE_PNG})"


def test_colour_by_part_adds_a_parts_pane_with_a_legend_naming_the_parts(start_server, open_page, articulated):
    page, _, _ = _open_drawer(start_server, open_page, articulated)
    page.set_checkbox("Colour by part", True)
    img, boxes = page.wait_panes(3)
    _save(img, "drawer_parts.png")
    legend = page.page.locator("p", has_text="drawer_case").first   # the Parts folder's legend, one line a part
    legend.wait_for(state="visible")
    assert [ln.strip("■ ").strip() for ln in legend.inner_text().splitlines() if ln.strip()] == \
        ["drawer_case", "drawer", "handle"]
    # the parts pane has several distinct colours (one per part), the ground truth pane (unlabelled) only greys
    parts = boxes[2].of(img).reshape(-1, 3).astype(int)
    vivid = parts[(parts.max(axis=1) - parts.min(axis=1)) > 60]
    assert len(vivid) > 300 and len({tuple(c // 32) for c in vivid}) >= 3
    page.set_checkbox("Show joint axes", True)
    with_axes = page.wait_change(img, boxes[0], min_pixels=30)
    _save(with_axes, "drawer_axes.png")
    orange = boxes[0].of(with_axes).reshape(-1, 3).astype(int)
    assert ((orange[:, 0] > 200) & (orange[:, 1] > 100) & (orange[:, 1] < 180) & (orange[:, 2] < 80)).sum() > 20


def test_a_dataset_without_joints_has_no_parts_folder(laso_server, open_page):
    page = open_page(laso_server)
    assert not page.page.get_by_text("Colour by part", exact=True).is_visible()
