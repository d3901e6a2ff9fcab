"""The instruction layer of the 2D formats: ``instructions.csv`` rows, their problems, and the hashed split."""
from __future__ import annotations

import subprocess
import sys
from collections import Counter

import pytest

from affviz.formats.instructions import Instruction, hashed_split, image_split, read_instructions

IDS = ["tools/knife_01/knife_01_00000001", "tools/knife_01/knife_01_00000002", "00_00000001"]
AFFS = ("grasp", "cut", "contain", "wrap_grasp", "display")


def read(tmp_path, text: str, *, encoding: str = "utf-8", affordances=AFFS):
    (tmp_path / "instructions.csv").write_text(text, encoding=encoding)
    problems: list = []
    return read_instructions(tmp_path, IDS, problems, affordances=affordances), problems


def test_rows_map_names_to_canonical_and_keep_file_order(tmp_path):
    rows, problems = read(tmp_path, "image,instruction,affordance,split\n"
                                    f"{IDS[0]},Use the knife to cut,cut,test\n"
                                    f"{IDS[0]},\"Hold it, firmly\",Grasp,test\n"
                                    f"{IDS[2]},Wrap a hand around it,w-grasp,train\n"
                                    f"{IDS[1]},Grip the handle,wrap-grasp,val\n")
    assert problems == []
    assert rows[IDS[0]] == [Instruction("cut", "Use the knife to cut", "test", 2),
                            Instruction("grasp", "Hold it, firmly", "test", 3)]
    assert rows[IDS[2]] == [Instruction("wrap_grasp", "Wrap a hand around it", "train", 4)]
    assert rows[IDS[1]][0].affordance == "wrap_grasp" and rows[IDS[1]][0].split == "val"


def test_columns_in_any_order_split_optional_and_bom(tmp_path):
    rows, problems = read(tmp_path, f"\ufeffAffordance,Image,Instruction\ncut,{IDS[1]},Slice it\n",
                          encoding="utf-8")
    assert problems == []
    assert rows == {IDS[1]: [Instruction("cut", "Slice it", hashed_split(IDS[1]), 2)]}


def test_an_image_has_one_split_rows_without_one_take_it(tmp_path):
    rows, _ = read(tmp_path, "image,instruction,affordance,split\n"
                             f"{IDS[0]},Cut,cut,\n{IDS[0]},Hold,grasp,test\n{IDS[1]},Cut,cut,\n")
    assert [r.split for r in rows[IDS[0]]] == ["test", "test"]
    assert image_split(rows[IDS[0]], IDS[0]) == "test"
    assert image_split(rows.get("other"), "other") == hashed_split("other")
    assert rows[IDS[1]][0].split == hashed_split(IDS[1])


@pytest.mark.parametrize("row, words", [
    (f"{IDS[0]}x,Cut it,cut,test", f"names the image '{IDS[0]}x'"),
    (f"{IDS[0]},Sit on it,sit,test", "names the affordance 'sit'"),
    (f"{IDS[0]},Fly it,fly,test", "names the affordance 'fly'"),
    (f"{IDS[0]},,cut,test", "has no instruction"),
    (f"{IDS[0]},Cut it,cut,holdout", "names the split 'holdout'"),
])
def test_bad_row_is_a_problem_with_its_line_and_is_skipped(tmp_path, row, words):
    rows, problems = read(tmp_path, f"image,instruction,affordance,split\n{IDS[1]},Cut,cut,\n\n{row}\n")
    assert list(rows) == [IDS[1]]
    assert len(problems) == 1
    p = problems[0]
    assert p.file == str(tmp_path / "instructions.csv") and p.entry == "line 4" and words in p.message
    assert "skipped" in p.message


def test_header_without_required_columns(tmp_path):
    rows, problems = read(tmp_path, f"image,text\n{IDS[0]},Cut\n")
    assert rows == {} and len(problems) == 1
    assert "instruction, affordance" in problems[0].message and problems[0].entry == "line 1"


def test_no_file_is_no_instructions_and_no_problem(tmp_path):
    problems: list = []
    assert read_instructions(tmp_path, IDS, problems) == {} and problems == []


def test_undecodable_file_is_one_problem(tmp_path):
    (tmp_path / "instructions.csv").write_bytes(b"image,instruction,affordance\n\xff\xfe bad\n")
    problems: list = []
    assert read_instructions(tmp_path, IDS, problems) == {}
    assert len(problems) == 1 and problems[0].file == str(tmp_path / "instructions.csv")


def test_hashed_split_is_80_10_10_and_the_same_in_another_process():
    ids = [f"obj_{i:04d}/frame_{i:08d}" for i in range(4000)]
    counts = Counter(hashed_split(i) for i in ids)
    assert set(counts) == {"train", "val", "test"}
    assert abs(counts["train"] / 4000 - 0.8) < 0.03 and abs(counts["val"] / 4000 - 0.1) < 0.02
    assert hashed_split(ids[0], seed=1) in ("train", "val", "test")
    assert sum(hashed_split(i) != hashed_split(i, seed=1) for i in ids) > 400    # the seed reshuffles
    code = ("from affviz.formats.instructions import hashed_split;"
            "print(','.join(hashed_split(f'obj_{i:04d}/frame_{i:08d}') for i in range(50)))")
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                           env={"PYTHONHASHSEED": "123", "PATH": ""}).stdout.strip()
    assert other == ",".join(hashed_split(i) for i in ids[:50])
