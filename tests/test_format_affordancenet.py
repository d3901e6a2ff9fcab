"""3D AffordanceNet format (docs/formats.md §4): full, partial and rotated samples, tasks, writing back, bad input."""
from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

import affviz
from affviz.core.errors import FormatError, LabelError, ReadOnlyError, WriteError
from affviz.formats import affordancenet, detect_format, laso
from tests.fixtures.affordancenet import CANONICAL, NAMES, load, make_affordancenet

TO_CANONICAL = dict(zip(NAMES, CANONICAL))


@pytest.fixture
def data(tmp_path):
    root = tmp_path / "an"
    return root, make_affordancenet(root)


def dump(path: Path, obj, protocol: int = 4) -> None:
    with open(path, "wb") as f:
        pickle.dump(obj, f, protocol=protocol)


def problems_text(ds) -> str:
    return "\n".join(str(p) for p in ds.problems)


def full_id(split: str, e: dict) -> str:
    return f"{split}/{e['shape_id']}"


# --- reading -----------------------------------------------------------------------------------------------

def test_sniffing_picks_affordancenet_and_ignores_other_files(data):
    root, _ = data
    (root / "README.txt").write_text("3D AffordanceNet")
    assert detect_format(root) == "affordancenet" and not laso.detect(root)
    ds = affviz.open_dataset(root)
    assert ds.format == "affordancenet" and ds.problems == []   # semi_label_1.pkl / semi_unlabel_1.pkl ignored
    assert ds.splits == ["train", "val", "test", "partial/train", "partial/val", "partial/test",
                         "rotate/val", "rotate/test"]
    assert ds.affordances == list(CANONICAL)


def test_full_shape_samples(data):
    root, w = data
    ds = affviz.open_dataset(root)
    for split, entries in w["full"].items():
        assert [s for s in ds.ids if s.count("/") == 1 and s.startswith(split + "/")] == \
               [full_id(split, e) for e in entries]
        for i, e in enumerate(entries):
            s = ds[full_id(split, e)]
            assert s.split == split and s.object_class == e["semantic class"] and s.meta["index"] == i
            assert s.points.dtype == np.float32
            assert np.array_equal(s.points, e["full_shape"]["coordinate"].astype(np.float32))
            assert list(s.labels) == list(CANONICAL)                      # canonical names, stored order
            for name, values in e["full_shape"]["label"].items():         # (2048,) and (2048, 1) alike
                got = s.labels[TO_CANONICAL[name]]
                assert got.shape == (2048,) and np.array_equal(got, values.reshape(-1))
    assert set(ds.classes) == {e["semantic class"] for es in w["full"].values() for e in es}


def test_repeated_shape_ids_get_the_index(tmp_path):
    root = tmp_path / "d"
    w = make_affordancenet(root, partial_splits=(), rotate_splits=())
    full = w["full"]["train"]
    full[2]["shape_id"] = full[0]["shape_id"]
    dump(root / "full_shape_train_data.pkl", full)
    ds = affviz.open_dataset(root)
    sid = full[0]["shape_id"]
    assert f"train/{sid}#0" in ds and f"train/{sid}#2" in ds and f"train/{sid}" not in ds
    assert f"train/{full[1]['shape_id']}" in ds


def test_partial_samples(data):
    root, w = data
    ds = affviz.open_dataset(root)
    for split, entries in w["partial"].items():
        for e in entries:
            for view, v in e["partial"].items():
                s = ds[f"partial/{split}/{e['shape_id']}/{view}"]
                assert s.split == f"partial/{split}" and s.meta["view_id"] == view
                assert np.array_equal(s.points, v["coordinate"].astype(np.float32))
                assert s.num_points == 1024
                for name, values in v["label"].items():
                    assert np.array_equal(s.labels[TO_CANONICAL[name]], values.reshape(-1))


def test_rotated_samples_rotate_the_full_shape_at_the_same_index(data):
    root, w = data
    ds = affviz.open_dataset(root)
    for split, entries in w["rotate"].items():
        for i, e in enumerate(entries):
            full = w["full"][split][i]
            pts = full["full_shape"]["coordinate"]
            for axis, mats in e["rotate"].items():
                for rot_id, r in mats.items():
                    s = ds[f"rotate/{split}/{full['shape_id']}/{axis}/{rot_id}"]
                    assert s.split == f"rotate/{split}" and s.object_class == full["semantic class"]
                    assert np.allclose(s.points, pts @ r.T, atol=1e-5)   # each point p -> R p
                    assert not np.allclose(s.points, pts @ r, atol=1e-3)
                    # rotations keep distances to the origin
                    assert np.allclose(np.linalg.norm(s.points, axis=1), np.linalg.norm(pts, axis=1), atol=1e-5)
                    for name, values in full["full_shape"]["label"].items():
                        assert np.array_equal(s.labels[TO_CANONICAL[name]], values.reshape(-1))


