"""LASO format (docs/formats.md §1): reading, tasks, the unseen setting, writing back, and bad input."""
from __future__ import annotations

import csv
import pickle
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

import affviz
from affviz.core.errors import FormatError, ReadOnlyError, WriteError
from affviz.formats import detect_format, laso
from tests.fixtures.laso import load, make_laso, question, write_questions

SPLITS = ("train", "val", "test")


@pytest.fixture
def data(tmp_path):
    root = tmp_path / "laso"
    return root, make_laso(root)


def dump(path: Path, obj, protocol: int = 4) -> None:
    with open(path, "wb") as f:
        pickle.dump(obj, f, protocol=protocol)


def problems_text(ds) -> str:
    return "\n".join(str(p) for p in ds.problems)


# --- reading -----------------------------------------------------------------------------------------------

def test_sniffing_picks_laso(data, tmp_path):
    root, _ = data
    assert detect_format(root) == "laso"
    ds = affviz.open_dataset(root)
    assert ds.format == "laso" and ds.splits == list(SPLITS) and ds.problems == []
    assert not laso.detect(tmp_path)


def test_samples_are_shapes_with_their_entries(data):
    root, w = data
    ds = affviz.open_dataset(root)
    for split in SPLITS:
        anno, objects = w["anno"][split], w["objects"][split]
        shape_ids = list(dict.fromkeys(e["shape_id"] for e in anno))
        assert [sid for sid in ds.ids if sid.startswith(split + "/")] == [f"{split}/{s}" for s in shape_ids]
        for shape_id in shape_ids:
            s = ds[f"{split}/{shape_id}"]
            assert s.split == split and ds.split_of(s.id) == split
            mine = [e for e in anno if e["shape_id"] == shape_id]
            assert s.object_class == mine[0]["class"] == ds.class_of(s.id)
            assert s.points.dtype == np.float32 and np.array_equal(s.points, objects[shape_id])
            assert list(s.labels) == [e["affordance"] for e in mine]
            for e in mine:
                assert np.array_equal(s.labels[e["affordance"]], e["mask"])
                assert s.questions[e["affordance"]] == [question(e["class"], e["affordance"], k) for k in range(15)]
                assert s.meta["question_columns"][e["affordance"]] == {
                    "Source": "expert" if e["affordance"] != "pour" else "gpt-4, checked"}
    assert ds.affordances[:18] == list(laso.AFFORDANCES)
    assert set(ds.classes) == {"mug", "chair", "scissors", "vase", "door", "bottle"}


def test_tasks_follow_the_anno_lists(data):
    root, w = data
    ds = affviz.open_dataset(root)
    total = 0
    for split in SPLITS:
        anno = w["anno"][split]
        tasks = ds.tasks(split)
        total += len(anno)
        assert len(tasks) == len(anno)
        for i, (t, e) in enumerate(zip(tasks, anno)):
            assert t.id == f"{split}/{i}" and t.split == split
            assert t.sample_id == f"{split}/{e['shape_id']}" and t.affordance == e["affordance"]
            assert t.question == question(e["class"], e["affordance"], 0)   # Question0 for every split
    assert len(ds.tasks()) == total


@pytest.mark.parametrize("bom", [True, False])
def test_question_csv_with_or_without_bom(tmp_path, bom):
    root = tmp_path / "d"
    make_laso(root, bom=bom)
    raw = (root / "Affordance-Question.csv").read_bytes()
    assert raw.startswith(b"\xef\xbb\xbf") == bom
    ds = affviz.open_dataset(root)
    assert ds.problems == [] and all(t.question for t in ds.tasks())


def test_missing_question_row_is_a_problem(tmp_path):
    root = tmp_path / "d"
    make_laso(root)
    write_questions(root / "Affordance-Question.csv", skip=(("mug", "pour"),))
    ds = affviz.open_dataset(root)
    [p] = ds.problems
    assert p.file.endswith("Affordance-Question.csv") and "mug" in str(p) and "pour" in str(p)
    for t in ds.tasks():
        cls = ds.class_of(t.sample_id)
        assert (t.question is None) == ((cls, t.affordance) == ("mug", "pour"))


def test_missing_question_file_is_a_problem(data):
    root, w = data
    (root / "Affordance-Question.csv").unlink()
    ds = affviz.open_dataset(root)
    assert "Affordance-Question.csv" in problems_text(ds)
    assert len(ds.tasks("train")) == len(w["anno"]["train"]) and all(t.question is None for t in ds.tasks())


