"""Edit integrity in the browser (issue 11, findings 1, 2, 3 and 10): no lost update from another process, per-channel
versions and an honest History, an author that stays with the browser, and a vocabulary the page can grow.

Real parts only: an ``affviz serve`` process of each test's own (on its own copy of a dataset), Debian Chromium, and
separate Python processes (``subprocess``) that read and write the dataset as a researcher's script would.
"""
from __future__ import annotations

import json
import pickle
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from tests.e2e.browser import REPO
from tests.hang import BROWSER_HANG_MS, HANG_S
from tests.e2e.test_editing import (GT, centre, click_at, current, dialog, files_written, laso_copy,  # noqa: F401
                                    original, ringless_changes, start_editing, values_by_pickle, wait_recolour,
                                    wait_status)


def python(code: str, *args: str) -> str:
    """Run ``code`` in a new Python process (as a researcher's script); its last line of output."""
    out = subprocess.run([sys.executable, "-c", code, *map(str, args)], cwd=REPO, capture_output=True, text=True,
                         timeout=HANG_S)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip().splitlines()[-1] if out.stdout.strip() else ""


def history_options(page) -> list[str]:
    page.field("Journaled edit").click()
    opts = page.page.get_by_role("option")
    opts.first.wait_for()
    texts = opts.all_inner_texts()
    page.page.keyboard.press("Escape")
    return texts


def save(page) -> None:
    page.click("Save")
    wait_status(page, "all saved")


# --- 1. no lost update across processes ------------------------------------------------------------------
def test_a_save_from_the_page_never_undoes_a_revert_made_by_another_process(laso_copy, serve, open_page):
    """Browser save -> another browser save -> ``ds.revert`` of the first from a separate Python process -> one more
    stroke and Save in the page. The page must show the reverted labels before editing them, so the last save keeps
    the revert (or it must be refused): the points the first save painted are back to their original values."""
    root, fx = laso_copy
    page = open_page(serve(root), panes=3)
    still, boxes = page.wait_panes(3, red_in=(GT,))
    sid, aff = current(page)
    orig = original(fx, sid, aff)
    start_editing(page, mode="set")
    x, y = centre(boxes[GT])
    click_at(page, x - 30, y)                                   # edit A
    wait_status(page, "1 unsaved change")
    save(page)
    after_a = values_by_pickle(root, sid, aff)
    painted_by_a = after_a != orig
    assert painted_by_a.any()
    click_at(page, x, y + 25)                                   # edit B
    wait_status(page, "1 unsaved change")
    save(page)
    page.set_checkbox("Edit labels", False)                     # stop editing, as the user did
    page.page.get_by_text("Click: dab").wait_for(state="hidden")
    shown = page.wait_stable()

    # Another process undoes edit A (its id: the first journaled edit of the channel).
    first = python("import sys, affviz; ds = affviz.open_dataset(sys.argv[1]); "
                   "print(ds.history(sys.argv[2])[0].id)", root, sid)
    python("import sys, affviz; ds = affviz.open_dataset(sys.argv[1]); ds.revert(int(sys.argv[2]))", root, first)
    reverted = values_by_pickle(root, sid, aff)
    np.testing.assert_array_equal(reverted[painted_by_a], orig[painted_by_a])

    # The page shows the reverted labels (A's dab is gone) ...
    wait_recolour(page, shown, boxes[GT], min_pixels=10)
    # ... and a stroke + Save from there keeps the revert.
    start_editing(page, mode="set")
    click_at(page, x + 30, y - 25)
    wait_status(page, "1 unsaved change")
    page.click("Save")
    refused = page.page.get_by_role("dialog").filter(has_text="Saved by someone else")
    page.page.get_by_text(re.compile(r"^Editing .*all saved")).or_(refused).first.wait_for(timeout=BROWSER_HANG_MS)
    final = values_by_pickle(root, sid, aff)
    if refused.is_visible():
        np.testing.assert_array_equal(final, reverted)          # refused: nothing written
    else:
        # The last dab lies far from A's: nearly all of A's points keep the reverted (original) values.
        kept = float(np.mean(final[painted_by_a] == orig[painted_by_a]))
        assert kept > 0.5, f"the page's save wrote edit A back over the other process's revert ({kept:.0%} kept)"
        assert (final != reverted).any()                        # the last dab itself was saved


