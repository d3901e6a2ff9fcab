"""Trust in the write path, one process: soft labels never narrowed, links and damaged journals refused clearly,
a killed writer's temp files cleared, read-only copies showing the journal (issue 10, items 1, 10, 12)."""
import os
import pickle
import shutil
import sqlite3
import subprocess
import sys
import time

import numpy as np
import pytest

import affviz
from affviz.core.errors import ReadOnlyError
from affviz.store.atomic import TMP_MARK
from tests.fixtures import affordancenet as fx_an, laso as fx_laso, native as fx_native
from tests.hang import HANG_S


def _soft(n, seed=0):
    return np.random.default_rng(seed).random(n).astype(np.float32)


# --- 1. soft labels are never truncated by the stored dtype ---------------------------------------------------
@pytest.mark.parametrize("dtype", ["uint8", "bool", "int64"])
def test_laso_int_or_bool_mask_is_widened_not_truncated(tmp_path, dtype):
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    anno = fx_laso.load(root / "anno_train.pkl")
    anno[0]["mask"] = (anno[0]["mask"] >= 0.5).astype(dtype)
    with open(root / "anno_train.pkl", "wb") as f:
        pickle.dump(anno, f, protocol=4)
    ds = affviz.open_dataset(root)
    sid = f"train/{anno[0]['shape_id']}"
    aff = ds.resolve_affordance(anno[0]["affordance"])
    values = _soft(ds[sid].num_points)
    edit = ds.save_labels(sid, aff, values, note="fix")
    ds.close()
    stored = fx_laso.load(root / "anno_train.pkl")[0]["mask"]
    assert stored.dtype == np.float32 and stored.shape == anno[0]["mask"].shape
    np.testing.assert_array_equal(stored, values)
    assert f"stored as {np.dtype(dtype)}" in edit.note and "widened to float32" in edit.note
    assert edit.note.startswith("fix; anno_train.pkl entry 0")
    # Other entries keep their own dtype.
    assert fx_laso.load(root / "anno_train.pkl")[1]["mask"].dtype == anno[1]["mask"].dtype


def test_int_mask_keeps_its_dtype_when_the_values_fit(tmp_path):
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    anno = fx_laso.load(root / "anno_train.pkl")
    anno[0]["mask"] = (anno[0]["mask"] >= 0.5).astype(np.uint8)
    with open(root / "anno_train.pkl", "wb") as f:
        pickle.dump(anno, f, protocol=4)
    with affviz.open_dataset(root) as ds:
        sid = f"train/{anno[0]['shape_id']}"
        hard = np.zeros(ds[sid].num_points, np.float32)
        hard[:10] = 1
        edit = ds.save_labels(sid, ds.resolve_affordance(anno[0]["affordance"]), hard)
    stored = fx_laso.load(root / "anno_train.pkl")[0]["mask"]
    assert stored.dtype == np.uint8 and edit.note is None
    np.testing.assert_array_equal(stored, hard)


def test_affordancenet_bool_label_is_widened(tmp_path):
    root = tmp_path / "an"
    fx_an.make_affordancenet(root, label_dtype="bool")
    ds = affviz.open_dataset(root)
    s = next(s for s in ds if s.id.startswith("train/"))
    aff = sorted(s.labels)[0]
    values = _soft(s.num_points, 1)
    edit = ds.save_labels(s.id, aff, values)
    ds.close()
    assert "stored as bool" in edit.note
    with affviz.open_dataset(root) as ds:
        np.testing.assert_allclose(ds[s.id].labels[aff], values)


def test_native_int_label_is_widened_with_a_note(tmp_path):
    root = tmp_path / "native"
    fx_native.build_native(root)
    with affviz.open_dataset(root) as ds:
        s = next(s for s in ds if s.labels)
        aff = sorted(s.labels)[0]
    labels_file = root / "labels" / f"{s.id}.npz"
    with np.load(labels_file) as z:
        arrays = {k: z[k] for k in z.files}
    key = next(k for k in arrays if affviz.open_dataset(root).resolve_affordance(k) == aff)
    arrays[key] = (arrays[key] >= 0.5).astype(np.uint8)
    np.savez(labels_file, **arrays)
    with affviz.open_dataset(root) as ds:
        values = _soft(ds[s.id].num_points, 2)
        edit = ds.save_labels(s.id, aff, values)
    assert "stored as uint8" in edit.note
    with np.load(labels_file) as z:
        np.testing.assert_allclose(z[key], values)