def test_garbage_question_file_raises(data):
    root, _ = data
    (root / "Affordance-Question.csv").write_bytes(b"\xff\xfe\x00garbage\x81\x82")
    with pytest.raises(FormatError, match="Affordance-Question.csv"):
        affviz.open_dataset(root)


def test_split_without_objects_file_is_left_out(data):
    root, _ = data
    (root / "objects_val.pkl").unlink()
    ds = affviz.open_dataset(root)
    assert ds.splits == ["train", "test"] and "objects_val.pkl" in problems_text(ds)


# --- the unseen setting ---------------------------------------------------------------------------------

def test_unseen_drops_pairs_from_train_only(tmp_path):
    root = tmp_path / "d"
    w = make_laso(root, classes=("mug", "keyboard", "chair", "bag"))
    seen = affviz.open_dataset(root)
    unseen = affviz.open_dataset(root, setting="unseen")
    dropped = {(a, c) for a, cs in laso.UNSEEN_TRAIN_DROPS.items() for c in cs}
    train = w["anno"]["train"]
    kept = [(i, e) for i, e in enumerate(train) if (e["affordance"], e["class"]) not in dropped]
    assert 0 < len(kept) < len(train)
    assert [t.id for t in unseen.tasks("train")] == [f"train/{i}" for i, _ in kept]
    for split in ("val", "test"):
        assert [t.id for t in unseen.tasks(split)] == [t.id for t in seen.tasks(split)]
    # Every pair of a keyboard (press) and of a mug is dropped: their train shapes disappear, not their test ones.
    for cls in ("keyboard", "mug"):
        assert not any(unseen.class_of(s) == cls for s in unseen.ids if s.startswith("train/"))
        assert any(unseen.class_of(s) == cls for s in unseen.ids if s.startswith("test/"))
    # A chair loses `support` in train only and keeps its other labels; a bag loses nothing.
    chair = next(s for s in unseen.ids if s.startswith("train/") and unseen.class_of(s) == "chair")
    assert set(seen[chair].labels) == {"sit", "support", "move"} and set(unseen[chair].labels) == {"sit", "move"}
    test_chair = next(s for s in unseen.ids if s.startswith("test/") and unseen.class_of(s) == "chair")
    assert set(unseen[test_chair].labels) == {"sit", "support", "move"}
    bag = next(s for s in unseen.ids if s.startswith("train/") and unseen.class_of(s) == "bag")
    assert set(unseen[bag].labels) == {"grasp", "lift", "contain"}


def test_unseen_write_keeps_dropped_entries(tmp_path):
    root = tmp_path / "d"
    w = make_laso(root, classes=("chair",))
    ds = affviz.open_dataset(root, setting="unseen")
    sid = ds.ids[0]
    with pytest.raises(ReadOnlyError, match="one anno entry per labelled"):
        ds.save_labels(sid, "support", np.zeros(2048))   # dropped in unseen train: not writable
    ds.save_labels(sid, "sit", np.full(2048, 0.25))
    after = load(root / "anno_train.pkl")
    assert len(after) == len(w["anno"]["train"])
    for a, b in zip(after, w["anno"]["train"]):
        if f"train/{b['shape_id']}" == sid and b["affordance"] == "sit":
            assert np.all(a["mask"] == np.float32(0.25))
        else:
            assert a.keys() == b.keys() and np.array_equal(a["mask"], b["mask"])


def test_unknown_setting_raises(data):
    with pytest.raises(affviz.AffvizError, match="setting"):
        affviz.open_dataset(data[0], setting="novel")


# --- writing ----------------------------------------------------------------------------------------------

def assert_only_edited(root: Path, written: dict, split: str, edited: dict[int, np.ndarray]) -> None:
    after = load(root / f"anno_{split}.pkl")
    before = written["anno"][split]
    assert len(after) == len(before)
    for i, (a, b) in enumerate(zip(after, before)):
        assert list(a) == list(b)
        assert a["shape_id"] == b["shape_id"] and a["class"] == b["class"] and a["affordance"] == b["affordance"]
        assert a["mask"].dtype == b["mask"].dtype and a["mask"].shape == b["mask"].shape
        if i in edited:
            assert np.array_equal(a["mask"].reshape(-1), edited[i]) and not np.array_equal(a["mask"], b["mask"])
        else:
            assert np.array_equal(a["mask"], b["mask"])