def expected_tasks(entries: list[dict], key: str = "full_shape") -> list[tuple[int, str]]:
    return [(i, TO_CANONICAL[name]) for i, e in enumerate(entries)
            for name, v in e[key]["label"].items() if np.any(v >= 0.5)]


def test_tasks_are_channels_with_a_positive_point(data):
    root, w = data
    ds = affviz.open_dataset(root)
    for split, entries in w["full"].items():
        tasks = ds.tasks(split)
        want = expected_tasks(entries)
        assert [t.id for t in tasks] == [f"{split}/{i}/{aff}" for i, aff in want]
        assert all(t.sample_id == full_id(split, entries[int(t.id.split("/")[1])]) for t in tasks)
        assert all(t.affordance != "pull" and t.question is None for t in tasks)   # pull: soft, all < 0.5
    n_rot = {s: sum(len(m) for e in es for m in e["rotate"].values()) for s, es in w["rotate"].items()}
    for split in ("val", "test"):
        per_shape = len(ds.tasks(split)) // len(w["full"][split])
        assert len(ds.tasks(f"rotate/{split}")) == per_shape * n_rot[split]
        assert ds.tasks(f"rotate/{split}")[0].id.startswith(f"rotate/{split}/0/z/0/")
    assert len(ds.tasks("partial/val")) == sum(
        np.any(v >= 0.5) for e in w["partial"]["val"] for view in e["partial"].values()
        for v in view["label"].values())
    assert len(ds.tasks()) == sum(len(ds.tasks(s)) for s in ds.splits)


def test_parts_option(data):
    root, _ = data
    ds = affviz.open_dataset(root, parts=("full",))
    assert ds.splits == ["train", "val", "test"] and ds.problems == []
    ds = affviz.open_dataset(root, parts=("full", "rotate"))
    assert ds.splits == ["train", "val", "test", "rotate/val", "rotate/test"]
    with pytest.raises(affviz.AffvizError, match="part"):
        affviz.open_dataset(root, parts=("meshes",))


# --- writing ----------------------------------------------------------------------------------------------

def assert_only_edited(root: Path, written: dict, split: str, edited: dict[tuple[int, str], np.ndarray]) -> None:
    after = load(root / f"full_shape_{split}_data.pkl")
    before = written["full"][split]
    assert len(after) == len(before)
    for i, (a, b) in enumerate(zip(after, before)):
        assert list(a) == list(b) and a["shape_id"] == b["shape_id"] and a["affordance"] == b["affordance"]
        assert a["semantic class"] == b["semantic class"]
        assert list(a["full_shape"]) == list(b["full_shape"])
        assert np.array_equal(a["full_shape"]["coordinate"], b["full_shape"]["coordinate"])
        la, lb = a["full_shape"]["label"], b["full_shape"]["label"]
        assert list(la) == list(lb)
        for name in lb:
            assert la[name].dtype == lb[name].dtype and la[name].shape == lb[name].shape
            if (i, name) in edited:
                assert np.array_equal(la[name].reshape(-1), edited[(i, name)].astype(lb[name].dtype))
                assert not np.array_equal(la[name], lb[name])
            else:
                assert np.array_equal(la[name], lb[name]), (i, name)


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_write_changes_only_the_edited_channel(tmp_path, protocol):
    root = tmp_path / "d"
    w = make_affordancenet(root, protocol=protocol)
    untouched = {p.name: p.read_bytes() for p in root.iterdir() if p.name != "full_shape_val_data.pkl"}
    ds = affviz.open_dataset(root)
    values = np.linspace(0, 1, 2048, dtype=np.float32)
    e0, e1 = w["full"]["val"][0], w["full"]["val"][1]       # labels shaped (2048,) and (2048, 1)
    ds.save_labels(full_id("val", e0), "display", values)   # stored as `displaY`
    ds.save_labels(full_id("val", e1), "open", values[::-1])  # stored as `openable`
    assert_only_edited(root, w, "val", {(0, "displaY"): values, (1, "openable"): values[::-1]})
    raw = (root / "full_shape_val_data.pkl").read_bytes()
    assert raw[:2] == bytes([0x80, protocol]) if protocol >= 2 else raw[:1] == b"("
    for name, content in untouched.items():       # partial, rotate, semi and the other full files
        assert (root / name).read_bytes() == content, name


