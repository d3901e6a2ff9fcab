"""Ask → "Show the 3D interaction" against a real App and viser server, driven by a websocket client.

The dataset is the PIAD fixture with real depth files (:func:`affviz.models.lifting.write_depth`) beside all but one
of its interaction images: a sloping backdrop with a box standing in front of it, over a colour gradient. The model
is :class:`CentreAnchors` (``tests.test_hoi_view:centre``): it lifts the image with :func:`~affviz.models.lifting.lift`
and selects as anchors the points nearest the cloud's centre — the ``interaction`` contract honestly, no network.
The tests check where the pane goes (beside the object, not over it, at its size), what it draws (cloud, anchors),
that toggling again and coming back to an image lift nothing again, that the scene keeps no stale node after an
image or sample switch or the toggle off, and what an image without depth shows.
"""
from __future__ import annotations

import time

import numpy as np
import pytest
from PIL import Image

import affviz
from affviz.app.hoi_view import HOI_KEY, LIFTING, TOGGLE, camera_to_world, place_cloud, prepare
from affviz.core.errors import AffvizError
from affviz.models.lifting import DepthMap, depth_path, lift, pinhole, write_depth
from tests.fixtures import piad as fx_piad
from tests.fixtures.security import RawClient
from tests.hang import HANG_S

ANCHORS = 24
W, H = 48, 36


class CentreAnchors:
    """An image model that shows the interaction it reads: the image lifted with the depth stored beside it, and as
    anchors the ``ANCHORS`` points nearest the cloud's centre. Its answer is a height ramp (not under test here)."""

    name = "centre-anchors"
    inputs = frozenset({"image"})

    def predict(self, points, *, text=None, image=None, boxes=None, knowledge=None, seed=0):
        z = np.asarray(points, dtype=np.float64)[:, 1]
        return ((z - z.min()) / (np.ptp(z) + 1e-12)).astype(np.float32)

    def interaction(self, *, image, image_path=None, seed=0):
        cloud = lift(image, image_path=image_path, max_points=2048, seed=seed)
        d = np.linalg.norm(cloud[:, :3] - cloud[:, :3].mean(axis=0), axis=1)
        return cloud, np.argsort(d)[:ANCHORS]


def centre(**kwargs):
    return CentreAnchors()


def scene_depth() -> np.ndarray:
    """(H, W) z-depth: a backdrop sloping from 3 to 4 down the image, a box at depth 2 in the middle."""
    rows = np.linspace(3.0, 4.0, H)[:, None] * np.ones((1, W))
    rows[10:26, 16:32] = 2.0
    return rows.astype(np.float32)


def gradient() -> Image.Image:
    u, v = np.meshgrid(np.linspace(0, 1, W), np.linspace(0, 1, H))
    rgb = np.stack([u, v, 1 - u], axis=-1)
    return Image.fromarray(np.rint(rgb * 255).astype(np.uint8))


@pytest.fixture(scope="module")
def piad(tmp_path_factory):
    """The PIAD fixture, its images a gradient with depth beside each but the last listed."""
    fx = fx_piad.build_piad(tmp_path_factory.mktemp("hoi") / "piad")
    images = [p for split in fx.images.values() for p in split]
    for path in images:
        gradient().save(path, format="JPEG", quality=95)
    for path in images[:-1]:
        write_depth(depth_path(path), DepthMap(scene_depth(), pinhole(W, H), np.eye(4)))
    return fx.root, images[-1]


def until(pred, client: RawClient, what: str):
    """Wait (pumping the client's messages) until ``pred()`` is truthy; a hang guard, not a speed check."""
    deadline = time.monotonic() + HANG_S
    while not (got := pred()):
        assert time.monotonic() < deadline, f"never: {what}"
        client.pump(0.05)
    return got


