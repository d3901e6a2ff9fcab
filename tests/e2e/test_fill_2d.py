"""Fill by colour on an image, in the browser: the real ``affviz serve`` on the UMD-layout fixture of
:mod:`tests.e2e.umd2d` (photos blue above, green below; ``cut`` on the left third) and Chromium. Choosing "Fill by
colour" and clicking a blue pixel selects the photo's blue half (its connected similar-coloured region); Set gives
it the target value; Save rewrites the ``_label.mat``, read back with plain ``scipy.io.loadmat``: exactly the blue
pixels that were not cut became class 2 (cut), nothing else changed. Screenshots: ``affviz-e2e-fill2d-*.png`` in
the temp folder.
"""
from __future__ import annotations

import numpy as np
from scipy.io import loadmat

from tests.e2e import umd2d
from tests.e2e.browser import AffvizPage, AffvizServer
from tests.e2e.test_editing import click_at, start_editing, wait_recolour, wait_status
from tests.e2e.test_viewer_2d import QUESTION_MODEL, SHOTS, _module, is_red, near, part, share, wait_pictures


def test_fill_by_colour_selects_the_clicked_region_and_save_writes_exactly_it(tmp_path, browser,
                                                                              _browser_available):
    from PIL import Image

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
        start_editing(page, mode="set")       # target value 1
        page.page.get_by_text("Tolerance (RGB 0-255)", exact=True).wait_for()
        page.click("Fill by colour (next click)")
        page.page.get_by_role("button", name="Click a pixel to select its colour…").wait_for()
        still = page.wait_stable()
        # A blue pixel right of the cut third: the whole blue half is one region of that colour.
        x, y = gt.x0 + int(0.7 * (gt.x1 - gt.x0)), gt.y0 + int(0.25 * (gt.y1 - gt.y0))
        click_at(page, x, y)
        blue = umd2d.H // 2 * umd2d.W
        page.page.get_by_text(f"{blue} points selected.", exact=True).wait_for()
        selected = wait_recolour(page, still, gt, min_pixels=500)   # the selection's tint shows on the photo
        page.page.screenshot(path=str(SHOTS / "affviz-e2e-fill2d-editor.png"))   # with the panel
        assert share(near(part(selected, gt, (0.4, 0.95), (0.05, 0.45)), umd2d.BLUE)) < 0.05
        assert share(near(part(selected, gt, (0.4, 0.95), (0.55, 0.95)), umd2d.GREEN)) > 0.95
        assert (loadmat(mats[sid])["gt_label"] == before).all()   # a selection writes nothing
        page.button("Set").click()
        wait_status(page, "1 unsaved change")
        page.button("Deselect").click()
        painted = wait_recolour(page, selected, gt, min_pixels=500)
        Image.fromarray(painted).save(SHOTS / "affviz-e2e-fill2d-set.png")
        assert share(is_red(part(painted, gt, (0.4, 0.95), (0.05, 0.45)))) > 0.95   # the blue half: red now
        assert share(near(part(painted, gt, (0.4, 0.95), (0.55, 0.95)), umd2d.GREEN)) > 0.95   # the rest kept
        page.click("Save")
        wait_status(page, "all saved")
    finally:
        if page is not None:
            page.close()
        tracebacks = server.tracebacks()
        server.stop()
    assert not tracebacks, "the server printed a traceback:\n" + "\n".join(tracebacks)

    after = loadmat(mats[sid])["gt_label"]                  # plain scipy reads the rewritten file
    expected = np.zeros_like(before, dtype=bool)
    expected[: umd2d.H // 2, umd2d.CUT_COLS:] = True         # the blue half, less what was cut already
    np.testing.assert_array_equal(after != before, expected)
    assert (after[expected] == 2).all()
    for path, data in original.items():                     # only that file changed (.affviz/ aside)
        if path != mats[sid]:
            assert path.read_bytes() == data, path
