"""The Highlighter folder against a real App and viser server, driven by a websocket client that clicks its buttons.

The model is the real :class:`~affviz.models.highlighter.HighlighterModel` (renderer, field, Adam) with a toy
scorer (:func:`toy`: rewards the highlight colour, no CLIP) that can hold a run at a chosen step (:data:`GATE`),
so "mid-run" is a state the test waits for, not a moment it hopes to catch; and once with the random-weight CLIP
(``tests.highlighter_plugins:quick``). A run advances and recolours its pane through the tab's redraw, Stop keeps the
current result, a sample switch stops the run, a second tab's run waits for the first, Save as prediction writes
what :class:`~affviz.models.predictions.PredictionFolder` reads back, a read-only server refuses to save.
"""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import affviz
from affviz.models.highlighter import HighlightConfig, HighlighterModel
from tests.fixtures import laso as fx_laso
from tests.fixtures.security import RawClient
from tests.hang import HANG_S

pytestmark = pytest.mark.usefixtures("one_torch_thread")


class Gate:
    """Holds the toy scorer's ``hold_at``-th call (a step) until ``release`` is set."""

    def __init__(self) -> None:
        self.calls = 0
        self.hold_at: int | None = None
        self.reached = threading.Event()
        self.release = threading.Event()

    def passed(self) -> None:
        self.calls += 1
        if self.hold_at is not None and self.calls == self.hold_at:
            self.reached.set()
            assert self.release.wait(HANG_S), "the test never released the run"


GATE = Gate()


def toy(checkpoint=None, **options):
    """The highlighter on a toy scorer (the mean green of the renders: the highlight colour's), small and fast."""
    cfg = HighlightConfig(**{"steps": 8, "size": 24, "views": 1, "augs": 0, "report_every": 1, "depth": 1,
                             "width": 16, "features": 8, **options})

    def scorer_for(prompt: str):
        def score(images):
            GATE.passed()
            return images[:, 1].mean()
        return score

    return HighlighterModel(scorer_for, cfg)


def until(pred, client: RawClient, what: str):
    """Wait (pumping the client's messages) until ``pred()`` is truthy; a hang guard, not a speed check."""
    deadline = time.monotonic() + HANG_S
    while not (got := pred()):
        assert time.monotonic() < deadline, f"never: {what}"
        client.pump(0.05)
    return got


class Page:
    def __init__(self, app, server, client, tab):
        self.app, self.server, self.client, self.tab = app, server, client, tab
        self.panel = tab.highlighter

    def click(self, label: str) -> None:
        self.client.click(self.client.widget("GuiButtonMessage", label))

    def finished(self):
        return until(lambda: self.panel.run is not None and self.panel.run.finished and self.panel.run,
                     self.client, "the run ended")


def open_page(app, *, port: int = 0):
    from affviz.app.server import start_server

    assert app.wait_for_models(HANG_S)
    server, tabs = start_server(app, port=port)
    client = RawClient(server.get_port())
    client.send_camera()
    tab = until(lambda: next(iter(tabs.values()), None), client, "the tab")
    until(lambda: tab.sample is not None and tab.highlighter.folder.visible, client, "the Highlighter folder")
    return Page(app, server, client, tab)


@pytest.fixture
def laso(tmp_path):
    fx_laso.make_laso(tmp_path / "laso", shapes_per_split={"test": 2}, classes=("mug",), num_points=256)
    return tmp_path / "laso"


@pytest.fixture
def gate():
    global GATE
    GATE = Gate()
    yield GATE
    GATE.release.set()


@pytest.fixture
def page(laso, gate):
    from affviz.app.server import App

    app = App(affviz.open_dataset(laso), ["tests.test_highlight_panel:toy"])
    p = open_page(app)
    yield p
    gate.release.set()
    p.client.close()
    p.server.stop()


def pane_colors(page: Page, name: str) -> np.ndarray:
    from affviz.app.panes import pane_key

    return np.array(page.tab.panes.pane_handles(pane_key(name))["points"].colors, copy=True)


