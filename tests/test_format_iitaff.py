"""IIT-AFF: reading rgb/ + affordances_labels/ + object_labels/ as 2D samples, instructions, the byte-preserving
text-mask write-back with soft channels beside it, and the bad inputs of docs/formats.md §9."""
from __future__ import annotations

import hashlib
import io
import re
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from PIL import Image

import affviz
from affviz import FormatError
from affviz.core.errors import LabelError
from affviz.formats import detect_format, iitaff
from affviz.formats.dataset import Dataset

H, W = 30, 40
# The classes of the text masks: 1 contain 2 cut 3 display 4 engine 5 grasp 6 hit 7 pound 8 support 9 w-grasp.
CUT, GRASP, WGRASP = 2, 5, 9
SMALL = (1, 3, 4)     # contain, display, engine: a small region of one of them per image


@dataclass
class Fixture:
    root: Path
    masks: dict[str, np.ndarray] = field(default_factory=dict)     # stem -> (H, W) int classes
    soft: dict[str, np.ndarray] = field(default_factory=dict)      # stem -> the grasp .npy of the first image


# stem -> (separator, line ending, final newline): the styles a text mask may have.
STYLES = {
    "00_00000001": (b" ", b"\n", True),
    "00_00000002": (b" ", b"\r\n", True),        # written on Windows
    "01_00000003": (b"\t", b"\n", False),        # tabs, no newline after the last row
}


def mask_text(classes: np.ndarray, sep: bytes, end: bytes, final: bool) -> bytes:
    rows = [sep.join(str(int(v)).encode() for v in row) for row in classes]
    return end.join(rows) + (end if final else b"")


def write_image(path: Path, seed: int) -> None:
    rgb = np.random.default_rng(seed).integers(0, 255, (H, W, 3), dtype=np.uint8)
    Image.fromarray(rgb).save(path, format="JPEG" if path.suffix == ".jpg" else "PNG")


def build_iitaff(root: Path, *, instructions: bool = True) -> Fixture:
    fx = Fixture(root)
    for d in ("rgb", "affordances_labels", "object_labels"):
        (root / d).mkdir(parents=True)
    for i, (stem, style) in enumerate(STYLES.items()):
        m = np.zeros((H, W), np.int64)
        m[2:12, 3:15] = GRASP                     # a handle
        m[14:25, 3:30] = CUT if i != 2 else WGRASP
        m[26:29, 30:38] = SMALL[i]
        fx.masks[stem] = m
        (root / "affordances_labels" / f"{stem}.txt").write_bytes(mask_text(m, *style))
        write_image(root / "rgb" / f"{stem}.jpg", i)
        objects = "5 2 1 31 26\n" if i != 2 else "6 1 1 38 29\n10 28 24 39 29\n"
        (root / "object_labels" / f"{stem}.txt").write_text(objects)
    soft = np.zeros((H, W), np.float32)
    soft[2:12, 3:15] = np.linspace(0.5, 1.0, 120, dtype=np.float32).reshape(10, 12)
    soft[12, 3:15] = 0.25                           # soft scores beyond the hard mask
    np.save(root / "affordances_labels" / "00_00000001.grasp.npy", soft)
    fx.soft["00_00000001"] = soft
    if instructions:
        (root / "instructions.csv").write_text(
            "image,instruction,affordance,split\n"
            "00_00000001,Grab the knife by its handle,grasp,train\n"
            "00_00000001,Cut the bread with the knife,cut,train\n"
            "00_00000001,Hold it by the handle,grasp,\n"
            "00_00000002,Hold the knife,grasp,\n"
            "01_00000003,\"Hold the cup, wrapping your hand around it\",w-grasp,test\n")
    return fx


@pytest.fixture
def fx(tmp_path):
    return build_iitaff(tmp_path / "IIT_AFF")


def open_ds(root: Path, **options) -> Dataset:
    return Dataset.load(root, lambda: iitaff.open(root, **options))