# --- 10. links out of the dataset and damaged journals: a clear message, nothing stuck ------------------------
def test_symlinked_file_is_refused_before_anything_is_journaled(tmp_path):
    root, outside = tmp_path / "laso", tmp_path / "elsewhere"
    fx_laso.make_laso(root)
    outside.mkdir()
    shutil.move(root / "anno_train.pkl", outside / "anno_train.pkl")
    os.symlink(outside / "anno_train.pkl", root / "anno_train.pkl")
    before = (outside / "anno_train.pkl").read_bytes()
    for _ in range(2):  # and again after a restart: nothing was left pending
        with affviz.open_dataset(root) as ds:
            sid = next(i for i in ds.ids if i.startswith("train/"))
            aff = sorted(ds[sid].labels)[0]
            with pytest.raises(ReadOnlyError) as err:
                ds.save_labels(sid, aff, _soft(ds[sid].num_points))
            assert "anno_train.pkl" in str(err.value) and "symbolic link" in str(err.value)
            with pytest.raises(ReadOnlyError):
                ds.check_writable(sid, aff)
            assert ds.unsaved == [] and ds.history(sid) == []
            # Other splits still save.
            tid = next(i for i in ds.ids if i.startswith("test/"))
            ds.save_labels(tid, sorted(ds[tid].labels)[0], _soft(ds[tid].num_points))
    assert (outside / "anno_train.pkl").read_bytes() == before and (root / "anno_train.pkl").is_symlink()


def test_a_pending_edit_that_cannot_be_written_does_not_block_others_and_can_be_dropped(tmp_path):
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    with affviz.open_dataset(root) as ds:
        sid = next(i for i in ds.ids if i.startswith("train/"))
        aff = sorted(ds[sid].labels)[0]
        stuck = ds.save_labels(sid, aff, _soft(ds[sid].num_points), write=False)
    # The file became a link after the edit was journaled (an older affviz, or a user's reshuffle).
    (tmp_path / "store").mkdir()
    shutil.move(root / "anno_train.pkl", tmp_path / "store" / "anno_train.pkl")
    os.symlink(tmp_path / "store" / "anno_train.pkl", root / "anno_train.pkl")
    with affviz.open_dataset(root) as ds:
        tid = next(i for i in ds.ids if i.startswith("test/"))
        ds.save_labels(tid, sorted(ds[tid].labels)[0], _soft(ds[tid].num_points, 3))   # not held back
        with pytest.raises(ReadOnlyError) as err:
            ds.flush()
        assert "--drop-pending" in str(err.value)
        assert ds.unsaved == [(sid, aff)]
    out = subprocess.run([sys.executable, "-m", "affviz.cli", "journal", str(root), "--drop-pending"],
                         capture_output=True, text=True)
    assert out.returncode == 0 and f"#{stuck.id}" in out.stdout
    with affviz.open_dataset(root) as ds:
        assert ds.unsaved == [] and [e.status for e in ds.history(sid)] == ["dropped"]
        ds.flush()   # nothing left to write


