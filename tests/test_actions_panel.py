"""The Actions folder without a browser (issue 13, Deliver 6), driven through its door: a fake tab offering exactly
:class:`affviz.app.actions_panel.ActionsHost` (``__slots__``), a real viser server's GUI and scene, the tab's
:class:`~affviz.app.executor.TabExecutor`, the cabinet of test_articulated_partnet.py and real SAPIEN.

A ticked model's pane is its map of the object *as the sliders pose it*; a click draws k gripper glyphs and lists
them; Try it plays the simulated motion frame by frame and leaves the object (the sliders) at the trial's end state;
a model without weights for the primitive, and SAPIEN failing mid-run, are said in the page and nothing stops."""
from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np
import pytest
import viser

from affviz.app.actions_panel import GLYPH, ActionsPanel, gripper_segments
from affviz.app.executor import TabExecutor
from affviz.app.posing import Articulation
from affviz.core.errors import AffvizError
from affviz.formats import partnet
from tests.test_articulated_partnet import DRAWER_HANDLE_POINT, write_cabinet

INTO_FRONT = (-1.0, 0.0, 0.0)   # the cabinet's front faces +x


class FakeTab:
    """ActionsHost and nothing else."""

    __slots__ = ("client", "executor", "sample", "affordance", "colormap", "articulation", "values", "moves",
                 "notes", "errors", "panel")

    def __init__(self, server, sample):
        self.client = SimpleNamespace(gui=server.gui, scene=server.scene)
        self.errors: list[BaseException] = []
        self.executor = TabExecutor("test-actions", self.errors.append)
        self.sample, self.affordance, self.colormap = sample, "pulling", "grey-red"
        self.articulation = Articulation(sample)
        self.values = {"joint_0": 0.0, "joint_1": 0.0}
        self.moves: list[np.ndarray] = []
        self.notes: list[tuple[str, str, bool]] = []
        self.panel: ActionsPanel | None = None

    def joint_values(self):
        return dict(self.values)

    def set_joint_values(self, values):
        self.values.update(values)
        assert self.panel is not None
        self.panel.pose_changed()   # as the tab does: the Parts folder poses, the maps follow

    def move_object(self, points, mesh_vertices):
        self.moves.append(np.asarray(points).copy())

    def to_shown(self, points):
        return (np.asarray(points, np.float64) / 0.5).astype(np.float32)

    def pane_node(self, key):
        return f"/panes/{key}/object"

    def guarded(self, fn):
        def run(*args):
            if args and getattr(args[0], "client", True) is None:
                return None   # a programmatic assignment (viser 1.1 calls back with client None)
            return fn(*args)
        return run

    def notify(self, title, body, *, error=False):
        self.notes.append((title, body, error))

    def redraw(self):
        pass


class SpyModel:
    """Records the points it is given; its map is x, its proposals all approach along -x (the drawer's front)."""

    name = "spy"

    def __init__(self):
        self.seen: list[np.ndarray] = []

    def actionability(self, points, *, seed=0):
        self.seen.append(np.asarray(points).copy())
        x = np.asarray(points, np.float64)[:, 0]
        return ((x - x.min()) / (np.ptp(x) or 1.0)).astype(np.float32)

    def proposals(self, points, at, k=10, *, seed=0):
        d = np.tile(INTO_FRONT, (k, 1))
        u = np.tile((0.0, 0.0, 1.0), (k, 1))
        return d, u, np.linspace(0.9, 0.1, k)


@pytest.fixture(scope="module")
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    root = tmp_path_factory.mktemp("actions") / "ds"
    write_cabinet(root / "40417")
    return partnet.open(root, num_points=3000).read_sample("40417")


@pytest.fixture
def tab(server, sample):
    t = FakeTab(server, sample)
    t.panel = ActionsPanel(t)
    yield t
    t.executor.shutdown(wait=True)
    t.panel.folder.remove()


@pytest.fixture
def spy(monkeypatch):
    model = SpyModel()
    monkeypatch.setattr("affviz.articulated.evaluation.open_actionability_model", lambda name, primitive: model)
    return model


def settle(tab: FakeTab) -> None:
    for _ in range(4):   # a job may queue another
        done = threading.Event()
        tab.executor.submit(done.set)
        assert done.wait(60), "the tab's executor did not drain (a hang guard, not a speed check)"


def test_a_ticked_model_gets_a_pane_of_the_object_as_the_sliders_pose_it(tab, spy, sample):
    panel = tab.panel
    tab.values["joint_0"] = 0.2                      # the drawer pulled out 20 cm
    panel.boxes["maal"].value = True
    panel.sample_shown()
    settle(tab)
    gt = sample.labels.get("pulling")
    views = panel.views(gt, sample.num_points)
    assert [v.title for v in views] == ["MAAL · pulling"]
    posed = tab.articulation.points({"joint_0": 0.2})
    assert np.array_equal(spy.seen[-1], posed) and not np.allclose(posed, sample.points)   # metres, posed
    assert np.allclose(views[0].values, spy.actionability(posed))
    assert panel.point_rows(0, gt)[0].startswith("| MAAL · pulling | ")
    assert panel.folder.visible


