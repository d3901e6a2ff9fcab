"""Labelling in the browser (issue 11, findings 9 and 6): the brush cursor, a single dab, polygon select, smoothing
only the selection, a fill that stops at a box's creases, keyboard shortcuts, "Reset to saved" asking first, Enter
in the Question box, an empty question, and panes that cannot answer saying why.

Each test that writes labels has its own dataset copy and its own ``affviz serve``. The box dataset is a LASO
release whose objects are the surfaces of boxes with every label 0 (LASO is y-up and the camera looks from +z, so
the box's z = max face faces the viewer); values are read back with plain ``pickle`` after Save.
"""
from __future__ import annotations

import pickle
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.e2e.browser import changed
from tests.hang import BROWSER_HANG_MS, BROWSER_HANG_S, HANG_S
from tests.e2e.conftest import COLOUR_MODEL, QUESTION_MODEL
from tests.e2e.test_editing import centre, current, dialog, values_by_pickle, wait_status
from tests.fixtures import laso as fx_laso
from tests.plugin_models import question_ramp
from tests.fixtures.boxes import box_surface

GT = 0
RING = "#affviz-brush-cursor"
BOX = (1.0, 0.8, 0.6)
FRONT = 5          # box_surface's face at z = max


# --- fixtures ----------------------------------------------------------------------------------------------

@pytest.fixture
def boxes(tmp_path) -> tuple[Path, dict[str, np.ndarray]]:
    """A LASO release of boxes, all labels 0; and each shape's face index per point."""
    root = tmp_path / "boxes"
    fx = fx_laso.make_laso(root, shapes_per_split={"train": 2, "val": 1, "test": 1}, num_points=4096)
    faces = {}
    for split, objects in fx["objects"].items():
        for k, shape in enumerate(objects):
            pts, face = box_surface(4096, size=BOX, seed=k)
            objects[shape] = pts.astype(np.float32)
            faces[f"{split}/{shape}"] = face
        with open(root / f"objects_{split}.pkl", "wb") as f:
            pickle.dump(objects, f, protocol=4)
        anno = fx["anno"][split]
        for e in anno:
            e["mask"] = np.zeros(4096, np.float32)
        with open(root / f"anno_{split}.pkl", "wb") as f:
            pickle.dump(anno, f, protocol=4)
    return root, faces


@pytest.fixture
def laso_copy(tmp_path) -> Path:
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    return root


# --- helpers -----------------------------------------------------------------------------------------------
def edit(page, *, visible_only: bool = True) -> None:
    page.set_checkbox("Edit labels", True)
    page.page.get_by_text("Click: dab").wait_for()
    if not visible_only:
        page.set_checkbox("Visible points only", False)


def hover(page, x: int, y: int) -> None:
    page.page.mouse.move(x - 3, y - 3)
    page.page.mouse.move(x, y, steps=3)
    time.sleep(0.3)


def ring(page, *, timeout: float = BROWSER_HANG_S):
    """The brush cursor's (centre x, centre y, diameter) in page pixels, once it is shown."""
    loc = page.page.locator(RING)
    loc.wait_for(state="visible", timeout=timeout * 1000)
    b = loc.bounding_box()
    return b["x"] + b["width"] / 2, b["y"] + b["height"] / 2, b["width"]


def cyan(img: np.ndarray) -> np.ndarray:
    """The cursor / selection colour (0, 190, 255), anti-aliased."""
    p = img.astype(np.int16)
    return (p[..., 2] - p[..., 0] > 80) & (p[..., 1] - p[..., 0] > 60)


