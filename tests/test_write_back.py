"""Coalesced write-back (``Dataset.coalesce_writes``, :class:`affviz.store.WriteBack`): a save is durable in the
journal when it returns, the dataset's files are rewritten later — once for a burst of saves, never twice at once —
and a SIGKILL during the delay or in the middle of a rewrite loses no acknowledged save.

The kills hit real processes; every file is then read with the format's plain reader (pickle / numpy), the edits
are looked for in a new process, and after ``flush()`` in the files alone (the journal moved out of the way).
"""
import os
import pickle
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import affviz
from tests.fixtures import laso as fx_laso, piadv2 as fx_piadv2
from tests.hang import HANG_S

REPO = Path(__file__).resolve().parents[1]

# Child: coalesced saves, "ack <k>" after each save_labels has returned; "idle" after ``limit`` of them (then it
# waits, its rewrites still deferred); limit -1: saves for ever.
CHILD = """
import sys, time, numpy as np, affviz
root, delay, k, limit = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
ds = affviz.open_dataset(root)
ds.coalesce_writes(delay)
pairs = [(s.id, a) for s in ds for a in sorted(s.labels) if not s.id.startswith(("partial/", "rotate/"))][:12]
while limit < 0 or k < limit:
    sid, aff = pairs[k % len(pairs)]
    ds.save_labels(sid, aff, np.random.default_rng(k).random(ds.sample(sid).num_points), author="child", note=str(k))
    print("ack", k, flush=True)
    k += 1
print("idle", flush=True)
time.sleep(float(sys.argv[5]))
"""


def pairs_of(ds) -> list[tuple[str, str]]:
    return [(s.id, a) for s in ds for a in sorted(s.labels) if not s.id.startswith(("partial/", "rotate/"))][:12]


def values_of(k: int, n: int) -> np.ndarray:
    return np.random.default_rng(k).random(n).astype(np.float32)


def start_child(root: Path, *, delay: float, first: int, limit: int) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p))
    return subprocess.Popen([sys.executable, "-c", CHILD, str(root), str(delay), str(first), str(limit), str(HANG_S)],
                            stdout=subprocess.PIPE, text=True, env=env, cwd=REPO)


def plain_read_all(root: Path) -> int:
    """Every dataset file with the format's plain reader (raises on a torn one); how many were read."""
    n = 0
    for p in sorted(root.rglob("*")):
        if ".affviz" in p.parts or not p.is_file():
            continue
        if p.suffix == ".pkl":
            with open(p, "rb") as f:
                pickle.load(f)
        elif p.suffix in (".npy", ".npz"):
            np.load(p)
        else:
            continue
        n += 1
    return n


def snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and ".affviz" not in p.parts}


def check_every_acked_save(root: Path, acked: int) -> None:
    """In this (new) process: each channel shows its newest acknowledged save (or a later unacknowledged one that
    was journaled just before the kill); after ``flush()`` the files alone hold the same."""
    with affviz.open_dataset(root) as ds:
        pairs = pairs_of(ds)
        last = {pairs[k % len(pairs)]: k for k in range(acked + 1)}
        shown = {}
        for (sid, aff), k in last.items():
            n = ds.sample(sid).num_points
            got = ds.sample(sid).labels[aff]
            ok = [j for j in range(k, k + 3 * len(pairs) + 1, len(pairs))
                  if np.allclose(got, values_of(j, n), atol=1e-6)]
            assert ok, (sid, aff, k)
            shown[(sid, aff)] = got.copy()
        ds.flush()
        assert ds.unsaved == []
    (root / ".affviz").rename(root.parent / "journal-set-aside")   # now only the files can answer
    try:
        with affviz.open_dataset(root) as ds:
            for (sid, aff), values in shown.items():
                np.testing.assert_allclose(ds.sample(sid).labels[aff], values, atol=1e-6)
    finally:
        (root.parent / "journal-set-aside").rename(root / ".affviz")


