"""Ask → "Show the 3D interaction" in Chromium on the bundled demo: the lifted interaction image beside the object.

The server runs in this process (``App`` + ``start_server``), so the test reads the scene the server keeps as well as
the pixels the page draws. The model is ``tests.test_hoi_view:centre``: the demo's image lifted with the depth
stored beside it (``images/<name>.jpg.depth.npz``) and, as anchors, the points nearest the cloud's centre. The
screenshot is saved in the test's tmp folder (``hoi_view.png``).
"""
from __future__ import annotations

import time

import numpy as np
from PIL import Image

from affviz.app.hoi_view import HOI_KEY, TOGGLE
from affviz.models.lifting import depth_path
from affviz.paths import DEMO_DATASET
from tests.e2e.browser import AffvizPage, Box, drawn, drawn_count
from tests.hang import BROWSER_HANG_S, HANG_S

MODEL = "tests.test_hoi_view:centre"


class InProcessServer:
    """What :class:`~tests.e2e.browser.AffvizPage` reads of a server, for one started in this process."""

    def __init__(self, server):
        self.url = f"http://127.0.0.1:{server.get_port()}"
        self.output = "(the server runs in the test process: its output is the test's)"


def wait(pred, what: str, timeout: float = BROWSER_HANG_S):
    deadline = time.monotonic() + timeout
    while not (got := pred()):
        assert time.monotonic() < deadline, f"never: {what}"
        time.sleep(0.1)
    return got


def magenta(img: np.ndarray, box: Box) -> int:
    p = box.of(img).astype(np.int16)
    return int(((p[..., 0] > 200) & (p[..., 2] > 200) & (p[..., 1] < 90)).sum())


def test_the_3d_interaction_shows_beside_the_object_with_the_anchors(browser, tmp_path):
    import affviz
    from affviz.app.server import App, start_server

    app = App(affviz.open_dataset(DEMO_DATASET), [MODEL])
    assert app.wait_for_models(HANG_S)
    server, tabs = start_server(app, port=0)
    page = None
    try:
        page = AffvizPage(browser, InProcessServer(server))
        tab = wait(lambda: next(iter(tabs.values()), None), "the tab")
        wait(lambda: tab.ask.image_info is not None, "an interaction image")
        assert depth_path(tab.ask.image_info.path).is_file(), "the demo ships a depth file beside each image"
        page.wait_panes(3)   # ground truth, the model, its difference
        page.set_checkbox(TOGGLE, True)
        # The server's scene: the pane's frame holds the cloud and the anchors.
        wait(lambda: {"cloud", "anchors"} <= set(tab.hoi.nodes), "the clouds in the scene")
        names = {n for n in tab.client.scene._handle_from_node_name if n.startswith(f"/panes/{HOI_KEY}/")}
        assert {f"/panes/{HOI_KEY}/object/cloud", f"/panes/{HOI_KEY}/object/anchors"} <= names
        assert tab.panes.order[:2] == ["gt", HOI_KEY]
        # The page: a pane of its own right of the object's (the server's grid of cells, in canvas pixels), with a
        # readable cloud and magenta anchors inside it, none over the object's pane, nothing off the canvas.
        cells = tab.pane_boxes()
        gt, hoi = (Box(*(int(round(v)) for v in cells[k])) for k in ("gt", HOI_KEY))
        assert hoi.x0 >= gt.x1 - 1, f"the 3D interaction's cell {hoi} overlaps the object's {gt}"

        def anchors_drawn():
            shot = page.wait_stable()
            return [shot] if magenta(shot, hoi) > 20 else None

        img = wait(anchors_drawn, "the anchors drawn")[0]
        Image.fromarray(img).save(tmp_path / "hoi_view.png")
        assert magenta(img, gt) == 0 and drawn_count(img, gt) > 200   # the object is drawn, without anchors
        ys, xs = np.nonzero(drawn(hoi.of(img)))
        assert len(ys) > 500, "a readable cloud, not a few dots"
        x0, x1, y0, y1 = hoi.x0 + xs.min(), hoi.x0 + xs.max(), hoi.y0 + ys.min(), hoi.y0 + ys.max()
        h, w = img.shape[:2]
        assert 0 < x0 and x1 < w - 1 and 0 < y0 and y1 < h - 1, f"the cloud {x0, y0, x1, y1} leaves the canvas"
        obj = np.nonzero(drawn(gt.of(img)))
        size_obj, size_cloud = np.ptp(obj[0]), y1 - y0
        assert 0.4 < size_cloud / size_obj < 2.5, (size_cloud, size_obj)   # about the object's size on screen
        # Off again: the pane and its nodes go; the three panes are back.
        page.set_checkbox(TOGGLE, False)
        wait(lambda: not [n for n in tab.client.scene._handle_from_node_name if n.startswith(f"/panes/{HOI_KEY}")],
             "the pane's nodes removed")
        page.wait_panes(3)
    finally:
        if page is not None:
            page.close()
        server.stop()