REWRITE = """
import os, pickle, sys
import numpy as np
root, split, shape, aff, other, value = sys.argv[1:7]
path = os.path.join(root, f"anno_{split}.pkl")
with open(path, "rb") as f:
    anno = pickle.load(f)
for e in anno:
    if e["shape_id"] == shape and e["affordance"] == aff:
        e["mask"] = np.full_like(np.asarray(e["mask"]), float(value))   # this channel set to one value ...
    elif e["shape_id"] == other:
        e["mask"] = np.full_like(np.asarray(e["mask"]), 0.5)    # ... and another sample of the file changed
with open(path + ".tmp", "wb") as f:
    pickle.dump(anno, f, protocol=4)
os.replace(path + ".tmp", path)
"""


def test_a_label_file_rewritten_by_another_program_is_shown_and_never_overwritten(laso_copy, serve, open_page):
    """A script that knows nothing of affviz rewrites ``anno_train.pkl`` while the page shows one of its samples: the
    page shows the new labels, and a stroke + Save keeps both that change and the file's other entries (or the save
    is refused). A second rewrite while the page has unsaved edits makes their Save a conflict, and History lists
    the change as an edit made outside affviz."""
    root, fx = laso_copy
    page = open_page(serve(root), panes=3)
    still, boxes = page.wait_panes(3, red_in=(GT,))
    sid, aff = current(page)
    split, shape = sid.split("/")
    other = next(e["shape_id"] for e in fx["anno"][split] if e["shape_id"] != shape)
    python(REWRITE, root, split, shape, aff, other, 0)
    page.wait_change(still, boxes[GT], min_pixels=40)          # the red of the GT pane is gone: all zeros now
    start_editing(page, mode="set")
    click_at(page, *centre(boxes[GT]))
    wait_status(page, "1 unsaved change")
    page.click("Save")
    refused = page.page.get_by_role("dialog").filter(has_text="Saved by someone else")
    page.page.get_by_text(re.compile(r"^Editing .*all saved")).or_(refused).first.wait_for(timeout=BROWSER_HANG_MS)
    final = values_by_pickle(root, sid, aff)
    if refused.is_visible():
        assert not final.any()
    else:
        painted = final > 0
        assert 0 < painted.sum() < len(final) // 2, "the save wrote the old labels back over the outside change"
    with open(root / f"anno_{split}.pkl", "rb") as f:
        others = [np.asarray(e["mask"]) for e in pickle.load(f) if e["shape_id"] == other]
    assert others and all(np.all(m == 0.5) for m in others), "another sample's change in the file was lost"
    # Unsaved edits, then the script rewrites the file again: their Save is refused, nothing is written.
    x, y = centre(boxes[GT])
    click_at(page, x + 35, y + 20)
    wait_status(page, "1 unsaved change")
    python(REWRITE, root, split, shape, aff, other, 0.25)
    page.notification("Saved elsewhere").wait_for(timeout=BROWSER_HANG_MS)
    page.click("Save")
    dialog(page, "Saved by someone else").get_by_role("button", name="Cancel").click()
    assert np.all(values_by_pickle(root, sid, aff) == 0.25)
    opts = history_options(page)
    assert "outside affviz" in opts[0], opts


# --- 2. versions and History -----------------------------------------------------------------------------
SAVE_OTHER = """
import sys, numpy as np, affviz
ds = affviz.open_dataset(sys.argv[1])
sid = sys.argv[2]
for s in ds:
    if s.id != sid and s.labels:
        aff = sorted(s.labels)[0]
        for k in range(2):
            ds.save_labels(s.id, aff, np.full(s.num_points, 0.1 * (k + 1)), author="script")
        break
"""