@pytest.mark.parametrize("fmt", ["laso", "piadv2"])
def test_sigkill_during_the_coalescing_delay_loses_no_acknowledged_save(tmp_path, fmt):
    root = tmp_path / fmt
    (fx_laso.make_laso if fmt == "laso" else fx_piadv2.build_piadv2)(root)
    before = snapshot(root)
    proc = start_child(root, delay=HANG_S, first=0, limit=7)
    acked = -1
    for line in proc.stdout:
        if line.startswith("ack"):
            acked = int(line.split()[1])
        if line.startswith("idle"):
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=HANG_S)
    assert acked == 6
    # Killed inside the delay: no file was rewritten (the saves are only in the journal), none is torn.
    assert snapshot(root) == before
    assert plain_read_all(root) > 0
    with affviz.open_dataset(root) as ds:
        assert len(ds.unsaved) == len({pairs_of(ds)[k % len(pairs_of(ds))] for k in range(7)})
    check_every_acked_save(root, acked)
    plain_read_all(root)


def test_sigkill_in_the_middle_of_a_rewrite_loses_no_acknowledged_save(tmp_path):
    """delay 0: every save asks for an immediate background rewrite while the next saves go on; the kill comes
    once a rewrite's temp file is seen. A round where the temp file was gone by the time the kill landed does not
    count; one of several rounds must hit."""
    root = tmp_path / "laso"
    fx_laso.make_laso(root, shapes_per_split={"train": 400, "val": 3, "test": 3})
    acked, hits = -1, 0
    for _ in range(6):
        proc = start_child(root, delay=0.0, first=acked + 1, limit=-1)
        got = threading.Event()

        def pump(proc=proc, got=got, first=acked + 1):
            nonlocal acked
            for line in proc.stdout:
                if line.startswith("ack ") and line.endswith("\n"):   # (not a line the kill cut short)
                    acked = max(acked, int(line.split()[1]))
                    if acked >= first + 2:   # a few saves first, so rewrites and saves overlap
                        got.set()

        t = threading.Thread(target=pump, daemon=True)
        t.start()
        assert got.wait(HANG_S), "the child acknowledged too few saves"
        deadline = time.monotonic() + HANG_S
        while not list(root.glob(".anno_train.pkl.affviz-tmp-*")):
            assert time.monotonic() < deadline and proc.poll() is None, "no rewrite was seen"
            time.sleep(0.001)   # (a poll, not a wait for time to pass: let the other processes run)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=HANG_S)
        t.join(timeout=HANG_S)
        hits += bool(list(root.glob(".anno_train.pkl.affviz-tmp-*")))   # the rewrite was cut short
        plain_read_all(root)                                          # ... and the file is not torn
        if hits >= 2:
            break
    assert hits >= 1, "no kill landed during a rewrite"
    assert acked >= 5
    check_every_acked_save(root, acked)
    assert not list(root.glob(".*affviz-tmp-*")), "the killed writer's temp files are removed on opening"


def test_a_burst_of_saves_is_one_rewrite_and_the_backup_is_made_once(tmp_path):
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    anno = root / "anno_train.pkl"
    before = anno.read_bytes()
    with affviz.open_dataset(root) as ds:
        ds.coalesce_writes(HANG_S)
        train = [sid for sid in ds.ids if ds.split_of(sid) == "train"]
        aff = sorted(ds.sample(train[0]).labels)[0]
        aff1 = sorted(ds.sample(train[1]).labels)[0]
        for k in range(6):   # six saves of two samples, all in one file
            ds.save_labels(train[k % 2], (aff, aff1)[k % 2], values_of(k, ds.sample(train[k % 2]).num_points))
        assert anno.read_bytes() == before and ds.file_writes == {}      # within the delay: journal only
        assert set(ds.unsaved) == {(train[0], aff), (train[1], aff1)}
        ds.write_back_soon()                                             # what a sample switch does
        assert ds.wait_written(HANG_S)
        assert ds.file_writes == {anno: 1}, ds.file_writes
        backup = root / ".affviz" / "originals" / "anno_train.pkl"
        assert backup.read_bytes() == before
        mark = os.stat(backup).st_mtime_ns, os.stat(backup).st_ino
        for k in range(6, 9):
            ds.save_labels(train[0], aff, values_of(k, ds.sample(train[0]).num_points))
        ds.flush()
        assert ds.file_writes == {anno: 2} and ds.unsaved == []
        assert (os.stat(backup).st_mtime_ns, os.stat(backup).st_ino) == mark   # the original is kept, not re-copied
        assert sorted(p.name for p in backup.parent.iterdir()) == ["anno_train.pkl"]
    with open(anno, "rb") as f:
        entries = pickle.load(f)
    shape = train[0].split("/")[1]
    mask = next(e["mask"] for e in entries if e["shape_id"] == shape and e["affordance"] == aff)
    np.testing.assert_allclose(np.asarray(mask, np.float32), values_of(8, len(mask)), atol=1e-6)