def test_a_run_advances_recolours_its_pane_and_ends_done(page, gate):
    from affviz.app.ask_panel import PRESS_HIGHLIGHT

    tab, panel = page.tab, page.panel
    name = panel.slot().name
    assert tab.ask.reasons.get(name) == PRESS_HIGHLIGHT and name not in tab.ask.answers   # grounding skips it
    assert int(panel.steps.value) == 8 and panel.stop_btn.disabled   # the model's parameters; nothing to stop
    gate.hold_at = 4
    page.click("Highlight")
    assert gate.reached.wait(HANG_S)
    assert tab.executor.submit(lambda: "free").result(HANG_S) == "free"   # the run is not on the tab's executor
    until(lambda: panel.status.content.startswith("step 3/8"), page.client, "step 3 in the status")
    assert " · loss −" in panel.status.content and " · CLIP " in panel.status.content
    assert panel.bar.value == pytest.approx(37.5) and not panel.stop_btn.disabled and panel.save_btn.disabled
    mid = tab.ask.answers[name]
    assert mid.query == panel.run.prompt and mid.values.shape == (tab.sample.num_points,)
    mid_values, mid_colors = mid.values.copy(), pane_colors(page, name)
    gate.release.set()
    run = page.finished()
    until(lambda: panel.status.content.startswith("done"), page.client, "done")
    assert run.result.steps_done == 8 and not run.result.stopped and panel.bar.value == 100.0
    final = tab.ask.answers[name]
    np.testing.assert_array_equal(final.values, run.result.probabilities)
    assert np.abs(final.values - mid_values).max() > 0   # it optimised on after step 3 …
    assert (pane_colors(page, name) != mid_colors).any()  # … and the pane was redrawn with it
    assert panel.stop_btn.disabled and not panel.save_btn.disabled
    # An ordinary answer: the metrics table scores it and Edit → Prediction offers it.
    assert f"| {name} |" in tab.ask.metrics_md(tab.gt())
    assert name in tab.editor.tools.pred_from.options
    # Edit → Start from prediction takes it as the start of an edit.
    c = page.client
    c.set_value(c.widget("GuiCheckboxMessage", "Edit labels"), True)
    until(lambda: tab.editor.ctl.active, c, "editing on")
    c.set_value(c.widget("GuiDropdownMessage", "Prediction"), name)
    until(lambda: tab.editor.tools.pred_from.value == name, c, "the prediction picked")
    page.click("Start from prediction")
    until(lambda: np.array_equal(tab.editor.ctl.values, final.values), c, "the labels became the answer")


def test_stop_keeps_the_current_result(page, gate):
    panel = page.panel
    panel.steps.value = 50
    gate.hold_at = 3
    page.click("Highlight")
    assert gate.reached.wait(HANG_S)
    until(lambda: not panel.stop_btn.disabled, page.client, "Stop enabled")
    page.click("Stop")
    until(lambda: panel.run.stop.is_set(), page.client, "the stop reached the run")
    gate.release.set()
    run = page.finished()
    until(lambda: panel.status.content.startswith("stopped at step 3"), page.client, "stopped in the status")
    assert run.result.stopped and run.result.steps_done == 3 < 50
    np.testing.assert_array_equal(page.tab.ask.answers[run.model].values, run.result.probabilities)
    assert not panel.save_btn.disabled   # a stopped result can be saved


def test_a_sample_switch_stops_the_run_and_drops_it(page, gate):
    from affviz.app.ask_panel import PRESS_HIGHLIGHT

    tab, panel = page.tab, page.panel
    first = tab.sample
    panel.steps.value = 50
    gate.hold_at = 3
    page.click("Highlight")
    assert gate.reached.wait(HANG_S)
    run = panel.run
    page.click("Next sample")
    until(lambda: panel.run is not run, page.client, "the next sample shown")
    assert run.stop.is_set() and panel.run is None and tab.sample.id != first.id
    gate.release.set()
    until(lambda: run.finished, page.client, "the old run ended")
    assert run.result.stopped and run.result.steps_done == 3
    tab.executor.submit(lambda: None).result(HANG_S)   # its last post, if any, has run
    assert run.model not in tab.ask.answers and tab.ask.reasons.get(run.model) == PRESS_HIGHLIGHT
    assert panel.status.content == "" and panel.stop_btn.disabled and panel.save_btn.disabled


def test_a_second_tab_waits_for_the_first_tabs_run(page, gate):
    gate.hold_at = 3
    page.click("Highlight")
    assert gate.reached.wait(HANG_S)
    other = RawClient(page.server.get_port())
    try:
        other.send_camera()
        tab2 = until(lambda: next((t for t in page.app.tabs.values() if t is not page.tab
                                   and t.sample is not None and t.highlighter.folder.visible), None),
                     other, "the second tab")
        other.click(other.widget("GuiButtonMessage", "Highlight"))
        until(lambda: tab2.highlighter.status.content == "waiting for another tab's run …", other, "waiting")
        gate.release.set()
        run = page.finished()
        assert run.result.steps_done == 8
        until(lambda: tab2.highlighter.run is not None and tab2.highlighter.run.finished, other, "the second run")
        assert tab2.highlighter.run.result.steps_done == 8
        until(lambda: tab2.highlighter.status.content.startswith("done"), other, "done in the second tab")
    finally:
        other.close()


