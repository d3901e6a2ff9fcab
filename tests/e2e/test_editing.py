"""Editing mode in the browser: paint the ground truth, undo, box-select, save into LASO's own files, leave with
unsaved edits, two tabs saving the same labels, a read-only server, and drafts recovered after the server is killed.

Each test works on its own copy of a LASO release and its own ``affviz serve`` process (the shared e2e server's
dataset must not change under the other tests). Values are checked outside the server: by a new ``affviz``
process (``affviz.open_dataset`` in a subprocess) and by plain ``pickle`` on ``anno_<split>.pkl``. The random LASO
fixture is a volumetric blob, so "Visible points only" is switched off (on a blob only the hull counts as visible).
"""
from __future__ import annotations

import json
import pickle
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.e2e.browser import REPO, AffvizPage, changed
from tests.hang import BROWSER_HANG_MS, BROWSER_HANG_S, HANG_S
from tests.fixtures import laso as fx_laso
from tests.plugin_models import QuestionModel

GT = 0


# --- fixtures ----------------------------------------------------------------------------------------------
@pytest.fixture
def laso_copy(tmp_path) -> tuple[Path, dict]:
    """A LASO release of this test's own, and what the fixture wrote into it."""
    root = tmp_path / "laso"
    return root, fx_laso.make_laso(root)



# --- helpers -----------------------------------------------------------------------------------------------
def current(page) -> tuple[str, str]:
    """(sample id, affordance) the tab shows."""
    sid = page.sample_text().splitlines()[1].strip().strip("`")
    return sid, page.field("Affordance").input_value()


def start_editing(page, *, mode: str = "erase") -> None:
    page.set_checkbox("Edit labels", True)
    page.page.get_by_text("Click: dab").wait_for()
    page.set_checkbox("Visible points only", False)
    page.choose("Brush mode", mode)


def click_at(page, x: int, y: int, *, modifier: str | None = None) -> None:
    m = page.page.mouse
    m.move(x, y)
    time.sleep(0.3)   # viser updates its hover state in the render loop
    if modifier:
        page.page.keyboard.down(modifier)
    m.click(x, y)
    if modifier:
        page.page.keyboard.up(modifier)
    m.move(5, 5)      # away from the panes: no hover outline in the next screenshot


def ringless_changes(a: np.ndarray, b: np.ndarray, box) -> int:
    """Pixels that changed between two screenshots inside ``box``, not counting the brush ring (cyan) in either."""
    def ring(img):  # cyan-ish pixels, grown by 2 px for the ring's anti-aliased edges
        p = box.of(img).astype(np.int16)
        m = (p[..., 2] - p[..., 0] > 40) & (p[..., 1] - p[..., 0] > 20)
        out = m.copy()
        for dy in range(-2, 3):
            for dx in range(-2, 3):
                out |= np.roll(np.roll(m, dy, axis=0), dx, axis=1)
        return out
    diff = np.abs(box.of(a).astype(np.int16) - box.of(b).astype(np.int16)).max(axis=2) > 24
    return int((diff & ~ring(a) & ~ring(b)).sum())


def wait_recolour(page, before: np.ndarray, box, *, min_pixels: int, timeout: float = BROWSER_HANG_S) -> np.ndarray:
    """The still view once at least ``min_pixels`` pixels of ``box`` (brush ring aside) changed from ``before``."""
    deadline = time.monotonic() + timeout
    while ringless_changes(before, page.shot(), box) < min_pixels:
        if time.monotonic() > deadline:
            raise AssertionError(f"{box} did not change within {timeout:.0f} s\n{page.server.output[-3000:]}")
        time.sleep(0.1)
    return page.wait_stable()


def centre(box) -> tuple[int, int]:
    return (box.x0 + box.x1) // 2, (box.y0 + box.y1) // 2


def wait_status(page, text: str) -> None:
    """Wait for the Edit panel's status line (the GT pane's title says the same, but is drawn in the canvas)."""
    page.page.get_by_text(re.compile(r"^Editing .*" + re.escape(text))).first.wait_for(timeout=BROWSER_HANG_MS)


def dialog(page, title: str):
    d = page.page.get_by_role("dialog").filter(has_text=title)
    d.wait_for(timeout=BROWSER_HANG_MS)
    return d


