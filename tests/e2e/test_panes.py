"""Seeing (issue 11, findings 4, 5 and 11) in the browser: panes in a grid that orbit about their own objects and
never overlap, fill their cells, view presets, editing that does not move anything, legends and questions in the
canvas, the PNG export, a point's values on click, and an opaque surface for thin walls.

Everything is measured on screenshots of the real page (pixels), on a native dataset written here: a flat box
(2 x 1.2 x 0.5, so each preset has its own outline) and a thin spherical shell labelled on its back half.
"""
from __future__ import annotations

import json
import random
import re
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.e2e.browser import FAILURE_PNG, AffvizServer, Box, drawn, find_panes, reddish
from tests.hang import BROWSER_HANG_MS, BROWSER_HANG_S
from tests.plugin_models import _ramp, question_ramp

VIEWPORT = {"width": 1600, "height": 900}
FREE_W = 1600 - 420            # the canvas the control panel leaves free
BOX_DIMS = (2.0, 1.2, 0.5)     # x, y, z (z up)
MODELS = {4: ["tests.plugin_models:question", "tests.plugin_models:height"],
          6: ["tests.plugin_models:question", "tests.plugin_models:height", "tests.plugin_models:colour"]}


def _box_surface(n: int, rng) -> np.ndarray:
    """Points on the surface of the flat box, off-centre like a scan."""
    dims = np.array(BOX_DIMS)
    p = (rng.random((n, 3)) - 0.5) * dims
    face = rng.integers(0, 3, n)
    side = rng.choice([-0.5, 0.5], n)
    p[np.arange(n), face] = side * dims[face]
    return (p + [3.0, -1.0, 0.7]).astype(np.float32)


def _shell() -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=3)
    return np.asarray(s.vertices, np.float32), np.asarray(s.faces, np.int64)


@pytest.fixture(scope="module")
def seeing_dir(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("seeing") / "ds"
    for d in ("points", "labels", "meshes"):
        (root / d).mkdir(parents=True)
    rng = np.random.default_rng(7)
    box = _box_surface(3000, rng)
    box_grasp = (box[:, 0] > 3.4).astype(np.float32)              # one end of the box
    shell_v, shell_f = _shell()
    shell_grasp = (shell_v[:, 1] > 0.2).astype(np.float32)        # the back half: seen from the front, behind
    np.save(root / "points/box.npy", box)
    np.save(root / "points/shell.npy", shell_v)
    np.savez(root / "labels/box.npz", grasp=box_grasp, contain=(box[:, 2] > 0.9).astype(np.float32))
    np.savez(root / "labels/shell.npz", grasp=shell_grasp, contain=np.zeros(len(shell_v), np.float32))
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in shell_v]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in shell_f]
    (root / "meshes/shell.obj").write_text("\n".join(lines) + "\n")
    manifest = {"format": "affviz", "version": 1, "affordances": ["grasp", "contain"], "samples": [
        {"id": "box", "class": "box", "split": "test", "points": "points/box.npy", "labels": "labels/box.npz"},
        {"id": "shell", "class": "ball", "split": "test", "points": "points/shell.npy", "mesh": "meshes/shell.obj",
         "labels": "labels/shell.npz"}]}
    (root / "affviz.json").write_text(json.dumps(manifest))
    return root, {"box": box, "box_grasp": box_grasp}


@pytest.fixture(scope="module")
def servers(seeing_dir):
    running: dict[int, AffvizServer] = {}

    def get(n: int) -> AffvizServer:
        if n not in running or not running[n].alive():
            running[n] = AffvizServer(seeing_dir[0], MODELS[n])
        return running[n]

    yield get
    for s in running.values():
        s.stop()


def _open(open_page, servers, n: int):
    page = open_page(servers(n), viewport=VIEWPORT)
    if n == 6:
        page.set_checkbox("Argmax of all GT affordances", True)
    img, boxes = page.wait_panes(n, timeout=BROWSER_HANG_S)
    return page, img, boxes


# --- pixels of titles ----------------------------------------------------------------------------------------
def text_blocks(img: np.ndarray) -> list[Box]:
    """Blocks of near-black text (a pane's title and caption lines make one block)."""
    from scipy import ndimage

    dark = img.astype(np.int16).max(axis=2) < 110
    grown = ndimage.binary_dilation(dark, structure=np.ones((7, 15), bool))
    lab, _ = ndimage.label(grown)
    out = []
    for sl in ndimage.find_objects(lab):
        if dark[sl].sum() >= 30:
            out.append(Box(sl[1].start, sl[0].start, sl[1].stop, sl[0].stop))
    return out