def test_a_click_draws_k_gripper_glyphs_and_lists_them_best_first(tab, spy, sample):
    panel = tab.panel
    panel.k.value = 6
    panel.sample_shown()
    i = int(np.argmin(((sample.points - DRAWER_HANDLE_POINT) ** 2).sum(1)))
    tab.executor.submit(panel.point_picked, i)
    settle(tab)
    rows = [r for r in panel.table.content.splitlines() if r.startswith("| ") and r[2].isdigit()]
    assert len(rows) == 6 and rows[0].startswith("| 1 | 0.900 | (-1.00, +0.00, +0.00)")
    lines = [h for h in panel._glyphs if isinstance(h, viser.LineSegmentsHandle)]
    assert len(lines) == 6 and not panel.try_btn.disabled
    # a glyph: finger tips either side of the point along up, palm and stem behind it (against the approach)
    tip = tab.to_shown(sample.points[i][None])[0]
    seg = gripper_segments(tip, INTO_FRONT, (0, 0, 1))
    assert np.allclose(seg[0, 1], tip + (0, 0, 0.22 * GLYPH), atol=1e-5)
    assert np.allclose(seg[1, 1], tip - (0, 0, 0.22 * GLYPH), atol=1e-5)
    assert np.allclose(seg[3, 1], tip + (GLYPH, 0, 0), atol=1e-5)      # the stem's end, GLYPH behind the tips


def test_try_it_plays_the_pull_and_leaves_the_drawer_out(tab, spy, sample):
    panel = tab.panel
    panel.sample_shown()
    i = int(np.argmin(((sample.points - DRAWER_HANDLE_POINT) ** 2).sum(1)))
    tab.executor.submit(panel.point_picked, i)
    settle(tab)
    panel.try_it()
    settle(tab)
    assert not tab.errors
    drawer = sample.meta["point_links"] == "link_0"
    xs = [float(m[drawer, 0].mean()) for m in tab.moves]
    assert len(tab.moves) > 20                                    # frame by frame, not one jump
    assert xs[-1] - xs[0] > 0.03 and all(b >= a - 1e-3 for a, b in zip(xs, xs[1:]))   # out, steadily
    assert tab.values["joint_0"] == pytest.approx(xs[-1] - xs[0], abs=2e-3)          # the sliders at the end state
    assert panel.last_outcome.startswith("succeeded: the drawer moved")
    assert "succeeded" in panel.status.content and tab.notes[-1][0] == "Try it"


def test_a_model_without_weights_for_the_primitive_is_named_in_the_page(tab, sample):
    panel = tab.panel
    tab.affordance = "pulling-up"                    # the primitive follows it; no bundled MAAL weights for it
    panel.boxes["maal"].value = True
    panel.sample_shown()
    settle(tab)
    assert not tab.errors
    (view,) = panel.views(None, sample.num_points)
    assert view.title == "MAAL · pulling-up" and "no bundled maal weights for pulling-up" in view.caption
    assert any(err and "maal" in body for _, body, err in tab.notes)


def test_sapien_failing_mid_run_is_said_and_the_tab_goes_on(tab, spy, sample, monkeypatch):
    from affviz.articulated.sim import ArticulationSim

    def boom(self, *a, **kw):
        raise AffvizError("SAPIEN failed at step 12: PxScene lost", entry="40417")

    monkeypatch.setattr(ArticulationSim, "interact_traced", boom)
    panel = tab.panel
    panel.sample_shown()
    tab.executor.submit(panel.point_picked, 0)
    settle(tab)
    panel.try_it()
    settle(tab)
    assert not tab.errors and not tab.moves
    assert "The simulation failed" in panel.status.content and "step 12" in panel.status.content
    assert tab.notes[-1][2] and not panel.try_btn.disabled


def test_another_sample_or_primitive_clears_the_glyphs_and_the_maps(tab, spy, sample):
    panel = tab.panel
    panel.boxes["random-actions"].value = True
    panel.sample_shown()
    tab.executor.submit(panel.point_picked, 0)
    settle(tab)
    assert panel._glyphs and panel.maps and not panel.try_btn.disabled
    tab.affordance = "pushing"                      # the Affordance list on another primitive: shown anew
    panel.sample_shown()
    assert not panel._glyphs and panel.proposals is None and panel.try_btn.disabled
    assert panel.primitive.value == "pushing" and "random-actions" not in panel.maps
    settle(tab)
    assert [v.title for v in panel.views(None, sample.num_points)] == ["random actions · pushing"]
