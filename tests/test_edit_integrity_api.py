"""The Dataset and Journal side of issue 11 (findings 1, 2, 10): files rewritten on disk by another program become
journaled edits (so a stale save conflicts), per-channel versions, explicit restore / undo with an author, and an
affordance added to the native manifest (refused, with the reason, by formats with a fixed list)."""
import json
import os
import pickle

import numpy as np
import pytest

import affviz
from affviz.core.errors import ConflictError, LabelError, ReadOnlyError
from affviz.formats.dataset import OUTSIDE
from tests.fixtures import laso as fx_laso
from tests.fixtures import native as fx_native


@pytest.fixture
def laso(tmp_path):
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    return root


def _rewrite(root, sid, aff, value, *, other=None):
    """What a script that knows nothing of affviz does: load the pickle, change masks, write it back."""
    split, shape = sid.split("/")
    path = root / f"anno_{split}.pkl"
    with open(path, "rb") as f:
        anno = pickle.load(f)
    for e in anno:
        if e["shape_id"] == shape and e["affordance"] == aff:
            e["mask"] = np.full_like(np.asarray(e["mask"]), value)
        elif other is not None and e["shape_id"] == other:
            e["mask"] = np.full_like(np.asarray(e["mask"]), 0.5)
    with open(path, "wb") as f:
        pickle.dump(anno, f, protocol=4)
    st = os.stat(path)   # a rewrite within one mtime tick is still seen (the size or inode differ), but be sure
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))


def _channel(ds):
    sid = next(s.id for s in ds if s.id.startswith("train/") and s.labels)
    return sid, sorted(ds[sid].labels)[0]


def test_a_file_rewritten_on_disk_is_read_again_and_journaled_so_a_stale_save_conflicts(laso):
    ds = affviz.open_dataset(laso)
    sid, aff = _channel(ds)
    n = ds[sid].num_points
    ds.save_labels(sid, aff, np.zeros(n), author="ana")          # the journal exists: changes get a version
    base = ds.label_version(sid, aff)
    other = next(s for s in ds.ids if s.startswith("train/") and s != sid).split("/")[1]
    _rewrite(laso, sid, aff, 0.75, other=other)
    np.testing.assert_array_equal(ds.sample(sid).labels[aff], np.full(n, 0.75, np.float32))
    last = ds.channel_history(sid, aff)[-1]
    assert (last.tool, last.author, last.status, last.version) == (OUTSIDE, OUTSIDE, "written", 2)
    with pytest.raises(ConflictError):
        ds.save_labels(sid, aff, np.ones(n), expected_version=base)
    # A save from the new version keeps the file's other entries as the script left them.
    ds.save_labels(sid, aff, np.ones(n), expected_version=ds.label_version(sid, aff))
    ds.close()
    split, shape = sid.split("/")
    with open(laso / f"anno_{split}.pkl", "rb") as f:
        anno = pickle.load(f)
    assert all(np.all(np.asarray(e["mask"]) == 0.5) for e in anno if e["shape_id"] == other)
    # History can undo the outside change: back to the zeros saved before it.
    with affviz.open_dataset(laso) as again:
        again.revert(last.id, author="ana")
        np.testing.assert_array_equal(again[sid].labels[aff], np.zeros(n, np.float32))


def test_without_a_journal_a_rewritten_file_is_only_read_again(laso):
    with affviz.open_dataset(laso) as ds:
        sid, aff = _channel(ds)
        ds.sample(sid)
        _rewrite(laso, sid, aff, 0.25)
        assert ds.refresh() == [s for s in ds.ids if s.startswith(sid.split("/")[0] + "/")]
        assert np.all(ds[sid].labels[aff] == 0.25)
        assert not (laso / ".affviz").exists()       # reading never creates the journal
        assert ds.refresh() == []


def test_per_channel_versions_restore_and_undo_with_an_author(laso):
    with affviz.open_dataset(laso) as ds:
        sid, aff = _channel(ds)
        other = next(s.id for s in ds if s.id != sid and s.labels)
        n, orig = ds[sid].num_points, ds[sid].labels[aff].copy()
        ds.save_labels(other, sorted(ds[other].labels)[0], np.zeros(ds[other].num_points))   # journal id 1
        e1 = ds.save_labels(sid, aff, np.full(n, 0.2), author="ana")
        e2 = ds.save_labels(sid, aff, np.full(n, 0.4), author="ana", note="second")
        assert (e1.id, e1.version, e2.id, e2.version) == (2, 1, 3, 2)
        assert ds.channel_version(sid, aff) == 2
        r = ds.restore(e1.id, author="bob")                  # the state after edit #2
        assert r.version == 3 and np.all(ds[sid].labels[aff] == np.float32(0.2))
        u = ds.revert(e1.id, author="cy")                    # undo edit #2: the state before it
        np.testing.assert_array_equal(ds[sid].labels[aff], orig)
        ds.save_labels(sid, aff, np.ones(n))
        o = ds.restore_original(sid, aff, author="dee")
        np.testing.assert_array_equal(ds[sid].labels[aff], orig)
        hist = ds.channel_history(sid, aff)
        assert [e.version for e in hist] == [1, 2, 3, 4, 5, 6]
        assert [(e.author, e.tool) for e in hist[2:4]] == [("bob", "restore"), ("cy", "undo")]
        assert hist[2].note == "restore the state after edit #2 (version 1)"
        assert hist[3].note == "undo edit #2 (back to version 0)" and u.reverts == e1.id
        assert o.note == "restore the original (as first opened)"
        with pytest.raises(ConflictError):
            ds.restore(e2.id, expected_version=e2.id)        # the channel moved on since
        with pytest.raises(affviz.AffvizError, match="to='before'"):
            ds.revert(e1.id, to="sideways")


def test_add_affordance_writes_the_native_manifest_and_other_formats_say_why_not(tmp_path, laso):
    root = tmp_path / "native"
    fx_native.build_native(root)
    with affviz.open_dataset(root) as ds:
        assert "tilt_open" not in ds.affordances
        assert ds.add_affordance("Tilt open") == "tilt_open"
        assert ds.add_affordance("tilt_open") == "tilt_open"   # already there: nothing changes
        with pytest.raises(LabelError):
            ds.add_affordance("../etc")
        assert "tilt_open" in ds.affordances
        ds.save_labels("bag_1", "tilt_open", np.ones(ds["bag_1"].num_points))
    manifest = json.loads((root / "affviz.json").read_text())
    assert manifest["affordances"].count("tilt_open") == 1 and manifest["x_custom"] == {"keep": [1, 2.5, "three"]}
    with affviz.open_dataset(root) as ds:
        assert "tilt_open" in ds.affordances and np.all(ds["bag_1"].labels["tilt_open"] == 1)
    with affviz.open_dataset(laso) as ds, pytest.raises(ReadOnlyError, match="fixed list of affordances"):
        ds.add_affordance("tilt_open")


def test_tools_of_a_save_are_only_the_steps_that_survive_undo(laso):
    from affviz.app.edit_controller import EditController
    from affviz.app.panes import normalise

    with affviz.open_dataset(laso) as ds:
        s = ds[0]
        aff = sorted(s.labels)[0]
        ctl = EditController(ds, key="t", author="ana")
        ctl.open(s, aff, normalise(s.points)[0])
        ctl.dab(0, radius=0.1, value=1.0, mode="set")
        ctl.undo()
        ctl.binarize(0.5)
        assert ctl.tools == ["binarize"]
        edit = ctl.save()
        assert edit.tool == "binarize" and (ctl.base_version, ctl.base_number) == (edit.id, 1)