@pytest.mark.parametrize("protocol", [0, 1, 2, 4, 5])
def test_write_changes_only_the_edited_mask(tmp_path, protocol):
    root = tmp_path / "d"
    w = make_laso(root, protocol=protocol)
    untouched = {p.name: p.read_bytes() for p in root.iterdir() if p.name != "anno_train.pkl"}
    ds = affviz.open_dataset(root)
    e = w["anno"]["train"][3]
    values = np.linspace(0, 1, 2048, dtype=np.float32)
    ds.save_labels(f"train/{e['shape_id']}", e["affordance"], values, author="test")
    assert_only_edited(root, w, "train", {3: values})
    raw = (root / "anno_train.pkl").read_bytes()
    assert (raw[:2] == bytes([0x80, protocol])) if protocol >= 2 else raw[:1] == (b"]" if protocol else b"(")
    for name, content in untouched.items():        # objects_*.pkl, other anno files, the csv: byte-identical
        assert (root / name).read_bytes() == content, name
    assert (root / ".affviz" / "originals" / "anno_train.pkl").exists()


def numpy_1_pickle(obj, protocol: int = 2) -> bytes:
    """``obj`` pickled as numpy 1.x writes it: its arrays name ``numpy.core.multiarray``. Protocols 0-2 spell
    globals as text lines, so the numpy 2 name can be swapped without touching any length field."""
    raw = pickle.dumps(obj, protocol=protocol)
    assert b"numpy._core.multiarray" in raw
    return raw.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")


@pytest.mark.parametrize("protocol", [0, 2])
def test_numpy_1_pickles_are_rewritten_with_numpy_1_names(data, protocol):
    # The reference code pins numpy < 1.26.1, which cannot load the numpy._core names that numpy 2 writes.
    root, w = data
    (root / "anno_val.pkl").write_bytes(numpy_1_pickle(w["anno"]["val"], protocol))
    ds = affviz.open_dataset(root)
    assert ds.problems == []
    e = w["anno"]["val"][1]
    assert np.array_equal(ds[f"val/{e['shape_id']}"].labels[e["affordance"]], e["mask"])
    ds.save_labels(f"val/{e['shape_id']}", e["affordance"], np.full(2048, 0.5))
    raw = (root / "anno_val.pkl").read_bytes()
    assert b"numpy.core.multiarray" in raw and b"numpy._core" not in raw
    assert_only_edited(root, w, "val", {1: np.full(2048, 0.5)})
    # Other files keep numpy 2's own names: nothing is renamed for good.
    ds.save_labels(f"test/{w['anno']['test'][0]['shape_id']}", w["anno"]["test"][0]["affordance"], np.zeros(2048))
    assert b"numpy._core.multiarray" in (root / "anno_test.pkl").read_bytes()
    assert pickle.dumps(np.zeros(1)).count(b"numpy._core") == 1


def test_write_keeps_dtype_and_shape(tmp_path):
    root = tmp_path / "d"
    w = make_laso(root)
    anno = w["anno"]["val"]
    anno[0]["mask"] = anno[0]["mask"].astype(np.float64)
    anno[1]["mask"] = anno[1]["mask"].reshape(-1, 1)
    anno[1]["extra"] = {"annotator": 7}           # unknown keys are kept
    dump(root / "anno_val.pkl", anno)
    ds = affviz.open_dataset(root)
    assert ds.problems == []
    ds.save_labels(f"val/{anno[0]['shape_id']}", anno[0]["affordance"], np.full(2048, 0.5))
    ds.save_labels(f"val/{anno[1]['shape_id']}", anno[1]["affordance"], np.full(2048, 0.75))
    after = load(root / "anno_val.pkl")
    assert after[0]["mask"].dtype == np.float64 and np.all(after[0]["mask"] == 0.5)
    assert after[1]["mask"].shape == (2048, 1) and np.all(after[1]["mask"] == np.float32(0.75))
    assert after[1]["extra"] == {"annotator": 7} and list(after[1]) == list(anno[1])
    assert_only_edited(root, w, "val", {0: np.full(2048, 0.5), 1: np.full(2048, 0.75)})


