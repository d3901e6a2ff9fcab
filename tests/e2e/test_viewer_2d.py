"""2D samples in the browser: an image is shown face-on, upright, as its photo under the soft mask's colours.

A UMD-layout dataset written by the test (:mod:`tests.e2e.umd2d`: photos blue above and green below, ``cut`` on
the left third, a little ``grasp`` bottom right) is served by the real ``affviz serve`` — through
``affviz.formats.umd`` once it exists, else through the stand-in reader of :mod:`tests.e2e.umd2d` — and looked at
in Chromium: in every pane the photo's colours where the value is 0 and the colour map's red where it is 1, the
image upright and not mirrored, filling its cell, with its colour bar under it; a 3D model's pane says it cannot
answer; an instruction and Ground recolour a 2D model's pane; a brush dab changes pixels and Save rewrites the
``_label.mat`` (read back with plain ``scipy.io.loadmat``). Screenshots are kept in the temp folder
(``affviz-e2e-viewer2d-*.png``).
"""
from __future__ import annotations

import importlib.util
import time
import tempfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage
from scipy.io import loadmat

from tests.e2e import umd2d
from tests.e2e.browser import VIEWPORT, AffvizPage, AffvizServer, Box, reddish
from tests.e2e.test_editing import click_at, start_editing, wait_recolour, wait_status
from tests.hang import BROWSER_HANG_S

QUESTION_MODEL = "tests.plugin_models:question"       # a 3D model: it cannot answer on an image
PICTURE_MODEL = "tests.e2e.umd2d:picture_model"       # a 2D model (is_2d)
SHOTS = Path(tempfile.gettempdir())
TOL = 40          # how far (any channel) a screen pixel may be from the photo's colour


def _module() -> str:
    """``affviz`` when it reads UMD itself, else the wrapper that registers the stand-in reader."""
    return "affviz" if importlib.util.find_spec("affviz.formats.umd") is not None else "tests.e2e.umd2d"


@pytest.fixture(scope="module")
def umd_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("e2e2d") / "umd"
    umd2d.write_umd(root)
    return root


@pytest.fixture(scope="module")
def server_2d(umd_root, _browser_available):
    s = AffvizServer(umd_root, [QUESTION_MODEL, PICTURE_MODEL], module=_module())
    yield s
    tracebacks = s.tracebacks()
    s.stop()
    assert not tracebacks, "the server printed a traceback:\n" + "\n".join(tracebacks)


# --- pixels ------------------------------------------------------------------------------------------------
def near(img: np.ndarray, colour) -> np.ndarray:
    return (np.abs(img.astype(np.int16) - np.array(colour, np.int16)).max(axis=2) <= TOL)