def red_mask(img: np.ndarray) -> np.ndarray:
    p = img.astype(np.int16)
    return (p[..., 0] - (p[..., 1] + p[..., 2]) // 2) > 80


def front_click_point(box) -> tuple[int, int]:
    """A point on the box's front face: a little below the middle of the pane (the top face is above)."""
    x, y = centre(box)
    return x, y + (box.y1 - box.y0) // 8


def answer_line(page, model: str, pattern: str, *, timeout: float = BROWSER_HANG_S) -> str:
    """The Ask folder's line about ``model`` once it matches ``pattern`` (what its pane's caption says too: the
    canvas draws labels on the GPU, out of reach of the page's text)."""
    loc = page.page.locator("p", has_text=re.compile(rf"{re.escape(model)}: {pattern}")).first
    loc.wait_for(timeout=timeout * 1000)
    line = next(ln for ln in loc.inner_text().splitlines() if ln.startswith(f"{model}:"))
    return line


# --- finding 9: the brush ----------------------------------------------------------------------------------
def test_the_brush_cursor_follows_the_pointer_and_no_ring_stays_behind(boxes, serve, open_page):
    root, _ = boxes
    page = open_page(serve(root), panes=3)
    _, panes = page.wait_panes(3)
    edit(page)
    x, y = front_click_point(panes[GT])
    hover(page, x, y)
    cx, cy, d = ring(page)
    assert abs(cx - x) <= 2 and abs(cy - y) <= 2 and d > 8      # a ring around the pointer, while hovering
    hover(page, x + 15, y + 5)
    cx2, cy2, _ = ring(page)
    assert abs(cx2 - (x + 15)) <= 2 and abs(cy2 - (y + 5)) <= 2     # it moves with the pointer
    # Over another pane, or off the objects: no ring.
    hover(page, *centre(panes[1]))
    page.page.locator(RING).wait_for(state="hidden", timeout=BROWSER_HANG_MS)
    # Paint a dab, move away: nothing cyan is left in the GT pane (old: a ring stayed at the last dab).
    hover(page, x, y)
    page.page.mouse.click(x, y)
    wait_status(page, "1 unsaved change")
    page.page.mouse.move(5, 5)
    page.page.locator(RING).wait_for(state="hidden", timeout=BROWSER_HANG_MS)
    still = page.wait_stable()
    assert cyan(panes[GT].of(still)).sum() == 0
    # The 0 key makes the brush larger, and the ring says so.
    hover(page, x, y)
    _, _, before = ring(page)
    page.page.keyboard.press("0")
    page.page.wait_for_function(f"d => document.querySelector('{RING}').getBoundingClientRect().width > d + 1",
                                arg=before, timeout=BROWSER_HANG_MS)


def test_a_single_click_paints_the_whole_patch_under_the_brush(boxes, serve, open_page):
    root, faces = boxes
    page = open_page(serve(root), panes=3)
    _, panes = page.wait_panes(3)
    sid, aff = current(page)
    edit(page)                                                 # default settings: "Visible points only" on
    x, y = front_click_point(panes[GT])
    hover(page, x, y)
    _, _, d = ring(page)
    page.page.mouse.click(x, y)
    wait_status(page, "1 unsaved change")
    page.page.mouse.move(5, 5)
    time.sleep(0.5)
    after = page.wait_stable()
    # A visible dab, as large as the ring said.
    ys, xs = np.nonzero(red_mask(panes[GT].of(after)))
    assert len(xs) > 100
    assert 0.6 * d <= xs.max() - xs.min() + 1 <= 1.4 * d, (xs.max() - xs.min() + 1, d)
    page.click("Save")
    wait_status(page, "all saved")
    v = values_by_pickle(root, sid, aff)
    face = faces[sid]
    painted = v > 0
    assert painted.sum() > 20 and np.all(face[painted] == FRONT)     # the front face only: nothing behind it
    # Every point of the face under the brush is set to the target value (old: the smooth falloff reached 1 at
    # the very centre only). The radius is 0.08 of the object's size (its bounding box diagonal).
    pts = load_points(root, sid)
    r = 0.08 * np.linalg.norm(np.ptp(pts, axis=0))
    middle = pts[painted].mean(axis=0)
    under = (face == FRONT) & (np.linalg.norm(pts - middle, axis=1) < 0.7 * r)
    assert under.sum() > 10 and (v[under] == 1.0).mean() > 0.95, (v[under] == 1.0).mean()


def load_points(root: Path, sid: str) -> np.ndarray:
    split, shape = sid.split("/")
    with open(root / f"objects_{split}.pkl", "rb") as f:
        return np.asarray(pickle.load(f)[shape], dtype=np.float64)


def test_polygon_select_takes_the_visible_points_inside_the_clicked_corners(boxes, serve, open_page):
    root, faces = boxes
    page = open_page(serve(root), panes=3)
    _, panes = page.wait_panes(3)
    sid, aff = current(page)
    edit(page)
    still = page.wait_stable()
    x, y = front_click_point(panes[GT])
    page.click("Polygon select")
    page.button("Close polygon").wait_for()
    corners = [(x - 20, y - 15), (x + 20, y - 15), (x + 25, y + 15), (x - 15, y + 18)]
    for cx, cy in corners:
        hover(page, cx, cy)
        page.page.mouse.click(cx, cy)
        time.sleep(0.4)
    page.page.mouse.move(5, 5)
    page.page.keyboard.press("Enter")                         # closes the polygon (the button does the same)
    label = page.page.get_by_text(re.compile(r"\d+ points selected")).first
    label.wait_for(timeout=BROWSER_HANG_MS)
    n = int(label.inner_text().split()[0])
    assert n > 10
    tinted = page.wait_change(still, panes[GT], min_pixels=20)
    ys, xs = np.nonzero((np.abs(tinted.astype(np.int16) - still.astype(np.int16)).max(axis=2) > 24)
                        & cyan(tinted))
    # The tint lies inside the polygon's bounding box (a few pixels for the drawn point size).
    assert xs.min() >= x - 20 - 8 and xs.max() <= x + 25 + 8 and ys.min() >= y - 15 - 8 and ys.max() <= y + 18 + 8
    page.button("Set").click()
    wait_status(page, "1 unsaved change")
    page.click("Save")
    wait_status(page, "all saved")
    v = values_by_pickle(root, sid, aff)
    assert (v == 1).sum() == n
    assert np.all(faces[sid][v == 1] == FRONT)                # visible only: not the back face behind it


def test_fill_stops_at_the_creases_of_a_box(boxes, serve, open_page):
    root, faces = boxes
    page = open_page(serve(root), panes=3)
    _, panes = page.wait_panes(3)
    sid, aff = current(page)
    edit(page)
    assert page.field("Fill stops at").input_value() == "creases"
    page.click("Fill region (next click)")
    x, y = front_click_point(panes[GT])
    hover(page, x, y)
    page.page.mouse.click(x, y)
    wait_status(page, "1 unsaved change")
    page.click("Save")
    wait_status(page, "all saved")
    v = values_by_pickle(root, sid, aff)
    face = faces[sid]
    filled = v == 1
    front = face == FRONT
    # The front face, and at most the crease band around it (old: the whole box, one connected region of 0s).
    assert (filled & front).sum() >= 0.85 * front.sum(), ((filled & front).sum(), front.sum())
    assert (filled & ~front).sum() <= 0.05 * filled.sum(), (filled & ~front).sum()


def test_smooth_selection_only_leaves_the_rest_alone(laso_copy, serve, open_page):
    root = laso_copy
    page = open_page(serve(root), panes=3)
    _, panes = page.wait_panes(3, red_in=(GT,))
    sid, aff = current(page)
    before = values_by_pickle(root, sid, aff)
    edit(page, visible_only=False)
    x, y = centre(panes[GT])
    m = page.page.mouse
    hover(page, x - 15, y - 15)
    page.page.keyboard.down("Shift")
    m.down()
    m.move(x + 15, y + 15, steps=6)
    m.up()
    page.page.keyboard.up("Shift")
    label = page.page.get_by_text(re.compile(r"\d+ points selected")).first
    label.wait_for(timeout=BROWSER_HANG_MS)
    n = int(label.inner_text().split()[0])
    page.set_checkbox("Smooth selection only", True)
    page.let_gui_send()
    page.click("Smooth")
    wait_status(page, "1 unsaved change")
    page.click("Save")
    wait_status(page, "all saved")
    after = values_by_pickle(root, sid, aff)
    moved = after != before
    assert 0 < moved.sum() <= n                                 # only selected points changed
    # Unticked, Smooth is the whole channel even with a selection (old: the selection, silently).
    page.set_checkbox("Smooth selection only", False)
    page.let_gui_send()
    page.click("Smooth")
    wait_status(page, "1 unsaved change")
    page.click("Save")
    wait_status(page, "all saved")
    assert (values_by_pickle(root, sid, aff) != after).sum() > 2 * n


def test_shortcuts_pick_tools_and_brush_size_but_not_while_typing(laso_copy, serve, open_page):
    page = open_page(serve(laso_copy), panes=3)
    edit(page)
    mode = page.field("Brush mode")
    radius = page.slider("Radius (× object size)")
    page.page.mouse.click(300, 60)                             # the canvas has the focus (empty space)
    for key, want in (("x", "erase"), ("m", "smooth"), ("b", "set")):
        page.page.keyboard.press(key)
        page.page.wait_for_function("([el, v]) => el.value === v", arg=[mode.element_handle(), want],
                                    timeout=BROWSER_HANG_MS)
    r0 = float(radius.get_attribute("aria-valuenow"))
    page.page.keyboard.press("0")
    page.page.wait_for_function("([el, v]) => parseFloat(el.getAttribute('aria-valuenow')) > v",
                                arg=[radius.element_handle(), r0], timeout=BROWSER_HANG_MS)
    page.page.keyboard.press("9")
    page.page.keyboard.press("9")
    page.page.wait_for_function("([el, v]) => parseFloat(el.getAttribute('aria-valuenow')) < v",
                                arg=[radius.element_handle(), r0], timeout=BROWSER_HANG_MS)
    # Typing an x into the Author field is text, not the eraser.
    page.field("Author").click()
    page.page.keyboard.type("xm")
    time.sleep(1.0)
    assert mode.input_value() == "set"
    assert page.field("Author").input_value().endswith("xm")


def test_reset_to_saved_asks_first_and_sits_apart_from_save(laso_copy, serve, open_page):
    root = laso_copy
    page = open_page(serve(root), panes=3)
    _, panes = page.wait_panes(3, red_in=(GT,))
    edit(page, visible_only=False)
    page.choose("Brush mode", "erase")
    x, y = centre(panes[GT])
    hover(page, x, y)
    page.page.mouse.click(x, y)
    wait_status(page, "1 unsaved change")
    save, reset = page.button("Save").bounding_box(), page.button("Reset to saved").bounding_box()
    assert abs(reset["y"] - save["y"]) > 150                   # not next to Save
    page.click("Reset to saved")
    d = dialog(page, "Reset to saved?")
    assert "1 unsaved change" in d.inner_text()
    d.get_by_role("button", name="Cancel").click()
    d.wait_for(state="detached")
    time.sleep(0.5)
    wait_status(page, "1 unsaved change")                      # nothing was thrown away
    page.click("Reset to saved")
    dialog(page, "Reset to saved?").get_by_role("button", name="Reset").click()
    wait_status(page, "all saved")


# --- finding 9: asking -------------------------------------------------------------------------------------
def _other_question(text: str) -> str:
    """A question the question model answers with another ramp than ``text``."""
    for k in range(100):
        q = f"where would a person hold it, variant {k}?"
        if question_ramp(q) != question_ramp(text):
            return q
    raise AssertionError("no such question")


def test_enter_in_the_question_box_grounds_and_an_empty_question_says_so(laso_server, open_page):
    page = open_page(laso_server)
    before, panes = page.wait_panes(3, red_in=(GT, 1))
    box = page.field("Question")
    new = _other_question(box.input_value())
    box.click()
    box.fill("")
    page.page.keyboard.type(new, delay=5)
    page.page.keyboard.press("Enter")                          # at once: the last keystroke must still count
    after = page.wait_change(before, panes[1], min_pixels=40)
    # The answer is for the typed question: its metrics caption appears, and a Ground click changes nothing more.
    page.click("Ground")
    time.sleep(1.5)
    assert changed(after, page.wait_stable(), panes[1]) < 40
    # An empty question: a message, no model run, and the pane says what it needs.
    box.fill("")
    page.let_gui_send()
    page.click("Ground")
    page.notification("Empty question").wait_for(timeout=BROWSER_HANG_MS)
    assert "needs a question" in answer_line(page, "question", "needs a question")


# --- finding 6: panes that cannot answer -------------------------------------------------------------------
@pytest.fixture(scope="module")
def val_predictions(laso_dir, tmp_path_factory) -> Path:
    """Saved predictions of the height model for the val split only."""
    out = tmp_path_factory.mktemp("pred") / "height-val"
    r = subprocess.run([sys.executable, "-m", "affviz", "predict", str(laso_dir), "--model",
                        "tests.plugin_models:height", "--split", "val", "--out", str(out)], capture_output=True,
                       text=True, timeout=HANG_S)
    assert r.returncode == 0, r.stderr
    return out


def test_panes_that_cannot_answer_say_why(laso_dir, val_predictions, serve, open_page):
    server = serve(laso_dir, models=(QUESTION_MODEL, COLOUR_MODEL, str(val_predictions),
                                    "tests.e2e.labelling_models:broken"))
    page = open_page(server)
    for _ in range(12):                                        # a sample outside the val split
        if "split **val**" not in page.sample_text() and "split val" not in page.sample_text():
            break
        page.click("Next sample")
        time.sleep(1.0)
    assert "split val" not in page.sample_text()
    assert "needs an image" in answer_line(page, "colour", "needs an image")         # LASO has no images
    answer_line(page, val_predictions.name, ".*no saved prediction for this task")   # not a val task
    assert "broken on purpose" in answer_line(page, "broken", ".*broken on purpose")  # the model's error
    answer_line(page, "question", r"\d+ ms")                                        # the others still answer


def test_an_image_of_another_affordance_is_flagged_and_not_scored(piad_server, open_page):
    page = open_page(piad_server)
    page.wait_panes(3, red_in=(1,))
    aff = page.field("Affordance").input_value()
    options = page.options("Interaction image")
    other = next((o for o in options if o.split(" · ")[0].split(". ", 1)[1] != aff), None)
    page.page.keyboard.press("Escape")
    if other is None:                                         # this sample's class has one affordance: the next
        pytest.skip("the fixture's first sample has images of its own affordance only")
    page.choose("Interaction image", other)
    img_aff = other.split(" · ")[0].split(". ", 1)[1]
    text = answer_line(page, "colour", r"\d+ ms · ⚠ not scored")
    assert repr(img_aff) in text and repr(aff) in text
    row = page.page.locator("tr", has_text="not scored").first     # the Metrics table withholds its numbers
    row.wait_for(timeout=BROWSER_HANG_MS)
    assert "colour" in row.inner_text() and not re.search(r"\d+\.\d", row.inner_text()), row.inner_text()
