"""The highlighter's prompt strategies (affviz.models.prompts): the paper's exact prompts, the user's table file."""
from __future__ import annotations

import json

import pytest

from affviz.core.errors import AffvizError
from affviz.models.prompts import (STRATEGIES, default_prompt_table, load_prompt_table, make_prompt,
                                   write_prompt_table)

# (affordance as the dataset spells it, shape, strategy) -> the paper's prompt, word for word (003, 4.2-4.4, 5.3)
PAPER = [
    ("cut", "Knife", "basic", "A 3D render of a gray knife with highlighted cut regions."),
    ("cut", "knife", "action", "A 3D render indicating the parts of the gray knife that can be used to cut."),
    ("cut", "knife", "affordance_specific", ("A 3D render of a gray knife with highlighted regions showing the sharp "
     "blade edge and cutting tip, emphasizing the main cutting surface and pointed end.")),
    ("openable", "door", "basic", "A 3D render of a gray door with highlighted openable regions."),
    ("pushable", "door", "basic", "A 3D render of a gray door with highlighted pushable regions."),
    ("pull", "door", "basic", "A 3D render of a gray door with highlighted pull regions."),
    ("openable", "door", "affordance_specific", ("A 3D render of a gray door with highlighted hinge regions and "
     "handle areas that enable opening movement.")),
    ("push", "door", "affordance_specific", ("A 3D render of a gray door with highlighted flat surface regions "
     "designed for pushing.")),
    ("pull", "door", "affordance_specific", ("A 3D render of a gray door with highlighted regions showing handles, "
     "grip spots, or edges used for pulling.")),
    ("contain", "bottle", "basic", "A 3D render of a gray bottle with highlighted contain regions."),
    ("contain", "vase", "action", "A 3D render indicating the parts of the gray vase that can be used to contain."),
    ("contain", "bowl", "affordance_specific", ("A 3D render of a gray bowl highlighting the internal cavity or "
     "surface regions designed for containing objects.")),
    ("sittable", "chair", "action", "A 3D render indicating the parts of the gray chair that can be used to sit."),
]


@pytest.mark.parametrize("affordance,shape,strategy,expected", PAPER)
def test_the_papers_prompts_word_for_word(affordance, shape, strategy, expected):
    assert make_prompt(affordance, shape, strategy) == expected


def test_strategies_per_affordance_and_no_invented_specific_prompts():
    table = default_prompt_table()
    assert table.strategies("cut") == list(STRATEGIES)
    assert table.strategies("grasp") == ["basic", "action"]
    assert table.strategies("hang") == ["basic", "action"]   # a user's own affordance, used as written
    assert table.prompt("wrap_grasp", "mug", "action") == ("A 3D render indicating the parts of the gray mug that "
                                                           "can be used to wrap-grasp.")
    assert table.prompt("hang", "coat_rack", "basic") == ("A 3D render of a gray coat rack with highlighted hang "
                                                          "regions.")
    assert table.prompt("grasp", None) == "A 3D render of a gray object with highlighted grasp regions."
    with pytest.raises(AffvizError) as err:
        table.prompt("grasp", "mug", "affordance_specific")
    assert "basic, action" in str(err.value) and "grasp,affordance_specific," in str(err.value)
    with pytest.raises(AffvizError, match="unknown prompt strategy"):
        table.prompt("cut", "knife", "fancy")
    assert table.prompt("cut", "knife", "Affordance-Specific").startswith("A 3D render of a gray knife with high")
    with pytest.raises(AffvizError, match="no affordance"):
        table.prompt(" ", "knife")


def test_a_csv_file_replaces_and_adds_rows(tmp_path):
    f = tmp_path / "prompts.csv"
    f.write_text("affordance,strategy,template\n"
                 "*,basic,\"A photo of a {shape}, {affordance} parts in red.\"\n"
                 "grasp,affordance_specific,A 3D render of a gray {shape} with highlighted handles to {verb}.\n"
                 "lay,verb,lie on\n"
                 "\n", encoding="utf-8")
    table = load_prompt_table(f)
    assert table.prompt("cut", "knife") == "A photo of a knife, cut parts in red."
    assert table.prompt("grasp", "mug", "affordance_specific") == ("A 3D render of a gray mug with highlighted "
                                                                   "handles to grasp.")
    assert table.prompt("layable", "bed", "action").endswith("can be used to lie on.")
    assert table.prompt("cut", "knife", "action") == PAPER[1][3]   # untouched rows stay the paper's


def test_a_json_file_and_the_written_defaults_round_trip(tmp_path):
    for suffix in (".json", ".csv"):
        f = write_prompt_table(tmp_path / f"defaults{suffix}")
        again = load_prompt_table(f, base=default_prompt_table().__class__({}, {}, {}))
        assert again == default_prompt_table()
    f = tmp_path / "mine.json"
    f.write_text(json.dumps({"templates": {"openable": {"affordance_specific": "Door {verb} parts of the {shape}."}},
                             "words": {"push": "push"}}))
    table = load_prompt_table(f)
    assert table.prompt("open", "cabinet", "affordance_specific") == "Door open parts of the cabinet."
    assert table.prompt("pushable", "door") == "A 3D render of a gray door with highlighted push regions."


@pytest.mark.parametrize("name,content,match,entry", [
    ("p.csv", "aff,strat,tpl\n", "header affordance,strategy,template", "line 1"),
    ("p.csv", "affordance,strategy,template\ncut,basic,a,b\n", "expected 3 columns", "line 2"),
    ("p.csv", "affordance,strategy,template\ncut,fancy,A {shape}\n", "unknown prompt strategy", "line 2"),
    ("p.csv", "affordance,strategy,template\ncut,basic,A {object}\n", r"unknown placeholder\(s\) \{object\}",
     "line 2"),
    ("p.csv", "affordance,strategy,template\ncut,basic,A {shape\n", "unbalanced braces", "line 2"),
    ("p.csv", "affordance,strategy,template\ncut,basic,  \n", "template is empty", "line 2"),
    ("p.csv", "affordance,strategy,template\n*,verb,do\n", "needs an affordance", "line 2"),
    ("p.json", "{not json", "not valid JSON", None),
    ("p.json", '{"prompts": {}}', "keys templates, verbs", None),
    ("p.json", '{"templates": {"cut": "x"}}', "must map strategy", "templates.cut"),
    ("p.txt", "x", "unknown prompt file type", None),
])
def test_a_bad_prompt_file_names_the_file_and_entry(tmp_path, name, content, match, entry):
    f = tmp_path / name
    f.write_text(content, encoding="utf-8")
    with pytest.raises(AffvizError, match=match) as err:
        load_prompt_table(f)
    assert err.value.file == str(f) and err.value.entry == entry and err.value.fix


def test_a_missing_prompt_file(tmp_path):
    with pytest.raises(AffvizError, match="does not exist"):
        load_prompt_table(tmp_path / "nope.csv")
    assert load_prompt_table(None) == default_prompt_table()