def test_versions_count_per_channel_and_history_says_what_each_button_does(laso_copy, serve, open_page):
    root, fx = laso_copy
    page = open_page(serve(root), panes=3)
    still, boxes = page.wait_panes(3, red_in=(GT,))
    sid, aff = current(page)
    orig = original(fx, sid, aff)
    python(SAVE_OTHER, root, sid)                      # journal ids 1 and 2 go to another channel
    start_editing(page, mode="set")
    wait_status(page, "version 0 (the original)")
    x, y = centre(boxes[GT])
    click_at(page, x - 25, y)
    wait_status(page, "1 unsaved change")
    save(page)
    wait_status(page, "version 1 (edit #3)")           # this channel's first version; journal id 3
    v1 = values_by_pickle(root, sid, aff)
    # The tool list keeps only what survives undo: a dab undone, then Binarise, saves as "binarize".
    click_at(page, x + 25, y)
    wait_status(page, "1 unsaved change")
    page.page.keyboard.press("Control+z")
    wait_status(page, "all saved")
    page.click("Binarise at threshold")
    wait_status(page, "1 unsaved change")
    page.type_into("Note", "threshold pass")
    save(page)
    wait_status(page, "version 2 (edit #4)")
    opts = history_options(page)
    assert opts[0].startswith("v2 · #4 · ") and opts[0].endswith("binarize · threshold pass"), opts
    assert opts[1].startswith("v1 · #3 · ") and opts[-1] == "original (as first opened)", opts
    # "Restore this version" on v1: the state after edit #3, like ds.restore(3).
    page.choose("Journaled edit", opts[1])
    page.page.get_by_text(re.compile(r"Restore this version: restore the state after edit #3")).wait_for()
    page.click("Restore this version")
    page.notification("Restored").wait_for(timeout=BROWSER_HANG_MS)
    np.testing.assert_array_equal(values_by_pickle(root, sid, aff), v1)
    wait_status(page, "version 3 (edit #5)")
    # "Undo this edit" on v1: the state before edit #3 (the original), like ds.revert(3).
    page.choose("Journaled edit", history_options(page)[2])
    page.click("Undo this edit")
    page.notification("Undone").wait_for(timeout=BROWSER_HANG_MS)
    np.testing.assert_array_equal(values_by_pickle(root, sid, aff), orig)
    notes = python("import sys, affviz; ds = affviz.open_dataset(sys.argv[1]); "
                   "print([e.note for e in ds.channel_history(sys.argv[2], sys.argv[3])][-2:])", root, sid, aff)
    assert "restore the state after edit #3" in notes and "undo edit #3" in notes, notes


# --- 3. the author stays with the browser ----------------------------------------------------------------
def test_the_author_is_kept_in_the_browser_and_a_revert_from_python_records_its_author(laso_copy, serve,
                                                                                     open_page):
    root, _ = laso_copy
    server = serve(root)
    page = open_page(server, panes=3)
    _, boxes = page.wait_panes(3, red_in=(GT,))
    sid, aff = current(page)
    start_editing(page, mode="set")
    page.type_into("Author", "ana")
    page.page.reload()                                 # the same browser: its local storage stays
    page.close_toast()
    page.wait_sample_text(r"Sample 1 of \d+")
    _, boxes = page.wait_panes(3, red_in=(GT,))
    start_editing(page, mode="set")
    page.page.wait_for_function("el => el.value === 'ana'", arg=page.field("Author").element_handle(),
                                timeout=BROWSER_HANG_MS)
    wait_status(page, "as ana (via 127.0.0.1, tab")    # shown in the panel: who the saves will name
    click_at(page, *centre(boxes[GT]))
    wait_status(page, "1 unsaved change")
    save(page)
    first = python("import sys, affviz; ds = affviz.open_dataset(sys.argv[1]); "
                   "e = ds.history(sys.argv[2])[-1]; print(e.id, e.author, sep='|')", root, sid)
    edit_id, author = first.split("|")
    assert re.fullmatch(r"ana \(via 127\.0\.0\.1, tab \d+\)", author), author
    python("import sys, affviz; affviz.open_dataset(sys.argv[1]).revert(int(sys.argv[2]), author='bob')",
           root, edit_id)
    page.page.get_by_text(re.compile(r"^Editing .*version 2 .*")).first.wait_for(timeout=BROWSER_HANG_MS)
    assert history_options(page)[0].split(" · ")[3] == "bob"