def test_the_rewrite_comes_after_the_delay_without_being_asked(tmp_path):
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    delay = 0.3
    with affviz.open_dataset(root) as ds:
        ds.coalesce_writes(delay)
        assert ds.write_delay == delay
        sid = ds.ids[0]
        aff = sorted(ds.sample(sid).labels)[0]
        t0 = time.time()
        ds.save_labels(sid, aff, values_of(0, ds.sample(sid).num_points))
        assert ds.wait_written(HANG_S)
        path = next(iter(ds.file_writes))
        assert ds.file_writes == {path: 1} and ds.unsaved == []
        assert os.stat(path).st_mtime - t0 >= delay - 0.05   # not before the delay (mtime: when the data landed)


def test_a_save_during_a_rewrite_is_written_by_the_next_one(tmp_path):
    root = tmp_path / "laso"
    fx_laso.make_laso(root, shapes_per_split={"train": 400, "val": 3, "test": 3})
    anno = root / "anno_train.pkl"
    with affviz.open_dataset(root) as ds:
        ds.coalesce_writes(HANG_S)
        train = [sid for sid in ds.ids if ds.split_of(sid) == "train"]
        affs = {sid: sorted(ds.sample(sid).labels)[0] for sid in train[:2]}
        caught = False
        for k in range(0, 10, 2):
            ds.save_labels(train[0], affs[train[0]], values_of(k, ds.sample(train[0]).num_points))
            writes = ds.file_writes.get(anno, 0)
            flusher = threading.Thread(target=ds.flush)
            flusher.start()
            while flusher.is_alive() and not list(root.glob(".anno_train.pkl.affviz-tmp-*")):
                time.sleep(0.001)   # (a poll: it leaves the interpreter to the rewriting thread)
            if not flusher.is_alive():
                continue     # the rewrite was over before it was seen: try again
            ds.save_labels(train[1], affs[train[1]], values_of(k + 1, ds.sample(train[1]).num_points))  # waits
            flusher.join(HANG_S)
            # The save waited for the rewrite in flight, and is left for the next one.
            assert ds.file_writes[anno] == writes + 1
            assert ds.unsaved == [(train[1], affs[train[1]])]
            assert ds.write_back is not None and ds.write_back.scheduled
            caught = True
            break
        assert caught, "no save was made during a rewrite"
        ds.write_back_soon()
        assert ds.wait_written(HANG_S)
        assert ds.file_writes[anno] == writes + 2 and ds.unsaved == []
    with open(anno, "rb") as f:
        entries = pickle.load(f)
    for sid, j in ((train[0], k), (train[1], k + 1)):
        mask = next(e["mask"] for e in entries if e["shape_id"] == sid.split("/")[1] and e["affordance"] == affs[sid])
        np.testing.assert_allclose(np.asarray(mask, np.float32), values_of(j, len(mask)), atol=1e-6)


