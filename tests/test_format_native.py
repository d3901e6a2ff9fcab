"""The native affviz format (affviz.json manifest) and plain folders of meshes / point clouds."""
from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

import affviz
from affviz.core.affordances import CANONICAL
from affviz.core.errors import FormatError, LabelError, ReadOnlyError
from affviz.formats import detect_format, native
from tests.fixtures.native import (CUBE_VERTICES, N, build_native, build_plain, cloud, soft, write_glb, write_npy,
                                   write_obj_cube)


def open_native(root: Path, **options) -> affviz.Dataset:
    return affviz.open_dataset(root, format="affviz", **options)


def members(path: Path) -> dict[str, tuple[int, bytes]]:
    """Every zip member of an npz: name -> (compression, uncompressed bytes)."""
    with zipfile.ZipFile(path) as z:
        return {i.filename: (i.compress_type, z.read(i)) for i in z.infolist()}


def tree(root: Path) -> dict[str, bytes]:
    """Every file below root except affviz's own bookkeeping, with its bytes."""
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and ".affviz" not in p.parts}


def write_manifest(root: Path, manifest: dict) -> None:
    (root / "affviz.json").write_text(json.dumps(manifest, indent=2))


@pytest.fixture
def ds_root(tmp_path: Path) -> tuple[Path, dict]:
    root = tmp_path / "native"
    return root, build_native(root)


@pytest.fixture
def plain_root(tmp_path: Path) -> tuple[Path, dict]:
    root = tmp_path / "scans"
    return root, build_plain(root)


def sniff(root: Path) -> str:
    """detect_format, skipped only while an official format module of the registry is not written yet."""
    try:
        return detect_format(root)
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.startswith("affviz.formats."):
            pytest.skip(f"{exc.name} is not in this checkout yet")
        raise


# --- detection and opening ---------------------------------------------------------------------------------
def test_detect(ds_root, plain_root, tmp_path):
    assert native.detect(ds_root[0]) and native.detect(plain_root[0])
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "README.txt").write_text("x y z\n1 2 3\n")  # .txt is not scanned: READMEs, official list files
    write_npy(empty / ".affviz/originals/points.npy", cloud(1))  # affviz's bookkeeping is never data
    write_npy(empty / ".git/x.npy", cloud(1))
    assert not native.detect(empty)


def test_open_dataset_sniffs_native_and_plain(ds_root, plain_root):
    assert sniff(ds_root[0]) == "affviz"
    assert sniff(plain_root[0]) == "affviz"
    ds = affviz.open_dataset(ds_root[0])
    assert ds.format == "affviz" and len(ds) == 5


