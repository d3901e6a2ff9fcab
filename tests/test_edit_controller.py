"""Editing mode without a browser: drafts journaled on every operation, save through ``save_labels`` with the
version editing began at, conflicts, recovery of another session's draft, the "unsaved changes" count."""
import pickle

import numpy as np
import pytest

import affviz
from affviz.app.edit_controller import EditController
from affviz.app.panes import normalise
from affviz.core.editing import Camera
from affviz.store import Journal
from tests.fixtures import laso as fx_laso


@pytest.fixture
def root(tmp_path):
    fx_laso.make_laso(tmp_path / "laso")
    return tmp_path / "laso"


@pytest.fixture
def ds(root):
    with affviz.open_dataset(root) as d:
        yield d


def open_first(ds, key="tab-a", author="ana"):
    s = ds[0]
    aff = sorted(s.labels)[0]
    ctl = EditController(ds, key=key, author=author)
    ctl.open(s, aff, normalise(s.points)[0])
    return ctl, s, aff


def anno_mask(root, split, sid_shape, aff):
    with open(root / f"anno_{split}.pkl", "rb") as f:
        anno = pickle.load(f)
    return next(np.asarray(e["mask"]) for e in anno if e["shape_id"] == sid_shape and e["affordance"] == aff)


def test_every_operation_is_a_durable_draft_until_saved(ds, root):
    ctl, s, aff = open_first(ds)
    before = s.labels[aff].copy()
    ctl.dab(0, radius=0.1, value=0.0, mode="set")
    assert ctl.unsaved == 1
    # Another process sees the draft at once (it is committed, not cached).
    j = Journal(root / ".affviz" / "journal.sqlite")
    (d,) = j.drafts(s.id, aff)
    assert (d.session, d.author, d.tool, d.operations, d.base_version) == ("tab-a", "ana", "brush-set", 1, 0)
    np.testing.assert_array_equal(j.draft_values("tab-a", s.id, aff), ctl.values)
    # A stroke is journaled at its end, as one step.
    ctl.begin_stroke("brush-set")
    for i in (5, 6, 7):
        ctl.dab(i, radius=0.05, value=1.0)
    assert j.drafts(s.id, aff)[0].operations == 1
    assert ctl.end_stroke()
    assert ctl.unsaved == 2 and j.drafts(s.id, aff)[0].operations == 2
    # The dataset file is untouched until Save.
    assert not (root / ".affviz" / "originals").exists()
    ds2 = affviz.open_dataset(root)
    np.testing.assert_array_equal(ds2.sample(s.id).labels[aff], before)
    edit = ctl.save(note="handle")
    assert edit.tool == "brush-set" and edit.author == "ana" and ctl.unsaved == 0 and ctl.base_version == edit.id
    assert j.drafts() == []
    np.testing.assert_array_equal(affviz.open_dataset(root).sample(s.id).labels[aff], ctl.values)
    # ... and so does plain pickle, reading LASO's own file.
    np.testing.assert_allclose(anno_mask(root, s.split, s.id.split("/")[-1], aff), ctl.values)
    j.close()
    ds2.close()


def test_undo_back_to_saved_drops_the_draft_and_redo_brings_it_back(ds):
    ctl, s, aff = open_first(ds)
    ctl.dab(0, radius=0.2, value=0.0)
    assert ds.drafts(s.id, aff)
    assert ctl.undo() and not ctl.dirty and ctl.unsaved == 0
    assert ds.drafts(s.id, aff) == []
    assert ctl.redo() and ctl.unsaved == 1
    assert ds.drafts(s.id, aff)[0].operations == 1


def test_unsaved_count_after_undoing_past_a_save_and_branching(ds):
    ctl, s, aff = open_first(ds)
    for i in range(3):
        ctl.dab(i * 50, radius=0.1, value=float(i % 2))
    ctl.save()
    ctl.undo()
    ctl.undo()
    assert ctl.unsaved == 2
    ctl.binarize(0.5)       # a new branch: the save point is now 2 undos + 1 new step away
    assert ctl.unsaved == 3


def test_whole_channel_tools_selection_and_reset(ds):
    ctl, s, aff = open_first(ds)
    cam = Camera.look_at((0, -4, 0), (0, 0, 0), fov=0.6, aspect=1.0)
    n = ctl.select_box((0.4, 0.4), (0.6, 0.6), camera=cam, visible_only=False)
    assert 0 < n < s.num_points
    assert ctl.apply_selection("set", 1.0)
    assert np.all(ctl.values[ctl.selection] == 1.0)
    grown = ctl.grow_selection()
    assert grown > n and ctl.shrink_selection() <= grown
    assert ctl.apply_selection("clear")
    assert np.all(ctl.values[ctl.selection] == 0.0)
    ctl.deselect()
    assert ctl.smooth()
    assert ctl.binarize(0.5) and set(np.unique(ctl.values)) <= {0.0, 1.0}
    other = next((a for a in s.labels if a != aff), None)
    if other is not None:
        assert ctl.set_values(s.labels[other], f"copy:{other}")
        np.testing.assert_array_equal(ctl.values, s.labels[other])
    seed = int(np.argmax(ctl.values))
    ctl.fill(seed, threshold=0.5, value=0.25)
    assert ctl.reset_to_saved() and not ctl.dirty
    assert ds.drafts() == []


