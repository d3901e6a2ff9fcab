"""What a robotics researcher meets on opening articulated data (issue 13, Deliver 6): the panes chosen at the start
(``affviz.app.server.starting_panes``: the GT actionability map beside MAAL's; the 3D demo as before), the question
offered for a primitive ("Where would you pull up this …?"), the Parts folder holding the object at rest while its
labels are edited (the brush works on the points as stored), and a parts legend that fits its pane's cell."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from affviz.app.actions_panel import ActionsPanel
from affviz.app.ask_panel import default_question
from affviz.app.executor import TabExecutor
from affviz.app.parts_panel import PartsPanel
from affviz.app.server import DEFAULT_MODELS, starting_panes
from affviz.formats import open_dataset
from affviz.paths import DEMO_DATASET, STATIC
from tests.test_actions_panel import FakeTab, sample, server, settle, spy  # noqa: F401 — sample, server, spy: fixtures


def test_articulated_data_opens_on_maal_and_the_3d_demo_on_the_grounding_models():
    articulated = open_dataset(STATIC / "articulated")
    assert articulated.format == "partnet"
    opening = starting_panes(articulated, None)
    assert opening.models == () and opening.actionability == ("maal",)   # no grounding model, no difference pane
    assert starting_panes(articulated, []) == opening
    given = starting_panes(articulated, ["tests.plugin_models:height"])   # --model X: X answers, as before
    assert given.models == ("tests.plugin_models:height",) and given.actionability == ()
    demo = starting_panes(open_dataset(DEMO_DATASET), None)
    assert demo.models == DEFAULT_MODELS == ("default-text", "default-image") and demo.actionability == ()


@pytest.mark.parametrize("affordance, question", [
    ("pushing", "Where would you push this StorageFurniture?"),
    ("pulling", "Where would you pull this StorageFurniture?"),
    ("pulling-up", "Where would you pull up this StorageFurniture?"),
    ("pushing-left", "Where would you push left this StorageFurniture?"),
    ("grasp", "Where would you grasp this StorageFurniture?"),              # the 3D demo's: unchanged
    ("wrap_grasp", "Where would you wrap grasp this StorageFurniture?"),
])
def test_a_primitive_is_asked_as_a_verb(affordance, question):
    assert default_question(affordance, "StorageFurniture") == question


def test_the_actions_panel_opens_with_the_panes_it_is_given(server, sample):
    tab = FakeTab(server, sample)
    try:
        on = ActionsPanel(tab, panes_on=("maal",))
        off = ActionsPanel(tab)
        assert on.active_models() == ["maal"] and on.boxes["maal"].value is True
        assert off.active_models() == []
        for p in (on, off):
            p.folder.remove()
    finally:
        tab.executor.shutdown(wait=True)


class PartsTab:
    """PartsHost and nothing else."""

    __slots__ = ("client", "executor", "sample", "gt_node", "moves", "posed", "errors")

    def __init__(self, server, sample):
        self.client = SimpleNamespace(gui=server.gui, scene=server.scene)
        self.errors: list[BaseException] = []
        self.executor = TabExecutor("test-parts", self.errors.append)
        self.sample, self.gt_node = sample, "/panes/gt/object"
        self.moves: list[np.ndarray] = []
        self.posed = 0

    def guarded(self, fn):
        def run(*args):
            if args and getattr(args[0], "client", True) is None:
                return None
            return fn(*args)
        return run

    def notify(self, title, body, *, error=False):
        raise AssertionError(f"{title}: {body}")

    def redraw(self):
        pass

    def move_object(self, points, mesh_vertices):
        self.moves.append(np.asarray(points).copy())

    def to_shown(self, points):
        return np.asarray(points, np.float32)

    def object_posed(self):
        self.posed += 1


def test_editing_puts_the_object_back_at_rest_and_holds_the_sliders_there(server, sample):
    tab = PartsTab(server, sample)
    panel = PartsPanel(tab)
    try:
        panel.sample_shown()
        drawer = panel.sliders["joint_0"]
        drawer.value = 0.2                        # the visitor pulled the drawer out 20 cm
        panel.set_values({"joint_0": 0.2})
        assert not np.allclose(tab.moves[-1], sample.points)
        panel.hold_rest(True)                     # editing starts
        assert panel.joint_values()["joint_0"] == pytest.approx(0.0)
        np.testing.assert_allclose(tab.moves[-1], sample.points, atol=1e-6)   # back where the labels are stored
        assert all(h.disabled for h in panel.sliders.values())
        assert "at rest while editing labels" in panel.note.content
        panel.hold_rest(False)                    # editing stops: the sliders come back, the object stays at rest
        assert not any(h.disabled for h in panel.sliders.values())
        assert "a slider poses the object" in panel.note.content
        assert not tab.errors
    finally:
        tab.executor.shutdown(wait=True)
        panel.folder.remove()


def test_a_sample_shown_while_editing_gets_disabled_sliders(server, sample):
    tab = PartsTab(server, sample)
    panel = PartsPanel(tab)
    try:
        panel.hold_rest(True)                     # editing, before any articulated sample was shown
        panel.sample_shown()
        assert panel.sliders and all(h.disabled for h in panel.sliders.values())
        assert "at rest while editing labels" in panel.note.content
    finally:
        tab.executor.shutdown(wait=True)
        panel.folder.remove()


def test_a_long_parts_legend_shrinks_to_its_cell_and_a_short_one_keeps_its_size():
    """A legend is drawn LEGEND_PX·0.55 pixels high at zoom 1; one on a single line too wide for its cell (the parts
    of a many-part object, six panes on a small screen) is scaled down to the cell's width instead of running into
    the next pane or under the control panel."""
    from affviz.app.legends import legend_image
    from affviz.app.panes import Panes

    names = tuple((f"part number {k}", (40 * k, 90, 200)) for k in range(8))
    wide, short = legend_image("colors", names=names), legend_image("scores")
    place = {"legend_size": (0.1, 0.1), "legend_max_w": 1.0}
    w, h = Panes._image_size("legend", {"legend_src": wide}, place)
    assert w == pytest.approx(1.0) and h < 0.1 and w / h == pytest.approx(wide.shape[1] / wide.shape[0])
    w, h = Panes._image_size("legend", {"legend_src": short}, {**place, "legend_max_w": 2.0})   # a wide cell
    assert h == pytest.approx(0.1) and w == pytest.approx(0.1 * short.shape[1] / short.shape[0]) and w < 2.0


def test_editing_leaves_no_proposal_to_try(server, sample, spy):
    """Editing starts (the tab holds the object at rest): the glyphs, the table and Try it go."""
    tab = FakeTab(server, sample)
    panel = tab.panel = ActionsPanel(tab, panes_on=("maal",))
    try:
        panel.sample_shown()
        tab.executor.submit(panel.point_picked, 0)
        settle(tab)
        assert panel.proposals is not None and not panel.try_btn.disabled
        tab.executor.submit(panel.clear_proposals)
        settle(tab)
        assert panel.proposals is None and panel.try_btn.disabled and "Click a point" in panel.table.content
    finally:
        tab.executor.shutdown(wait=True)
        panel.folder.remove()