def test_damaged_journal_opens_read_only_with_a_fix_and_can_be_moved_aside(tmp_path):
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    with affviz.open_dataset(root) as ds:
        sid = ds.ids[0]
        aff = sorted(ds[sid].labels)[0]
        ds.save_labels(sid, aff, _soft(ds[sid].num_points))
    journal = root / ".affviz" / "journal.sqlite"
    for suffix in ("-wal", "-shm"):
        (root / ".affviz" / f"journal.sqlite{suffix}").unlink(missing_ok=True)
    journal.write_bytes(b"this is not a database" * 100)
    files = {p: p.read_bytes() for p in root.iterdir() if p.is_file()}
    ds = affviz.open_dataset(root)
    assert any("journal" in str(p) and "damaged" in str(p) for p in ds.problems)
    assert len(ds) > 0 and ds[sid].labels[aff] is not None
    with pytest.raises(ReadOnlyError) as err:
        ds.save_labels(sid, aff, _soft(ds[sid].num_points, 1))
    assert "journal.sqlite" in str(err.value) and "--move-aside" in str(err.value)
    assert ds.history() == [] and ds.unsaved == []
    ds.close()
    assert {p: p.read_bytes() for p in root.iterdir() if p.is_file()} == files
    info = subprocess.run([sys.executable, "-m", "affviz.cli", "info", str(root)], capture_output=True, text=True)
    assert info.returncode == 0 and "damaged" in info.stdout + info.stderr
    out = subprocess.run([sys.executable, "-m", "affviz.cli", "journal", str(root), "--move-aside"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    kept = list((root / ".affviz").glob("journal.damaged-*.sqlite"))
    assert len(kept) == 1 and kept[0].read_bytes().startswith(b"this is not a database")
    with affviz.open_dataset(root) as ds:
        assert ds.problems == [] or not any("journal" in str(p) for p in ds.problems)
        ds.save_labels(sid, aff, _soft(ds[sid].num_points, 2))


# --- 12. a killed writer's temp files; read-only copies without the -shm file -----------------------------------
def test_a_killed_writers_temp_file_is_removed_on_the_next_open(tmp_path):
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    with affviz.open_dataset(root) as ds:
        ds.save_labels(ds.ids[0], sorted(ds[ds.ids[0]].labels)[0], _soft(ds[ds.ids[0]].num_points))
    stale = root / f".anno_train.pkl{TMP_MARK}4242-deadbeef"
    stale.write_bytes(b"half a pickle")
    with affviz.open_dataset(root):
        pass
    assert not stale.exists()


def test_temp_files_of_a_live_writer_are_left_alone(tmp_path):
    import fcntl

    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    with affviz.open_dataset(root) as ds:
        ds.save_labels(ds.ids[0], sorted(ds[ds.ids[0]].labels)[0], _soft(ds[ds.ids[0]].num_points))
    live = root / f".anno_train.pkl{TMP_MARK}4243-cafebabe"
    live.write_bytes(b"being written")
    code = f"import affviz; affviz.open_dataset({str(root)!r}).close(); print('opened')"
    with open(root / ".affviz" / "lock", "a+b") as f:
        fcntl.flock(f, fcntl.LOCK_EX)   # a writer at work, as another process holds it
        child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
        time.sleep(3)   # the opening waits for the writer to finish (it reads no half-written file) ...
        assert child.poll() is None and live.exists()
    assert child.communicate(timeout=HANG_S)[0].strip() == "opened"
    assert live.exists()   # ... and never deletes a temp file a writer may still be using


def test_read_only_copy_without_shm_still_shows_journaled_edits(tmp_path):
    root = tmp_path / "native"
    fx_native.build_native(root)
    ds = affviz.open_dataset(root)
    s = next(s for s in ds if s.labels)
    aff = sorted(s.labels)[0]
    values = _soft(s.num_points, 5)
    ds.save_labels(s.id, aff, values, write=False)   # only in the journal (its WAL file, not yet checkpointed)
    wal = root / ".affviz" / "journal.sqlite-wal"
    assert wal.exists() and wal.stat().st_size > 0
    copy = tmp_path / "copy"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns("*-shm"))
    ds.close()
    # The copy is read-only: a read-only bind mount (root ignores permission bits), as in the suite's other tests.
    mnt = tmp_path / "ro"
    mnt.mkdir()
    if subprocess.run(["mount", "--bind", "-o", "ro", str(copy), str(mnt)], capture_output=True).returncode != 0:
        pytest.skip("needs a read-only bind mount (root in a mount namespace)")
    try:
        with affviz.open_dataset(mnt) as ro:
            np.testing.assert_array_equal(ro[s.id].labels[aff], values)
            assert ro.unsaved == [(s.id, aff)] and [e.author for e in ro.history(s.id)]
            with pytest.raises(ReadOnlyError):
                ro.save_labels(s.id, aff, values)
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)   # lazy: a handle still open must not leave it mounted
    assert not (copy / ".affviz" / "journal.sqlite-shm").exists()
    with sqlite3.connect(copy / ".affviz" / "journal.sqlite") as db:
        assert db.execute("SELECT COUNT(*) FROM edits").fetchone()[0] == 1
