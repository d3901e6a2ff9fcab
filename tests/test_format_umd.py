"""UMD part affordance dataset as 2D samples: reading, instructions, lossless write-back into ``_label.mat``, and
the bad inputs of docs/formats.md §8. Fixtures are real files written with scipy.io.savemat and PIL."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import scipy.io as sio
from PIL import Image

import affviz
from affviz.core.errors import UnknownAffordanceError
from affviz.formats import detect_format, umd
from affviz.formats.instructions import hashed_split
from affviz.formats.summary import describe, format_summary

H, W = 30, 40
KNIFE = ["tools/knife_01/knife_01_00000001", "tools/knife_01/knife_01_00000002"]
CUP = ["kitchen/cup_02/cup_02_00000001", "kitchen/cup_02/cup_02_00000002"]
INSTRUCTIONS = """image,instruction,affordance,split
tools/knife_01/knife_01_00000001,Use the knife to cut,cut,test
tools/knife_01/knife_01_00000001,Hold the knife,grasp,test
tools/knife_01/knife_01_00000002,Slice the bread,cut,
kitchen/cup_02/cup_02_00000001,Pour water into the cup,contain,val
kitchen/cup_02/cup_02_00000002,Wrap your hand around the cup,wrap-grasp,
"""


def knife_mask(frame: int) -> np.ndarray:
    gt = np.zeros((H, W), np.uint8)
    gt[2:12, 5:30] = 1            # grasp: the handle
    gt[14:20, 5:35 - frame] = 2   # cut: the blade
    return gt


def cup_mask(frame: int) -> np.ndarray:
    gt = np.zeros((H, W), np.uint8)
    gt[5:25, 10:30] = 4           # contain
    gt[10:20, 30:36 + frame] = 7  # wrap-grasp: the handle
    return gt


def picture(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (H, W, 3), dtype=np.uint8)


def make_umd(root: Path, *, instructions: str | None = INSTRUCTIONS) -> Path:
    """Two object folders, two frames each; the first knife frame's .mat also holds other variables (kept as they
    are), the cup's are stored uncompressed and as double, the knife's compressed and uint8."""
    for sid, mask, compress in [(KNIFE[0], knife_mask(1), True), (KNIFE[1], knife_mask(2), True),
                                (CUP[0], cup_mask(1), False), (CUP[1], cup_mask(2), False)]:
        base = root / sid
        base.parent.mkdir(parents=True, exist_ok=True)
        i = (KNIFE + CUP).index(sid)
        Image.fromarray(picture(i)).save(f"{base}_rgb.jpg" if sid in KNIFE else f"{base}_rgb.png")
        Image.fromarray(np.full((H, W), 1000 + i, np.uint16)).save(f"{base}_depth.png")
        variables: dict = {"gt_label": mask if sid in KNIFE else mask.astype(np.float64)}
        if sid == KNIFE[0]:
            variables |= {"note": "labelled by hand", "rank": np.arange(6, dtype=np.int16).reshape(2, 3),
                          "scale": np.array([[0.25]])}
        sio.savemat(f"{base}_label.mat", variables, do_compression=compress)
    if instructions is not None:
        (root / "instructions.csv").write_text(instructions)
    return root


def tree_hashes(root: Path, *, skip_store: bool = True) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not (skip_store and ".affviz" in p.parts)}


def mat_of(root: Path, sid: str) -> dict:
    return {k: v for k, v in sio.loadmat(f"{root / sid}_label.mat").items() if not k.startswith("__")}


@pytest.fixture
def root(tmp_path):
    return make_umd(tmp_path / "umd")


# --- reading ----------------------------------------------------------------------------------------------------
def test_sniffed_and_read_as_image_grids(root):
    assert detect_format(root) == "umd"
    ds = affviz.open_dataset(root)
    assert ds.format == "umd" and ds.problems == []
    assert sorted(ds.ids) == sorted(KNIFE + CUP)
    assert ds.classes == ["cup", "knife"]
    assert ds.affordances == ["grasp", "cut", "scoop", "contain", "pound", "support", "wrap_grasp"]
    for sid, mask in [(KNIFE[0], knife_mask(1)), (KNIFE[1], knife_mask(2)), (CUP[0], cup_mask(1)),
                      (CUP[1], cup_mask(2))]:
        s = ds.sample(sid)
        assert s.is_image and (s.grid.height, s.grid.width) == (H, W)
        assert s.grid.path.name.startswith(Path(sid).name + "_rgb.")
        assert s.grid.depth == Path(f"{root / sid}_depth.png")
        assert np.array_equal(s.points, s.grid.points()) and s.points.shape == (H * W, 3)
        assert s.object_class == ("knife" if sid in KNIFE else "cup")
        for k, aff in enumerate(ds.affordances, start=1):
            assert s.labels[aff].dtype == np.float32
            assert np.array_equal(s.grid.as_mask(s.labels[aff]), (mask == k).astype(np.float32)), (sid, aff)
    # pixel (row, col) is label index row * W + col
    assert ds.sample(KNIFE[0]).labels["cut"][14 * W + 5] == 1 and ds.sample(KNIFE[0]).labels["cut"][13 * W + 5] == 0
    ds.close()


def test_soft_channel_comes_from_affviz_variable(root):
    soft = np.linspace(0, 1, H * W, dtype=np.float32).reshape(H, W)
    sio.savemat(f"{root / KNIFE[1]}_label.mat", {"gt_label": knife_mask(2), "affviz_cut": soft})
    ds = affviz.open_dataset(root)
    s = ds.sample(KNIFE[1])
    assert np.array_equal(s.labels["cut"], soft.reshape(-1))
    assert np.array_equal(s.labels["grasp"], (knife_mask(2) == 1).reshape(-1).astype(np.float32))
    assert ds.problems == []
    ds.close()


def test_instructions_give_questions_tasks_and_splits(root):
    ds = affviz.open_dataset(root)
    assert ds.sample(KNIFE[0]).questions == {"cut": ["Use the knife to cut"], "grasp": ["Hold the knife"]}
    assert ds.sample(CUP[1]).questions == {"wrap_grasp": ["Wrap your hand around the cup"]}
    tasks = ds.tasks()
    assert [(t.sample_id, t.affordance, t.question) for t in sorted(tasks, key=lambda t: t.id)] == sorted(
        [(KNIFE[0], "cut", "Use the knife to cut"), (KNIFE[0], "grasp", "Hold the knife"),
         (KNIFE[1], "cut", "Slice the bread"), (CUP[0], "contain", "Pour water into the cup"),
         (CUP[1], "wrap_grasp", "Wrap your hand around the cup")], key=lambda x: f"{x[0]}/{x[1]}")
    assert len({t.id for t in tasks}) == len(tasks)
    # given splits, and the hashed split where the row leaves it empty
    assert ds.sample(KNIFE[0]).split == "test" and ds.sample(CUP[0]).split == "val"
    assert ds.sample(KNIFE[1]).split == hashed_split(KNIFE[1]) and ds.split_of(CUP[1]) == hashed_split(CUP[1])
    assert {t.sample_id for t in ds.tasks("test")} >= {KNIFE[0]}
    assert all(t.split == ds.split_of(t.sample_id) for t in tasks)
    ds.close()


def test_without_instructions_tasks_are_the_mask_classes_without_question(tmp_path):
    root = make_umd(tmp_path / "umd", instructions=None)
    ds = affviz.open_dataset(root)
    assert ds.problems == [] and ds.sample(KNIFE[0]).questions == {}
    pairs = sorted((t.sample_id, t.affordance) for t in ds.tasks())
    assert pairs == sorted([(s, a) for s in KNIFE for a in ("grasp", "cut")] +
                           [(s, a) for s in CUP for a in ("contain", "wrap_grasp")])
    assert all(t.question is None and t.split == hashed_split(t.sample_id) for t in ds.tasks())
    ds.close()


def test_opening_and_reading_decode_no_image(root, monkeypatch):
    def refuse(self, *a, **k):
        raise AssertionError("an image was decoded")

    monkeypatch.setattr(Image.Image, "load", refuse)
    monkeypatch.setattr(Image.Image, "convert", refuse)
    ds = affviz.open_dataset(root)
    assert [ds.sample(sid).grid.width for sid in ds.ids] == [W] * 4
    ds.close()


def test_info_describes_images(root):
    ds = affviz.open_dataset(root)
    info = describe(ds)
    assert info["format"] == "umd" and info["samples"] == 4 and info["problems"] == []
    assert info["images"] == {"count": 4, "sizes": {f"{W} x {H}": 4}, "with_instructions": 4}
    assert info["labelled"]["cut"] == 2 and info["labelled"]["contain"] == 2 and info["labelled"]["scoop"] == 0
    text = format_summary(info)
    assert "umd dataset, 4 samples" in text and f"4 images ({W} x {H}: 4)" in text
    ds.close()


# --- writing back -------------------------------------------------------------------------------------------------
def test_hard_edit_changes_only_the_edited_pixels_of_the_edited_file(root):
    before_tree = tree_hashes(root)
    before = mat_of(root, KNIFE[0])
    ds = affviz.open_dataset(root)
    values = ds.sample(KNIFE[0]).labels["cut"].copy()
    edited = [14 * W + 5, 14 * W + 6, 0, 29 * W + 39]        # two blade pixels off, two background pixels on
    values[edited] = [0, 0, 1, 1]
    ds.save_labels(KNIFE[0], "cut", values, author="test")
    ds.close()
    after_tree = tree_hashes(root)
    changed = {k for k in before_tree if before_tree[k] != after_tree[k]}
    assert changed == {f"{KNIFE[0]}_label.mat"} and set(after_tree) == set(before_tree)
    after = mat_of(root, KNIFE[0])                             # plain scipy reads the result
    assert set(after) == set(before)                           # no affviz_cut: the edit is hard
    diff = np.argwhere(before["gt_label"] != after["gt_label"])
    assert sorted(r * W + c for r, c in diff) == sorted(edited)
    assert after["gt_label"].dtype == np.uint8 and after["gt_label"][0, 0] == 2 and after["gt_label"][14, 5] == 0
    for name in ("note", "rank", "scale"):
        assert after[name].dtype == before[name].dtype and np.array_equal(after[name], before[name])
    re = affviz.open_dataset(root)
    assert np.array_equal(re.sample(KNIFE[0]).labels["cut"], values)
    assert np.array_equal(re.sample(KNIFE[0]).labels["grasp"], before["gt_label"].reshape(-1) == 1)
    assert re.problems == []
    re.close()


def test_painting_over_another_class_keeps_that_class_channel(root):
    """gt_label holds one class per pixel: cut painted over the handle takes those pixels from grasp in gt_label,
    and grasp keeps them as a stored channel (it had no edit of its own: nothing in the journal would undo it)."""
    ds = affviz.open_dataset(root)
    grasp_before = ds.sample(KNIFE[0]).labels["grasp"].copy()
    values = ds.sample(KNIFE[0]).labels["cut"].copy()
    painted = [3 * W + 10, 3 * W + 11]                       # handle (grasp) pixels
    assert grasp_before[painted].tolist() == [1, 1]
    values[painted] = 1
    ds.save_labels(KNIFE[0], "cut", values, author="test")
    ds.close()
    after = mat_of(root, KNIFE[0])
    assert after["gt_label"][3, 10] == 2 and after["gt_label"][3, 11] == 2     # the mask shows the new class
    assert "affviz_grasp" in after and "affviz_cut" not in after
    re = affviz.open_dataset(root)
    assert np.array_equal(re.sample(KNIFE[0]).labels["grasp"], grasp_before)
    assert np.array_equal(re.sample(KNIFE[0]).labels["cut"], values)
    re.close()


def test_other_variables_keep_their_bytes(root):
    path = Path(f"{root / KNIFE[0]}_label.mat")
    data = path.read_bytes()
    ds = affviz.open_dataset(root)
    values = ds.sample(KNIFE[0]).labels["grasp"].copy()
    values[:W] = 1
    ds.save_labels(KNIFE[0], "grasp", values)
    ds.close()
    new = path.read_bytes()
    old_parts = {n: data[a:b] for n, a, b, _ in umd.mat_elements(data, file=path)}
    new_parts = {n: new[a:b] for n, a, b, _ in umd.mat_elements(new, file=path)}
    assert list(new_parts) == list(old_parts) == ["gt_label", "note", "rank", "scale"]
    assert new[:128] == data[:128]                              # the header too
    assert all(new_parts[n] == old_parts[n] for n in ("note", "rank", "scale"))
    assert new_parts["gt_label"] != old_parts["gt_label"]


def test_soft_edit_stores_affviz_variable_and_thresholds_gt_label(root):
    before_tree = tree_hashes(root)
    before = mat_of(root, CUP[0])
    ds = affviz.open_dataset(root)
    values = ds.sample(CUP[0]).labels["contain"].copy()
    values[5 * W + 10] = 0.25    # was contain: falls below 0.5 -> background
    values[0] = 0.75             # was background: becomes contain
    values[1] = 0.4              # stays background
    edit = ds.save_labels(CUP[0], "contain", values)
    assert "affviz_contain" in (edit.note or "")                  # the edit's note says where soft scores go
    ds.close()
    assert {k for k, v in tree_hashes(root).items() if before_tree[k] != v} == {f"{CUP[0]}_label.mat"}
    after = mat_of(root, CUP[0])
    assert after["affviz_contain"].dtype == np.float32
    assert np.array_equal(after["affviz_contain"].reshape(-1), values)
    assert after["gt_label"].dtype == np.float64                  # the map keeps its class (double)
    assert sorted(map(tuple, np.argwhere(before["gt_label"] != after["gt_label"]))) == [(0, 0), (5, 10)]
    assert after["gt_label"][0, 0] == 4 and after["gt_label"][5, 10] == 0
    re = affviz.open_dataset(root)
    assert np.array_equal(re.sample(CUP[0]).labels["contain"], values)
    assert np.array_equal(re.sample(CUP[0]).labels["wrap_grasp"], before["gt_label"].reshape(-1) == 7)
    # a hard edit afterwards removes the soft copy, which would otherwise hide gt_label
    hard = (values >= 0.5).astype(np.float32)
    re.save_labels(CUP[0], "contain", hard)
    re.close()
    assert "affviz_contain" not in mat_of(root, CUP[0])
    again = affviz.open_dataset(root)
    assert np.array_equal(again.sample(CUP[0]).labels["contain"], hard)
    again.close()


def test_affordance_outside_umd_is_refused_and_nothing_written(root):
    before = tree_hashes(root, skip_store=False)
    ds = affviz.open_dataset(root)
    with pytest.raises(UnknownAffordanceError):
        ds.save_labels(KNIFE[0], "sit", np.zeros(H * W, np.float32))
    ds.close()
    assert tree_hashes(root, skip_store=False) == before


# --- bad input ----------------------------------------------------------------------------------------------------
def _problems_about(ds, path: Path) -> list[str]:
    return [p.message for p in ds.problems if p.file and Path(p.file) == path]


@pytest.mark.parametrize("case", ["wrong_size", "transposed", "not_an_image", "no_gt_label", "corrupt_mat",
                                  "no_label_file"])
def test_bad_frame_is_a_problem_naming_the_file_and_left_out(root, case):
    base = root / KNIFE[1]
    label, rgb = Path(f"{base}_label.mat"), Path(f"{base}_rgb.jpg")
    at, words = label, ""
    if case == "wrong_size":
        sio.savemat(label, {"gt_label": np.zeros((H + 2, W), np.uint8)})
        words = f"is {H + 2} x {W} but the image is {H} x {W}"
    elif case == "transposed":
        sio.savemat(label, {"gt_label": np.zeros((W, H), np.uint8)})
        words = "but the image is"
    elif case == "not_an_image":
        rgb.write_bytes(b"this is not a jpeg\n" * 10)
        at, words = rgb, "not an image"
    elif case == "no_gt_label":
        sio.savemat(label, {"labels": knife_mask(2)})
        words = "holds no 'gt_label' (it has labels)"
    elif case == "corrupt_mat":
        label.write_bytes(label.read_bytes()[:150])
        words = "not a MAT-file scipy can read"
    else:
        label.unlink()
        at, words = rgb, "has no label file"
    before = tree_hashes(root, skip_store=False)
    ds = affviz.open_dataset(root)
    assert KNIFE[1] not in ds.ids and len(ds) == 3
    found = _problems_about(ds, at)
    assert len(found) == 1 and words in found[0] and "left out" in found[0], ds.problems
    # its instruction row now names an image the dataset lacks: skipped, with the line
    csv_problems = [p for p in ds.problems if p.file and Path(p.file).name == "instructions.csv"]
    assert [p.entry for p in csv_problems] == ["line 4"] and "left out" in csv_problems[0].message
    assert KNIFE[1] not in {t.sample_id for t in ds.tasks()}
    for sid in ds.ids:
        ds.sample(sid)
    describe(ds)
    ds.close()
    assert tree_hashes(root, skip_store=False) == before     # nothing written, not even a journal


def test_mat_broken_past_its_headers_raises_naming_the_file(root):
    label = Path(f"{root / KNIFE[1]}_label.mat")
    noisy = np.random.default_rng(0).integers(0, 8, (H, W)).astype(np.uint8)   # compresses little: long data
    sio.savemat(label, {"gt_label": noisy}, do_compression=True)
    data = bytearray(label.read_bytes())
    data[-30:] = bytes(30)             # inside gt_label's compressed data: the headers still read, the values not
    label.write_bytes(bytes(data))
    before = tree_hashes(root, skip_store=False)
    ds = affviz.open_dataset(root)
    assert KNIFE[1] in ds.ids          # opening reads variable headers only
    with pytest.raises(affviz.FormatError) as err:
        ds.sample(KNIFE[1])
    assert err.value.file == str(label) and "cannot be read" in err.value.problem
    assert [p.file for p in ds.problems] == [str(label)]
    with pytest.raises(affviz.FormatError):
        ds.save_labels(KNIFE[1], "cut", np.zeros(H * W, np.float32))
    ds.close()
    assert tree_hashes(root, skip_store=False) == before
    verified = affviz.open_dataset(root, verify=True)   # verify reads it now and leaves it out
    assert KNIFE[1] not in verified.ids and any(p.file == str(label) for p in verified.problems)
    verified.close()


def test_instruction_rows_naming_a_missing_image_or_unknown_affordance_are_skipped(root):
    (root / "instructions.csv").write_text(INSTRUCTIONS + "tools/knife_01/knife_01_00000009,Cut it,cut,test\n"
                                           "tools/knife_01/knife_01_00000002,Sit on it,sit,\n")
    before = tree_hashes(root, skip_store=False)
    ds = affviz.open_dataset(root)
    found = {p.entry: p.message for p in ds.problems if Path(p.file or "").name == "instructions.csv"}
    assert set(found) == {"line 7", "line 8"}
    assert "'tools/knife_01/knife_01_00000009'" in found["line 7"] and "'sit'" in found["line 8"]
    assert len(ds.tasks()) == 5 and "sit" not in ds.sample(KNIFE[1]).questions
    ds.close()
    assert tree_hashes(root, skip_store=False) == before


def test_mat_v4_reads_but_refuses_edits_and_nothing_is_written(root):
    sio.savemat(f"{root / KNIFE[1]}_label.mat", {"gt_label": knife_mask(2).astype(np.float64)}, format="4")
    before = tree_hashes(root, skip_store=False)
    ds = affviz.open_dataset(root)
    assert np.array_equal(ds.sample(KNIFE[1]).labels["cut"], (knife_mask(2) == 2).reshape(-1))
    with pytest.raises(affviz.ReadOnlyError, match="MAT v5"):
        ds.save_labels(KNIFE[1], "cut", np.zeros(H * W, np.float32))
    ds.close()
    assert tree_hashes(root, skip_store=False) == before


def test_classes_txt_numbers_the_classes_otherwise(root):
    (root / "classes.txt").write_text("0 background\n1 grasp\n2 cut\n3 open\n4 contain\n7 wrap-grasp\n9 flying\n"
                                      "not a line\n")
    ds = affviz.open_dataset(root)
    assert ds.affordances == ["grasp", "cut", "open", "contain", "wrap_grasp"]
    found = {p.entry: p.message for p in ds.problems if Path(p.file or "").name == "classes.txt"}
    assert set(found) == {"line 7", "line 8"} and "'flying'" in found["line 7"]
    assert np.array_equal(ds.sample(CUP[0]).labels["wrap_grasp"], (cup_mask(1) == 7).reshape(-1))
    assert np.array_equal(ds.sample(KNIFE[0]).labels["open"], np.zeros(H * W, np.float32))
    # an edit of 'open' writes class 3 into gt_label
    values = np.zeros(H * W, np.float32)
    values[:5] = 1
    ds.save_labels(KNIFE[0], "open", values)
    assert (mat_of(root, KNIFE[0])["gt_label"].reshape(-1)[:5] == 3).all()
    ds.close()


def test_class_number_the_stored_dtype_cannot_hold_is_refused(root):
    (root / "classes.txt").write_text("0 background\n1 grasp\n300 cut\n")
    ds = affviz.open_dataset(root)
    before = Path(f"{root / KNIFE[0]}_label.mat").read_bytes()
    with pytest.raises(affviz.ReadOnlyError, match="cannot hold class 300"):
        ds.save_labels(KNIFE[0], "cut", np.ones(H * W, np.float32))
    assert ds.unsaved == [] and ds.history() == []      # refused before it was journaled
    ds.close()
    assert Path(f"{root / KNIFE[0]}_label.mat").read_bytes() == before


@pytest.mark.parametrize("dtype", [np.uint8, np.float64])
def test_class_numbers_without_an_affordance_are_background_with_a_problem(root, dtype):
    mask = knife_mask(2).astype(dtype)
    mask[0, :3] = 9
    sio.savemat(f"{root / KNIFE[1]}_label.mat", {"gt_label": mask})
    ds = affviz.open_dataset(root)
    s = ds.sample(KNIFE[1])
    assert all(s.labels[a][:3].sum() == 0 for a in ds.affordances)
    found = _problems_about(ds, Path(f"{root / KNIFE[1]}_label.mat"))
    assert len(found) == 1 and "3 pixels" in found[0] and "e.g. 9" in found[0]
    ds.close()