def test_numpy_1_pickle_is_rewritten_with_numpy_1_names(data):
    root, w = data
    raw = pickle.dumps(w["full"]["train"], protocol=2).replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    (root / "full_shape_train_data.pkl").write_bytes(raw)
    ds = affviz.open_dataset(root)
    assert ds.problems == []
    ds.save_labels(full_id("train", w["full"]["train"][0]), "grasp", np.zeros(2048))
    raw = (root / "full_shape_train_data.pkl").read_bytes()
    assert raw[:2] == b"\x80\x02" and b"numpy.core.multiarray" in raw and b"numpy._core" not in raw
    assert_only_edited(root, w, "train", {(0, "grasp"): np.zeros(2048)})


def test_write_keeps_float64_labels(tmp_path):
    root = tmp_path / "d"
    w = make_affordancenet(root, label_dtype="float64", partial_splits=(), rotate_splits=())
    ds = affviz.open_dataset(root)
    e = w["full"]["train"][3]
    ds.save_labels(full_id("train", e), "grasp", np.full(2048, 0.1))
    after = load(root / "full_shape_train_data.pkl")[3]["full_shape"]["label"]["grasp"]
    assert after.dtype == np.float64 and after.shape == (2048, 1) and np.all(after == np.float64(np.float32(0.1)))
    assert_only_edited(root, w, "train", {(3, "grasp"): np.full(2048, np.float32(0.1))})


def test_edit_close_reopen_revert_and_rotations_follow(data):
    root, w = data
    e = w["full"]["test"][1]
    sid = full_id("test", e)
    rot = f"rotate/test/{e['shape_id']}/so3/1"
    values = np.random.default_rng(3).random(2048).astype(np.float32)
    with affviz.open_dataset(root) as ds:
        edit = ds.save_labels(sid, "grasp", values)
        assert np.array_equal(ds[sid].labels["grasp"], values)
    with affviz.open_dataset(root) as ds:
        assert np.array_equal(ds[sid].labels["grasp"], values)
        assert np.array_equal(ds[rot].labels["grasp"], values)        # rotated samples share the labels
        ds.revert(edit.id)
        assert np.array_equal(ds[sid].labels["grasp"], e["full_shape"]["label"]["grasp"].reshape(-1))
    assert_only_edited(root, w, "test", {})


@pytest.mark.parametrize("kind, words", [("partial", "stored apart from the full shapes"),
                                         ("rotate", "derive from entry")])
def test_partial_and_rotated_samples_are_read_only(data, kind, words):
    root, _ = data
    ds = affviz.open_dataset(root)
    sid = next(s for s in ds.ids if s.startswith(kind + "/"))
    before = {p.name: p.read_bytes() for p in root.iterdir() if p.is_file()}
    with pytest.raises(ReadOnlyError) as err:
        ds.save_labels(sid, "grasp", np.zeros(ds[sid].num_points))
    assert words in str(err.value) and f"{kind}_" in str(err.value)
    assert ds.history() == []
    assert {p.name: p.read_bytes() for p in root.iterdir() if p.is_file()} == before


def test_channel_the_shape_does_not_store(tmp_path):
    root = tmp_path / "d"
    w = make_affordancenet(root, partial_splits=(), rotate_splits=())
    full = w["full"]["train"]
    del full[0]["full_shape"]["label"]["stab"]
    dump(root / "full_shape_train_data.pkl", full)
    ds = affviz.open_dataset(root)
    with pytest.raises(LabelError, match=r"full_shape_train_data.pkl entry 0.*no 'stab' channel"):
        ds.save_labels(full_id("train", full[0]), "stab", np.zeros(2048))


def test_failed_write_leaves_memory_and_file_unchanged(data, monkeypatch):
    root, w = data
    e = w["full"]["train"][0]
    ds = affviz.open_dataset(root)
    before = (root / "full_shape_train_data.pkl").read_bytes()

    def full_disk(self, path, write):
        raise WriteError("cannot write: the disk is full", file=path)

    monkeypatch.setattr("affviz.store.Store.replace", full_disk)
    with pytest.raises(WriteError):
        ds.save_labels(full_id("train", e), "cut", np.ones(2048))
    assert (root / "full_shape_train_data.pkl").read_bytes() == before
    got = ds._backend.read_sample(full_id("train", e)).labels["cut"]
    assert np.array_equal(got, e["full_shape"]["label"]["cut"].reshape(-1))


