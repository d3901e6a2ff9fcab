"""The "Edit labels" panel without a browser, driven through its door: a fake tab that offers exactly
:class:`affviz.app.edit_host.EditHost` (any other attribute is an AttributeError), a real viser server's GUI and
scene, and the tab's :class:`~affviz.app.executor.TabExecutor`. A save reaches the other tabs through one App method,
``App.broadcast_saved``; the panel's own widget assignments do not re-enter it; autosave is a timer on the executor
(no polling thread)."""
from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
import viser

import affviz
from affviz.app.edit_panel import EditPanel
from affviz.app.executor import TabExecutor
from tests.fixtures import laso as fx_laso


class _Camera:
    def on_update(self, callback):
        return callback


class _Storage:
    def __init__(self):
        self.items = {"affviz-author": "ana"}

    def get_item(self, key, timeout=None):
        return self.items.get(key)

    def set_item(self, key, value):
        self.items[key] = value


class FakeTab:
    """EditHost and nothing else (``__slots__``: reading anything the protocol lacks raises AttributeError)."""

    __slots__ = ("client", "dataset", "executor", "read_only", "peer", "sample", "affordance", "answers",
                 "threshold", "point_size", "gt_node", "photo", "calls", "errors")

    def __init__(self, server, ds, sample, affordance):
        self.client = SimpleNamespace(gui=server.gui, scene=server.scene, camera=_Camera(), local_storage=_Storage(),
                                      client_id=7)
        self.dataset, self.sample, self.affordance = ds, sample, affordance
        self.errors: list[BaseException] = []
        self.executor = TabExecutor("test-tab", self.errors.append)
        self.read_only, self.peer, self.answers = False, "127.0.0.1", {}
        self.photo = None   # a 3D sample
        self.threshold, self.point_size, self.gt_node = 0.5, 0.02, "/panes/gt/object"
        self.calls: list[tuple] = []

    def gt_pose(self):
        return np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])

    def colors_of(self, view):
        return np.full((len(view.values), 3), 128, np.uint8)

    def recolour_gt(self, colors):
        self.calls.append(("recolour_gt",))

    def redraw(self):
        self.calls.append(("redraw",))

    def notify(self, title, body, *, error=False):
        self.calls.append(("notify", title, body, error))

    def show_sample(self):
        self.calls.append(("show_sample",))

    def return_to(self, sample_id, affordance):
        self.calls.append(("return_to", sample_id, affordance))

    def reread_sample(self, sample_id):
        self.sample = self.dataset.sample(sample_id)

    def refresh_affordances(self):
        self.calls.append(("refresh_affordances",))

    def affordance_added(self, name):
        return True

    def broadcast_saved(self, sample_id, affordance, what):
        self.calls.append(("broadcast_saved", sample_id, affordance, what))

    def live_draft_keys(self):
        return set()

    def ground_now(self):
        self.calls.append(("ground_now",))

    def hold_rest_pose(self, editing):
        self.calls.append(("hold_rest_pose", editing))


@pytest.fixture
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


@pytest.fixture
def tab(tmp_path, server):
    fx_laso.make_laso(tmp_path / "laso")
    with affviz.open_dataset(tmp_path / "laso") as ds:
        s = ds[0]
        t = FakeTab(server, ds, s, sorted(s.labels)[0])
        yield t
        t.executor.shutdown(wait=True)


def settle(tab: FakeTab, panel: EditPanel) -> None:
    """Wait until the executor has run everything queued so far, the panel's redraw after it included."""
    done = threading.Event()
    tab.executor.on_idle(done.set)    # registered after the panel's: runs after its redraw
    for _ in range(3):                # (a job may queue another: settle until a pass queues nothing more)
        done.clear()
        tab.executor.submit(lambda: None)
        assert done.wait(30), "the tab's executor did not drain (a timeout for a hang, not a speed check)"


def test_the_panel_edits_and_saves_through_its_host_only(tab):
    panel = EditPanel(tab)
    settle(tab, panel)
    panel.run(panel.enable, redraw=False)
    settle(tab, panel)
    assert panel.enabled and panel.toggle.value is True and ("redraw",) in tab.calls
    assert not tab.errors and not [c for c in tab.calls if c[0] == "notify" and c[3]]

    n = tab.sample.num_points
    panel.run(lambda: panel.ctl.set_values(np.zeros(n, np.float32), "test"))
    settle(tab, panel)
    edited = panel.edited_gt()
    assert panel.ctl.dirty and edited is not None and not edited.any()

    tab.calls.clear()
    panel.run(panel.saving.save)
    settle(tab, panel)
    saved = [c for c in tab.calls if c[0] == "broadcast_saved"]
    assert len(saved) == 1 and saved[0][1:3] == (tab.sample.id, tab.affordance) and "version 1" in saved[0][3]
    assert ("refresh_affordances",) in tab.calls and not panel.ctl.dirty
    np.testing.assert_array_equal(tab.dataset.sample(tab.sample.id).labels[tab.affordance], np.zeros(n))
    panel.close()