def is_red(img: np.ndarray) -> np.ndarray:
    p = img.astype(np.int16)
    return (p[..., 0] - (p[..., 1] + p[..., 2]) // 2) > 80


def pictures(img: np.ndarray) -> list[Box]:
    """The panes' images on screen: filled rectangles of the photo's colours and the map's red, row by row."""
    mask = near(img, umd2d.BLUE) | near(img, umd2d.GREEN) | is_red(img)
    lab, _ = ndimage.label(ndimage.binary_dilation(mask))   # (an anti-aliased seam between colours: one picture)
    boxes = []
    for i, sl in enumerate(ndimage.find_objects(lab), 1):
        h, w = sl[0].stop - sl[0].start, sl[1].stop - sl[1].start
        if h * w >= 3000 and h >= 30 and (lab[sl] == i).mean() > 0.97:   # not a colour bar, not text
            boxes.append(Box(sl[1].start + 1, sl[0].start + 1, sl[1].stop - 1, sl[0].stop - 1))
    rows: list[list[Box]] = []
    for b in sorted(boxes, key=lambda b: b.y0):
        if rows and abs(rows[-1][0].y0 - b.y0) < 20:
            rows[-1].append(b)
        else:
            rows.append([b])
    return [b for row in rows for b in sorted(row, key=lambda b: b.x0)]


def part(img: np.ndarray, box: Box, cols: tuple[float, float], rows: tuple[float, float]) -> np.ndarray:
    """A sub-rectangle of a picture on screen, by fractions of its width and height."""
    w, h = box.x1 - box.x0, box.y1 - box.y0
    y0, y1 = box.y0 + int(rows[0] * h), box.y0 + int(rows[1] * h)
    return img[y0:y1, box.x0 + int(cols[0] * w): box.x0 + int(cols[1] * w)]


def share(mask: np.ndarray) -> float:
    return float(mask.mean()) if mask.size else 0.0


def wait_pictures(page: AffvizPage, n: int) -> tuple[np.ndarray, list[Box]]:
    """The still view once it shows ``n`` pictures, and their boxes."""
    deadline = time.monotonic() + BROWSER_HANG_S
    while True:
        img = page.wait_stable()
        found = pictures(img)
        if len(found) == n:
            return img, found
        if time.monotonic() > deadline:
            Image.fromarray(img).save(SHOTS / "affviz-e2e-viewer2d-failure.png")
            raise AssertionError(f"expected {n} pictures, found {found}\n{page.server.output[-3000:]}")
        time.sleep(0.3)


def keep(img: np.ndarray, name: str) -> Path:
    path = SHOTS / f"affviz-e2e-viewer2d-{name}.png"
    Image.fromarray(img).save(path)
    return path


# --- tests -------------------------------------------------------------------------------------------------
def test_an_image_shows_its_photo_under_the_mask_upright_in_every_pane(server_2d, browser):
    page = AffvizPage(browser, server_2d)
    try:
        page.choose("Affordance", "cut")
        # GT, the 3D model (no answer), the 2D model (answered the instruction), the difference.
        page.page.get_by_text("a 3D grounding model: it cannot answer on an image").first.wait_for()
        img, boxes = wait_pictures(page, 4)
        keep(img, "panes")
        gt, model3d, model2d, diff = boxes

        # Upright, not mirrored: where cut is 0 (the right two thirds) the photo is blue above, green below; the
        # left third (cut = 1) is the colour map's red, top to bottom.
        assert share(near(part(img, gt, (0.45, 0.75), (0.1, 0.4)), umd2d.BLUE)) > 0.95
        assert share(near(part(img, gt, (0.45, 0.75), (0.6, 0.9)), umd2d.GREEN)) > 0.95
        assert share(is_red(part(img, gt, (0.05, 0.28), (0.05, 0.95)))) > 0.95
        # The 3D model has no answer: its pane is the bare photo, the cut region included.
        assert share(near(part(img, model3d, (0.05, 0.28), (0.1, 0.4)), umd2d.BLUE)) > 0.95
        assert share(near(part(img, model3d, (0.05, 0.28), (0.6, 0.9)), umd2d.GREEN)) > 0.95
        # The 2D model answered "cut" with the left third: red there, the photo elsewhere; no difference to GT
        # there, so the difference pane shows the photo on the left (the grasp corner aside).
        assert share(is_red(part(img, model2d, (0.05, 0.28), (0.05, 0.95)))) > 0.95
        assert share(near(part(img, model2d, (0.45, 0.75), (0.1, 0.4)), umd2d.BLUE)) > 0.95
        assert share(near(part(img, diff, (0.05, 0.28), (0.1, 0.4)), umd2d.BLUE)) > 0.95

        # Every pixel drawn (no gaps between them: the picture is one filled rectangle of the photo's colours),
        # the image's own shape (48 x 32), and as large as its cell allows: the four pictures equal.
        for b in boxes:
            w, h = b.x1 - b.x0, b.y1 - b.y0
            assert abs(w / h - umd2d.W / umd2d.H) < 0.08, b
            assert abs(w - (gt.x1 - gt.x0)) <= 3, boxes
        from affviz.app import layout

        cell = layout.grid(4, VIEWPORT["width"], VIEWPORT["height"], extent=(1.0, umd2d.H / umd2d.W)).cells[0]
        assert (gt.x1 - gt.x0) >= 0.93 * cell.size, (gt, cell)
        assert (gt.y1 - gt.y0) >= 0.93 * (cell.y1 - cell.y0 - layout.LABEL_LINES * layout.LINE_PX
                                          - layout.LEGEND_PX - 14), (gt, cell)
        # The colour bar under each picture: grey to red.
        for b in boxes[:3]:
            bar = Box(b.x0, b.y1 + 2, b.x1, min(b.y1 + 30, img.shape[0]))
            assert reddish(img, bar) > 10, b

        # 3D-only controls are gone for an image.
        for label in ("Point size", "Show mesh", "Hide far side (thin walls)"):
            assert not page.page.get_by_text(label, exact=True).is_visible(), label

        # An instruction and Ground recolour the 2D model's pane: the bottom half now, the top stays the photo.
        page.type_into("Question", "Hold the knife by its handle")
        page.click("Ground")
        grounded = page.wait_change(img, model2d, min_pixels=500)
        keep(grounded, "ground")
        after = pictures(grounded)[2]
        assert share(is_red(part(grounded, after, (0.05, 0.95), (0.6, 0.95)))) > 0.95
        assert share(near(part(grounded, after, (0.45, 0.75), (0.1, 0.4)), umd2d.BLUE)) > 0.95
    finally:
        page.close()


def test_a_brush_dab_paints_pixels_and_save_rewrites_the_label_mat(tmp_path, browser, _browser_available):
    root = tmp_path / "umd"
    mats = umd2d.write_umd(root)
    sid = umd2d.IDS[0]
    before = loadmat(mats[sid])["gt_label"]
    original = {p: p.read_bytes() for p in root.rglob("*") if p.is_file()}
    server = AffvizServer(root, [QUESTION_MODEL], module=_module())
    page = None
    try:
        page = AffvizPage(browser, server)
        page.choose("Affordance", "cut")
        img, boxes = wait_pictures(page, 3)   # GT, the 3D model (no answer), their difference
        gt = boxes[0]
        start_editing(page, mode="set")                   # target value 1
        # The brush radius in pixels: 0.08 of the diagonal of the pixel centres' box (47 x 31 pixels) = 4.5.
        page.page.get_by_text("Radius (pixels)", exact=True).wait_for()   # an image's brush counts pixels
        page.page.wait_for_function("el => el.getAttribute('aria-valuenow') === '4.5'",
                                    arg=page.slider("Radius (pixels)").element_handle(), timeout=BROWSER_HANG_S * 1000)
        still = page.wait_stable()
        # A dab in the photo (cut = 0 there), right of the middle: those pixels turn red.
        x, y = gt.x0 + int(0.7 * (gt.x1 - gt.x0)), gt.y0 + int(0.5 * (gt.y1 - gt.y0))
        click_at(page, x, y)
        painted = wait_recolour(page, still, gt, min_pixels=50)
        wait_status(page, "1 unsaved change")
        keep(painted, "dab")
        assert is_red(painted[y - 2:y + 3, x - 2:x + 3]).all()
        assert share(near(part(painted, gt, (0.45, 0.55), (0.1, 0.3)), umd2d.BLUE)) > 0.95   # the rest kept
        assert (loadmat(mats[sid])["gt_label"] == before).all()   # nothing written before Save
        page.click("Save")
        wait_status(page, "all saved")
    finally:
        if page is not None:
            page.close()
        tracebacks = server.tracebacks()
        server.stop()
    assert not tracebacks, "the server printed a traceback:\n" + "\n".join(tracebacks)

    after = loadmat(mats[sid])["gt_label"]                  # plain scipy reads the rewritten file
    assert after.shape == before.shape
    hit = after != before
    rows, cols = np.nonzero(hit)
    assert 5 <= hit.sum() < before.size // 4
    assert (after[hit] == 2).all()                           # painted pixels became class 2 (cut) ...
    assert abs(cols.mean() - 0.7 * umd2d.W) < 3 and abs(rows.mean() - 0.5 * umd2d.H) < 3   # ... where the dab was
    assert (after[before == 1] == 1).all()                   # the grasp pixels kept
    # Only that file changed (the journal and backups live in .affviz/).
    for path, data in original.items():
        if path != mats[sid]:
            assert path.read_bytes() == data, path


def test_an_image_dataset_starts_with_the_2d_model(umd_root):
    """Without --model an image dataset opens with the 2D model answering (the 3D ones cannot)."""
    from affviz.app.server import DEFAULT_2D_MODELS, starting_panes
    from affviz.formats import open_dataset

    ds = open_dataset(umd_root)
    assert starting_panes(ds, None).models == DEFAULT_2D_MODELS == ("default-2d",)
    assert starting_panes(ds, [QUESTION_MODEL]).models == (QUESTION_MODEL,)