def values_in_new_process(root: Path, sid: str, aff: str) -> np.ndarray:
    """The labels as a fresh ``affviz`` process reads them."""
    code = ("import json, sys, affviz; ds = affviz.open_dataset(sys.argv[1]); "
            "print(json.dumps(ds.sample(sys.argv[2]).labels[sys.argv[3]].tolist()))")
    out = subprocess.run([sys.executable, "-c", code, str(root), sid, aff], cwd=REPO, capture_output=True,
                         text=True, timeout=HANG_S, check=True).stdout
    return np.asarray(json.loads(out.strip().splitlines()[-1]), dtype=np.float32)


def files_written(root: Path) -> None:
    """Wait until every journaled save is in the dataset's files: ``affviz serve`` coalesces the rewrites (within its
    ``--write-delay``), so a save the page acknowledged (durable in the journal) may not be in the files yet."""
    from affviz.store.journal import Journal

    journal = Journal.existing(root / ".affviz")
    if journal is None:
        return
    try:
        deadline = time.monotonic() + HANG_S
        while journal.pending():
            assert time.monotonic() < deadline, f"saves still not written into the files: {list(journal.pending())}"
            time.sleep(0.05)
    finally:
        journal.close()


def values_by_pickle(root: Path, sid: str, aff: str) -> np.ndarray:
    """The channel's values as a plain ``pickle.load`` of the LASO file reads them (once the saves are written)."""
    files_written(root)
    split, shape = sid.split("/")
    with open(root / f"anno_{split}.pkl", "rb") as f:
        anno = pickle.load(f)
    return np.asarray(next(e["mask"] for e in anno if e["shape_id"] == shape and e["affordance"] == aff))


def original(root_fixture: dict, sid: str, aff: str) -> np.ndarray:
    split, shape = sid.split("/")
    return np.asarray(next(e["mask"] for e in root_fixture["anno"][split]
                           if e["shape_id"] == shape and e["affordance"] == aff))