def test_edit_close_reopen_and_revert(data):
    root, w = data
    e = w["anno"]["test"][2]
    sid, aff = f"test/{e['shape_id']}", e["affordance"]
    values = np.random.default_rng(1).random(2048).astype(np.float32)
    with affviz.open_dataset(root) as ds:
        edit = ds.save_labels(sid, aff, values)
        assert np.array_equal(ds[sid].labels[aff], values)
    with affviz.open_dataset(root) as ds:
        assert np.array_equal(ds[sid].labels[aff], values) and ds.unsaved == []
        ds.revert(edit.id)
        assert np.array_equal(ds[sid].labels[aff], e["mask"])
    assert np.array_equal(load(root / "anno_test.pkl")[2]["mask"], e["mask"])
    with affviz.open_dataset(root) as ds:
        assert np.array_equal(ds[sid].labels[aff], e["mask"])


def test_duplicate_entries_all_get_the_edit(data):
    root, w = data
    anno = w["anno"]["train"]
    anno.append(dict(anno[0], mask=anno[0]["mask"] * 0.5))
    dump(root / "anno_train.pkl", anno)
    ds = affviz.open_dataset(root)
    assert "second entry" in problems_text(ds) and f"entry {len(anno) - 1}" in problems_text(ds)
    sid = f"train/{anno[0]['shape_id']}"
    assert np.array_equal(ds[sid].labels[anno[0]["affordance"]], anno[0]["mask"])   # the first is shown
    ds.save_labels(sid, anno[0]["affordance"], np.ones(2048))
    assert_only_edited(root, w, "train", {0: np.ones(2048), len(anno) - 1: np.ones(2048)})


def test_affordance_without_entry_is_not_writable(data):
    root, w = data
    e = w["anno"]["train"][0]                         # a mug: it has no `sit` entry
    ds = affviz.open_dataset(root)
    before = (root / "anno_train.pkl").read_bytes()
    with pytest.raises(ReadOnlyError) as err:
        ds.save_labels(f"train/{e['shape_id']}", "sit", np.zeros(2048))
    assert "one anno entry per labelled (shape, affordance) pair" in str(err.value)
    assert "anno_train.pkl" in str(err.value)
    assert ds.history() == [] and (root / "anno_train.pkl").read_bytes() == before


def test_failed_write_leaves_memory_and_file_unchanged(data, monkeypatch):
    root, w = data
    e = w["anno"]["train"][0]
    sid, aff = f"train/{e['shape_id']}", e["affordance"]
    ds = affviz.open_dataset(root)
    before = (root / "anno_train.pkl").read_bytes()

    def full_disk(self, path, write):
        raise WriteError("cannot write: the disk is full", file=path)

    monkeypatch.setattr("affviz.store.Store.replace", full_disk)
    with pytest.raises(WriteError):
        ds.save_labels(sid, aff, np.zeros(2048))
    assert (root / "anno_train.pkl").read_bytes() == before
    assert np.array_equal(ds._backend.read_sample(sid).labels[aff], e["mask"])
    assert ds.unsaved == [(sid, aff)]
    monkeypatch.undo()
    ds.flush()
    assert np.all(load(root / "anno_train.pkl")[0]["mask"] == 0)


# --- bad input ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["anno_train.pkl", "objects_test.pkl"])
def test_corrupt_pickle_raises(data, name):
    root, _ = data
    (root / name).write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(FormatError) as err:
        affviz.open_dataset(root)
    assert name in str(err.value)