def test_closing_writes_what_is_deferred_and_a_script_exit_too(tmp_path):
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    with affviz.open_dataset(root) as ds:
        ds.coalesce_writes(HANG_S)
        sid = ds.ids[0]
        aff = sorted(ds.sample(sid).labels)[0]
        ds.save_labels(sid, aff, values_of(1, ds.sample(sid).num_points))
        assert ds.unsaved
    with affviz.open_dataset(root) as ds:
        assert ds.unsaved == []
    with affviz.open_dataset(root) as ds:
        sid = ds.ids[1]
        aff = sorted(ds.sample(sid).labels)[0]
        rolled = np.roll(ds.sample(sid).labels[aff], 1)   # the script's save: the channel stays labelled
    # A script that ends without closing: the interpreter's exit writes it.
    script = ("import sys, numpy as np, affviz\nds = affviz.open_dataset(sys.argv[1])\nds.coalesce_writes(1e9)\n"
              "sid = ds.ids[1]\naff = sorted(ds.sample(sid).labels)[0]\n"
              "ds.save_labels(sid, aff, np.roll(ds.sample(sid).labels[aff], 1))\nprint(len(ds.unsaved))\n")
    out = subprocess.run([sys.executable, "-c", script, str(root)], capture_output=True, text=True, timeout=HANG_S,
                         cwd=REPO)
    assert out.returncode == 0 and out.stdout.strip() == "1", out.stderr
    with affviz.open_dataset(root) as ds:
        assert ds.unsaved == []
        np.testing.assert_array_equal(ds.sample(sid).labels[aff], rolled)


def test_a_failed_deferred_rewrite_is_reported_and_kept(tmp_path):
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    errors: list[BaseException] = []
    with affviz.open_dataset(root) as ds:
        ds.coalesce_writes(HANG_S, on_error=errors.append)
        sid = next(s for s in ds.ids if ds.split_of(s) == "train")
        aff = sorted(ds.sample(sid).labels)[0]
        ds.save_labels(sid, aff, values_of(3, ds.sample(sid).num_points))
        # The file becomes a symbolic link behind affviz's back: the rewrite refuses to cut it.
        anno, copy = root / "anno_train.pkl", tmp_path / "anno_train.copy.pkl"
        anno.rename(copy)
        anno.symlink_to(copy)
        ds.write_back_soon()
        assert ds.wait_written(HANG_S)
        assert len(errors) == 1 and isinstance(errors[0], affviz.AffvizError), errors
        assert "kept in the journal" in str(errors[0])
        assert ds.unsaved == [(sid, aff)]
        anno.unlink()
        copy.rename(anno)
    with affviz.open_dataset(root) as ds:
        np.testing.assert_allclose(ds.sample(sid).labels[aff], values_of(3, ds.sample(sid).num_points), atol=1e-6)


def test_edits_left_pending_by_an_earlier_process_are_written_within_the_delay(tmp_path):
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    with affviz.open_dataset(root) as ds:
        sid = ds.ids[0]
        aff = sorted(ds.sample(sid).labels)[0]
        ds.save_labels(sid, aff, values_of(5, ds.sample(sid).num_points), write=False)   # journal only
    with affviz.open_dataset(root) as ds:   # what `affviz serve` does on opening
        assert ds.unsaved == [(sid, aff)]
        ds.coalesce_writes(0.0)
        assert ds.wait_written(HANG_S)
        assert ds.unsaved == [] and sum(ds.file_writes.values()) == 1


def test_another_process_sees_the_deferred_saves_and_its_own_save_writes_them(tmp_path):
    """Process A defers its rewrites (alive, within the delay); process B (this one) shows A's saves, saves another
    channel of the same file at once — which writes A's pending saves too — and A, killed later, loses nothing."""
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    proc = start_child(root, delay=HANG_S, first=0, limit=4)
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("idle"):
                break
        assert lines[-1].startswith("idle"), lines
        with affviz.open_dataset(root) as ds:
            pairs = pairs_of(ds)
            for k in range(4):
                sid, aff = pairs[k]
                np.testing.assert_allclose(ds.sample(sid).labels[aff], values_of(k, ds.sample(sid).num_points),
                                           atol=1e-6)
            mine = next((sid, aff) for sid, aff in pairs[4:] if ds.split_of(sid) == ds.split_of(pairs[0][0]))
            ds.save_labels(*mine, values_of(99, ds.sample(mine[0]).num_points))
            assert ds.unsaved == []
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=HANG_S)
    (root / ".affviz").rename(tmp_path / "journal-set-aside")   # the files alone
    with affviz.open_dataset(root) as ds:
        for k, (sid, aff) in enumerate([*pairs[:4], mine]):
            j = 99 if (sid, aff) == mine else k
            np.testing.assert_allclose(ds.sample(sid).labels[aff], values_of(j, ds.sample(sid).num_points),
                                       atol=1e-6)


