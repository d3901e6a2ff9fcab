"""PIADv2: the official layout, tasks with knowledge text, npy write-back, and the bad inputs of docs/formats.md §3."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import affviz
from affviz import FormatError, ReadOnlyError
from affviz.formats import detect_format, piad, piadv2
from affviz.formats.dataset import Dataset
from tests.fixtures.piad import labelme
from tests.fixtures.piadv2 import HK, IMAGES, OK, PAIRS, POINTS, build_piadv2


@pytest.fixture
def fx(tmp_path):
    return build_piadv2(tmp_path / "piadv2")


def open_ds(path, **options) -> Dataset:
    return Dataset(piadv2.open(Path(path), **options))


def problems_about(ds, name: str) -> list:
    return [p for p in ds.problems if p.file and Path(p.file).name == name]


# --- detection and opening ------------------------------------------------------------------------------------------
def test_sniffing_picks_piadv2_from_every_entry_folder(fx):
    for path in (fx.root, fx.root / "Data", fx.setting_dir):
        assert detect_format(path) == "piadv2"
        assert not piad.detect(path)                          # the lower-case list names are not PIAD's
    ds = affviz.open_dataset(fx.root)
    assert ds.format == "piadv2" and len(ds) == 8
    ds.close()


def test_samples_are_npy_files_with_their_folder_affordance(fx):
    ds = open_ds(fx.root)
    assert ds.ids == fx.ids["train"] + fx.ids["val"] + fx.ids["test"]
    assert ds.splits == ["train", "val", "test"]
    assert ds.classes == ["Bicycle", "Kettle", "Mug"]         # GREAT's object order
    assert len(ds.affordances) == 24 and "wrap_grasp" in ds.affordances and "ride" in ds.affordances
    assert ds.problems == []
    for split, specs in POINTS.items():
        for sid, (obj, _, aff, _) in zip(fx.ids[split], specs):
            s = ds.sample(sid)
            assert (s.split, s.object_class) == (split, obj)
            canonical_aff = "wrap_grasp" if aff == "wrapgrasp" else aff
            assert list(s.labels) == [canonical_aff]
            assert s.points.dtype == np.float32
            assert np.array_equal(s.points, fx.arrays[sid][:, :3].astype(np.float32))
            assert np.array_equal(s.labels[canonical_aff], fx.arrays[sid][:, 3].astype(np.float32))


def test_opening_loads_no_npy(fx, monkeypatch):
    monkeypatch.setattr(np, "load", lambda *a, **k: pytest.fail("loaded an npy while opening"))
    ds = open_ds(fx.root)
    assert len(ds) == 8 and len(ds.tasks()) == 10


def test_opening_imports_neither_torch_nor_viser(fx):
    code = ("import sys, affviz; ds = affviz.open_dataset(sys.argv[1], format='piadv2'); ds.tasks(); ds[0]; "
            "print('torch' in sys.modules, 'viser' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code, str(fx.root)], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_unseen_settings_have_train_and_test(tmp_path):
    fx = build_piadv2(tmp_path / "v2", setting="Unseen_aff", splits=("train", "test"))
    with pytest.raises(FormatError, match="Unseen_aff"):
        piadv2.open(fx.root)                                 # default Seen is not there; the fix names Unseen_aff
    ds = open_ds(fx.root, setting="unseen_aff")
    assert ds.splits == ["train", "test"] and len(ds.tasks("test")) == 3
    assert open_ds(fx.setting_dir).ids[0] == "Point/train/Kettle/3D_Aff/pour/kettle_pour_1.npy"


# --- tasks ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("split", ["val", "test"])
def test_val_and_test_tasks_pair_by_line_with_knowledge(fx, split):
    ds = open_ds(fx.root)
    tasks = ds.tasks(split)
    assert [t.id for t in tasks] == [f"{split}/{i}" for i in range(len(IMAGES[split]))]
    for i, t in enumerate(tasks):
        obj, aff = IMAGES[split][i]
        assert t.sample_id == fx.ids[split][PAIRS[split][i]]
        assert t.image.path == fx.images[split][i] and t.image.object_class == obj
        assert t.affordance == aff and t.affordance in ds.sample(t.sample_id).labels
        assert t.knowledge == {"human": HK[aff].split(","), "object": OK[aff]}
        assert len(t.knowledge["human"]) == 3 and ",".join(t.knowledge["human"]) == HK[aff]
        assert t.image.subject_box is None and t.image.box_file is None      # PIADv2 has no boxes


def test_train_tasks_pair_within_object_and_affordance(fx):
    ds = open_ds(fx.root)
    pour1, pour2, grasp, wrap = fx.ids["train"]
    tasks = ds.tasks("train")
    assert [t.id for t in tasks] == [f"train/{i}" for i in range(5)]
    # Kettle/pour images 0, 2, 4 are the group's 0th, 1st, 2nd -> pour point clouds 0, 1, 0
    assert [t.sample_id for t in tasks] == [pour1, grasp, pour2, wrap, pour1]
    assert [t.affordance for t in tasks] == ["pour", "grasp", "pour", "wrap_grasp", "pour"]
    assert all(t.knowledge and len(t.knowledge["human"]) == 3 for t in tasks)
    s = ds.sample(pour1)
    assert [im.path for im in s.images] == [fx.images["train"][i] for i in (0, 2, 4)]


def test_a_labelme_json_beside_an_image_gives_its_boxes(fx):
    img = fx.images["test"][1]
    img.with_suffix(".json").write_text(json.dumps(labelme(img.read_bytes(), "stale.jpg")))
    t = open_ds(fx.root).tasks("test")[1]
    assert t.image.subject_box == (4.0, 2.5, 30.5, 20.25) and t.image.object_box == (6.0, 8.0, 25.75, 22.0)


# --- writing --------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("index", [0, 1])                    # a float32 file and a float64 file
def test_write_replaces_only_the_label_column(fx, index):
    sid = fx.ids["train"][index]
    path = fx.points[sid]
    original = np.load(path)
    ds = open_ds(fx.root)
    new = ds.sample(sid).labels["pour"].copy()
    new[[3, 1000]] = [0.5, 0.123456789]
    ds.save_labels(sid, "pour", new)
    back = np.load(path)
    assert back.dtype == original.dtype and back.shape == original.shape
    assert np.array_equal(back[:, :3].view(np.uint8), original[:, :3].view(np.uint8))    # bit-identical xyz
    keep = np.ones(2048, bool)
    keep[[3, 1000]] = False
    assert np.array_equal(back[keep, 3], original[keep, 3])   # untouched labels keep their stored (e.g. float64) bits
    assert back[3, 3] == 0.5 and np.float32(back[1000, 3]) == np.float32(0.123456789)
    assert np.array_equal(np.load(fx.root / ".affviz" / "originals" / sid), original)   # one-time backup
    ds.close()
    assert np.array_equal(open_ds(fx.root).sample(sid).labels["pour"], new)


def test_extra_columns_survive_a_write(fx):
    sid = fx.ids["test"][1]
    arr = np.concatenate([fx.arrays[sid], np.arange(2048, dtype=np.float32)[:, None]], axis=1)
    np.save(fx.points[sid], arr)
    ds = open_ds(fx.root)
    ds.save_labels(sid, "grasp", np.full(2048, 0.25, np.float32))
    back = np.load(fx.points[sid])
    assert back.shape == (2048, 5) and np.array_equal(back[:, 4], arr[:, 4]) and np.all(back[:, 3] == 0.25)


def test_edit_close_reopen_and_revert(fx):
    sid = fx.ids["val"][1]
    original = np.load(fx.points[sid])
    ds = open_ds(fx.root)
    values = np.linspace(0, 1, 2048, dtype=np.float32)
    edit = ds.save_labels(sid, "ride", values, author="test")
    ds.close()
    ds = open_ds(fx.root)
    assert np.array_equal(ds.sample(sid).labels["ride"], values) and ds.unsaved == []
    ds.revert(edit.id)
    assert np.array_equal(np.load(fx.points[sid]), original)
    ds.close()


def test_only_the_folder_affordance_is_writable(fx):
    ds = open_ds(fx.root)
    sid = fx.ids["train"][0]
    with pytest.raises(ReadOnlyError, match="only the 'pour' label column") as exc:
        ds.save_labels(sid, "grasp", np.zeros(2048))
    assert exc.value.file.endswith("kettle_pour_1.npy")
    assert ds.history() == [] and np.array_equal(np.load(fx.points[sid]), fx.arrays[sid])


# --- bad input ------------------------------------------------------------------------------------------------------
def test_missing_npy(fx):
    sid = fx.ids["test"][1]
    fx.points[sid].unlink()
    ds = open_ds(fx.root)
    assert sid not in ds
    [p] = problems_about(ds, "Point_test.txt")
    assert p.entry == "line 2" and "mug_grasp_2.npy" in p.message
    assert [t.id for t in ds.tasks("test")] == ["test/0", "test/2"]


@pytest.mark.parametrize("shape", [(2048, 3), (1024, 4), (2048,)])
def test_npy_of_wrong_shape(fx, shape):
    sid = fx.ids["train"][2]
    np.save(fx.points[sid], np.zeros(shape, np.float32))
    ds = open_ds(fx.root)
    with pytest.raises(FormatError, match=r"expected \(2048, 4\)") as exc:
        ds.sample(sid)
    assert exc.value.file.endswith("kettle_grasp_3.npy") and str(shape) in str(exc.value)
    strict = open_ds(fx.root, verify=True)
    assert sid not in strict and all(t.sample_id != sid for t in strict.tasks())
    assert problems_about(strict, "kettle_grasp_3.npy")


def test_truncated_npy(fx):
    sid = fx.ids["train"][3]
    fx.points[sid].write_bytes(fx.points[sid].read_bytes()[:500])
    with pytest.raises(FormatError, match="cannot read the .npy") as exc:
        open_ds(fx.root).sample(sid)
    assert exc.value.file.endswith("mug_wrapgrasp_4.npy")


def test_nan_coordinates(fx):
    sid = fx.ids["val"][0]
    arr = fx.arrays[sid].copy()
    arr[17, 2] = np.nan
    np.save(fx.points[sid], arr)
    with pytest.raises(FormatError, match="NaN") as exc:
        open_ds(fx.root).sample(sid)
    assert exc.value.entry == "row 17" and exc.value.file.endswith("mug_grasp_1.npy")


def test_hk_line_without_three_phrases(fx):
    hk = fx.list_file("hk", "test")
    lines = hk.read_text().splitlines()
    lines[1] = "hold the handle and drink"
    hk.write_text("\n".join(lines) + "\n")
    ds = open_ds(fx.root)
    [p] = problems_about(ds, "hk_test.txt")
    assert p.entry == "line 2" and "1 comma-separated phrases, expected 3" in p.message
    tasks = ds.tasks("test")
    assert tasks[1].knowledge is None and tasks[0].knowledge is not None and len(tasks) == 3


def test_list_lengths_that_differ(fx):
    point_list = fx.list_file("Point", "test")
    point_list.write_text("".join(point_list.read_text().splitlines(keepends=True)[:2]))
    ok = fx.list_file("ok", "val")
    ok.write_text(ok.read_text().splitlines(keepends=True)[0])
    ds = open_ds(fx.root)
    [p] = problems_about(ds, "Point_test.txt")
    assert "2 lines" in p.message and "Img_test.txt has 3" in p.message
    assert ds.tasks("test") == []
    [p] = problems_about(ds, "ok_val.txt")
    assert "1 lines" in p.message and "Img_val.txt has 2" in p.message
    assert [t.knowledge for t in ds.tasks("val")] == [None, None] and len(ds.tasks("train")) == 5


def test_unknown_affordance_folder(fx):
    img_list = fx.list_file("Img", "train")
    lines = img_list.read_text().splitlines()
    lines[1] = lines[1].replace("/grasp/", "/juggle/")
    img_list.write_text("\n".join(lines) + "\n")
    ds = open_ds(fx.root)
    [p] = problems_about(ds, "Img_train.txt")
    assert p.entry == "line 2" and "'juggle'" in p.message
    assert [t.id for t in ds.tasks("train")] == ["train/0", "train/2", "train/3", "train/4"]