@pytest.mark.parametrize("name", ["anno_val.pkl", "objects_train.pkl"])
def test_truncated_pickle_raises(data, name):
    root, _ = data
    raw = (root / name).read_bytes()
    (root / name).write_bytes(raw[: len(raw) // 2])
    with pytest.raises(FormatError) as err:
        affviz.open_dataset(root)
    assert name in str(err.value) and "truncated" in str(err.value)


def test_wrong_type_pickle_raises(data):
    root, w = data
    dump(root / "anno_train.pkl", {"entries": w["anno"]["train"]})
    with pytest.raises(FormatError, match=r"anno_train.pkl.*holds a dict, expected a list"):
        affviz.open_dataset(root)
    dump(root / "anno_train.pkl", w["anno"]["train"])
    dump(root / "objects_train.pkl", list(w["objects"]["train"].values()))
    with pytest.raises(FormatError, match=r"objects_train.pkl.*holds a list, expected a dict"):
        affviz.open_dataset(root)


def test_pickle_with_foreign_classes_is_refused(data):
    root, w = data
    anno = w["anno"]["val"]
    anno[0] = dict(anno[0], note=Fraction(1, 3))
    dump(root / "anno_val.pkl", anno)
    with pytest.raises(FormatError, match=r"anno_val.pkl.*fractions.Fraction.*trusted=True"):
        affviz.open_dataset(root)
    assert affviz.open_dataset(root, trusted=True).problems == []


def bad_entry_dataset(root: Path, w: dict, index: int, change) -> affviz.Dataset:
    anno = w["anno"]["train"]
    change(anno[index])
    dump(root / "anno_train.pkl", anno)
    return affviz.open_dataset(root)


@pytest.mark.parametrize("change, words", [
    (lambda e: e.pop("mask"), "has no mask"),
    (lambda e: e.update(mask=e["mask"][:1024]), "mask has 1024 values, expected 2048"),
    (lambda e: e.update(affordance="fly"), "unknown affordance 'fly'"),
    (lambda e: e.update(mask=np.full(2048, np.nan, np.float32)), "NaN"),
])
def test_bad_entry_is_left_out(data, change, words):
    root, w = data
    n = len(w["anno"]["train"])
    ds = bad_entry_dataset(root, w, 4, change)
    [p] = ds.problems
    assert words in str(p) and p.file.endswith("anno_train.pkl") and p.entry == 4
    assert "anno_train.pkl entry 4" in str(p)
    ids = [t.id for t in ds.tasks("train")]
    assert len(ids) == n - 1 and "train/4" not in ids
    e = w["anno"]["train"][4]
    s = ds[f"train/{e['shape_id']}"]
    assert e.get("affordance") not in s.labels and s.labels    # the shape keeps its other labels


def test_entry_that_is_not_a_dict(data):
    root, w = data
    anno = w["anno"]["train"]
    anno[2] = ["not", "a", "dict"]
    dump(root / "anno_train.pkl", anno)
    ds = affviz.open_dataset(root)
    assert "anno_train.pkl entry 2" in problems_text(ds) and "expected a dict" in problems_text(ds)
    assert len(ds.tasks("train")) == len(anno) - 1


def test_nan_coordinates_leave_the_shape_out(data):
    root, w = data
    objects = w["objects"]["val"]
    shape_id = w["anno"]["val"][0]["shape_id"]
    objects[shape_id][17, 1] = np.nan
    dump(root / "objects_val.pkl", objects)
    ds = affviz.open_dataset(root)
    [p] = ds.problems
    assert p.file.endswith("objects_val.pkl") and p.entry == shape_id and "NaN" in str(p) and "point 17" in str(p)
    assert f"val/{shape_id}" not in ds
    lost = sum(e["shape_id"] == shape_id for e in w["anno"]["val"])
    assert len(ds.tasks("val")) == len(w["anno"]["val"]) - lost


def test_shape_missing_from_objects(data):
    root, w = data
    objects = w["objects"]["test"]
    shape_id = w["anno"]["test"][1]["shape_id"]
    del objects[shape_id]
    dump(root / "objects_test.pkl", objects)
    ds = affviz.open_dataset(root)
    [p] = ds.problems
    assert p.file.endswith("anno_test.pkl") and p.entry == 1
    assert shape_id in str(p) and "objects_test.pkl" in str(p)
    assert f"test/{shape_id}" not in ds and len(ds) == 11


def test_the_official_layout_of_the_csv_is_read_with_the_stdlib(data):
    # The csv module (not pandas) reads what pandas wrote: a quoted comma in a question survives.
    root, _ = data
    path = root / "Affordance-Question.csv"
    with open(path, newline="", encoding="utf-8-sig") as f:
        rows = list(csv.DictReader(f))
    row = next(r for r in rows if (r["Object"].lower(), r["Affordance"]) == ("mug", "contain"))
    row["Question0"] = 'Where, exactly, would you "contain" it?'
    with open(path, "w", newline="", encoding="utf-8-sig") as f:
        wr = csv.DictWriter(f, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    ds = affviz.open_dataset(root)
    hits = [t for t in ds.tasks() if ds.class_of(t.sample_id) == "mug" and t.affordance == "contain"]
    assert hits and all(t.question == 'Where, exactly, would you "contain" it?' for t in hits)