# --- tests -------------------------------------------------------------------------------------------------
def test_click_paints_undo_restores_and_save_reaches_the_laso_files(laso_copy, serve, open_page):
    root, fx = laso_copy
    page = open_page(serve(root), panes=3)
    before, boxes = page.wait_panes(3, red_in=(GT,))
    sid, aff = current(page)
    start_editing(page, mode="set")                          # target value 1: paints grey points red
    page.type_into("Author", "ana")
    still = page.wait_stable()
    x, y = centre(boxes[GT])
    click_at(page, x, y)
    painted = wait_recolour(page, still, boxes[GT], min_pixels=20)
    wait_status(page, "1 unsaved change")
    n_painted = ringless_changes(still, painted, boxes[GT])
    assert changed(still, painted, boxes[1]) == 0            # the model's pane keeps its colours

    page.page.keyboard.press("Control+z")                     # the Undo command's hotkey (the button does the same)
    undone = wait_recolour(page, painted, boxes[GT], min_pixels=n_painted // 2)
    wait_status(page, "all saved")
    # Back to the first colours (the brush ring, drawn at the last dab, is all that may differ).
    assert ringless_changes(still, undone, boxes[GT]) < n_painted // 4
    page.click("Redo")
    wait_recolour(page, undone, boxes[GT], min_pixels=n_painted // 2)
    wait_status(page, "1 unsaved change")

    # Nothing reaches the dataset's files before Save ...
    np.testing.assert_array_equal(values_by_pickle(root, sid, aff), original(fx, sid, aff))
    page.click("Save")
    wait_status(page, "all saved")
    # ... and after it a new affviz process and plain pickle both read the painted values.
    new = values_in_new_process(root, sid, aff)
    np.testing.assert_array_equal(values_by_pickle(root, sid, aff), new)
    old = original(fx, sid, aff)
    hit = new != old
    assert 0 < hit.sum() < len(old) // 2
    assert np.all(new[hit] > old[hit])                       # raised towards the target value 1 ...
    assert (new[hit] == 1.0).any()                           # ... reaching it at the dab's centre
    # The journal says who did it (the typed name and the tab's connection), and with which tool.
    code = ("import sys, affviz; e = affviz.open_dataset(sys.argv[1]).history(sys.argv[2])[-1]; "
            "print(e.author, e.tool, e.affordance, sep='|')")
    out = subprocess.run([sys.executable, "-c", code, str(root), sid], cwd=REPO, capture_output=True, text=True,
                         timeout=HANG_S, check=True).stdout.strip().splitlines()[-1].split("|")
    assert re.fullmatch(r"ana \(via 127\.0\.0\.1, tab \d+\)", out[0]), out
    assert out[1:] == ["brush-set", aff]


def test_box_select_then_set(laso_copy, serve, open_page):
    root, fx = laso_copy
    page = open_page(serve(root), panes=3)
    _, boxes = page.wait_panes(3, red_in=(GT,))
    sid, aff = current(page)
    start_editing(page, mode="set")
    still = page.wait_stable()
    box = boxes[GT]
    x, y = centre(box)
    m = page.page.mouse
    m.move(x - 5, y - 30)
    time.sleep(0.3)
    page.page.keyboard.down("Shift")
    m.down()
    m.move(x + 15, y - 5, steps=4)
    m.move(x + 35, y + 25, steps=4)
    m.up()
    page.page.keyboard.up("Shift")
    m.move(5, 5)
    label = page.page.get_by_text(re.compile(r"\d+ points selected")).first
    label.wait_for(timeout=BROWSER_HANG_MS)
    selected = int(label.inner_text().split()[0])
    assert selected > 10
    tinted = page.wait_change(still, box, min_pixels=20)     # the selection is shown (tinted)
    page.button("Set").click()                               # target value 1 on the selection
    wait_status(page, "1 unsaved change")
    page.field("Autosave every (s, 0 = off)").fill("1")      # saved by the autosave, a second after the last edit
    wait_status(page, "all saved")
    new, old = values_by_pickle(root, sid, aff), original(fx, sid, aff)
    hit = new != old
    assert 0 < hit.sum() <= selected and np.all(new[hit] == 1.0)
    assert (new == 1.0).sum() >= selected
    page.button("Deselect").click()
    page.wait_change(tinted, box, min_pixels=20)


def test_leaving_a_sample_with_unsaved_edits_asks_first(laso_copy, serve, open_page):
    root, fx = laso_copy
    page = open_page(serve(root), panes=3)
    _, boxes = page.wait_panes(3, red_in=(GT,))
    sid, aff = current(page)
    start_editing(page)
    click_at(page, *centre(boxes[GT]))
    wait_status(page, "1 unsaved change")
    page.click("Next sample")
    d = dialog(page, "Unsaved edits")
    d.get_by_role("button", name="Stay").click()
    d.wait_for(state="detached")
    assert current(page)[0] == sid
    wait_status(page, "1 unsaved change")
    page.click("Next sample")
    dialog(page, "Unsaved edits").get_by_role("button", name="Save").click()
    page.wait_sample_text(r"Sample 2 of \d+")
    assert current(page) != (sid, aff)
    wait_status(page, "all saved")      # still editing, the new sample now
    assert not np.array_equal(values_by_pickle(root, sid, aff), original(fx, sid, aff))   # saved on the way


def test_two_tabs_a_save_refreshes_the_other_and_a_stale_save_is_refused(laso_copy, serve, open_page):
    root, _ = laso_copy
    server = serve(root)
    a = open_page(server, panes=3)
    b = open_page(server, panes=3)
    _, boxes = a.wait_panes(3, red_in=(GT,))
    b_before, b_boxes = b.wait_panes(3, red_in=(GT,))
    sid, aff = current(a)
    assert current(b) == (sid, aff)
    # Tab A saves; tab B (only looking) shows the new ground truth.
    start_editing(a)
    a.type_into("Author", "ana")
    click_at(a, *centre(boxes[GT]))
    wait_status(a, "1 unsaved change")
    a.click("Save")
    wait_status(a, "all saved")
    b.wait_change(b_before, b_boxes[GT], min_pixels=40)
    # Both edit from this version; A saves first, so B's save is stale and refused.
    start_editing(b, mode="set")
    b.type_into("Author", "ben")
    x, y = centre(b_boxes[GT])
    click_at(b, x + 25, y)
    wait_status(b, "1 unsaved change")
    click_at(a, x - 25, y)
    wait_status(a, "1 unsaved change")
    a.click("Save")
    wait_status(a, "all saved")
    b.notification("Saved elsewhere").wait_for(timeout=BROWSER_HANG_MS)
    saved_by_a = values_by_pickle(root, sid, aff)
    b.click("Save")
    d = dialog(b, "Saved by someone else")
    assert "ana" in d.inner_text()
    np.testing.assert_array_equal(values_by_pickle(root, sid, aff), saved_by_a)   # refused: nothing written
    d.get_by_role("button", name="Overwrite").click()
    wait_status(b, "all saved")
    mine = values_by_pickle(root, sid, aff)
    assert not np.array_equal(mine, saved_by_a)
    # The History lists the three saves with their authors.
    b.field("Journaled edit").click()
    options = b.page.get_by_role("option").all_inner_texts()
    assert [o.split(" · ")[3].split(" (via ")[0] for o in options[:3]] == ["ben", "ana", "ana"], options
    # "Restore this version" on ana's second save brings her labels back (as a new edit), in the files too.
    b.page.get_by_role("option", name=options[1], exact=True).click()
    b.click("Restore this version")
    b.notification("Restored").wait_for(timeout=BROWSER_HANG_MS)
    np.testing.assert_array_equal(values_by_pickle(root, sid, aff), saved_by_a)


def test_read_only_server_refuses_editing(laso_copy, serve, open_page):
    root, _ = laso_copy
    page = open_page(serve(root, "--read-only"), panes=3)
    page.set_checkbox("Edit labels", True)
    page.notification("Read-only").wait_for(timeout=BROWSER_HANG_MS)
    box = page.page.locator("xpath=//label[normalize-space()='Edit labels']/following::input[@type='checkbox'][1]")
    page.page.wait_for_function("el => !el.checked", arg=box.element_handle(), timeout=BROWSER_HANG_MS)
    assert not page.page.get_by_text("Click: dab").is_visible()
    assert not (root / ".affviz").exists()


def test_drafts_survive_sigkill_and_are_offered_back(laso_copy, serve, browser, open_page):
    root, fx = laso_copy
    server = serve(root)
    page = AffvizPage(browser, server, panes=3)     # (not open_page: that one wants its servers alive at the end)
    still, boxes = page.wait_panes(3, red_in=(GT,))
    sid, aff = current(page)
    start_editing(page)
    x, y = centre(boxes[GT])
    click_at(page, x - 20, y)
    wait_status(page, "1 unsaved change")
    click_at(page, x + 20, y + 10)
    wait_status(page, "2 unsaved changes")
    painted = page.wait_stable()
    page.close()
    server.proc.send_signal(signal.SIGKILL)
    server.proc.wait(timeout=HANG_S)

    again = open_page(serve(root))      # the new server offers the draft back at once, over the panes
    d = dialog(again, "Recover 2 unsaved edits?")
    assert "never saved" in d.inner_text()
    d.get_by_role("button", name="Recover").click()
    d.wait_for(state="detached")
    wait_status(again, "2 unsaved changes")
    shown, _ = again.wait_panes(3)
    # The recovered ground truth looks as painted (the brush ring of the old tab is not drawn here) ...
    assert ringless_changes(painted, shown, boxes[GT]) < ringless_changes(still, painted, boxes[GT]) // 4
    # ... and nothing was written into the dataset's files: it is a draft until saved.
    np.testing.assert_array_equal(values_by_pickle(root, sid, aff), original(fx, sid, aff))
    again.click("Save")
    wait_status(again, "all saved")
    assert not np.array_equal(values_by_pickle(root, sid, aff), original(fx, sid, aff))


def model_row(page) -> list[str]:
    """The model's row of the Metrics table: name, AUC, aIoU, SIM, MAE, ms."""
    row = page.page.locator("tr", has_text=QuestionModel.name).first
    row.wait_for()
    return [c.strip() for c in row.locator("td").all_inner_texts()]


def test_metrics_follow_the_edited_ground_truth(laso_copy, serve, open_page):
    root, _ = laso_copy
    page = open_page(serve(root), panes=3)
    page.wait_panes(3, red_in=(GT, 1))
    before = model_row(page)
    assert before[4] != "0.000"
    start_editing(page)
    page.field("Prediction").click()
    page.page.get_by_role("option", name=QuestionModel.name, exact=True).click()
    page.click("Start from prediction")       # the ground truth becomes the model's answer ...
    wait_status(page, "1 unsaved change")
    page.page.wait_for_function(
        "name => [...document.querySelectorAll('tr')].some(r => r.innerText.includes(name) && "
        "r.innerText.includes('0.000') && r.innerText.includes('100.0'))", arg=QuestionModel.name,
        timeout=BROWSER_HANG_MS)
    row = model_row(page)
    assert row[1] == "100.0" and row[3] == "1.000" and row[4] == "0.000", row    # ... so it scores perfectly
    page.click("Undo")
    wait_status(page, "all saved")
    page.page.wait_for_function(
        "([name, mae]) => [...document.querySelectorAll('tr')].some(r => r.innerText.includes(name) && "
        "r.innerText.includes(mae))", arg=[QuestionModel.name, before[4]], timeout=BROWSER_HANG_MS)
    page.click("Binarise at threshold")
    wait_status(page, "1 unsaved change")
