"""PIAD: reading the official layout, tasks, byte-preserving write-back, and every bad input of docs/formats.md §2."""
from __future__ import annotations

import difflib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import affviz
from affviz import FormatError, ReadOnlyError, UnknownAffordanceError
from affviz.formats import detect_format, piad, piadv2
from affviz.formats.dataset import Dataset
from tests.fixtures.piad import (COLUMNS, OBJECT_BOX, SUBJECT_BOX, TEST_IMAGES, TEST_PAIRS, TRAIN_IMAGES, build_piad,
                                 fmt, point_txt, point_values, read_point_txt)


@pytest.fixture
def fx(tmp_path):
    return build_piad(tmp_path / "piad")


def open_ds(path, **options) -> Dataset:
    return Dataset(piad.open(Path(path), **options))


def problems_about(ds, name: str) -> list:
    return [p for p in ds.problems if p.file and Path(p.file).name == name]


# --- detection and opening ------------------------------------------------------------------------------------------
def test_sniffing_picks_piad_from_every_entry_folder(fx):
    for path in (fx.root, fx.root / "Data", fx.setting_dir):
        assert detect_format(path) == "piad"
        assert not piadv2.detect(path)
    ds = affviz.open_dataset(fx.root)
    assert ds.format == "piad" and len(ds) == 6
    ds.close()


def test_samples_are_the_point_files_with_17_canonical_columns(fx):
    ds = open_ds(fx.root)
    assert ds.ids == fx.train_ids + fx.test_ids          # Point_Train order then Point_Test, a repeated file once
    assert ds.splits == ["train", "test"]
    assert ds.classes == ["Bag", "Chair", "Mug"]          # the reference's Seen class order
    assert ds.affordances == [c if c != "wrapgrasp" else "wrap_grasp" for c in COLUMNS]
    assert "pull" not in ds.affordances
    assert ds.problems == []
    for sid, values in fx.arrays.items():
        s = ds.sample(sid)
        assert s.split == ("train" if sid in fx.train_ids else "test")
        assert s.object_class == Path(sid).name.split("_")[-2]
        assert s.points.dtype == np.float32 and np.array_equal(s.points, values[:, :3])   # as stored, not normalised
        for j, col in enumerate(COLUMNS):
            assert np.array_equal(s.labels["wrap_grasp" if col == "wrapgrasp" else col], values[:, 3 + j])
        assert s.meta["shape_id"] == fx.shape_ids[sid]


def test_opening_parses_no_point_file(fx, monkeypatch):
    # A Point_Train list of thousands of files must open without reading them: the class comes from the name.
    calls = []
    monkeypatch.setattr(piad.PiadBackend, "_parse", lambda self, *a: calls.append(a) or pytest.fail("parsed"))
    monkeypatch.setattr(piad, "read_labelme_boxes", lambda *a: pytest.fail("read a box file"))
    ds = open_ds(fx.root)
    assert [ds.class_of(sid) for sid in ds.ids] == ["Bag", "Bag", "Chair", "Mug", "Bag", "Mug"]
    assert len(ds.tasks("train")) == 5 and calls == []