class Page:
    def __init__(self, root, models):
        from affviz.app.server import App, start_server

        self.app = App(affviz.open_dataset(root), models)
        assert self.app.wait_for_models(HANG_S)
        self.server, tabs = start_server(self.app, port=0)
        self.client = RawClient(self.server.get_port())
        self.client.send_camera()
        self.tab = until(lambda: next(iter(tabs.values()), None), self.client, "the tab")
        until(lambda: self.tab.sample is not None and self.tab.ask.image is not None, self.client, "a sample")
        self.hoi = self.tab.hoi

    def close(self):
        self.tab.executor.submit(lambda: None).result(HANG_S)   # a lifting or redraw in flight ends first
        self.client.close()
        self.server.stop()

    def set(self, kind: str, label: str, value) -> None:
        self.client.set_value(self.client.widget(kind, label), value)

    def toggle(self, on: bool) -> None:
        self.set("GuiCheckboxMessage", TOGGLE, on)
        until(lambda: self.hoi.toggle.value == on, self.client, f"the toggle {on}")

    def drawn(self, *, anchors: bool = True):
        """Wait until the pane has its clouds (and anchors); returns the nodes."""
        return until(lambda: (n := self.hoi.nodes) and ("anchors" in n) == anchors and n, self.client,
                     "the 3D interaction drawn")

    def hoi_nodes(self) -> list[str]:
        """Every scene node of the 3D interaction's pane now (the server's own record)."""
        return sorted(n for n in self.tab.client.scene._handle_from_node_name if n.startswith(f"/panes/{HOI_KEY}"))

    def pick_image(self, index: int) -> None:
        option = self.tab.ask.images.options[index]
        self.set("GuiDropdownMessage", "Interaction image", option)
        until(lambda: self.tab.ask.images.value == option, self.client, "the image picked")


@pytest.fixture
def page(piad):
    p = Page(piad[0], ["tests.test_hoi_view:centre"])
    yield p
    p.close()


def world_points(tab, key: str, points: np.ndarray) -> np.ndarray:
    import viser.transforms as tf

    pos, wxyz = tab.panes.object_pose(key)
    return points @ tf.SO3(np.asarray(wxyz, np.float64)).as_matrix().T + pos


# --- placement, without a server ---------------------------------------------------------------------------
@pytest.mark.parametrize("up, front", [((0, 0, 1), (0, -1, 0)), ((0, 1, 0), (0, 0, 1)), ((1, 0, 0), (0, -1, 0))])
def test_camera_to_world_stands_the_photo_up_and_faces_the_default_view(up, front):
    R = camera_to_world(np.array(up, float), np.array(front, float))
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)   # a rotation
    assert np.allclose(R @ [0, -1, 0], up)        # image up → the dataset's up
    assert np.allclose(R @ [0, 0, -1], front)     # towards the camera → the objects' front (the default view)


def test_a_cloud_is_centred_and_scaled_to_the_unit_sphere():
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(500, 3)) * [3.0, 1.0, 0.2] + [10.0, -4.0, 7.0]
    for camera_frame in (False, True):
        p = place_cloud(xyz, up=np.array([0, 0, 1.0]), front=np.array([0, -1.0, 0]), camera_frame=camera_frame)
        r = np.linalg.norm(p, axis=1)
        assert p.dtype == np.float32 and r.max() == pytest.approx(1.0, abs=1e-5)
        assert np.linalg.norm(p.mean(axis=0)) < 0.5 and r.max() > 0.99
    kept = place_cloud(xyz, up=np.array([0, 0, 1.0]), front=np.array([0, -1.0, 0]), camera_frame=False)
    assert np.argmax(np.ptp(kept, axis=0)) == 0   # not turned: the long axis stays x