def test_stale_save_is_refused_then_overwrite_writes(ds, root):
    a, s, aff = open_first(ds, key="tab-a", author="ana")
    b, _, _ = open_first(ds, key="tab-b", author="ben")
    a.dab(0, radius=0.2, value=0.0)
    b.dab(0, radius=0.2, value=1.0)
    a.save()
    with pytest.raises(affviz.ConflictError):
        b.save()
    assert b.dirty and ds.drafts(s.id, aff, session="tab-b")   # nothing lost: b's draft is still there
    np.testing.assert_array_equal(ds.sample(s.id).labels[aff], a.values)
    b.save(overwrite=True)
    np.testing.assert_array_equal(affviz.open_dataset(root).sample(s.id).labels[aff], b.values)


def test_a_dead_sessions_draft_is_recovered_with_its_base_version(root):
    ds = affviz.open_dataset(root)
    a, s, aff = open_first(ds, key="old-tab")
    a.dab(3, radius=0.15, value=0.0)
    a.dab(9, radius=0.15, value=0.0)
    painted = a.values.copy()
    ds.close()                       # the server stops without saving

    ds = affviz.open_dataset(root)
    b, s, aff = open_first(ds, key="new-tab")
    found = b.recoverable(s, aff)
    assert found is not None
    draft, values = found
    assert draft.operations == 2 and draft.session == "old-tab"
    np.testing.assert_array_equal(values, painted)
    b.recover(draft, values)
    np.testing.assert_array_equal(b.values, painted)
    assert b.unsaved == 2
    assert [d.session for d in ds.drafts(s.id, aff)] == ["new-tab"]
    assert b.undo() and not b.dirty      # the recovery is one undoable step
    b.redo()
    b.save()
    np.testing.assert_array_equal(affviz.open_dataset(root).sample(s.id).labels[aff], painted)


def test_a_draft_equal_to_the_saved_labels_is_dropped_not_offered(ds):
    s = ds[0]
    aff = sorted(s.labels)[0]
    ds.put_draft("crashed-after-save", s.id, aff, s.labels[aff], base_version=0, operations=1)
    ctl = EditController(ds, key="tab")
    assert ctl.recoverable(s, aff) is None
    assert ds.drafts() == []


def test_read_only_dataset_refuses_to_open_an_unwritable_channel(ds):
    s = ds[0]
    missing = next(a for a in ds.affordances if a not in s.labels)
    ctl = EditController(ds)
    with pytest.raises(affviz.ReadOnlyError):
        ctl.open(s, missing, normalise(s.points)[0])


def test_fill_by_colour_selects_the_clicked_colours_connected_region(tmp_path):
    """On a two-colour picture (blue, with two green squares apart) a click on a green pixel selects that square
    only; without Contiguous both squares; Within selection keeps it inside the selection; Set then edits exactly
    the selected pixels, as one undoable step."""
    from tests.e2e import umd2d

    umd2d.write_umd(tmp_path / "umd")
    with affviz.open_dataset(tmp_path / "umd") as ds:
        s = ds.sample(umd2d.IDS[0])
        ctl = EditController(ds, key="tab-a", author="ana")
        ctl.open(s, "cut", normalise(s.points)[0])
        h, w = umd2d.H, umd2d.W
        image = np.zeros((h, w, 3), np.uint8)
        image[:] = umd2d.BLUE
        image[4:12, 30:40] = umd2d.GREEN            # the square clicked
        image[20:28, 30:40] = (45, 175, 65)         # another green square, a shade off, not touching it
        left = np.zeros((h, w), bool)
        left[4:12, 30:40] = True
        right = np.zeros((h, w), bool)
        right[20:28, 30:40] = True
        seed = 6 * w + 33                            # pixel (row 6, col 33)

        assert ctl.select_color(image, seed, tolerance=20) == left.sum()
        np.testing.assert_array_equal(ctl.selection, left.ravel())
        # Tolerance is an RGB distance: the other square is sqrt(5² + 5² + 5²) ≈ 8.7 away.
        assert ctl.select_color(image, seed, tolerance=20, contiguous=False) == left.sum() + right.sum()
        np.testing.assert_array_equal(ctl.selection, (left | right).ravel())
        assert ctl.select_color(image, seed, tolerance=5, contiguous=False) == left.sum()

        # Within selection: only the part of the region inside the current selection.
        inside = np.zeros((h, w), bool)
        inside[:, :35] = True
        ctl.selection = inside.ravel()
        assert ctl.select_color(image, seed, tolerance=20, within_selection=True) == (left & inside).sum()
        np.testing.assert_array_equal(ctl.selection, (left & inside).ravel())
        ctl.deselect()
        with pytest.raises(affviz.AffvizError, match="nothing is selected"):
            ctl.select_color(image, seed, tolerance=20, within_selection=True)
        with pytest.raises(affviz.AffvizError, match="pixels"):
            ctl.select_color(image[:, :10], seed, tolerance=20)

        # The selection feeds Set / Undo like a box's.
        before = ctl.values.copy()
        ctl.select_color(image, seed, tolerance=20)
        assert ctl.apply_selection("set", 1.0)
        changed = ctl.values != before
        assert changed.any() and not changed[~left.ravel()].any()
        assert (ctl.values[left.ravel()] == 1.0).all()
        ctl.undo()
        np.testing.assert_array_equal(ctl.values, before)
