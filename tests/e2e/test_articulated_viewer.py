"""Articulated objects in the browser (issue 13, Deliver 1): a copy of the bundled demo ``static/articulated`` (12
PartNet-Mobility-style objects); on its drawer, the Parts folder's slider pulls the drawer out in the page, and
Colour by part adds a pane whose legend names the parts. A dataset without joints has no Parts folder.
"""
from __future__ import annotations

import io
import os
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from affviz.core.colormaps import CATEGORICAL
from affviz.paths import STATIC
from tests.e2e.browser import FAILURE_PNG, Box, changed, drawn
from tests.hang import BROWSER_HANG_S

VIEWPORT = {"width": 1400, "height": 800}
MODEL = "tests.plugin_models:height"   # a quick model (no weights): panes GT and height
GIZMO_PX = 80    # the axes gizmo's corner, bottom left (about 60 pixels square): a legend ends above its row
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


def test_the_default_view_faces_the_drawer_front(start_server, open_page, articulated):
    """The objects face +x (the partnet format's ``front``): the default view looks at the drawer's front, turned a
    little to show a side. Seen from the side (the old default, from -y), the handle was a sliver at the object's
    silhouette edge; from the front it is a bar across the object's front, inside its silhouette."""
    page, _, _ = _open_drawer(start_server, open_page, articulated)
    page.set_checkbox("Show mesh", False)                     # the parts' colours unblended
    page.set_checkbox("Colour by part", True)
    img, boxes = page.wait_panes(3)
    _save(img, "drawer_default_view.png")
    px = boxes[2].of(img).astype(int)
    case = np.abs(px - np.asarray(CATEGORICAL[0], int)).max(axis=2) < 30     # links in order: case, drawer, handle
    handle = np.abs(px - np.asarray(CATEGORICAL[2], int)).max(axis=2) < 30
    assert case.sum() > 300 and handle.sum() > 20, "the drawer's case or handle is not seen"
    cx = np.nonzero(case)[1]
    x0, x1 = np.percentile(cx, 2), np.percentile(cx, 98)      # the case's extent on screen
    hx = np.nonzero(handle)[1]
    where = (np.median(hx) - x0) / (x1 - x0)
    inside = float(np.mean((hx > x0) & (hx < x1)))
    assert 0.1 < where < 0.9, f"the handle is at {where:.2f} of the case's width: seen from the side"
    assert inside > 0.8, f"{inside:.0%} of the handle is within the case's outline: it sticks out sideways"


def test_a_dataset_without_joints_has_no_parts_folder(laso_server, open_page):
    page = open_page(laso_server)
    assert not page.page.get_by_text("Colour by part", exact=True).is_visible()


def _proposal_rows(page) -> list[list[str]]:
    """The Actions folder's proposals table: one row of cells (rank, likelihood, direction, up) per proposal."""
    table = page.page.locator("table", has=page.page.get_by_text("likelihood", exact=True))
    table.first.wait_for(state="visible")
    return [row.locator("td").all_inner_texts() for row in table.first.locator("tbody tr").all()]