def test_its_own_widget_assignments_do_not_re_enter_the_panel(tab):
    """viser calls a widget's callbacks for assignments made in Python too, with ``event.client`` None: the panel
    ignores those (no ``_quiet`` flag), so ticking the box from Python does not start editing."""
    panel = EditPanel(tab)
    settle(tab, panel)
    panel.toggle.value = True
    settle(tab, panel)
    assert not panel.enabled
    panel.run(panel.enable, redraw=False)
    settle(tab, panel)
    panel.run(panel.disable, redraw=False)   # assigns toggle.value = False: not a user's untick either
    settle(tab, panel)
    assert not panel.enabled and panel.toggle.value is False and not tab.errors
    panel.close()


def test_leaving_with_unsaved_edits_asks_and_stay_goes_back(tab):
    asked: list[tuple] = []

    class Asking(EditPanel):   # the modal's buttons, recorded instead of drawn
        def open_modal(self, title, text, buttons):
            asked.append((title, dict(buttons)))

    panel = Asking(tab)
    panel.run(panel.enable, redraw=False)
    settle(tab, panel)
    panel.run(lambda: panel.ctl.set_values(np.ones(tab.sample.num_points, np.float32), "test"))
    settle(tab, panel)
    assert not panel.intercept_leave(tab.sample.id, tab.affordance)     # the same channel: nothing to ask
    assert panel.intercept_leave("another-sample", tab.affordance)
    settle(tab, panel)
    ((title, buttons),) = asked
    assert title == "Unsaved edits" and set(buttons) == {"Save", "Discard", "Stay"}
    panel.run(buttons["Stay"])
    settle(tab, panel)
    assert ("return_to", tab.sample.id, tab.affordance) in tab.calls and panel.ctl.dirty
    panel.close()


def test_autosave_is_a_timer_on_the_tabs_executor(tab):
    panel = EditPanel(tab)
    panel.run(panel.enable, redraw=False)
    settle(tab, panel)
    panel.saving.autosave.value = 1   # (an int field: its step is 5)
    panel.run(panel.saving._rearm_autosave, redraw=False)
    panel.run(lambda: panel.ctl.set_values(np.ones(tab.sample.num_points, np.float32), "test"))
    settle(tab, panel)
    assert not [t for t in threading.enumerate() if "autosave" in t.name]
    deadline = time.monotonic() + 60   # generous: a timeout for a hang, not a speed check
    while panel.ctl.dirty and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not panel.ctl.dirty, "the autosave did not come"
    assert tab.dataset.label_version(tab.sample.id, tab.affordance) > 0
    panel.close()


def test_app_broadcast_saved_tells_every_other_tab_once(tmp_path):
    from affviz.app.server import App

    fx_laso.make_laso(tmp_path / "laso")
    app = App(affviz.open_dataset(tmp_path / "laso"), [])
    heard: dict[int, list] = {1: [], 2: [], 3: []}

    def tab(k, *, broken=False):
        def told(sid, aff, what):
            if broken:
                raise RuntimeError("a broken tab")
            heard[k].append((sid, aff, what))
        return SimpleNamespace(editor=SimpleNamespace(on_saved_elsewhere=told))

    app.tabs.update({1: tab(1), 2: tab(2, broken=True), 3: tab(3)})
    app._task_index = {"x": set()}
    app.broadcast_saved("s", "grasp", "ana saved version 2", source=app.tabs[1])
    assert heard == {1: [], 2: [], 3: [("s", "grasp", "ana saved version 2")]}
    assert app._task_index is None   # which samples are labelled for what is asked again


def test_editing_holds_the_object_at_rest_through_its_host(tab):
    """The brush works on the stored points (the object at rest): the panel tells its host when editing starts,
    before the first stroke, and when it stops (the Parts sliders are held at rest in between)."""
    panel = EditPanel(tab)
    settle(tab, panel)
    assert not [c for c in tab.calls if c[0] == "hold_rest_pose"]
    panel.run(panel.enable, redraw=False)
    settle(tab, panel)
    assert [c for c in tab.calls if c[0] == "hold_rest_pose"] == [("hold_rest_pose", True)]
    panel.run(panel.disable, redraw=False)
    settle(tab, panel)
    assert [c for c in tab.calls if c[0] == "hold_rest_pose"] == [("hold_rest_pose", True), ("hold_rest_pose", False)]
    panel.close()


def test_fill_by_colour_is_hidden_and_refused_for_a_3d_sample(tab):
    """A point cloud has no photo: the "Fill by colour" folder stays hidden, arming it is refused with a clear
    error, and the brush radius counts in object sizes (pixels only on an image)."""
    from affviz.core.errors import AffvizError

    panel = EditPanel(tab)
    settle(tab, panel)
    panel.run(panel.enable, redraw=False)
    settle(tab, panel)
    tools = panel.tools
    assert panel.enabled and tools.color_folder.visible is False
    assert tools.radius.label == "Radius (× object size)" and tools.brush_radius() == float(tools.radius.value)
    with pytest.raises(AffvizError, match="images only"):
        tools.arm_color()
    assert not tools.color_armed
    panel.close()