def test_the_edit_panel_saves_into_the_journal_and_a_sample_switch_writes_the_file(tmp_path):
    """The page's path (the Edit panel on a fake tab, a real viser GUI): Save is acknowledged with the file untouched;
    moving to another sample starts the rewrite."""
    import viser

    from affviz.app.edit_panel import EditPanel
    from tests.test_edit_panel import FakeTab, settle

    fx_laso.make_laso(tmp_path / "laso")
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        with affviz.open_dataset(tmp_path / "laso") as ds:
            ds.coalesce_writes(HANG_S)
            s = ds[0]
            tab = FakeTab(server, ds, s, sorted(s.labels)[0])
            rolled = np.roll(s.labels[tab.affordance], 1)
            try:
                panel = EditPanel(tab)
                panel.run(panel.enable, redraw=False)
                # the channel stays labelled (a save that labels or unlabels it is written at once: it changes tasks)
                panel.run(lambda: panel.ctl.set_values(rolled, "test"))
                panel.run(panel.saving.save)
                settle(tab, panel)
                assert not tab.errors and not panel.ctl.dirty
                assert ds.unsaved == [(s.id, tab.affordance)] and ds.file_writes == {}
                tab.sample = ds[1]            # what the tab's show_sample does, then it tells the panel
                panel.sample_shown()
                settle(tab, panel)
                wb = ds.write_back
                assert wb is not None and (wb.due_in is None or wb.due_in <= 0)   # started, not left to the delay
                assert ds.wait_written(HANG_S)
                assert ds.unsaved == [] and list(ds.file_writes.values()) == [1]
                panel.close()
            finally:
                tab.executor.shutdown(wait=True)
    finally:
        server.stop()
    with open(tmp_path / "laso" / f"anno_{s.id.split('/')[0]}.pkl", "rb") as f:
        entries = pickle.load(f)
    mask = next(e["mask"] for e in entries if e["shape_id"] == s.id.split("/")[1] and e["affordance"] == tab.affordance)
    np.testing.assert_array_equal(mask, rolled)


def test_affviz_journal_flush_writes_the_pending_edits(tmp_path, capsys):
    from affviz.cli import main

    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    with affviz.open_dataset(root) as ds:
        sid = next(s for s in ds.ids if ds.split_of(s) == "train")
        aff = sorted(ds.sample(sid).labels)[0]
        ds.save_labels(sid, aff, values_of(7, ds.sample(sid).num_points), write=False)
    assert main(["journal", str(root), "--flush"]) == 0
    assert "wrote 1 pending channel" in capsys.readouterr().out
    with affviz.open_dataset(root) as ds:
        assert ds.unsaved == []
    with open(root / "anno_train.pkl", "rb") as f:
        entries = pickle.load(f)
    mask = next(e["mask"] for e in entries if e["shape_id"] == sid.split("/")[1] and e["affordance"] == aff)
    np.testing.assert_allclose(np.asarray(mask, np.float32), values_of(7, len(mask)), atol=1e-6)


def test_a_save_that_labels_a_channel_is_written_at_once_so_the_tasks_follow(tmp_path):
    """The native format makes one task per affordance with a point >= 0.5, read from its files: a save that labels
    (or unlabels) a channel is written at once even when writes are coalesced, so ``tasks()`` follows it; a save
    that keeps the channel labelled waits."""
    from tests.fixtures.native import build_native

    root = tmp_path / "native"
    build_native(root)
    with affviz.open_dataset(root) as ds:
        ds.coalesce_writes(HANG_S)
        aff = ds.resolve_affordance("wrap_grasp")
        has_task = lambda: any(t.sample_id == "mug_1" and t.affordance == aff for t in ds.tasks())  # noqa: E731
        assert not has_task()
        n = ds.sample("mug_1").num_points
        ds.save_labels("mug_1", aff, np.linspace(0, 1, n))    # labels it: a new task
        assert ds.unsaved == [] and has_task()
        ds.save_labels("mug_1", aff, np.linspace(1, 0, n))    # still labelled: deferred
        assert ds.unsaved == [("mug_1", aff)] and has_task()
        ds.save_labels("mug_1", aff, np.zeros(n))             # unlabels it: written at once, the task goes
        assert ds.unsaved == [] and not has_task()