def test_click_the_drawer_proposals_appear_and_try_it_moves_it_in_the_page(start_server, open_page, articulated):
    """Issue 13's acceptance: on the demo drawer, pulled out, a MAAL pane joins the panes; a click on the drawer's
    front draws its top-k pushing proposals as gripper glyphs and lists them; Try it (the proposal pointing most
    into the front) plays the trial in the page — the drawer moves — and says how it went. Nothing here depends on
    the proposal succeeding (the weights may be retrained)."""
    page, _, _ = _open_drawer(start_server, open_page, articulated)
    page.drag_slider("drawer (m)", 0.95)                      # out 15 cm: a push has room to move it
    if page.field("Primitive").input_value() != "pushing":
        page.choose("Primitive", "pushing")
    page.set_checkbox("Show mesh", False)                     # the parts' colours unblended (to find the handle)
    page.set_checkbox("Colour by part", True)
    page.set_checkbox("MAAL pane", True)
    img, boxes = page.wait_panes(4)    # the default view: the drawer's front (+x), turned a little, handle across it
    _save(img, "actions_panes.png")
    gt, parts = boxes[0], boxes[3]
    # the handle's pixels in the parts pane (links in order: case, drawer, handle): click the middle one
    handle = np.asarray(CATEGORICAL[2], int)
    px = parts.of(img).astype(int)
    near = np.abs(px - handle).max(axis=2) < 30
    assert near.sum() > 20, "the handle is not seen in the parts pane"
    ys, xs = np.nonzero(near)
    k = int(np.argmin((xs - np.median(xs)) ** 2 + (ys - np.median(ys)) ** 2))
    x, y = parts.x0 + int(xs[k]), parts.y0 + int(ys[k])
    before = page.wait_stable()
    page.page.mouse.move(x, y)
    page.page.wait_for_timeout(300)
    page.page.mouse.click(x, y)
    rows = _proposal_rows(page)
    assert len(rows) == 8 and [r[0] for r in rows] == [str(k) for k in range(1, 9)]
    head = page.page.get_by_text(re.compile(r"proposals of MAAL for pushing at point \d+ \(on the handle"))
    assert head.first.is_visible()
    likelihoods = [float(r[1]) for r in rows]
    assert likelihoods == sorted(likelihoods, reverse=True)
    glyphs = page.wait_change(before, gt, min_pixels=150)     # the glyphs (and the readout's cross) are drawn
    _save(glyphs, "actions_proposals.png")
    # the chosen proposal: the one pointing most into the front (-x)
    into = [-float(r[2].strip("()").split(",")[0]) for r in rows]
    want = int(np.argmax(into)) + 1
    if want != 1:
        value = page.drag_slider("Chosen proposal", (want - 1) / 7)
        assert value == want, f"picked proposal {value}, wanted {want}"
    start = page.wait_stable()
    page.click("Try it")
    frames, status = [], page.page.get_by_text(re.compile(r"^(succeeded|failed|invalid trial)"))
    deadline = time.monotonic() + BROWSER_HANG_S
    while not status.first.is_visible():
        frames.append(page.shot())
        assert time.monotonic() < deadline, f"no outcome after {BROWSER_HANG_S} s:\n{page.server.output[-3000:]}"
    end = page.wait_stable()
    _save(end, "actions_tried.png")
    text = status.first.inner_text()
    # the part (and the gripper) moved in the page, frame by frame: several different views during the trial
    moving = [changed(start, f, gt) for f in frames]
    assert max(moving) > 300 and len({m // 50 for m in moving}) >= 3, moving   # several distinct frames
    moved = re.search(r"moved ([0-9.]+) m", text)
    if moved and float(moved.group(1)) > 0.005:   # the sliders follow the part to the trial's end state
        assert float(page.slider("drawer (m)").get_attribute("aria-valuenow")) < 0.152 - 0.004, text


def test_the_demo_opens_on_the_ground_truth_and_maal_with_the_question_in_words(start_server, open_page,
                                                                                articulated):
    """``affviz serve`` on articulated objects, no --model: the GT actionability map beside MAAL's (no 3D grounding
    model asking for an image, no difference pane), and the question offered says the primitive as a verb."""
    page = open_page(start_server(articulated, []), viewport=VIEWPORT)
    assert page.field("MAAL pane").is_checked()
    assert not page.page.get_by_text("default-text", exact=True).is_visible()
    assert not page.page.get_by_text("default-image", exact=True).is_visible()
    page.page.get_by_text(re.compile(r"^MAAL · (pushing|pulling)")).first.wait_for(state="visible")
    img, boxes = page.wait_panes(2)
    _save(img, "opening.png")
    assert re.fullmatch(r"Where would you (push|pull)( up| left)? this \S+\?", page.field("Question").input_value())
    assert not page.page.get_by_text(re.compile(r" − GT$")).first.is_visible()
    # the Metrics folder: MAAL's row in the actionability table, and no "appear once a model has answered" above it
    page.page.locator("table", has=page.page.get_by_text("actionability", exact=True)).first.wait_for(
        state="attached")
    assert page.page.get_by_text("Metrics appear once a model has answered.").count() == 0


@pytest.mark.parametrize("viewport", [{"width": 1400, "height": 800}, {"width": 1500, "height": 900}],
                         ids=["1400x800", "1500x900"])
def test_four_panes_keep_every_legend_inside_the_canvas(start_server, open_page, articulated, viewport):
    """GT, MAAL, the critic and Parts in a 2×2 grid: under each pane its legend (a colour bar; the parts' names),
    whole, clear of the canvas's bottom edge and of the axes gizmo's row, and left of the control panel. Looked at in
    a full-page screenshot (``shot`` leaves the bottom 70 pixels out)."""
    page = open_page(start_server(articulated, []), viewport=viewport)
    page.wait_panes(2)
    page.set_checkbox("Where2Act critic pane", True)
    page.set_checkbox("Colour by part", True)
    _, boxes = page.wait_panes(4)
    full = np.asarray(Image.open(io.BytesIO(page.page.screenshot())).convert("RGB"))
    _save(full, f"four_panes_{viewport['width']}x{viewport['height']}.png")
    height, left = viewport["height"], page.panel_left()
    ink = drawn(full[:, :left])
    bottom = sorted(boxes, key=lambda b: b.y0)[2:]              # the bottom row's panes
    for b in bottom:
        x0 = max(b.x0 - 200, GIZMO_PX)                          # (the axes gizmo has the bottom-left corner)
        below = ink[b.y1 + 4:, x0:min(b.x1 + 200, left)]
        rows = np.flatnonzero(below.any(axis=1))
        assert rows.size, f"no legend under the pane at {b}"
        last = b.y1 + 4 + int(rows.max())
        assert last < height - GIZMO_PX // 2, f"a legend reaches row {last} of {height}"
        cols = np.flatnonzero(below[rows].any(axis=0))
        assert x0 + int(cols.max()) < left - 2, "a legend runs under the control panel"
