"""The native format's knowledge csv (PIADv2's hk/ok texts per (class, affordance)), the demo's texts, and the bad
inputs of docs/native-format.md ("Knowledge text")."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

import affviz
from affviz.demo.knowledge import KNOWLEDGE, knowledge, write_knowledge_csv
from affviz.formats.summary import describe, format_summary
from tests.fixtures.native import build_native

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "static" / "demo"
HEADER = "class,affordance,human,object\n"
MUG_GRASP = ('mug,grasp,"fingers hook through the handle, thumb rests on top, wrist lifts the mug",'
             "A mug has a cylindrical body with a curved handle on one side.\n")
KNIFE_CUT = ('knife,cut,"hand grips the handle, edge presses on the food, arm draws the blade back",'
             '"A knife has a flat blade, sharp along one edge."\n')


def with_knowledge(root: Path, text: str | bytes, name: str = "knowledge.csv") -> affviz.Dataset:
    """The fixture dataset (mug, chair, knife, bag; images of mug/grasp and knife/cut) with a knowledge csv."""
    manifest = json.loads((root / "affviz.json").read_text())
    manifest["knowledge"] = name
    (root / "affviz.json").write_text(json.dumps(manifest, indent=2))
    path = root / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8"))
    return affviz.open_dataset(root, format="affviz")


@pytest.fixture
def root(tmp_path: Path) -> Path:
    build_native(tmp_path / "native")
    return tmp_path / "native"


def problems_at(ds: affviz.Dataset, name: str = "knowledge.csv") -> list:
    return [p for p in ds.problems if p.file is not None and Path(p.file).name == name]


# --- the demo ---------------------------------------------------------------------------------------------------
def test_the_demo_gives_every_image_task_and_every_image_its_pairs_knowledge():
    ds = affviz.open_dataset(DEMO)
    assert ds.format == "affviz" and not ds.problems
    manifest = json.loads((DEMO / "affviz.json").read_text(encoding="utf-8"))
    image_pairs = {(im["class"], im["affordance"]) for im in manifest["images"]}
    tasks = [t for t in ds.tasks() if t.image is not None]
    assert set(ds.splits) == {"train", "test"} and all(ds.tasks(s) for s in ds.splits)
    assert len(tasks) == len(ds.tasks()) > 100
    for t in tasks:
        assert t.knowledge == knowledge(ds.class_of(t.sample_id), t.affordance)
        human = t.knowledge["human"]
        assert len(human) == 3 and all(p and p == p.strip() and "," not in p for p in human)
        assert ",".join(human).split(",") == human   # what GREAT's and QueryMe's text encoders split
        assert t.image.meta["knowledge"] == t.knowledge   # the same objects as in sample.images (read: a mesh)
    seen = {(ds.class_of(t.sample_id), t.affordance) for t in tasks}
    assert seen == image_pairs and set(KNOWLEDGE) == image_pairs   # every pair, none extra


def test_the_demo_texts_are_written_per_pair_not_copied():
    humans = [h for h, _ in KNOWLEDGE.values()]
    sentences = [o for _, o in KNOWLEDGE.values()]
    assert len(set(humans)) == len(humans) and len(set(sentences)) == len(sentences)
    for (cls, aff), (human, sentence) in KNOWLEDGE.items():
        assert sentence[0].isupper() and sentence.endswith(".") and sentence.count(".") == 1, (cls, aff)
        assert all(len(p.split()) >= 3 for p in human), (cls, aff)   # short attributes, not single words


def test_the_builder_writes_the_shipped_csv_for_the_demos_pairs(tmp_path):
    with (DEMO / "questions.csv").open(encoding="utf-8") as f:
        pairs = [(r[0], r[1]) for r in list(csv.reader(f))[1:]]   # the builder's pairs, in its order
    assert write_knowledge_csv(tmp_path / "knowledge.csv", pairs) == len(pairs) == len(KNOWLEDGE)
    assert (tmp_path / "knowledge.csv").read_bytes() == (DEMO / "knowledge.csv").read_bytes()
    with pytest.raises(KeyError, match="'chair', 'pour'"):
        write_knowledge_csv(tmp_path / "other.csv", [("mug", "grasp"), ("chair", "pour")])
    assert not (tmp_path / "other.csv").exists()   # nothing written before every pair has its text


def test_build_demo_writes_the_csv_and_the_manifest_key(tmp_path):
    from affviz.demo.build import build_demo
    from tests.test_demo_build import TINY, make_source

    out = tmp_path / "demo"
    build_demo(make_source(tmp_path / "src"), out, progress=False, selection=TINY, images=False)
    assert json.loads((out / "affviz.json").read_text())["knowledge"] == "knowledge.csv"
    ds = affviz.open_dataset(out)
    assert not ds.problems
    for t in ds.tasks():
        assert t.knowledge == knowledge(ds.class_of(t.sample_id), t.affordance)


# --- reading ----------------------------------------------------------------------------------------------------
def test_rows_reach_tasks_and_images_of_their_pair_only(root):
    ds = with_knowledge(root, "\ufeff" + HEADER.upper() + MUG_GRASP + KNIFE_CUT.replace("knife,cut", "Knife,CUT"))
    assert not ds.problems
    tasks = {t.id: t for t in ds.tasks()}
    assert tasks["mug_1/grasp"].knowledge == {
        "human": ["fingers hook through the handle", "thumb rests on top", "wrist lifts the mug"],
        "object": "A mug has a cylindrical body with a curved handle on one side."}
    assert tasks["knife_1/cut"].knowledge["object"] == "A knife has a flat blade, sharp along one edge."
    assert tasks["mug_1/contain"].knowledge is None and tasks["knife_1/hang"].knowledge is None
    images = ds.sample("mug_1").images
    assert [im.meta["knowledge"] for im in images] == [tasks["mug_1/grasp"].knowledge] * 2
    images[0].meta["knowledge"]["human"].append("changed")   # each holder has its own copy
    assert len(images[1].meta["knowledge"]["human"]) == 3 and len(ds.tasks()[0].knowledge["human"]) == 3


def test_affviz_info_says_how_many_image_tasks_have_knowledge(root):
    info = describe(with_knowledge(root, HEADER + KNIFE_CUT))
    assert info["knowledge"] == {"image_tasks": 2, "with_knowledge": 1}   # mug_1/grasp and knife_1/cut: images
    assert "image tasks with knowledge text (GREAT, QueryMe): 1 of 2" in format_summary(info)


def test_columns_in_another_order_and_extra_columns(root):
    ds = with_knowledge(root, "object,note,human,affordance,class\n"
                              'A mug has a handle.,x,"a b c, d e f, g h i",grasp,mug\n')
    assert not ds.problems
    assert ds.tasks()[0].knowledge == {"human": ["a b c", "d e f", "g h i"], "object": "A mug has a handle."}


# --- bad input: each a problem naming the file and the line; the dataset opens -------------------------------
@pytest.mark.parametrize("row, says", [
    ('mug,grasp,"one phrase, two phrases",A mug.\n', "splits on ',' into 2 phrases"),
    ('mug,grasp,"a, b, c, d",A mug.\n', "into 4 phrases"),
    ('mug,grasp,"a,, c",A mug.\n', "3 phrases (some empty)"),
    ('mug,grasp,a b c,A mug.\n', "into 1 phrases"),
    ('mug,grasp,"a, b, c",\n', "the object field is empty"),
    ("mug,grasp\n", "2 fields, fewer than the 4 columns"),
    ('teapot,grasp,"a, b, c",A teapot.\n', "no sample or image has the class 'teapot'"),
    ('mug,juggle,"a, b, c",A mug.\n', "'juggle' is not an affordance of this dataset"),
])
def test_a_bad_row_is_a_problem_at_its_line_and_left_out(root, row, says):
    ds = with_knowledge(root, HEADER + KNIFE_CUT + "\n" + row)
    found = problems_at(ds)
    assert len(found) == 1 and found[0].entry == "line 4" and says in found[0].message, found
    assert Path(found[0].file) == root / "knowledge.csv" and found[0].fix
    assert "knowledge.csv" in str(found[0]) and "line 4" in str(found[0])
    tasks = {t.id: t for t in ds.tasks()}
    assert tasks["knife_1/cut"].knowledge is not None and tasks["mug_1/grasp"].knowledge is None


def test_a_duplicate_row_is_a_problem_and_the_first_is_used(root):
    ds = with_knowledge(root, HEADER + MUG_GRASP + 'Mug,GRASP,"x y, z w, v u",Another mug has a lid.\n')
    (p,) = problems_at(ds)
    assert p.entry == "line 3" and "a second row for 'mug', 'grasp' (the first is on line 2)" in p.message
    assert ds.tasks()[0].knowledge["object"].startswith("A mug has")


def test_the_line_of_a_row_after_a_field_spanning_lines(root):
    ds = with_knowledge(root, HEADER + 'knife,cut,"a, b, c","A knife\nhas a blade."\nmug,grasp,"a, b",x\n')
    (p,) = problems_at(ds)
    assert p.entry == "line 4"


def test_missing_columns(root):
    ds = with_knowledge(root, "class,affordance,hk\n" + MUG_GRASP)
    (p,) = problems_at(ds)
    assert p.entry == "line 1" and "lacks the column(s) human, object" in p.message
    assert "class,affordance,human,object" in p.fix
    assert all(t.knowledge is None for t in ds.tasks())


def test_a_missing_file_is_a_problem_naming_it(root):
    manifest = json.loads((root / "affviz.json").read_text())
    manifest["knowledge"] = "texts/knowledge.csv"
    (root / "affviz.json").write_text(json.dumps(manifest))
    ds = affviz.open_dataset(root, format="affviz")
    (p,) = [p for p in ds.problems if p.entry == "knowledge"]
    assert Path(p.file).name == "affviz.json" and "texts/knowledge.csv does not exist" in p.message
    assert all(t.knowledge is None for t in ds.tasks()) and ds.tasks()


def test_not_utf8_names_the_line_of_the_bad_byte(root):
    latin = 'mug,grasp,"a, b, c",Une tasse caf\xe9.\n'.encode("cp1252")
    ds = with_knowledge(root, (HEADER + KNIFE_CUT).encode() + latin)
    (p,) = problems_at(ds)
    assert p.entry == "line 3" and "not UTF-8" in p.message and p.fix == "save the csv as UTF-8"
    assert all(t.knowledge is None for t in ds.tasks())


@pytest.mark.parametrize("text, says", [("", "is empty"), ("\n\n", "is empty"),
                                        (HEADER + "knife,cut," + "x" * 200_000 + "\n", "cannot read the csv")])
def test_an_empty_or_unreadable_csv(root, text, says):
    ds = with_knowledge(root, text)
    (p,) = problems_at(ds)
    assert says in p.message


def test_a_knowledge_key_that_is_not_a_path(root):
    manifest = json.loads((root / "affviz.json").read_text())
    manifest["knowledge"] = ["knowledge.csv"]
    (root / "affviz.json").write_text(json.dumps(manifest))
    ds = affviz.open_dataset(root, format="affviz")
    (p,) = [p for p in ds.problems if p.entry == "knowledge"]
    assert "must be the path of a csv" in p.message
