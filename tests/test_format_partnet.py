"""Articulated datasets as an affviz format (issue 13, Deliver 1 and 3): a folder of PartNet-Mobility objects opens
with ``affviz.open_dataset`` — one sample per object, its class and split, one soft channel per primitive with a
stored actionability label — an edit is saved into the label file with its other arrays kept, and an object whose
URDF is broken is a problem while the rest opens. docs/formats.md, *Articulated objects*."""
from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

import affviz
from affviz.articulated.actionability import read_actionability, write_actionability
from affviz.articulated.dataset import ArticulatedDataset
from affviz.formats import FORMATS, detect_format, format_module
from tests.hang import HANG_S
from tests.test_articulated_partnet import DRAWER_HANDLE_POINT, cabinet_urdf, write_cabinet

N = 400
STATIC = Path(__file__).resolve().parents[1] / "static" / "articulated"


def _record(point, success: bool) -> dict:
    """The fields of ``Interaction.to_dict()`` that the actionability label reads (no physics run here)."""
    return {"object_id": "40417", "primitive": "pulling", "point": list(point), "direction": [-1.0, 0.0, 0.0],
            "up": [0.0, 0.0, 1.0], "target_link": "link_0", "target_joint": "joint_0",
            "joint_names": ["joint_0", "joint_1"], "qpos_before": [0.0, 0.0], "qpos_after": [0.1, 0.0],
            "valid": True, "success": success}


@pytest.fixture
def articulated(tmp_path):
    """D/40417 (train, a pulling label), D/7128 (test, no label), split.json."""
    d = tmp_path / "D"
    write_cabinet(d / "40417")
    write_cabinet(d / "7128")
    (d / "split.json").write_text(json.dumps({"train": ["40417"], "test": ["7128"]}))
    log = d / "40417" / "interactions" / "pulling.jsonl"
    log.parent.mkdir()
    log.write_text("".join(json.dumps(_record(DRAWER_HANDLE_POINT, True)) + "\n" for _ in range(4))
                   + json.dumps(_record((0.2, 0.2, 0.7), False)) + "\n")
    write_actionability(ArticulatedDataset(d), "40417", "pulling", n=N)
    return d