def test_opening_imports_neither_torch_nor_viser(fx):
    code = ("import sys, affviz; ds = affviz.open_dataset(sys.argv[1], format='piad'); ds.tasks('test'); ds[0]; "
            "print('torch' in sys.modules, 'viser' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code, str(fx.root)], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_setting_folder_opened_directly_and_unseen_setting(tmp_path):
    fx = build_piad(tmp_path / "u", setting="Unseen")
    with pytest.raises(FormatError, match="Unseen"):
        piad.open(fx.root)                                  # default Seen is not there; the fix names Unseen
    ds = open_ds(fx.root, setting="unseen")
    assert len(ds) == 6 and ds._backend.setting == "Unseen"
    direct = open_ds(fx.setting_dir)                        # the setting folder itself: ids relative to it
    assert direct.ids[0] == "Point/Train/Bag/Point_Train_Bag_1.txt"
    assert len(direct.tasks("test")) == 3


# --- images and tasks -----------------------------------------------------------------------------------------------
def test_test_tasks_pair_by_line_with_boxes(fx):
    ds = open_ds(fx.root)
    tasks = ds.tasks("test")
    assert [t.id for t in tasks] == ["test/0", "test/1", "test/2"]
    for i, t in enumerate(tasks):
        assert t.sample_id == fx.test_ids[TEST_PAIRS[i]]
        assert t.affordance == TEST_IMAGES[i][1] and t.image.object_class == TEST_IMAGES[i][0]
        assert t.image.path == fx.images["test"][i] and t.image.box_file == fx.boxes["test"][i]
        # two corners, sorted to x1 <= x2, y1 <= y2
        assert t.image.subject_box == (4.0, 2.5, 30.5, 20.25)
        assert t.image.object_box == tuple(float(v) for v in (*OBJECT_BOX[0], *OBJECT_BOX[1]))
        assert t.affordance in ds.sample(t.sample_id).labels
    assert SUBJECT_BOX[0][0] > SUBJECT_BOX[1][0]             # the fixture really stores them unsorted


def test_train_tasks_pair_image_k_with_point_cloud_k_mod_n(fx):
    ds = open_ds(fx.root)
    tasks = ds.tasks("train")
    assert [t.id for t in tasks] == [f"train/{i}" for i in range(len(TRAIN_IMAGES))]
    bag1, bag2, chair, mug = fx.train_ids
    # Bag images are the 0th, 1st, 2nd Bag images -> Bag point clouds 0, 1, 0
    assert [t.sample_id for t in tasks] == [bag1, bag2, chair, bag1, mug]
    assert [t.affordance for t in tasks] == ["lift", "grasp", "sit", "lift", "wrap_grasp"]
    assert len(ds.tasks()) == 8
    assert [t.id for t in open_ds(fx.root).tasks("train")] == [t.id for t in tasks]   # stable across openings


def test_sample_images_are_its_class_in_its_split(fx):
    ds = open_ds(fx.root)
    bag = ds.sample(fx.train_ids[0])
    assert [im.path for im in bag.images] == [fx.images["train"][i] for i in (0, 1, 3)]
    assert [im.affordance for im in bag.images] == ["lift", "grasp", "lift"]
    mug_test = ds.sample(fx.test_ids[1])
    assert [im.path for im in mug_test.images] == [fx.images["test"][1]]


# --- writing --------------------------------------------------------------------------------------------------------
def changed_tokens(before: bytes, after: bytes) -> set[tuple[int, int]]:
    """(line, token index) of every difference; asserts separators and line endings did not change."""
    a, b = before.decode().splitlines(keepends=True), after.decode().splitlines(keepends=True)
    assert len(a) == len(b)
    out = set()
    for i, (la, lb) in enumerate(zip(a, b)):
        ta, tb = la.split(" "), lb.split(" ")             # split on the separator itself: keeps the trailing " \n"
        assert len(ta) == len(tb)
        out |= {(i, k) for k, (x, y) in enumerate(zip(ta, tb)) if x != y}
    return out


def test_write_changes_only_the_edited_column(fx):
    sid = fx.test_ids[0]
    path = fx.points[sid]
    before = path.read_bytes()
    ds = open_ds(fx.root)
    old = ds.sample(sid).labels["grasp"]
    new = old.copy()
    new[[0, 5, 2047]] = [0.25, 1.0, 0.123456789]
    new[7] = np.float32(old[7])                            # unchanged value: its token must stay as it was
    ds.save_labels(sid, "grasp", new, author="test")
    after = path.read_bytes()
    # a unified diff of the two files shows exactly the three edited lines
    diff = [d for d in difflib.unified_diff(before.decode().splitlines(), after.decode().splitlines(), lineterm="")
            if d[:1] in "+-" and not d.startswith(("+++", "---"))]
    assert len(diff) == 6
    assert changed_tokens(before, after) == {(0, 5), (5, 5), (2047, 5)}     # column 0 of the scores = token 5
    rows = read_point_txt(path)
    assert rows[0][5] == "0.25" and rows[5][5] == "1.0" and rows[2047][5] == fmt(0.123456789)
    assert after.endswith(b" \n") and after.count(b"\n") == before.count(b"\n")
    assert (fx.root / ".affviz" / "originals" / sid).read_bytes() == before      # one-time backup
    ds.close()
    re = open_ds(fx.root)
    assert np.array_equal(re.sample(sid).labels["grasp"], new)
    assert np.array_equal(re.sample(sid).labels["lift"], fx.arrays[sid][:, 3 + COLUMNS.index("lift")])


def test_write_wrap_grasp_goes_to_the_wrapgrasp_column_and_keeps_equal_tokens(fx):
    sid = fx.train_ids[3]
    before = fx.points[sid].read_bytes()
    ds = open_ds(fx.root)
    col = COLUMNS.index("wrapgrasp")
    new = fx.arrays[sid][:, 3 + col].copy()
    new[100] = 0.5
    ds.save_labels(sid, "wrapgrasp", new)                  # the format's own spelling resolves to wrap_grasp
    assert changed_tokens(before, fx.points[sid].read_bytes()) == {(100, 5 + col)}
    assert "wrap_grasp" in ds.sample(sid).labels and ds.sample(sid).labels["wrap_grasp"][100] == 0.5


def test_tokens_in_other_spellings_are_kept_where_the_value_is_unchanged(fx):
    # Files written by other tools may spell numbers differently ("0", "0.50", "1e-1"); an edit must not respell them.
    sid = fx.test_ids[1]
    lines = fx.points[sid].read_text().splitlines(keepends=True)
    spelled = []
    for i, line in enumerate(lines):
        toks = line.split(" ")
        toks[5 + 2] = ("0", "0.50", "1e-1", "+0.25")[i % 4]      # the lift column
        spelled.append(" ".join(toks))
    fx.points[sid].write_text("".join(spelled))
    before = fx.points[sid].read_bytes()
    ds = open_ds(fx.root)
    new = ds.sample(sid).labels["lift"].copy()
    assert new[1] == 0.5 and new[2] == np.float32(0.1)
    new[9] = 0.75
    ds.save_labels(sid, "lift", new)
    assert changed_tokens(before, fx.points[sid].read_bytes()) == {(9, 7)}
    assert read_point_txt(fx.points[sid])[9][7] == "0.75" and read_point_txt(fx.points[sid])[10][7] == "1e-1"


def test_edit_close_reopen_and_revert_restores_the_original_bytes(fx):
    sid = fx.train_ids[0]
    before = fx.points[sid].read_bytes()
    ds = open_ds(fx.root)
    values = np.zeros(2048, np.float32)
    values[:64] = 0.75
    edit = ds.save_labels(sid, "lift", values)
    ds.close()
    ds = open_ds(fx.root)
    assert np.array_equal(ds.sample(sid).labels["lift"], values) and ds.unsaved == []
    ds.revert(edit.id)
    assert fx.points[sid].read_bytes() == before           # the old float32s keep their old tokens
    ds.close()
    assert np.array_equal(open_ds(fx.root).sample(sid).labels["lift"], fx.arrays[sid][:, 3 + COLUMNS.index("lift")])


def test_pull_has_no_column(fx):
    ds = open_ds(fx.root)
    sid = fx.train_ids[0]
    with pytest.raises(ReadOnlyError, match="no 'pull' column") as exc:
        ds._backend.check_writable(sid, "pull")
    assert exc.value.file.endswith("Point_Train_Bag_1.txt")
    with pytest.raises(UnknownAffordanceError, match="pull"):
        ds.save_labels(sid, "pull", np.zeros(2048))
    assert not (fx.root / ".affviz").exists()               # refused before anything was journaled


# --- bad input ------------------------------------------------------------------------------------------------------
def test_list_naming_a_missing_file(fx):
    fx.points[fx.train_ids[1]].unlink()
    ds = open_ds(fx.root)
    assert fx.train_ids[1] not in ds and len(ds) == 5
    [p] = problems_about(ds, "Point_Train.txt")
    assert p.entry == "line 2" and "Point_Train_Bag_2.txt" in p.message and "missing" in p.message
    bag1, _, chair, mug = fx.train_ids
    assert [t.sample_id for t in ds.tasks("train")] == [bag1, bag1, chair, bag1, mug]   # the Bag pool is now 1 long
    fx.images["test"][1].unlink()
    ds = open_ds(fx.root)
    [p] = problems_about(ds, "Img_Test.txt")
    assert p.entry == "line 2"
    assert [t.id for t in ds.tasks("test")] == ["test/0", "test/2"]


def test_point_file_with_wrong_number_of_lines(fx):
    sid = fx.train_ids[2]
    fx.points[sid].write_text(point_txt("ab" * 16, "Chair", point_values(np.random.default_rng(1), n=2000)))
    ds = open_ds(fx.root)                                   # opens: the file is read lazily
    with pytest.raises(FormatError, match="2000 point lines, expected 2048") as exc:
        ds.sample(sid)
    assert exc.value.file.endswith("Point_Train_Chair_3.txt")
    assert problems_about(ds, "Point_Train_Chair_3.txt")
    strict = open_ds(fx.root, verify=True)                  # verify: the broken sample and its task are left out
    assert sid not in strict and all(t.sample_id != sid for t in strict.tasks())
    assert "2000 point lines" in str(problems_about(strict, "Point_Train_Chair_3.txt")[0])


def test_point_line_with_wrong_number_of_tokens(fx):
    sid = fx.test_ids[1]
    lines = fx.points[sid].read_text().splitlines(keepends=True)
    lines[6] = " ".join(lines[6].split()[:-1]) + " \n"    # drop the last score
    fx.points[sid].write_text("".join(lines))
    with pytest.raises(FormatError, match="21 values, expected 22") as exc:
        open_ds(fx.root).sample(sid)
    assert exc.value.entry == "line 7" and "Point_Test_Mug_2.txt" in str(exc.value) and "line 7" in str(exc.value)


def test_nan_coordinates(fx):
    sid = fx.train_ids[0]
    values = fx.arrays[sid].copy()
    values[41, 1] = np.nan
    fx.points[sid].write_text(point_txt("cd" * 16, "Bag", values))
    ds = open_ds(fx.root)
    with pytest.raises(FormatError, match="NaN") as exc:
        ds.sample(sid)
    assert exc.value.entry == "line 42" and exc.value.file.endswith("Point_Train_Bag_1.txt")
    assert [sid] == [s for s in fx.arrays if s not in open_ds(fx.root, verify=True)]


def test_image_name_with_unknown_affordance(fx):
    lines = fx.list_file("Img", "Test").read_text().splitlines()
    lines[1] = lines[1].replace("_grasp_", "_juggle_")
    fx.list_file("Img", "Test").write_text("\n".join(lines) + "\n")
    ds = open_ds(fx.root)
    [p] = problems_about(ds, "Img_Test.txt")
    assert p.entry == "line 2" and "'juggle'" in p.message
    assert [t.id for t in ds.tasks("test")] == ["test/0", "test/2"]


def test_box_json_that_is_not_json(fx):
    fx.boxes["test"][2].write_text('{"version": "3.16.7", "shapes": [')
    ds = open_ds(fx.root)
    assert ds.problems == []                                 # boxes are read on first use
    task = ds.tasks("test")[2]
    assert task.image.subject_box is None and task.image.object_box is None
    [p] = problems_about(ds, fx.boxes["test"][2].name)
    assert "not valid JSON" in p.message and p.entry == "Box_Test.txt line 3"
    with pytest.raises(FormatError, match="not valid JSON") as exc:
        piad.read_labelme_boxes(fx.boxes["test"][2])
    assert exc.value.file.endswith(".json")
    assert ds.tasks("test")[0].image.subject_box == (4.0, 2.5, 30.5, 20.25)   # the others keep theirs
    assert json.loads(fx.boxes["test"][0].read_text())["imageData"]            # nothing was rewritten


def test_test_lists_of_different_lengths(fx):
    point_list = fx.list_file("Point", "Test")
    point_list.write_text("".join(point_list.read_text().splitlines(keepends=True)[:2]))
    ds = open_ds(fx.root)
    [p] = problems_about(ds, "Point_Test.txt")
    assert "2 lines" in p.message and "Img_Test.txt has 3" in p.message
    assert ds.tasks("test") == [] and len(ds.tasks("train")) == 5 and len(ds) == 6
    box_list = fx.list_file("Box", "Train")
    box_list.write_text("".join(box_list.read_text().splitlines(keepends=True)[:4]))
    ds = open_ds(fx.root)
    [p] = problems_about(ds, "Box_Train.txt")
    assert "4 lines" in p.message and "Img_Train.txt has 5" in p.message
    assert all(t.image.box_file is None and t.image.subject_box is None for t in ds.tasks("train"))


def test_training_image_of_a_class_without_point_clouds(fx):
    img = fx.images["train"][0]
    knife = fx.root / "Data/Seen/Img/Train/Knife/cut/Img_Train_Knife_cut_9.jpg"
    knife.parent.mkdir(parents=True)
    knife.write_bytes(img.read_bytes())
    box = fx.boxes["train"][0]
    for kind, extra in (("Img", knife), ("Box", box)):
        lst = fx.list_file(kind, "Train")
        lst.write_text(lst.read_text() + extra.relative_to(fx.root).as_posix() + "\n")
    ds = open_ds(fx.root)
    [p] = problems_about(ds, "Img_Train.txt")
    assert "1 Knife images have no Knife point cloud" in p.message
    assert [t.id for t in ds.tasks("train")] == [f"train/{i}" for i in range(5)]