@pytest.mark.parametrize("cloud, anchors, says", [
    (np.zeros((5, 3)), None, "not (N, 6)"),
    (np.zeros((0, 6)), None, "not (N, 6)"),
    (np.full((5, 6), np.nan), None, "NaN"),
    (np.hstack([np.zeros((5, 3)), np.full((5, 3), 255.0)]), None, "not in [0, 1]"),
    (np.zeros((5, 6)), np.array([0, 5]), "outside the cloud's 5 points"),
    (np.zeros((5, 6)), np.array([[0, 1]]), "not (M,) integers"),
    (np.zeros((5, 6)), np.array([0.5]), "not (M,) integers"),
])
def test_prepare_refuses_what_breaks_the_contract_naming_the_model(cloud, anchors, says):
    with pytest.raises(AffvizError, match="model 'x'") as e:
        prepare(cloud, anchors, who="model 'x'", up=np.array([0, 0, 1.0]), front=np.array([0, -1.0, 0]))
    assert says in str(e.value)


def test_prepare_keeps_colours_and_anchor_indices():
    cloud = np.hstack([np.random.default_rng(1).normal(size=(6, 3)), np.linspace(0, 1, 18).reshape(6, 3)])
    got = prepare(cloud, np.array([4, 1]), who="m", up=np.array([0, 0, 1.0]), front=np.array([0, -1.0, 0]),
                  model="m")
    assert got.colors.dtype == np.uint8 and got.colors[-1, -1] == 255 and got.colors[0, 0] == 0
    assert got.anchors.tolist() == [4, 1] and got.model == "m" and got.points.shape == (6, 3)


# --- in the page ---------------------------------------------------------------------------------------------
def test_the_pane_is_beside_the_object_at_its_size_with_the_models_anchors(page):
    tab, hoi = page.tab, page.hoi
    assert hoi.toggle.visible and not hoi.toggle.value and not page.hoi_nodes()   # offered, off, nothing drawn
    page.toggle(True)
    nodes = page.drawn()
    assert tab.panes.order[:2] == ["gt", HOI_KEY]   # right after the ground truth
    assert set(page.hoi_nodes()) >= {f"/panes/{HOI_KEY}/object/cloud", f"/panes/{HOI_KEY}/object/anchors"}
    got = hoi.cached(hoi._key()[0])
    assert got.model == "centre-anchors" and len(got.anchors) == ANCHORS
    assert len(nodes["anchors"].points) == ANCHORS and (nodes["anchors"].colors == [255, 0, 255]).all()
    assert nodes["anchors"].point_size > 2 * nodes["cloud"].point_size
    # The cloud's colours are the image's (a gradient: many colours, none magenta-only).
    assert len(np.unique(nodes["cloud"].colors, axis=0)) > 50
    caption = tab.panes._views[HOI_KEY].caption
    assert "centre-anchors" in caption and f"{ANCHORS} of" in caption
    assert "centre" in hoi.status.content and hoi.status.visible
    # Placement in the world: the cloud's box is beside the object's, not over it, and about as large.
    obj = world_points(tab, "gt", tab.to_shown(tab.sample.points))
    cloud = world_points(tab, HOI_KEY, np.asarray(nodes["cloud"].points, np.float64))
    lo1, hi1, lo2, hi2 = obj.min(0), obj.max(0), cloud.min(0), cloud.max(0)
    assert (hi1 < lo2).any() or (hi2 < lo1).any(), "the boxes intersect"
    size1, size2 = np.linalg.norm(hi1 - lo1), np.linalg.norm(hi2 - lo2)
    assert 0.5 < size2 / size1 < 2.0
    # A click on the cloud reads no object point (the pane has none).
    hit = tab.panes.pick(cloud.mean(0) - [0, 0, 50.0], [0, 0, 1.0], tolerance=0.5)
    assert hit is None or hit[0] != HOI_KEY


def test_toggling_again_is_cached_and_off_leaves_no_node(page):
    hoi = page.hoi
    page.toggle(True)
    page.drawn()
    runs, names = hoi.computed, page.hoi_nodes()
    page.toggle(False)
    until(lambda: not page.hoi_nodes() and not hoi.nodes, page.client, "the pane gone")
    assert HOI_KEY not in page.tab.panes.order and not hoi.status.visible
    page.toggle(True)
    page.drawn()
    assert hoi.computed == runs and page.hoi_nodes() == names   # from the cache; the same nodes, no more