def test_opening_imports_no_geometry_library_torch_or_viser(tmp_path):
    root = tmp_path / "light"
    write_npy(root / "points/a.npy", cloud(1))
    (root / "meshes").mkdir()
    write_glb(root / "meshes/b.glb")
    (root / "labels").mkdir()
    np.savez(root / "labels/a.npz", grasp=soft(1))
    write_manifest(root, {"format": "affviz", "version": 1, "samples": [
        {"id": "a", "class": "mug", "points": "points/a.npy", "mesh": "meshes/b.glb", "labels": "labels/a.npz"},
        {"id": "b", "class": "chair", "mesh": "meshes/b.glb"}]})
    code = ("import sys, affviz; ds = affviz.open_dataset(sys.argv[1], format='affviz'); ds.tasks(); "
            "print(len(ds), [m for m in ('trimesh', 'open3d', 'torch', 'viser') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code, str(root)], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["2", "[]"]


# --- reading a manifest dataset ----------------------------------------------------------------------------
def test_reads_every_file_kind(ds_root):
    root, built = ds_root
    ds = open_native(root)
    assert ds.problems == []
    assert ds.ids == ["mug_1", "mug_2", "chair_1", "knife_1", "bag_1"]
    assert ds.classes == ["mug", "chair", "knife", "bag"]  # "Mug" and "mug" are one class
    assert ds.splits == ["train", "test"]
    for sid in ("mug_1", "mug_2", "knife_1", "bag_1"):
        s = ds[sid]
        assert s.points.dtype == np.float32 and s.points.shape == (N, 3)
        np.testing.assert_allclose(s.points, built["points"][sid][:, :3], atol=1e-6)  # as stored, extra cols dropped
    mug = ds["mug_1"]
    assert mug.split == "train" and mug.object_class == "mug" and mug.meta == {"source": "hand", "scale_cm": 12}
    assert mug.mesh is not None and mug.mesh.faces.shape == (12, 3)  # six quads, triangulated
    np.testing.assert_array_equal(np.unique(mug.mesh.vertices, axis=0), np.unique(CUBE_VERTICES, axis=0))
    assert set(mug.labels) == {"grasp", "contain", "wrap_grasp"}
    np.testing.assert_array_equal(mug.labels["grasp"], built["labels"]["mug_1"]["grasp"])
    mug2 = ds["mug_2"]
    assert set(mug2.labels) == {"wrap_grasp", "open"}  # the file says "wrapgrasp" and "Openable"
    assert mug2.labels["open"].shape == (N,) and mug2.labels["open"].dtype == np.float32
    np.testing.assert_allclose(mug2.labels["open"], built["labels"]["mug_2"]["Openable"][:, 0], rtol=1e-6)
    assert set(ds["knife_1"].labels) == {"cut", "hang"}  # an invented affordance is kept
    assert ds.affordances == [*CANONICAL, "hang"]
    assert ds["bag_1"].labels == {} and ds["bag_1"].mesh is None


def test_mesh_only_sample_is_sampled_deterministically(ds_root):
    root, _ = ds_root
    a = open_native(root)["chair_1"]
    b = open_native(root)["chair_1"]
    assert a.points.shape == (N, 3) and a.mesh is not None and len(a.mesh.faces) > 0
    np.testing.assert_array_equal(a.points, b.points)  # same every time: labels are drawn on these points
    lo, hi = a.mesh.vertices.min(0), a.mesh.vertices.max(0)
    assert (a.points >= lo - 1e-5).all() and (a.points <= hi + 1e-5).all()
    assert a.points[:, 2].min() < -0.8  # the translated leg of the GLB scene is there: scene transforms applied
    c = open_native(root, num_points=256)["chair_1"]
    assert c.points.shape == (256, 3)


def test_sampling_is_seeded_by_sample_id():
    v, f = CUBE_VERTICES, np.array([[0, 1, 2], [0, 2, 3]])
    a = native.sample_surface(v, f, 100, seed=native._seed("x"))
    assert np.array_equal(a, native.sample_surface(v, f, 100, seed=native._seed("x")))
    assert not np.array_equal(a, native.sample_surface(v, f, 100, seed=native._seed("y")))
    assert np.allclose(a[:, 2], 0) and (a[:, 0] <= 2).all() and (a[:, 1] <= 1).all()


def test_questions_images_and_tasks(ds_root):
    root, _ = ds_root
    ds = open_native(root)
    mug = ds["mug_2"]
    assert set(mug.questions) == {"grasp", "contain"}  # rows "mug" and "Mug" both match
    assert len(mug.questions["grasp"]) == 15 and mug.questions["grasp"][0].startswith("Where would you grasp")
    assert [im.path.name for im in mug.images] == ["mug_grasp_a.jpg", "mug_grasp_b.jpg"]
    im = mug.images[0]
    assert im.affordance == "grasp" and im.object_class == "mug"
    assert im.subject_box == (10.0, 20.0, 110.0, 220.0) and im.object_box == (50.5, 60.0, 90.0, 100.0)
    assert im.meta == {"instance": "mug_1", "credit": "me"}
    assert mug.images[1].object_box is None
    tasks = {t.id: t for t in ds.tasks()}
    assert list(tasks) == ["mug_1/grasp", "mug_1/contain", "mug_2/open", "mug_2/wrap_grasp", "knife_1/cut",
                           "knife_1/hang"]  # wrap_grasp of mug_1 is all zeros: no task
    assert [t.id for t in ds.tasks("test")] == ["knife_1/cut", "knife_1/hang"]
    assert len(ds.tasks("train")) == 4
    t = tasks["mug_1/grasp"]
    assert t.sample_id == "mug_1" and t.affordance == "grasp" and t.split == "train"
    assert t.question == mug.questions["grasp"][0]  # Question0
    assert t.image.path.name == "mug_grasp_b.jpg"  # an image of another instance of the class
    assert tasks["knife_1/cut"].image.path.name == "knife_cut.jpg"
    assert tasks["mug_1/contain"].image is None and tasks["knife_1/hang"].question is None


def test_optional_ply_pcd_npz_and_text_points(tmp_path):
    root = tmp_path / "kinds"
    root.mkdir()
    pts = cloud(8, n=64)
    np.savez(root / "a.npz", xyz=pts, other=np.arange(3))
    (root / "b.txt").write_text("# x, y, z\n" + "\n".join(f"{x},{y},{z}" for x, y, z in pts))
    lines = ["# .PCD v0.7", "VERSION 0.7", "FIELDS x y z", "SIZE 4 4 4", "TYPE F F F", "COUNT 1 1 1",
             f"WIDTH {len(pts)}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {len(pts)}", "DATA ascii"]
    (root / "c.pcd").write_text("\n".join(lines + [" ".join(repr(float(c)) for c in p) for p in pts]) + "\n")
    write_manifest(root, {"format": "affviz", "version": 1, "samples": [
        {"id": k, "class": "thing", "points": f"{k}.{ext}"} for k, ext in (("a", "npz"), ("b", "txt"), ("c", "pcd"))]})
    ds = open_native(root)
    assert ds.problems == [] and ds.splits == ["all"]
    for s in ds:
        np.testing.assert_allclose(s.points, pts, atol=1e-5)


# --- writing -----------------------------------------------------------------------------------------------
def test_edit_existing_labels_keeps_everything_else(ds_root):
    root, built = ds_root
    before = tree(root)
    old1, old2 = members(root / "labels/mug_1.npz"), members(root / "labels/mug_2.npz")
    ds = open_native(root)
    new = soft(99)
    ds.save_labels("mug_1", "grasp", new, author="me")
    ds.save_labels("mug_2", "open", soft(98))  # stored as "Openable", float64 (N, 1), compressed
    ds.close()
    z = np.load(root / "labels/mug_1.npz")
    assert z.files == ["grasp", "contain", "wrap_grasp"]  # key order kept
    np.testing.assert_array_equal(z["grasp"], new)
    assert z["grasp"].dtype == np.float32
    m1 = members(root / "labels/mug_1.npz")
    assert m1["contain.npy"] == old1["contain.npy"] and m1["wrap_grasp.npy"] == old1["wrap_grasp.npy"]
    assert m1["grasp.npy"] != old1["grasp.npy"]
    z2 = np.load(root / "labels/mug_2.npz")
    assert z2.files == ["wrapgrasp", "Openable"]  # the file's own spelling, no new key
    assert z2["Openable"].dtype == np.float64 and z2["Openable"].shape == (N, 1)
    np.testing.assert_allclose(z2["Openable"][:, 0], soft(98))
    m2 = members(root / "labels/mug_2.npz")
    assert m2["wrapgrasp.npy"] == old2["wrapgrasp.npy"]
    assert {c for c, _ in m2.values()} == {zipfile.ZIP_DEFLATED}  # still compressed
    after = tree(root)
    changed = {k for k in before if before[k] != after.get(k)}
    assert changed == {"labels/mug_1.npz", "labels/mug_2.npz"}  # manifest untouched: no new file was needed
    assert set(after) == set(before)
    assert (root / ".affviz/originals/labels/mug_1.npz").read_bytes() == before["labels/mug_1.npz"]
    ds = open_native(root)  # reopen shows the saved values
    np.testing.assert_array_equal(ds["mug_1"].labels["grasp"], new)
    np.testing.assert_array_equal(ds["mug_1"].labels["contain"], built["labels"]["mug_1"]["contain"])
    assert ds.unsaved == []


def test_new_affordance_in_existing_file(ds_root):
    root, _ = ds_root
    ds = open_native(root)
    ds.save_labels("knife_1", "stab", soft(5))
    ds.close()
    z = np.load(root / "labels/knife_1.npz")
    assert z.files == ["cut", "hang", "stab"]
    np.testing.assert_array_equal(z["stab"], soft(5))


def test_mesh_only_sample_pins_its_points_on_first_save(ds_root):
    root, _ = ds_root
    before = tree(root)
    manifest_before = json.loads(before["affviz.json"])
    ds = open_native(root)
    shown = ds["chair_1"].points.copy()
    values = soft(42)
    ds.save_labels("chair_1", "sit", values)
    ds.close()
    np.testing.assert_array_equal(np.load(root / "points/chair_1.npy"), shown)  # the points the labels are on
    assert np.load(root / "labels/chair_1.npz").files == ["sit"]
    np.testing.assert_array_equal(np.load(root / "labels/chair_1.npz")["sit"], values)
    manifest = json.loads((root / "affviz.json").read_text())
    chair = manifest["samples"][2]
    assert chair == {**manifest_before["samples"][2], "points": "points/chair_1.npy", "labels": "labels/chair_1.npz"}
    manifest["samples"][2] = manifest_before["samples"][2]
    assert manifest == manifest_before  # unknown keys, order and everything else kept
    assert list(json.loads((root / "affviz.json").read_text())) == list(manifest_before)
    after = tree(root)
    assert all(after[k] == v for k, v in before.items() if k != "affviz.json")  # the GLB and the rest untouched
    ds = open_native(root)
    np.testing.assert_array_equal(ds["chair_1"].points, shown)
    np.testing.assert_array_equal(ds["chair_1"].labels["sit"], values)
    assert ds["chair_1"].mesh is not None
    assert [t.id for t in ds.tasks("train")][-1] == "chair_1/sit"


def test_failed_save_is_completed_by_the_retry(ds_root, monkeypatch):
    root, _ = ds_root
    ds = open_native(root)
    ds.save_labels("chair_1", "sit", soft(1), write=False)
    ds.save_labels("bag_1", "carry", soft(2), write=False)
    real, calls = native.NativeBackend._write_npz, []

    def bag_fails(src, updates):
        calls.append(src)
        if "carry" in updates:
            def write(f):
                raise OSError(28, "No space left on device")
            return write
        return real(src, updates)

    monkeypatch.setattr(native.NativeBackend, "_write_npz", staticmethod(bag_fails))
    with pytest.raises(affviz.WriteError):
        ds.flush()  # chair_1's new files are written, bag_1's labels fail (and do not hold chair_1 back)
    assert ds.unsaved == [("bag_1", "carry")]
    monkeypatch.undo()
    ds.flush()
    ds.close()
    samples = {s["id"]: s for s in json.loads((root / "affviz.json").read_text())["samples"]}
    assert samples["chair_1"]["labels"] == "labels/chair_1.npz" and samples["bag_1"]["labels"] == "labels/bag_1.npz"
    ds = open_native(root)
    np.testing.assert_array_equal(ds["chair_1"].labels["sit"], soft(1))
    np.testing.assert_array_equal(ds["bag_1"].labels["carry"], soft(2))


def test_declared_affordances_and_extra_names(tmp_path):
    root = tmp_path / "declared"
    write_npy(root / "points/a.npy", cloud(1))
    write_manifest(root, {"format": "affviz", "version": 1, "affordances": ["Grasp", "openable", "pour"],
                          "samples": [{"id": "a", "class": "mug", "points": "points/a.npy"}]})
    ds = open_native(root)
    assert ds.affordances == ["grasp", "open", "pour"]
    with pytest.raises(affviz.UnknownAffordanceError):
        ds.save_labels("a", "sit", soft(1))
    ds.close()
    ds = open_native(root, affordances=["hang"])
    ds.save_labels("a", "hang", soft(2))
    ds.close()
    manifest = json.loads((root / "affviz.json").read_text())
    assert manifest["affordances"] == ["Grasp", "openable", "pour", "hang"]  # spellings kept, new name appended
    assert manifest["samples"][0]["labels"] == "labels/a.npz"
    assert open_native(root).affordances == ["grasp", "open", "pour", "hang"]


def test_new_files_never_overwrite_existing_ones(tmp_path):
    root = tmp_path / "clash"
    (root / "meshes").mkdir(parents=True)
    write_obj_cube(root / "meshes/m.obj")
    write_npy(root / "points/m.npy", cloud(3))  # the user's file, not named by the manifest
    (root / "labels").mkdir()
    np.savez(root / "labels/m.npz", grasp=soft(3))
    write_manifest(root, {"format": "affviz", "version": 1, "samples": [
        {"id": "m", "class": "box", "mesh": "meshes/m.obj"},
        {"id": "../../evil", "class": "box", "mesh": "meshes/m.obj"}]})
    before = tree(root)
    ds = open_native(root)
    ds.save_labels("m", "grasp", soft(4))
    ds.save_labels("../../evil", "grasp", soft(5))
    ds.close()
    after = tree(root)
    assert all(after[k] == v for k, v in before.items() if k != "affviz.json")
    samples = json.loads(after["affviz.json"])["samples"]
    assert samples[0]["points"] == "points/m-1.npy" and samples[0]["labels"] == "labels/m-1.npz"
    assert samples[1]["points"] == "points/evil.npy" and samples[1]["labels"] == "labels/evil.npz"
    assert not (tmp_path / "evil.npz").exists()


def test_revert(ds_root):
    root, built = ds_root
    ds = open_native(root)
    edit = ds.save_labels("mug_1", "contain", soft(77))
    new_channel = ds.save_labels("mug_1", "pour", soft(78))
    ds.revert(edit.id)
    ds.revert(new_channel.id)
    ds.close()
    z = np.load(root / "labels/mug_1.npz")
    np.testing.assert_array_equal(z["contain"], built["labels"]["mug_1"]["contain"])
    np.testing.assert_array_equal(z["pour"], np.zeros(N, np.float32))  # a channel that did not exist → zeros
    assert members(root / "labels/mug_1.npz")["grasp.npy"] == members(
        root / ".affviz/originals/labels/mug_1.npz")["grasp.npy"]


# --- plain folders -----------------------------------------------------------------------------------------
def test_plain_folder_opens(plain_root):
    root, built = plain_root
    (root / ".affviz/originals").mkdir(parents=True)
    np.save(root / ".affviz/originals/old.npy", cloud(1))
    ds = open_native(root)
    assert ds.problems == []
    assert ds.ids == ["bottle", "bowl", "chairs/chair_a", "mug_01", "scan3"]  # README, .md, .mtl, hidden: skipped
    assert [ds.class_of(i) for i in ds.ids] == ["bottle", "bowl", "chairs", "mug", "scan"]
    assert ds.splits == ["all"] and ds.affordances == list(CANONICAL)
    assert all(s.labels == {} for s in ds) and ds.tasks() == []
    np.testing.assert_array_equal(ds["scan3"].points, built["points"]["scan3"])  # a PLY point cloud: its points
    assert ds["scan3"].mesh is None
    assert ds["bowl"].mesh is not None and len(ds["bowl"].mesh.faces) == 4  # a PLY with faces: a mesh
    assert ds["mug_01"].mesh.faces.shape == (12, 3) and ds["mug_01"].points.shape == (N, 3)
    np.testing.assert_array_equal(ds["bottle"].points, built["points"]["bottle"])


def test_plain_folder_first_save_writes_a_manifest(plain_root):
    root, _ = plain_root
    before = tree(root)
    ds = open_native(root)
    shown = {s.id: s.points.copy() for s in ds}
    ds.save_labels("mug_01", "grasp", soft(1))
    ds.save_labels("scan3", "lay", soft(2, n=500))
    ds.close()
    after = tree(root)
    assert all(after[k] == v for k, v in before.items())  # the user's files are never modified
    assert set(after) - set(before) == {"affviz.json", "points/mug_01.npy", "labels/mug_01.npz", "labels/scan3.npz"}
    manifest = json.loads(after["affviz.json"])
    assert manifest["format"] == "affviz" and manifest["version"] == 1 and manifest["name"] == "scans"
    assert [s["id"] for s in manifest["samples"]] == ["bottle", "bowl", "chairs/chair_a", "mug_01", "scan3"]
    assert manifest["samples"][3] == {"id": "mug_01", "class": "mug", "split": "all", "mesh": "mug_01.obj",
                                      "points": "points/mug_01.npy", "labels": "labels/mug_01.npz"}
    assert manifest["samples"][4] == {"id": "scan3", "class": "scan", "split": "all", "points": "scan3.ply",
                                      "labels": "labels/scan3.npz"}
    np.testing.assert_array_equal(np.load(root / "labels/scan3.npz")["lay"], soft(2, n=500))
    ds = open_native(root)
    assert ds.ids == list(shown)
    for sid, pts in shown.items():
        np.testing.assert_array_equal(ds[sid].points, pts)  # unedited mesh samples sample the same points again
    np.testing.assert_array_equal(ds["mug_01"].labels["grasp"], soft(1))
    assert [t.id for t in ds.tasks("all")] == ["mug_01/grasp", "scan3/lay"]


def test_plain_folder_journaled_edit_survives_reopen(plain_root):
    root, _ = plain_root
    ds = open_native(root)
    ds.save_labels("bottle", "grasp", soft(3), write=False)  # creates .affviz/, no dataset file yet
    ds.close()
    assert not (root / "affviz.json").exists()
    ds = open_native(root)
    assert "bottle" in ds and len(ds) == 5  # .affviz/ is not scanned as data
    assert ds.unsaved == [("bottle", "grasp")]
    np.testing.assert_array_equal(ds["bottle"].labels["grasp"], soft(3))
    ds.flush()
    ds.close()
    np.testing.assert_array_equal(np.load(root / "labels/bottle.npz")["grasp"], soft(3))


def test_plain_folder_save_failing_half_way(plain_root, monkeypatch):
    root, _ = plain_root

    def broken(src, updates):
        def write(f):
            raise OSError(28, "No space left on device")
        return write

    ds = open_native(root)
    monkeypatch.setattr(native.NativeBackend, "_write_npz", staticmethod(broken))
    with pytest.raises(affviz.WriteError):
        ds.save_labels("mug_01", "grasp", soft(1))  # its points file is written, then its labels fail
    ds.close()
    monkeypatch.undo()
    # The manifest listing what was found came first, so the added points file is not taken for a sample.
    assert [s["id"] for s in json.loads((root / "affviz.json").read_text())["samples"]] == [
        "bottle", "bowl", "chairs/chair_a", "mug_01", "scan3"]
    ds = open_native(root)
    assert len(ds) == 5 and ds.unsaved == [("mug_01", "grasp")]
    ds.flush()
    ds.close()
    ds = open_native(root)
    np.testing.assert_array_equal(ds["mug_01"].labels["grasp"], soft(1))


def test_plain_folder_duplicate_id(tmp_path):
    root = tmp_path / "dup"
    root.mkdir()
    write_obj_cube(root / "mug.obj")
    write_npy(root / "mug.npy", cloud(1))
    ds = open_native(root)
    assert ds.ids == ["mug"]
    (p,) = ds.problems
    assert "mug.obj" in str(p) and "duplicate sample id" in str(p) and "mug.npy" in str(p)


# --- bad input ---------------------------------------------------------------------------------------------
def test_manifest_not_json(ds_root):
    root, _ = ds_root
    (root / "affviz.json").write_text('{"format": "affviz", "samples": [\n  {"id": "a",,}\n]}')
    with pytest.raises(FormatError) as err:
        open_native(root)
    assert "affviz.json" in str(err.value) and "line 2" in str(err.value)
    (root / "affviz.json").write_text('{"format": "affviz", "version": 7, "samples": []}')
    with pytest.raises(FormatError, match="version 7"):
        open_native(root)
    (root / "affviz.json").write_text('[1, 2]')
    with pytest.raises(FormatError, match="affviz.json"):
        open_native(root)


def test_sample_naming_a_missing_file(ds_root):
    root, _ = ds_root
    (root / "points/mug_2.ply").unlink()
    (root / "images/knife_cut.jpg").unlink()
    ds = open_native(root)
    assert "mug_2" not in ds and len(ds) == 4
    msgs = [str(p) for p in ds.problems]
    assert any("affviz.json" in m and "'mug_2'" in m and "points/mug_2.ply" in m for m in msgs)
    assert any("images[2]" in m and "images/knife_cut.jpg" in m for m in msgs)
    assert ds["mug_1"].labels  # the rest opens


def test_label_array_of_wrong_length(ds_root):
    root, built = ds_root
    np.savez(root / "labels/mug_1.npz", grasp=soft(1, n=1024), contain=built["labels"]["mug_1"]["contain"])
    before = (root / "labels/mug_1.npz").read_bytes()
    ds = open_native(root)
    (p,) = ds.problems  # found on opening
    assert "labels/mug_1.npz" in p.file and "'mug_1'" in str(p) and "'grasp'" in str(p) and "1024" in str(p)
    s = ds["mug_1"]
    assert set(s.labels) == {"contain"}
    assert len(ds.problems) == 1  # reading again does not repeat it
    with pytest.raises(LabelError, match="grasp"):
        ds.save_labels("mug_1", "grasp", soft(2))  # not overwriting what it cannot read
    assert (root / "labels/mug_1.npz").read_bytes() == before
    ds.save_labels("mug_1", "contain", soft(3))  # other channels stay writable
    ds.close()
    z = np.load(root / "labels/mug_1.npz")
    assert z["grasp"].shape == (1024,)  # the unusable array is kept byte for byte
    assert members(root / "labels/mug_1.npz")["grasp.npy"] == members(
        root / ".affviz/originals/labels/mug_1.npz")["grasp.npy"]


def test_label_values_outside_unit_range(ds_root):
    root, _ = ds_root
    np.savez(root / "labels/knife_1.npz", cut=soft(1) * 3, hang=soft(2))
    ds = open_native(root)
    assert set(ds["knife_1"].labels) == {"hang"}
    assert any("labels/knife_1.npz" in str(p) and "'cut'" in str(p) for p in ds.problems)


def test_nan_coordinates(ds_root):
    root, built = ds_root
    pts = built["points"]["mug_1"].copy()
    pts[7, 1] = np.nan
    np.save(root / "points/mug_1.npy", pts)
    ds = open_native(root)
    assert "mug_1" not in ds and len(ds) == 4
    assert any("points/mug_1.npy" in str(p) and "'mug_1'" in str(p) and "NaN" in str(p) for p in ds.problems)
    lazy = open_native(root, check_points=False)  # found when the sample is read instead
    assert "mug_1" in lazy
    with pytest.raises(FormatError) as err:
        lazy["mug_1"]
    assert "points/mug_1.npy" in str(err.value) and "'mug_1'" in str(err.value)
    assert "mug_1" not in {t.sample_id for t in lazy.tasks()}


def test_unreadable_points_file(ds_root):
    root, _ = ds_root
    (root / "points/bag_1.npy").write_bytes(b"\x93NUMPY garbage")
    (root / "points/knife_1.xyz").write_text("1 2 3\nfour five six\n")
    ds = open_native(root)
    assert "bag_1" not in ds and "knife_1" not in ds and len(ds) == 3
    msgs = [str(p) for p in ds.problems]
    assert any("points/bag_1.npy" in m and "'bag_1'" in m for m in msgs)
    assert any("points/knife_1.xyz" in m and "'knife_1'" in m for m in msgs)


def test_unreadable_mesh(ds_root):
    root, _ = ds_root
    (root / "meshes/chair_1.glb").write_bytes(b"not a glb at all")
    (root / "meshes/mug_1.obj").write_text("this is\nnot an obj\n")
    ds = open_native(root)
    assert "chair_1" in ds and ds.problems == []  # meshes are read lazily
    with pytest.raises(FormatError) as err:
        ds["chair_1"]  # the mesh is its only geometry
    assert "meshes/chair_1.glb" in str(err.value) and "'chair_1'" in str(err.value)
    assert any("meshes/chair_1.glb" in str(p) for p in ds.problems)
    mug = ds["mug_1"]  # points of its own: opens without the mesh
    assert mug.mesh is None and mug.points.shape == (N, 3) and "grasp" in mug.labels
    assert any("meshes/mug_1.obj" in str(p) and "'mug_1'" in str(p) for p in ds.problems)
    with pytest.raises(FormatError, match="chair_1.glb"):
        ds.save_labels("chair_1", "sit", soft(1))
    assert not (root / "points/chair_1.npy").exists()


def test_corrupt_labels_file(ds_root):
    root, _ = ds_root
    (root / "labels/knife_1.npz").write_bytes(b"PK\x03\x04 truncated")
    before = (root / "labels/knife_1.npz").read_bytes()
    ds = open_native(root)
    assert ds["knife_1"].labels == {}
    assert any("labels/knife_1.npz" in str(p) and "'knife_1'" in str(p) for p in ds.problems)
    with pytest.raises(ReadOnlyError, match="knife_1.npz"):
        ds.save_labels("knife_1", "cut", soft(1))
    assert (root / "labels/knife_1.npz").read_bytes() == before


def test_questions_csv_without_columns(ds_root):
    root, _ = ds_root
    (root / "questions.csv").write_text("Name,Question0\nmug,where?\n")
    with pytest.raises(FormatError) as err:
        open_native(root)
    assert "questions.csv" in str(err.value) and "Object" in str(err.value)


def test_bad_manifest_entries(ds_root):
    root, _ = ds_root
    manifest = json.loads((root / "affviz.json").read_text())
    manifest["samples"] += [{"class": "mug", "points": "points/mug_1.npy"}, {"id": "mug_1", "points": "x.npy"},
                            {"id": "empty", "class": "mug"}]
    manifest["images"][0]["subject_box"] = [1, 2, 3]
    write_manifest(root, manifest)
    ds = open_native(root)
    assert ds.ids == ["mug_1", "mug_2", "chair_1", "knife_1", "bag_1"]
    msgs = [str(p) for p in ds.problems]
    assert any("samples[5]" in m and "'id'" in m for m in msgs)
    assert any("'mug_1'" in m and "duplicate" in m for m in msgs)
    assert any("'empty'" in m and "neither" in m for m in msgs)
    assert any("images[0]" in m and "subject_box" in m for m in msgs)
    assert ds["mug_1"].images[0].subject_box is None and ds["mug_1"].images[0].object_box is not None


def test_the_up_axis_comes_from_the_manifest_without_reading_a_sample(ds_root, tmp_path):
    """The viewer turns objects so the dataset's up points up: the manifest's ``meta.up``, else its first sample's,
    else z-up; the official datasets are y-up. Reading it loads no sample (the first may be huge, or broken)."""
    from tests.fixtures.laso import make_laso

    root, _ = ds_root
    manifest = json.loads((root / "affviz.json").read_text())
    assert open_native(root).up == "+z"
    first = manifest["samples"][0]
    first.setdefault("meta", {})["up"] = "Y"
    write_manifest(root, manifest)
    assert open_native(root).up == "+y"
    manifest["meta"] = {"up": "-x"}
    (root / first["points"]).write_bytes(b"not an npy file")   # a broken first sample: still opens, still says
    write_manifest(root, manifest)
    assert open_native(root).up == "-x"
    make_laso(tmp_path / "laso")
    assert affviz.open_dataset(tmp_path / "laso").up == "+y"