def snapshot(root: Path) -> dict[str, str]:
    """sha256 of every file of the dataset (outside .affviz/)."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and ".affviz" not in p.parts}


def loadtxt(path: Path) -> np.ndarray:
    return np.loadtxt(io.BytesIO(path.read_bytes()), dtype=np.int64, ndmin=2)


# --- reading --------------------------------------------------------------------------------------------------------
def test_sniffed_as_iitaff_and_opened_by_name(fx):
    assert detect_format(fx.root) == "iitaff"
    ds = affviz.open_dataset(fx.root)
    assert ds.format == "iitaff" and ds.ids == list(STYLES)
    assert ds.affordances == ["contain", "cut", "display", "engine", "grasp", "hit", "pound", "support",
                              "wrap_grasp"]
    assert ds.problems == []


def test_samples_are_images_with_one_channel_per_class_in_the_mask(fx):
    ds = open_ds(fx.root)
    for i, stem in enumerate(STYLES):
        s = ds.sample(stem)
        assert s.is_image and (s.grid.height, s.grid.width) == (H, W)
        assert s.grid.path == fx.root / "rgb" / f"{stem}.jpg"
        assert s.num_points == H * W and np.array_equal(s.points, s.grid.points())
        m = fx.masks[stem].reshape(-1)
        expected = {aff: (m == k).astype(np.float32) for k, aff in enumerate(ds.affordances, start=1) if (m == k).any()}
        if stem == "00_00000001":
            expected["grasp"] = fx.soft[stem].reshape(-1)     # the soft file beside the mask is the channel
        assert sorted(s.labels) == sorted(expected)
        for aff, values in expected.items():
            assert s.labels[aff].dtype == np.float32 and np.array_equal(s.labels[aff], values), (stem, aff)
        assert s.labels[ds.affordances[SMALL[i] - 1]].sum() == 24     # its small region: 3 x 8 pixels


def test_object_boxes_are_in_meta_and_the_first_object_is_the_class(fx):
    ds = open_ds(fx.root)
    s = ds.sample("01_00000003")
    assert s.meta["objects"] == [{"class": "cup", "class_id": 6, "box": (1.0, 1.0, 38.0, 29.0)},
                                 {"class": "bottle", "class_id": 10, "box": (28.0, 24.0, 39.0, 29.0)}]
    assert s.object_class == "cup" and ds.class_of("00_00000001") == "knife"


def test_instructions_are_questions_and_tasks(fx):
    ds = open_ds(fx.root)
    s = ds.sample("00_00000001")
    assert s.questions == {"grasp": ["Grab the knife by its handle", "Hold it by the handle"],
                           "cut": ["Cut the bread with the knife"]}
    assert ds.sample("01_00000003").questions == {"wrap_grasp": ["Hold the cup, wrapping your hand around it"]}
    tasks = ds.tasks()
    assert [(t.sample_id, t.affordance, t.question) for t in tasks] == [
        ("00_00000001", "grasp", "Grab the knife by its handle"),
        ("00_00000001", "cut", "Cut the bread with the knife"),
        ("00_00000001", "grasp", "Hold it by the handle"),
        ("00_00000002", "grasp", "Hold the knife"),
        ("01_00000003", "wrap_grasp", "Hold the cup, wrapping your hand around it")]
    assert [t.id for t in tasks] == ["00_00000001/grasp/1", "00_00000001/cut/1", "00_00000001/grasp/2",
                                     "00_00000002/grasp/1", "01_00000003/wrap_grasp/1"]
    assert "01_00000003" in {t.sample_id for t in ds.tasks("test")} and ds.split_of("01_00000003") == "test"
    assert all(t.split == ds.split_of(t.sample_id) for t in tasks)
    assert ds.split_of("00_00000001") == "train" and {t.split for t in tasks[:3]} == {"train"}
    assert ds.split_of("00_00000002") in ("train", "val", "test")   # empty split: the hashed one


def test_without_instructions_a_task_per_labelled_affordance_and_no_question(tmp_path):
    fx = build_iitaff(tmp_path / "d", instructions=False)
    ds = open_ds(fx.root)
    tasks = ds.tasks()
    assert {(t.sample_id, t.affordance) for t in tasks} == {
        (stem, aff) for stem in STYLES for aff, v in ds.sample(stem).labels.items() if v.max() >= 0.5}
    assert all(t.question is None for t in tasks) and len(tasks) == 9


def test_opening_reads_no_mask_and_imports_neither_torch_nor_viser(fx, monkeypatch):
    calls = []
    monkeypatch.setattr(iitaff, "parse_mask", lambda *a, **k: calls.append(a))
    open_ds(fx.root)
    assert calls == []
    code = (f"import sys, affviz; affviz.open_dataset({str(fx.root)!r}).tasks(); "
            "print('torch' in sys.modules, 'viser' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


# --- writing back ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("stem", list(STYLES))
def test_an_edit_changes_only_the_edited_pixels_of_its_mask_in_its_own_style(fx, stem):
    path = fx.root / "affordances_labels" / f"{stem}.txt"
    before_bytes, before = path.read_bytes(), loadtxt(path)
    files_before = snapshot(fx.root)
    ds = open_ds(fx.root)
    aff, k = ("wrap_grasp", WGRASP) if stem == "01_00000003" else ("cut", CUT)   # the blade / the cup's body
    new = ds.sample(stem).labels[aff].copy()
    mask = ds.sample(stem).grid.as_mask(new)        # a view: rows of the image
    mask[14:16, 3:30] = 0                           # erase the top of the region
    mask[5:8, 16:20] = 1                            # paint on the background
    ds.save_labels(stem, aff, new, author="test")
    after_bytes, after = path.read_bytes(), loadtxt(path)     # plain numpy reads the result
    changed = {tuple(x) for x in np.argwhere(before != after).tolist()}
    assert changed == {(r, c) for r in range(14, 16) for c in range(3, 30)} | \
        {(r, c) for r in range(5, 8) for c in range(16, 20)}
    assert (after[14:16, 3:30] == 0).all() and (after[5:8, 16:20] == k).all()
    sep, end, final = STYLES[stem]
    assert after_bytes.count(end) == before_bytes.count(end) and after_bytes.endswith(end) == final
    assert after_bytes.count(sep) == before_bytes.count(sep) and len(after_bytes) == len(before_bytes)
    if end == b"\n":
        assert b"\r" not in after_bytes
    rel = f"affordances_labels/{stem}.txt"
    files_after = snapshot(fx.root)
    assert files_after[rel] != files_before[rel]
    assert {k: v for k, v in files_after.items() if k != rel} == {k: v for k, v in files_before.items() if k != rel}
    assert (fx.root / ".affviz" / "originals" / rel).read_bytes() == before_bytes       # one-time backup
    ds.close()
    reopened = open_ds(fx.root).sample(stem)
    assert np.array_equal(reopened.labels[aff], new)
    assert np.array_equal(reopened.labels["grasp"], ds.sample(stem).labels["grasp"])


def test_an_edit_of_a_soft_channel_rewrites_its_npy_and_the_mask(fx):
    stem = "00_00000001"
    npy = fx.root / "affordances_labels" / f"{stem}.grasp.npy"
    ds = open_ds(fx.root)
    new = ds.sample(stem).labels["grasp"].copy()
    ds.sample(stem).grid.as_mask(new)[2:12, 3:9] = 0.2          # the left of the handle falls below half
    ds.save_labels(stem, "grasp", new, author="test")
    stored = np.load(npy)
    assert stored.dtype == np.float32 and np.array_equal(stored.reshape(-1), new)
    after = loadtxt(fx.root / "affordances_labels" / f"{stem}.txt")
    assert (after[2:12, 3:9] == 0).all() and (after[2:12, 9:15] == GRASP).all()
    assert (after[12, 3:15] == 0).all()                         # 0.25 stays below half: background
    ds.close()
    assert np.array_equal(open_ds(fx.root).sample(stem).labels["grasp"], new)


def test_a_soft_edit_goes_to_an_npy_beside_the_mask_and_the_mask_takes_half_and_above(fx):
    stem = "00_00000002"
    path = fx.root / "affordances_labels" / f"{stem}.txt"
    before = loadtxt(path)
    ds = open_ds(fx.root)
    new = ds.sample(stem).labels["cut"].copy()
    m = ds.sample(stem).grid.as_mask(new)
    m[14:25, 3:10] = 0.3                            # weaker than half: the mask drops these pixels of cut
    m[14:25, 10:20] = 0.7
    m[0:2, 0:5] = 0.5                               # exactly half counts
    edit = ds.save_labels(stem, "cut", new, author="test")
    assert "npy" in (edit.note or "")               # the note says where the soft scores went
    soft = np.load(fx.root / "affordances_labels" / f"{stem}.cut.npy")
    assert soft.dtype == np.float32 and soft.shape == (H, W) and np.array_equal(soft.reshape(-1), new)
    after = loadtxt(path)
    expected = before.copy()
    expected[14:25, 3:10] = 0
    expected[0:2, 0:5] = CUT
    assert np.array_equal(after, expected)
    ds.close()
    assert np.array_equal(open_ds(fx.root).sample(stem).labels["cut"], new)


def test_painting_over_another_class_keeps_that_channel(fx):
    stem = "00_00000002"
    ds = open_ds(fx.root)
    cut_before = ds.sample(stem).labels["cut"].copy()
    new = ds.sample(stem).labels["grasp"].copy()
    ds.sample(stem).grid.as_mask(new)[14:18, 3:30] = 1         # grasp over the blade
    ds.save_labels(stem, "grasp", new, author="test")
    after = loadtxt(fx.root / "affordances_labels" / f"{stem}.txt")
    assert (after[14:18, 3:30] == GRASP).all()                  # the mask has one class per pixel
    ds.close()
    re = open_ds(fx.root).sample(stem)
    assert np.array_equal(re.labels["grasp"], new)
    assert np.array_equal(re.labels["cut"], cut_before)         # cut kept, in its own .npy
    assert (fx.root / "affordances_labels" / f"{stem}.cut.npy").is_file()


def test_a_new_channel_and_an_unchanged_save(fx):
    stem = "00_00000002"
    ds = open_ds(fx.root)
    files = snapshot(fx.root)
    ds.save_labels(stem, "grasp", ds.sample(stem).labels["grasp"], author="test")   # same values: nothing to write
    assert snapshot(fx.root) == files
    new = np.zeros(H * W, np.float32)
    new[:W] = 1                                                 # the first row becomes 'hit' (class 6)
    ds.save_labels(stem, "hit", new, author="test")
    assert (loadtxt(fx.root / "affordances_labels" / f"{stem}.txt")[0] == 6).all()
    ds.close()
    assert np.array_equal(open_ds(fx.root).sample(stem).labels["hit"], new)


# --- bad input ------------------------------------------------------------------------------------------------------
def _mask(fx, stem: str) -> Path:
    return fx.root / "affordances_labels" / f"{stem}.txt"


def _refused_on_read(fx, stem: str, *entry: str) -> FormatError:
    """Reading the sample raises a FormatError naming its mask (and line); verify=True leaves it out with a problem;
    a save of it is refused; nothing is written."""
    files = snapshot(fx.root)
    ds = open_ds(fx.root)
    with pytest.raises(FormatError) as err:
        ds.sample(stem)
    assert [(p.file, p.entry) for p in ds.problems] == [(err.value.file, err.value.entry)]   # listed too
    with pytest.raises(FormatError):
        ds.save_labels(stem, "grasp", np.zeros(H * W, np.float32), author="test")
    verified = open_ds(fx.root, verify=True)
    assert stem not in verified.ids and len(verified) == 2
    [p] = [p for p in verified.problems if p.file == err.value.file]
    assert p.entry == err.value.entry and (not entry or p.entry == entry[0])
    assert snapshot(fx.root) == files
    return err.value


def test_mask_of_the_wrong_size(fx):
    stem = "00_00000002"
    _mask(fx, stem).write_bytes(mask_text(fx.masks[stem][:, :-1], b" ", b"\n", True))
    err = _refused_on_read(fx, stem, "line 1")
    assert err.file == str(_mask(fx, stem)) and "39 values, expected 40" in err.problem
    _mask(fx, stem).write_bytes(mask_text(fx.masks[stem][:-2], b" ", b"\n", True))
    err = _refused_on_read(fx, stem)
    assert "28 rows, expected 30" in err.problem and "rgb/00_00000002.jpg" in err.problem


def test_ragged_rows(fx):
    stem = "00_00000001"
    lines = mask_text(fx.masks[stem], b" ", b"\n", True).split(b"\n")
    lines[6] += b" 0"
    _mask(fx, stem).write_bytes(b"\n".join(lines))
    err = _refused_on_read(fx, stem, "line 7")
    assert "41 values, expected 40" in str(err) and str(_mask(fx, stem)) in str(err)


def test_a_token_that_is_not_a_number(fx):
    stem = "01_00000003"
    text = mask_text(fx.masks[stem], b" ", b"\n", True).split(b"\n")
    row = text[9].split(b" ")
    row[4] = b"x"
    text[9] = b" ".join(row)
    _mask(fx, stem).write_bytes(b"\n".join(text))
    err = _refused_on_read(fx, stem, "line 10")
    assert "'x' at column 5" in err.problem


def test_a_class_outside_the_dataset(fx):
    stem = "01_00000003"
    m = fx.masks[stem].copy()
    m[3, 7] = 12
    _mask(fx, stem).write_bytes(mask_text(m, b" ", b"\n", True))
    err = _refused_on_read(fx, stem, "line 4")
    assert "class 12 at column 8" in err.problem


def test_a_non_image_named_jpg(fx):
    stem = "00_00000002"
    image = fx.root / "rgb" / f"{stem}.jpg"
    image.write_bytes(b"not a picture at all")
    files = snapshot(fx.root)
    ds = open_ds(fx.root)
    with pytest.raises(FormatError) as err:
        ds.sample(stem)
    assert err.value.file == str(image) and "not an image" in err.value.problem
    verified = open_ds(fx.root, verify=True)
    assert stem not in verified.ids and any(p.file == str(image) for p in verified.problems)
    assert snapshot(fx.root) == files


def test_a_missing_mask_file(fx):
    stem = "00_00000002"
    _mask(fx, stem).unlink()
    files = snapshot(fx.root)
    ds = open_ds(fx.root)
    assert stem not in ds.ids and len(ds) == 2
    [p] = [p for p in ds.problems if p.file == str(_mask(fx, stem))]
    assert "is missing: rgb/00_00000002.jpg has no affordance mask" in p.message
    assert snapshot(fx.root) == files


def test_an_instruction_row_naming_a_missing_image(fx):
    csv = fx.root / "instructions.csv"
    csv.write_text(csv.read_text() + "00_00000099,Cut with it,cut,test\n")
    files = snapshot(fx.root)
    ds = open_ds(fx.root)
    [p] = ds.problems
    assert p.file == str(csv) and p.entry == "line 7" and "'00_00000099'" in p.message
    assert len(ds.tasks()) == 5
    assert snapshot(fx.root) == files


def test_an_unreadable_soft_file_is_shown_as_the_mask_and_not_overwritten(fx):
    stem = "00_00000001"
    npy = fx.root / "affordances_labels" / f"{stem}.grasp.npy"
    np.save(npy, np.ones((H, W + 1), np.float32))
    files = snapshot(fx.root)
    ds = open_ds(fx.root)
    s = ds.sample(stem)
    assert np.array_equal(s.labels["grasp"], (fx.masks[stem].reshape(-1) == GRASP).astype(np.float32))
    assert any(p.file == str(npy) and "shape (30, 41)" in p.message for p in ds.problems)
    with pytest.raises(LabelError):
        ds.save_labels(stem, "grasp", np.zeros(H * W, np.float32), author="test")
    assert snapshot(fx.root) == files


def test_a_soft_file_another_program_writes_is_noticed(fx):
    stem = "00_00000002"
    ds = open_ds(fx.root)
    assert "pound" not in ds.sample(stem).labels
    soft = np.full((H, W), 0.125, np.float32)
    np.save(fx.root / "affordances_labels" / f"{stem}.pound.npy", soft)
    assert ds.refresh([stem]) == [stem]
    assert np.array_equal(ds.sample(stem).labels["pound"], soft.reshape(-1))


def test_a_soft_file_of_no_affordance_is_a_problem(fx):
    odd = fx.root / "affordances_labels" / "00_00000002.wrap_grasp.npy"     # canonical, not IIT-AFF's w-grasp
    np.save(odd, np.ones((H, W), np.float32))
    ds = open_ds(fx.root)
    [p] = ds.problems
    assert p.file == str(odd) and "'wrap_grasp'" in p.message and "w-grasp" in p.fix
    assert "wrap_grasp" not in ds.sample("00_00000002").labels


@given(st.data())
@settings(max_examples=60)
def test_rewrite_keeps_every_byte_but_the_changed_tokens(data):
    h, w = data.draw(st.integers(1, 5)), data.draw(st.integers(1, 6))
    old = np.array(data.draw(st.lists(st.integers(0, 9), min_size=h * w, max_size=h * w))).reshape(h, w)
    new = np.array(data.draw(st.lists(st.integers(0, 9), min_size=h * w, max_size=h * w))).reshape(h, w)
    seps = st.sampled_from([b" ", b"  ", b"\t", b" \t"])
    end = data.draw(st.sampled_from([b"\n", b"\r\n", b"\r"]))
    lead, trail = data.draw(st.sampled_from([b"", b" "])), data.draw(st.sampled_from([b"", b" ", b"\t"]))
    widths = data.draw(st.sampled_from([1, 2]))                   # "5" or zero-padded "05"
    rows = [lead + b"".join((data.draw(seps) if c else b"") + str(int(v)).zfill(widths).encode()
                            for c, v in enumerate(r)) + trail for r in old]
    text = end.join(rows) + data.draw(st.sampled_from([b"", end, end + end]))
    assert np.array_equal(iitaff.parse_mask(text, height=h, width=w, file="m.txt", image="x.jpg"), old)
    out = iitaff.rewrite_mask(text, old, new, file="m.txt")
    assert np.array_equal(iitaff.parse_mask(out, height=h, width=w, file="m.txt", image="x.jpg"), new)
    # Token by token: the separators (everything between tokens) are the same bytes, unchanged tokens too.
    split_in, split_out = re.split(rb"(\S+)", text), re.split(rb"(\S+)", out)
    assert split_in[0::2] == split_out[0::2]
    flat_old, flat_new = old.reshape(-1), new.reshape(-1)
    for i, (a, b) in enumerate(zip(split_in[1::2], split_out[1::2])):
        assert b == a if flat_old[i] == flat_new[i] else b == str(int(flat_new[i])).encode()


def test_two_channels_of_one_image_written_in_one_flush(fx):
    stem = "01_00000003"
    ds = open_ds(fx.root)
    cup = ds.sample(stem).labels["wrap_grasp"].copy()
    grasp = np.zeros(H * W, np.float32)
    ds.sample(stem).grid.as_mask(grasp)[20:22, 5:10] = 1      # on the cup's body: taken from w-grasp in the mask
    ds.sample(stem).grid.as_mask(cup)[24, 3:30] = 0.6         # soft
    ds.save_labels(stem, "grasp", grasp, author="test", write=False)
    ds.save_labels(stem, "wrap_grasp", cup, author="test", write=False)
    ds.flush()
    assert ds.unsaved == []
    ds.close()
    re_ = open_ds(fx.root).sample(stem)
    assert np.array_equal(re_.labels["grasp"], grasp) and np.array_equal(re_.labels["wrap_grasp"], cup)
    mask = loadtxt(fx.root / "affordances_labels" / f"{stem}.txt")
    assert (mask[20:22, 5:10] == WGRASP).all() or (mask[20:22, 5:10] == GRASP).all()   # one class per pixel
    assert (fx.root / "affordances_labels" / f"{stem}.w-grasp.npy").is_file()


def test_an_image_declaring_too_many_pixels_is_refused_before_its_mask_is_read(fx, monkeypatch):
    stem = "00_00000001"
    monkeypatch.setattr(iitaff, "MAX_PIXELS", H * W - 1)
    calls = []
    monkeypatch.setattr(iitaff, "parse_mask", lambda *a, **k: calls.append(a))
    with pytest.raises(FormatError) as err:
        open_ds(fx.root).sample(stem)
    assert err.value.file == str(fx.root / "rgb" / f"{stem}.jpg") and "40 x 30 pixels" in err.value.problem
    assert calls == []