def test_a_read_only_server_refuses_to_save(laso, gate):
    from affviz.app.highlight_panel import prediction_folder
    from affviz.app.server import App

    app = App(affviz.open_dataset(laso), ["tests.test_highlight_panel:toy"], read_only=True)
    page = open_page(app)
    try:
        page.panel.steps.value = 2
        page.click("Highlight")
        page.finished()
        until(lambda: not page.panel.save_btn.disabled, page.client, "Save enabled")
        page.click("Save as prediction")
        until(lambda: any("read-only" in body for _, body in page.client.notifications()), page.client,
              "the refusal")
        assert not prediction_folder(laso, page.panel.run.model).exists()
    finally:
        page.client.close()
        page.server.stop()


def test_save_as_prediction_with_a_random_clip_writes_what_the_prediction_folder_reads(laso, tmp_path, clip_folder,
                                                                                      monkeypatch):
    import json

    from affviz.app.highlight_panel import prediction_folder
    from affviz.app.server import App
    from affviz.models.predictions import MANIFEST, PredictionFolder

    monkeypatch.setenv("AFFVIZ_CLIP", str(clip_folder))
    app = App(affviz.open_dataset(laso), ["tests.highlighter_plugins:quick"])
    page = open_page(app)
    try:
        panel, tab = page.panel, page.tab
        panel.seed.value = 3
        page.click("Highlight")
        run = page.finished()
        assert run.error is None and run.result.steps_done == 6 and run.task_id is not None
        until(lambda: panel.status.content.startswith("done"), page.client, "done")
        page.click("Save as prediction")
        until(lambda: any(t == "Saved as prediction" for t, _ in page.client.notifications()), page.client,
              "the save")
        folder = prediction_folder(laso, run.model)
        assert folder == laso / ".affviz" / "predictions" / "highlighter"
        saved = PredictionFolder(folder).load(run.task_id, tab.sample.num_points)
        np.testing.assert_array_equal(saved, tab.ask.answers[run.model].values)
        manifest = json.loads((folder / MANIFEST).read_text())
        entry = manifest["entries"][run.task_id]
        assert entry["prompt"] == run.prompt and entry["seed"] == 3 and entry["steps_done"] == 6
        assert entry["config"]["steps"] == 6 and manifest["seeds"] == [3] and PredictionFolder(folder).seeds == (3,)
    finally:
        page.client.close()
        page.server.stop()


def test_a_typed_question_is_the_prompt_but_not_a_dataset_task_to_save(page, gate):
    from affviz.app.highlight_panel import prediction_folder

    tab, panel = page.tab, page.panel
    panel.strategy.value = "question"
    tab.ask.question.value = ""
    page.click("Highlight")   # an empty question: said, nothing runs
    until(lambda: any("empty" in body for _, body in page.client.notifications()), page.client, "the refusal")
    assert panel.run is None
    tab.ask.question.value = "where  is the handle?"
    panel.steps.value = 2
    page.click("Highlight")
    run = page.finished()
    assert run.prompt == "where is the handle?" and run.task_id is None and run.result.steps_done == 2
    until(lambda: not panel.save_btn.disabled, page.client, "Save enabled")   # (after the answer is put)
    assert tab.ask.answers[run.model].query == "where is the handle?"
    page.click("Save as prediction")
    until(lambda: any("not a dataset task" in body for _, body in page.client.notifications()), page.client,
          "the refusal to save")
    assert not prediction_folder(page.app.dataset.root, run.model).exists()


def test_the_folder_is_hidden_without_a_progressive_model(laso):
    from affviz.app.server import App, start_server

    app = App(affviz.open_dataset(laso), [])
    server, tabs = start_server(app, port=0)
    client = RawClient(server.get_port())
    try:
        client.send_camera()
        tab = until(lambda: next(iter(tabs.values()), None), client, "the tab")
        until(lambda: tab.sample is not None, client, "the sample")
        tab.executor.submit(lambda: None).result(HANG_S)   # the models_changed job has run
        assert not tab.highlighter.folder.visible and tab.highlighter.slot() is None
    finally:
        client.close()
        server.stop()