# --- bad input ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["full_shape_train_data.pkl", "partial_val_data.pkl", "rotate_test_data.pkl"])
def test_corrupt_and_truncated_pickles_raise(data, name):
    root, _ = data
    raw = (root / name).read_bytes()
    for bad in (np.random.default_rng(0).bytes(4000), raw[: len(raw) // 2]):
        (root / name).write_bytes(bad)
        with pytest.raises(FormatError) as err:
            affviz.open_dataset(root)
        assert name in str(err.value)


def test_wrong_type_pickle_raises(data):
    root, w = data
    dump(root / "full_shape_val_data.pkl", {"data": w["full"]["val"]})
    with pytest.raises(FormatError, match=r"full_shape_val_data.pkl.*holds a dict, expected a list"):
        affviz.open_dataset(root)


def test_unknown_label_name_is_one_problem(data):
    root, w = data
    full = w["full"]["train"]
    for e in full:
        e["full_shape"]["label"]["hang"] = np.zeros(2048, np.float32)
    dump(root / "full_shape_train_data.pkl", full)
    ds = affviz.open_dataset(root)
    [p] = ds.problems
    assert "'hang'" in str(p) and p.file.endswith("full_shape_train_data.pkl") and p.entry == 0
    assert f"{len(full)} entries" in str(p)
    assert "hang" not in ds.affordances and list(ds[full_id("train", full[0])].labels) == list(CANONICAL)


def test_nan_coordinates_leave_the_shape_and_its_rotations_out(data):
    root, w = data
    full = w["full"]["val"]
    full[1]["full_shape"]["coordinate"][100] = np.inf
    dump(root / "full_shape_val_data.pkl", full)
    ds = affviz.open_dataset(root)
    [p] = ds.problems
    assert p.file.endswith("full_shape_val_data.pkl") and p.entry == 1 and "point 100" in str(p)
    shape_id = full[1]["shape_id"]
    assert full_id("val", full[1]) not in ds
    assert not any(s.startswith(f"rotate/val/{shape_id}/") for s in ds.ids)
    assert any(s.startswith(f"partial/val/{shape_id}/") for s in ds.ids)     # the partial file is its own
    assert not any(t.id.startswith("val/1/") or t.id.startswith("rotate/val/1/") for t in ds.tasks())


def test_label_of_wrong_length_leaves_the_channel_out(data):
    root, w = data
    full = w["full"]["test"]
    full[2]["full_shape"]["label"]["cut"] = np.zeros(1000, np.float32)
    dump(root / "full_shape_test_data.pkl", full)
    ds = affviz.open_dataset(root)
    [p] = ds.problems
    assert "'cut' has 1000 values, expected 2048" in str(p) and "full_shape_test_data.pkl entry 2" in str(p)
    s = ds[full_id("test", full[2])]
    assert "cut" not in s.labels and "grasp" in s.labels


def test_entry_without_full_shape(data):
    root, w = data
    full = w["full"]["train"]
    del full[1]["full_shape"]
    dump(root / "full_shape_train_data.pkl", full)
    ds = affviz.open_dataset(root)
    [p] = ds.problems
    assert "'full_shape'" in str(p) and "full_shape_train_data.pkl entry 1" in str(p)
    assert full_id("train", full[1]) not in ds and full_id("train", full[2]) in ds


def test_rotate_file_out_of_order_with_the_full_file(data):
    root, w = data
    rot = w["rotate"]["test"]
    rot[0], rot[1] = rot[1], rot[0]
    dump(root / "rotate_test_data.pkl", rot)
    ds = affviz.open_dataset(root)
    assert len(ds.problems) == 2 and all("rotate_test_data.pkl" in str(p) for p in ds.problems)
    assert "differs" in problems_text(ds)
    kept = {s.split("/")[2] for s in ds.ids if s.startswith("rotate/test/")}
    assert kept == {w["full"]["test"][2]["shape_id"]}


def test_rotate_file_without_its_full_file(data):
    root, _ = data
    (root / "full_shape_val_data.pkl").unlink()
    ds = affviz.open_dataset(root)
    assert "rotate/val" not in ds.splits and "val" not in ds.splits
    [p] = ds.problems
    assert p.file.endswith("rotate_val_data.pkl") and "full_shape_val_data.pkl" in str(p)


def test_detect_needs_a_data_pickle(tmp_path):
    (tmp_path / "semi_label_1.pkl").write_bytes(b"")
    assert not affordancenet.detect(tmp_path)
