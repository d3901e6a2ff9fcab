"""An articulated dataset (issue 13 data contract): object folders + optional split.json, and the surface points of an
object at a joint state, each with its link, sampled on the link meshes and posed like ``link_poses``.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from affviz.articulated.dataset import ArticulatedDataset, TornLineWarning, read_jsonl
from affviz.core.errors import AffvizError, FormatError
from tests.hang import HANG_S
from tests.test_articulated_partnet import BODY, DOOR, DRAWER, HINGE, write_cabinet


@pytest.fixture
def dataset(tmp_path):
    write_cabinet(tmp_path / "D" / "40417")
    write_cabinet(tmp_path / "D" / "7128")
    (tmp_path / "D" / "notes").mkdir()          # a folder without mobility.urdf is not an object
    return tmp_path / "D"


def _inside(points, boxes, tol=1e-6):
    lo = np.array([b[0] for b in boxes.values()]) - tol
    hi = np.array([b[1] for b in boxes.values()]) + tol
    return np.any(np.all((points[:, None] >= lo) & (points[:, None] <= hi), axis=2), axis=1)


def test_the_objects_and_the_split(dataset):
    ds = ArticulatedDataset(dataset)
    assert ds.ids == ["40417", "7128"] and len(ds) == 2 and "7128" in ds and "notes" not in ds
    assert ds.split("40417") == "test" and ds.splits == {"train": [], "test": ["40417", "7128"]}
    assert ds.object("7128").category == "StorageFurniture"
    (dataset / "split.json").write_text(json.dumps({"train": ["7128"], "test": ["40417"]}))
    ds = ArticulatedDataset(dataset)
    assert (ds.split("7128"), ds.split("40417")) == ("train", "test")
    with pytest.raises(AffvizError, match="no object '99'.*objects: 40417, 7128"):
        ds.object("99")


@pytest.mark.parametrize("split, words", [
    ({"train": ["7128", "555"]}, ["split.json entry train", "names object '555', which has no folder"]),
    ({"train": ["7128"], "test": ["7128"]}, ["'7128' is in both train and test"]),
    ({"val": []}, ["keys train and test"]),
    ('{"train": [', ["split.json entry line 1: not valid JSON"]),
])
def test_a_bad_split_names_the_file(dataset, split, words):
    (dataset / "split.json").write_text(split if isinstance(split, str) else json.dumps(split))
    with pytest.raises(FormatError) as err:
        ArticulatedDataset(dataset)
    assert str(dataset / "split.json") in str(err.value)
    for w in words:
        assert w in str(err.value)


def test_what_is_not_a_dataset_says_what_to_point_at(dataset, tmp_path):
    with pytest.raises(FormatError, match="one object's folder, not a dataset of them — point at its parent"):
        ArticulatedDataset(dataset / "40417")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FormatError, match="holds no object folder"):
        ArticulatedDataset(tmp_path / "empty")
    with pytest.raises(FormatError, match="is not a folder"):
        ArticulatedDataset(tmp_path / "nowhere")


def test_surface_points_lie_on_their_links_and_are_the_same_for_a_seed(dataset):
    ds = ArticulatedDataset(dataset)
    points, links = ds.surface("40417", n=4000, seed=3)
    assert points.shape == (4000, 3) and points.dtype == np.float32 and links.shape == (4000,)
    assert set(links) == {"link_0", "link_1", "link_2"}               # the base link has no mesh
    for link, boxes in (("link_0", DRAWER), ("link_1", DOOR), ("link_2", BODY)):
        assert _inside(points[links == link].astype(float), boxes, tol=1e-5).all(), link
    again, again_links = ds.surface("40417", n=4000, seed=3)
    assert np.array_equal(points, again) and np.array_equal(links, again_links)
    other, _ = ds.surface("40417", n=4000, seed=4)
    assert not np.array_equal(points, other)
    # Uniform by area: the body's share of the points is its share of the area.
    area = {name: 2 * sum(np.prod(np.subtract(hi, lo)[[0, 1]]) + np.prod(np.subtract(hi, lo)[[1, 2]])
                          + np.prod(np.subtract(hi, lo)[[0, 2]]) for lo, hi in boxes.values())
            for name, boxes in (("link_0", DRAWER), ("link_1", DOOR), ("link_2", BODY))}
    share = area["link_2"] / sum(area.values())
    assert np.mean(links == "link_2") == pytest.approx(share, abs=0.03)


def test_surface_points_move_with_the_joint_state(dataset):
    ds = ArticulatedDataset(dataset)
    closed, links = ds.surface("40417", n=3000, seed=0)
    opened, links2 = ds.surface("40417", {"joint_0": 0.2, "joint_1": math.pi / 2}, n=3000, seed=0)
    assert np.array_equal(links, links2)              # rigid motion keeps the areas: the same draws
    drawer, door, body = links == "link_0", links == "link_1", links == "link_2"
    assert np.allclose(opened[drawer] - closed[drawer], (0.2, 0.0, 0.0), atol=1e-5)
    assert np.array_equal(opened[body], closed[body])
    # The door turned a quarter about -z at the hinge: (x, y) - hinge -> (y, -x).
    rel = closed[door].astype(float) - HINGE
    turned = np.stack([rel[:, 1], -rel[:, 0], rel[:, 2]], axis=1) + HINGE
    assert np.allclose(opened[door], turned, atol=1e-5)


def test_a_torn_last_line_is_skipped_with_a_warning_naming_the_file(tmp_path):
    path = tmp_path / "pulling.jsonl"
    path.write_bytes(b'{"trial": 0}\n{"trial": 1}\n{"trial": 2, "obj')
    with pytest.warns(TornLineWarning, match=rf"{path}: line 3 is a torn last line .* skipped"):
        assert read_jsonl(path) == [{"trial": 0}, {"trial": 1}]
    assert read_jsonl(tmp_path / "none.jsonl") == []


def test_opening_a_dataset_and_sampling_loads_no_physics(dataset):
    code = ("import sys; import affviz.articulated.actionability; from affviz.articulated.dataset import "
            "ArticulatedDataset; "
            "ArticulatedDataset(sys.argv[1]).surface('40417', n=100); "
            "bad = [m for m in ('sapien', 'torch', 'viser') if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code, str(dataset)], check=True, timeout=HANG_S)