def test_image_and_sample_switches_replace_the_clouds_without_leaking_nodes(page):
    tab, hoi = page.tab, page.hoi
    page.toggle(True)
    first = page.drawn()["cloud"]
    names, runs = page.hoi_nodes(), hoi.computed
    with_depth = [i for i, info in enumerate(tab.ask._image_list) if depth_path(info.path).is_file()]
    other = next(i for i in with_depth if tab.ask._image_list[i].path != tab.ask.image_info.path)
    page.pick_image(other)
    until(lambda: "cloud" in hoi.nodes and hoi.nodes["cloud"] is not first, page.client, "the new image's cloud")
    assert hoi.computed == runs + 1 and page.hoi_nodes() == names
    page.pick_image(0)   # back: from the cache
    until(lambda: "cloud" in hoi.nodes and hoi._drawn is not None, page.client, "the first image again")
    assert hoi.computed == runs + 1 and page.hoi_nodes() == names
    before = tab.sample.id
    page.client.click(page.client.widget("GuiButtonMessage", "Next sample"))
    until(lambda: tab.sample.id != before, page.client, "the next sample")

    def settled():   # the pane shows the new sample's first image, lifted (or failed: its image has no depth)
        want = hoi._key()
        if want is None:
            return not page.hoi_nodes()
        got = hoi.cached(want[0])
        return got is not None and hoi._shown is not None and hoi._shown == (want[0], got)

    until(settled, page.client, "the pane follows the sample")
    want = hoi._key()
    if want is not None and not isinstance(hoi.cached(want[0]), str):
        assert page.hoi_nodes() == names and hoi._drawn == want[0]
    else:   # no pane, or one saying why: no cloud left of the other sample's image
        assert not [n for n in page.hoi_nodes() if n.endswith(("/cloud", "/anchors"))]


def test_without_a_model_offering_it_the_cloud_is_lifted_alone(piad):
    p = Page(piad[0], ["tests.plugin_models:colour"])
    try:
        p.toggle(True)
        nodes = p.drawn(anchors=False)
        assert set(nodes) == {"cloud"} and len(nodes["cloud"].points) > 100
        assert "no ticked model selects anchors" in p.tab.panes._views[HOI_KEY].caption
    finally:
        p.close()


def test_an_image_without_depth_says_why_in_the_page_and_the_server_keeps_serving(page, piad):
    tab, hoi = page.tab, page.hoi
    no_depth = piad[1]
    page.toggle(True)
    page.drawn()
    for s in tab.ids:   # the sample whose images include the one without depth
        if any(i.path == no_depth for i in tab.app.images_for(tab.ds.sample(s), tab.aff.value)):
            break
    else:
        pytest.skip("no sample lists the image without depth")
    if tab.sample.id != s:
        tab.executor.submit(lambda: (setattr(tab, "index", tab.ids.index(s)), tab._go())).result(HANG_S)
    index = next(i for i, info in enumerate(tab.ask._image_list) if info.path == no_depth)
    page.pick_image(index)
    # the line under the toggle is set as the pane's views are made, the pane's caption when they are drawn
    until(lambda: hoi.status.content.startswith("⚠") and tab.panes._views[HOI_KEY].caption.startswith("⚠"),
          page.client, "the failure said")
    assert "cannot lift" in hoi.status.content and "depth" in hoi.status.content
    assert not hoi.nodes and not [n for n in page.hoi_nodes() if n.endswith(("cloud", "anchors"))]
    assert LIFTING not in hoi.status.content
    until(lambda: any(t == "Cannot show the 3D interaction" for t, _ in page.client.notifications()), page.client,
          "the message")
    # still serving: another image with depth draws again
    page.pick_image(next(i for i, info in enumerate(tab.ask._image_list) if depth_path(info.path).is_file()))
    page.drawn()