def overlaps(a: Box, b: Box) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


def title_of(box: Box, blocks: list[Box]) -> Box | None:
    """The nearest text block above an object, overlapping it sideways (its title), if any."""
    above = [t for t in blocks if t.y1 <= box.y0 + 6 and t.x0 < box.x1 and box.x0 < t.x1]
    return max(above, key=lambda t: t.y1) if above else None


def full_shot(page) -> np.ndarray:
    """The whole canvas left of the panel, down to the bottom (the legends of the last row are low)."""
    import io

    png = page.page.screenshot(clip={"x": 0, "y": 0, "width": page.panel_left(),
                                     "height": page.page.viewport_size["height"]})
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def drag(page, dx: int, dy: int, *, button: str = "left") -> None:
    m = page.page.mouse
    x, y = FREE_W // 2, 420
    m.move(x, y)
    m.down(button=button)
    for k in range(1, 6):
        m.move(x + dx * k / 5, y + dy * k / 5)
        time.sleep(0.02)
    m.up(button=button)
    m.move(5, 5)


def wheel(page, notches: int) -> None:
    page.page.mouse.move(FREE_W // 2, 420)
    for _ in range(abs(notches)):
        page.page.mouse.wheel(0, 100 if notches > 0 else -100)
        time.sleep(0.05)
    page.page.mouse.move(5, 5)


# --- finding 4: panes ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [4, 6])
def test_panes_never_overlap_and_titles_stay_apart_at_50_random_poses(servers, open_page, n):
    page, img, boxes = _open(open_page, servers, n)
    rows = sorted({round((b.y0 + b.y1) / 2 / 40) for b in boxes})
    assert len(rows) >= 2, f"{n} panes should be a grid, not one row: {boxes}"
    rng = random.Random(n)
    zoom = 0
    for pose in range(int(__import__("os").environ.get("AFFVIZ_POSES", 50))):
        drag(page, rng.randint(-350, 350), rng.randint(-250, 250))
        if pose % 5 == 4:                       # now and then zoom a little (in or out), staying in view
            step = rng.choice([-2, -1, 1, 2])
            step = max(-3 - zoom, min(2 - zoom, step))
            wheel(page, step)
            zoom += step
        img = page.wait_stable()
        Image.fromarray(img).save(FAILURE_PNG)   # (the last pose looked at: kept when an assertion fails)
        found = find_panes(img)
        assert len(found) == n, (f"pose {pose}: {len(found)} separate objects, expected {n} (overlap?): {found}")
        for i, a in enumerate(found):
            for b in found[i + 1:]:
                assert not overlaps(a, b), f"pose {pose}: panes overlap: {a} {b}"
        blocks = text_blocks(img)
        titles = [title_of(b, blocks) for b in found]
        assert all(t is not None for t in titles), f"pose {pose}: a pane has no title above it: {found} {blocks}"
        for i, a in enumerate(titles):
            for b in titles[i + 1:]:
                assert a != b and not overlaps(a, b), f"pose {pose}: titles collide: {a} {b}"
    page.click("Fit")


def test_objects_fill_their_cells_at_every_angle(servers, open_page):
    page, img, boxes = _open(open_page, servers, 4)
    cell = min(FREE_W / 2, (900 - 64) / 2)      # a 2 x 2 grid in the free canvas
    rng = random.Random(3)
    for pose in range(8):
        drag(page, rng.randint(-300, 300), rng.randint(-200, 200))
        found = find_panes(page.wait_stable())
        assert len(found) == 4
        for b in found:
            side = max(b.x1 - b.x0, b.y1 - b.y0)
            assert side >= 0.33 * cell, f"pose {pose}: an object {side} px across in a {cell:.0f} px cell: {found}"


def _gt_aspect(page) -> float:
    found = find_panes(page.wait_stable())
    b = found[0]
    return (b.x1 - b.x0) / (b.y1 - b.y0)


def test_view_presets_show_the_box_from_the_front_side_and_top(servers, open_page):
    page, _, _ = _open(open_page, servers, 4)
    x, y, z = BOX_DIMS
    for name, want in (("Front", x / z), ("Side", y / z), ("Top", x / y)):
        page.click(name)
        time.sleep(0.5)
        got = _gt_aspect(page)
        assert abs(got - want) / want < 0.25, f"{name}: the box's outline is {got:.2f} wide per height, want {want:.2f}"
    # "Fit" undoes a zoom (and keeps the direction).
    page.click("Front")
    time.sleep(0.5)
    ref = find_panes(page.wait_stable())[0]
    wheel(page, -2)
    zoomed = find_panes(page.wait_stable())[0]
    assert abs((zoomed.x1 - zoomed.x0) - (ref.x1 - ref.x0)) > 20, "the wheel did not zoom"
    page.click("Fit")
    time.sleep(0.5)
    fit = find_panes(page.wait_stable())[0]
    assert abs((fit.x1 - fit.x0) - (ref.x1 - ref.x0)) <= 4, f"Fit gave {fit}, the front view was {ref}"


def test_enabling_editing_does_not_move_the_ground_truth_pane(servers, open_page):
    page, before, boxes = _open(open_page, servers, 4)
    gt = boxes[0]
    page.set_checkbox("Edit labels", True)
    page.page.get_by_text("Click: dab").wait_for()
    after = page.wait_stable()
    # The object's pixels (not its title, which now says "editing") are where they were.
    a, b = gt.of(before).astype(np.int16), gt.of(after).astype(np.int16)
    moved = int((np.abs(a - b).max(axis=2) > 24).sum())
    assert moved <= 0.01 * (gt.x1 - gt.x0) * (gt.y1 - gt.y0), f"{moved} pixels of the GT pane moved"
    assert find_panes(after)[0] == gt


# --- finding 5: legends, questions, images, export, readout -------------------------------------------------------
def _bars(img: np.ndarray, below: Box) -> np.ndarray:
    """The strip under an object where its legend is drawn (down to where the next row's titles could start)."""
    return img[below.y1:min(img.shape[0], below.y1 + 170), max(0, below.x0 - 60):below.x1 + 60].astype(np.int16)


def test_colour_bar_and_difference_scale_are_in_the_canvas(servers, open_page):
    page, _, boxes = _open(open_page, servers, 4)
    img = full_shot(page)
    gt_strip = _bars(img, boxes[0])
    grey = (np.abs(gt_strip - 190).max(axis=2) < 12).sum()
    red = ((gt_strip[..., 0] > 200) & (gt_strip[..., 1] < 60) & (gt_strip[..., 2] < 60)).sum()
    assert grey > 40 and red > 40, f"no grey → red colour bar under the GT pane (grey {grey}, red {red})"
    diff_strip = _bars(img, boxes[3])
    blue = ((diff_strip[..., 2] > 150) & (diff_strip[..., 0] < 80)).sum()
    dred = ((diff_strip[..., 0] > 150) & (diff_strip[..., 2] < 80) & (diff_strip[..., 1] < 80)).sum()
    assert blue > 40 and dred > 40, f"no blue → red scale under the difference pane (blue {blue}, red {dred})"


def test_the_question_is_shown_with_its_prediction(servers, open_page):
    page, img, boxes = _open(open_page, servers, 4)

    def title_height(question: str) -> int:
        before = page.shot()
        page.type_into("Question", question)
        page.click("Ground")
        deadline = time.monotonic() + BROWSER_HANG_S  # a hang guard
        while time.monotonic() < deadline:
            img = page.wait_stable()
            if (np.abs(img.astype(np.int16) - before).max(axis=2) > 24).sum() > 30:
                break
        found = find_panes(img)
        t = title_of(found[1], text_blocks(img))
        return t.y1 - t.y0

    short = title_height("Grab it?")
    long = title_height("Which part of this long flat box would you take hold of with one hand to lift it up and "
                        "carry it across the room without tipping it over?")
    assert long >= short + 12, (f"the model's title block is {short} px tall for a short question and {long} px "
                                "for a long one: the question is not in the canvas")


def test_the_interaction_image_is_shown_in_its_pane(piad_server, piad_dir, open_page):
    page = open_page(piad_server, viewport=VIEWPORT)
    page.wait_panes(3, red_in=(0,))
    options = page.options("Interaction image")
    page.page.keyboard.press("Escape")
    colours = {}
    for option in options:                       # "1. grasp · NAME.jpg": each picture is one plain colour
        with Image.open(piad_dir[1][option.split(" · ")[-1]]) as im:
            colours[option] = tuple(int(c) for c in np.asarray(im.convert("RGB")).reshape(-1, 3).mean(axis=0))
    # A green or blue picture (red ones could be confused with red points), then another colour.
    shown = next((o for o in options if max(colours[o][1:]) > colours[o][0] + 60), None)
    other = next((o for o in options if colours[o] != colours.get(shown)), None)
    assert shown and other, f"the fixture needs a green or blue picture and another one: {colours}"

    def pixels_of(colour) -> int:
        return int((np.abs(page.wait_stable().astype(np.int16) - colour).max(axis=2) < 30).sum())

    page.choose("Interaction image", shown)
    deadline = time.monotonic() + BROWSER_HANG_S  # a hang guard
    while pixels_of(colours[shown]) <= 300 and time.monotonic() < deadline:
        time.sleep(0.3)
    assert pixels_of(colours[shown]) > 300, f"the picked image ({colours[shown]}) is not in the canvas"
    page.choose("Interaction image", other)
    deadline = time.monotonic() + BROWSER_HANG_S  # a hang guard
    while pixels_of(colours[shown]) > 30 and time.monotonic() < deadline:
        time.sleep(0.3)
    assert pixels_of(colours[shown]) <= 30, "the canvas still shows the previous picture"


def test_png_export_is_the_cropped_view_at_the_chosen_width_named_by_affordance(servers, open_page):
    page, img, boxes = _open(open_page, servers, 4)
    page.page.get_by_text("Export", exact=True).click()  # (the folder starts closed)
    page.field("PNG width (px)").click()
    page.page.get_by_role("option", name="1280", exact=True).click()
    page.let_gui_send()
    with page.page.expect_download(timeout=BROWSER_HANG_MS) as dl:
        page.click("Download view (PNG)")
    name = dl.value.suggested_filename
    assert name.endswith(".png") and "grasp" in name, name
    path = Path(page._files.name) / name
    dl.value.save_as(path)
    png = np.asarray(Image.open(path).convert("RGB"))
    assert png.shape[1] == 1280, png.shape
    assert len(find_panes(png)) == 4, "the export does not show the four panes"
    m = drawn(png)
    cols, rows = np.flatnonzero(m.any(axis=0)), np.flatnonzero(m.any(axis=1))
    # Cropped to the panes: the drawing reaches (nearly) across the picture.
    assert cols[-1] - cols[0] > 0.9 * png.shape[1] and rows[-1] - rows[0] > 0.9 * png.shape[0]
    strip = png.astype(np.int16)
    assert ((strip[..., 0] > 200) & (strip[..., 1] < 60) & (strip[..., 2] < 60)).sum() > 100  # the colour bar's red


def test_clicking_a_point_shows_its_ground_truth_and_model_values(servers, open_page, seeing_dir):
    page, img, boxes = _open(open_page, servers, 4)
    _, fx = seeing_dir
    gt = boxes[0]
    mask = drawn(img)[gt.y0:gt.y1, gt.x0:gt.x1]
    ys, xs = np.nonzero(mask)
    k = np.argmin(np.abs(xs - xs.mean()) + np.abs(ys - ys.mean()))   # a drawn pixel near the middle
    page.page.mouse.click(gt.x0 + int(xs[k]), gt.y0 + int(ys[k]))
    readout = page.page.locator("table", has=page.page.get_by_text(re.compile(r"^GT · grasp$")))
    readout.first.wait_for(timeout=BROWSER_HANG_MS)
    text = page.page.locator("p", has_text=re.compile(r"Point \d+ of")).first.inner_text()
    i = int(re.search(r"Point (\d+) of", text).group(1))
    cells = readout.first.locator("td").all_inner_texts()
    values = dict(zip(cells[0::2], cells[1::2]))
    assert float(values["GT · grasp"]) == pytest.approx(float(fx["box_grasp"][i]), abs=1e-3), values
    question = page.field("Question").input_value()
    axis, flip = question_ramp(question)
    want = _ramp(fx["box"], axis, flip)[i]
    assert float(values["question"].split()[0]) == pytest.approx(float(want), abs=1e-3), values


# --- finding 11: thin walls ---------------------------------------------------------------------------------------
def test_hide_far_side_stops_a_label_behind_the_wall_showing_through(servers, open_page):
    page, _, _ = _open(open_page, servers, 4)
    page.click("Next sample")
    page.wait_sample_text(r"Sample 2 of 2")
    page.click("Front")                   # the labelled half is behind, facing away
    time.sleep(0.5)
    img = page.wait_stable()
    gt = find_panes(img)[0]
    through = reddish(img, gt)
    assert through > 150, f"the test needs the label to show through without the option ({through} red pixels)"
    page.set_checkbox("Hide far side (thin walls)", True)
    deadline = time.monotonic() + BROWSER_HANG_S  # a hang guard
    while True:
        img = page.wait_stable()
        hidden = reddish(img, find_panes(img)[0])
        if hidden < 0.05 * through or time.monotonic() > deadline:
            break
    assert hidden < 0.05 * through, f"{hidden} red pixels still show through the wall (were {through})"
    page.click("Side")                    # from the side the label is in view: the surface hides only what is behind
    time.sleep(0.5)
    img = page.wait_stable()
    assert reddish(img, find_panes(img)[0]) > 100