# --- 10. vocabulary ----------------------------------------------------------------------------------------
def _native(root: Path) -> None:
    """Three samples; two labelled for grasp, none for anything else; no affordance list in the manifest."""
    rng = np.random.default_rng(5)
    (root / "points").mkdir(parents=True)
    (root / "labels").mkdir()
    samples = []
    for i in range(3):
        pts = (rng.standard_normal((2048, 3)) * 0.3).astype(np.float32)
        np.save(root / f"points/s{i}.npy", pts)
        entry = {"id": f"s{i}", "class": "mug", "split": "test", "points": f"points/s{i}.npy"}
        if i < 2:
            np.savez(root / f"labels/s{i}.npz", grasp=(pts[:, 0] > 0.1).astype(np.float32))
            entry["labels"] = f"labels/s{i}.npz"
        samples.append(entry)
    (root / "affviz.json").write_text(json.dumps({"format": "affviz", "version": 1, "samples": samples}))


def add_affordance(page, name: str) -> None:
    page.page.get_by_text("Affordances", exact=True).click()
    page.type_into("New affordance", name)
    page.click("Add affordance")


def test_an_affordance_added_in_the_page_is_kept_and_the_labelled_list_follows_saves(tmp_path, serve, open_page):
    root = tmp_path / "native"
    _native(root)
    page = open_page(serve(root), panes=3)
    _, boxes = page.wait_panes(3)
    sid, _ = current(page)
    start_editing(page, mode="set")
    add_affordance(page, "Tilt open")
    page.notification("Affordance added").wait_for(timeout=BROWSER_HANG_MS)
    assert "tilt_open" in json.loads((root / "affviz.json").read_text())["affordances"]
    assert "tilt_open" in page.options("Affordance")
    page.choose("Affordance", "tilt_open")
    # Nothing is labelled for it yet: the list is every sample, still on the one in the panes.
    wait_status(page, "all saved")
    editing = page.page.get_by_text(re.compile(r"^Editing tilt_open of " + re.escape(sid)))
    editing.first.wait_for(timeout=BROWSER_HANG_MS)
    box = page.page.locator("xpath=//label[normalize-space()='Only samples labelled for it']"
                            "/following::input[@type='checkbox'][1]")
    page.page.wait_for_function("el => !el.checked", arg=box.element_handle(), timeout=BROWSER_HANG_MS)
    page.wait_sample_text(r"Sample \d+ of 3")
    assert current(page) == (sid, "tilt_open")
    still = page.wait_stable()
    click_at(page, *centre(boxes[GT]))
    wait_recolour(page, still, boxes[GT], min_pixels=20)
    save(page)
    page.set_checkbox("Only samples labelled for it", True)   # the save made this sample labelled for it
    page.wait_sample_text(r"Sample 1 of 1")
    assert current(page) == (sid, "tilt_open")
    files_written(root)
    with np.load(root / "labels" / f"{sid}.npz") if (root / "labels" / f"{sid}.npz").exists() else \
            np.load(next((root / "labels").glob(f"{sid}*.npz"))) as z:
        assert (z["tilt_open"] > 0).any()


def test_a_format_with_a_fixed_affordance_list_refuses_a_new_name_and_says_why(laso_copy, serve, open_page):
    root, _ = laso_copy
    page = open_page(serve(root), panes=3)
    start_editing(page)
    add_affordance(page, "tilt_open")
    note = page.notification("Cannot do that")
    note.wait_for(timeout=BROWSER_HANG_MS)
    assert "fixed list of affordances" in note.inner_text()
    assert "tilt_open" not in page.options("Affordance")