def _members(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as z:
        return {name: z.read(name) for name in z.namelist()}


def test_detected_before_the_native_format_and_only_there(articulated, tmp_path):
    assert list(FORMATS).index("partnet") < list(FORMATS).index("affviz")
    assert detect_format(articulated) == "partnet"
    # One object's folder is not a dataset of them; a folder of meshes stays native.
    assert not format_module("partnet").detect(articulated / "40417")
    assert detect_format(articulated / "40417") == "affviz"
    (tmp_path / "meshes").mkdir()
    (articulated / "40417" / "textured_objs" / "top.obj").rename(tmp_path / "meshes" / "top.obj")
    assert detect_format(tmp_path / "meshes") == "affviz"


def test_objects_are_samples_with_class_split_points_and_primitive_channels(articulated):
    ds = affviz.open_dataset(articulated)
    try:
        assert ds.format == "partnet" and ds.ids == ["40417", "7128"] and ds.problems == []
        assert ds.splits == ["train", "test"] and ds.classes == ["StorageFurniture"]
        assert ds.affordances[:6] == ["pushing", "pushing-up", "pushing-left", "pulling", "pulling-up", "pulling-left"]
        stored = read_actionability(ArticulatedDataset(articulated), "40417", "pulling")
        s = ds.sample("40417")
        assert (s.split, s.object_class) == ("train", "StorageFurniture") and ds.split_of("7128") == "test"
        assert list(s.labels) == ["pulling"]
        assert np.array_equal(s.points, stored.points) and np.array_equal(s.labels["pulling"], stored.values)
        assert s.labels["pulling"].max() > 0.5          # at the drawer's handle
        # The part structure: each point's link and part name (semantics.txt), the movable joints with limits.
        assert np.array_equal(s.meta["point_links"], stored.links)
        parts = s.meta["point_parts"]
        assert set(parts.tolist()) <= {"drawer", "door", "cabinet_frame"} and (parts == "drawer").any()
        assert [(j["name"], j["kind"], j["upper"]) for j in s.meta["joints"]] == [("joint_0", "prismatic", 0.3),
                                                                                  ("joint_1", "revolute", 1.5707963)]
        assert s.mesh is not None and len(s.mesh.faces) > 0
        # An object without a label: surface points at rest, no channel yet.
        other = ds.sample("7128")
        assert other.labels == {} and other.points.shape == (10000, 3) and other.points.dtype == np.float32
        assert [t.id for t in ds.tasks()] == ["40417/pulling"]
    finally:
        ds.close()


def test_an_edit_is_saved_into_the_label_file_and_reads_back(articulated):
    path = articulated / "40417" / "actionability" / "pulling.npz"
    before = _members(path)
    ds = affviz.open_dataset(articulated)
    values = np.array(ds.sample("40417").labels["pulling"])
    values[:50] = 1.0
    ds.save_labels("40417", "pulling", values, author="test")
    ds.close()
    after = _members(path)
    assert set(after) == set(before) and after["values.npy"] != before["values.npy"]
    assert {k: v for k, v in after.items() if k != "values.npy"} == {k: v for k, v in before.items()
                                                                      if k != "values.npy"}
    back = affviz.open_dataset(articulated)
    try:
        assert np.array_equal(back.sample("40417").labels["pulling"], values.astype(np.float32))
    finally:
        back.close()
    m = read_actionability(ArticulatedDataset(articulated), "40417", "pulling")   # still the record's reader's file
    assert m.values.dtype == np.float32 and np.array_equal(m.values, values)


def test_a_new_channel_is_written_as_a_label_file_on_the_sample_points(articulated):
    ds = affviz.open_dataset(articulated)
    points = np.array(ds.sample("7128").points)
    values = (points[:, 0] > 0.15).astype(np.float32)
    ds.save_labels("7128", "pushing", values, author="test")
    ds.close()
    m = read_actionability(ArticulatedDataset(articulated), "7128", "pushing")
    assert np.array_equal(m.points, points) and np.array_equal(m.values, values) and m.trials == 0
    back = affviz.open_dataset(articulated)
    try:
        s = back.sample("7128")
        assert np.array_equal(s.points, points) and np.array_equal(s.labels["pushing"], values)
    finally:
        back.close()


def test_a_broken_urdf_is_a_problem_naming_the_file_and_the_rest_opens(articulated):
    write_cabinet(articulated / "9000", urdf=cabinet_urdf(door_limit=""))      # a revolute joint without limits
    ds = affviz.open_dataset(articulated)
    try:
        assert ds.ids == ["40417", "7128"]
        (p,) = ds.problems
        assert p.file == str(articulated / "9000" / "mobility.urdf") and "9000" in p.message
        assert "limit" in str(p)
    finally:
        ds.close()


def test_a_torn_label_or_one_on_other_points_is_a_problem_and_read_only(articulated):
    # pulling-up.npz sampled with another seed: other points than the pulling label's (the object's first file)
    d = ArticulatedDataset(articulated)
    log = articulated / "40417" / "interactions" / "pulling-up.jsonl"
    log.write_text(json.dumps({**_record(DRAWER_HANDLE_POINT, True), "primitive": "pulling-up"}) + "\n")
    write_actionability(d, "40417", "pulling-up", n=N, seed=5)
    # pushing-left.npz, tried first for the sample's points, is torn: the points come from pulling.npz instead
    (articulated / "40417" / "actionability" / "pushing-left.npz").write_bytes(b"PK\x03\x04 torn")
    ds = affviz.open_dataset(articulated)
    try:
        s = ds.sample("40417")
        assert list(s.labels) == ["pulling"] and len(s.points) == N
        torn, other = ds.problems
        assert torn.file.endswith("pushing-left.npz") and "cannot read" in torn.message
        assert other.file.endswith("pulling-up.npz") and "other points" in other.message
        for prim in ("pulling-up", "pushing-left"):
            with pytest.raises(affviz.AffvizError, match=f"{prim}.npz"):
                ds.check_writable("40417", prim)
        assert (articulated / "40417" / "actionability" / "pushing-left.npz").read_bytes() == b"PK\x03\x04 torn"
    finally:
        ds.close()


def test_the_primitives_are_the_simulators_and_listed_in_the_docs():
    from affviz.formats import partnet

    sim = pytest.importorskip("affviz.articulated.sim")      # SAPIEN: kept out of the format module itself
    assert partnet.PRIMITIVES == sim.PRIMITIVES
    docs = " ".join((Path(__file__).resolve().parents[1] / "docs" / "formats.md").read_text().split())
    assert ", ".join(partnet.PRIMITIVES) in docs.split("## 7.", 1)[1]


PROBE = """
import json, sys, contextlib, io
from affviz.cli import main
out = io.StringIO()
with contextlib.redirect_stdout(out):
    rc = main(["info", sys.argv[1], "--json"])
print(json.dumps({"rc": rc, "info": json.loads(out.getvalue()),
                  "heavy": sorted(m for m in ("torch", "viser", "sapien") if m in sys.modules)}))
"""


def test_affviz_info_runs_on_the_demo_without_loading_physics():
    r = subprocess.run([sys.executable, "-c", PROBE, str(STATIC)], capture_output=True, text=True, timeout=HANG_S)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["rc"] == 0 and out["heavy"] == [] and out["info"]["format"] == "partnet"
    assert out["info"]["problems"] == []
    ids = sorted(p.name for p in STATIC.iterdir() if (p / "mobility.urdf").is_file())
    assert out["info"]["samples"] == len(ids) >= 8
    split = json.loads((STATIC / "split.json").read_text())
    assert out["info"]["samples_per_split"] == {"train": len(split["train"]), "test": len(split["test"])}
