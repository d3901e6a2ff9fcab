"""The demo builder (affviz.demo) on a tiny, hand-made Sweet Home 3D package written by the test itself.

The package mimics Debian's ``sweethome3d-furniture`` layout (``usr/share/sweethome3d/furniture/*.sh3f`` zips with a
``PluginFurnitureCatalog.properties`` and one folder per model) and holds four models of the real selection,
as small OBJ files whose object / material names are the ones the selection's part rules look for: two doors
(named parts) and two cups (one with named inside / outside materials, one moulded in one piece, labelled by
the geometric vessel rules). CI has no copy of the real package, so nothing here reads one.
"""
from __future__ import annotations

import csv
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import affviz
from affviz.core.errors import FormatError
from affviz.demo import build as demo_build
from affviz.demo.build import build_demo
from affviz.demo.questions import NUM_QUESTIONS, questions
from affviz.demo.sh3d import parse_properties, read_obj
from affviz.demo.specs import SELECTION

TINY_IDS = ("door_scopia_door", "door_scopia_puerta", "cup_blendswap_plasticCup", "cup_katorlegaz_12-oz-glass")
TINY = [s for s in SELECTION if s.id in TINY_IDS]


# --- a tiny package -----------------------------------------------------------------------------------------
class Obj:
    """Writes OBJ text: boxes and cylinder walls as quads, under object/material names."""

    def __init__(self):
        self.lines: list[str] = []
        self.n = 0

    def part(self, obj: str, material: str) -> None:
        self.lines += [f"o {obj}", f"usemtl {material}"]

    def quad(self, *corners) -> None:
        for c in corners:
            self.lines.append("v {:.5f} {:.5f} {:.5f}".format(*c))
        self.lines.append("f " + " ".join(str(self.n + i + 1) for i in range(4)))
        self.n += 4

    def box(self, lo, hi) -> None:
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        self.quad((x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1))  # +z
        self.quad((x1, y0, z0), (x0, y0, z0), (x0, y1, z0), (x1, y1, z0))  # -z
        self.quad((x1, y0, z1), (x1, y0, z0), (x1, y1, z0), (x1, y1, z1))  # +x
        self.quad((x0, y0, z0), (x0, y0, z1), (x0, y1, z1), (x0, y1, z0))  # -x
        self.quad((x0, y1, z1), (x1, y1, z1), (x1, y1, z0), (x0, y1, z0))  # +y
        self.quad((x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1))  # -y

    def wall(self, r0: float, r1: float, y0: float, y1: float, *, inward: bool, n: int = 24) -> None:
        """A y-up cylinder wall (radius r0 at y0 to r1 at y1), facing out or towards the axis."""
        for i in range(n):
            a, b = 2 * np.pi * i / n, 2 * np.pi * (i + 1) / n
            q = [(r0 * np.cos(a), y0, r0 * np.sin(a)), (r0 * np.cos(b), y0, r0 * np.sin(b)),
                 (r1 * np.cos(b), y1, r1 * np.sin(b)), (r1 * np.cos(a), y1, r1 * np.sin(a))]
            self.quad(*(q if inward else q[::-1]))

    def disc(self, r: float, y: float, *, up: bool, r_in: float = 0.0, n: int = 24) -> None:
        for i in range(n):
            a, b = 2 * np.pi * i / n, 2 * np.pi * (i + 1) / n
            q = [(r_in * np.cos(a), y, r_in * np.sin(a)), (r * np.cos(a), y, r * np.sin(a)),
                 (r * np.cos(b), y, r * np.sin(b)), (r_in * np.cos(b), y, r_in * np.sin(b))]
            self.quad(*(q[::-1] if up else q))

    def text(self) -> str:
        return "\n".join(self.lines) + "\n"


def door_obj(frame: str, panel: str, handle: str) -> str:
    o = Obj()
    o.part(frame, "wood")
    o.box((-0.5, 0, -0.08), (-0.45, 2.1, 0.08))
    o.box((0.45, 0, -0.08), (0.5, 2.1, 0.08))
    o.box((-0.45, 2.05, -0.08), (0.45, 2.1, 0.08))
    o.part(panel, "paint")
    o.box((-0.45, 0, -0.02), (0.45, 2.05, 0.02))
    o.part(handle, "metal")
    o.box((0.32, 0.98, 0.02), (0.42, 1.02, 0.05))
    o.box((0.32, 0.98, -0.05), (0.42, 1.02, -0.02))
    return o.text()


def cup_obj(*, outside: str, inside: str, obj: str = "cup") -> str:
    """A cup 10 units high, 4 units in radius, with a 0.3-unit wall and bottom."""
    o = Obj()
    o.part(obj, outside)
    o.wall(3.6, 4.0, 0.0, 10.0, inward=False)
    o.disc(3.6, 0.0, up=False)
    o.disc(4.0, 10.0, up=True, r_in=3.7)
    o.part(obj, inside)
    o.wall(3.3, 3.7, 0.3, 10.0, inward=True)
    o.disc(3.3, 0.3, up=True)
    return o.text()


PROPS_HEAD = "# test catalogue\nid=test#{name}\nname={name} catalog\nlicense={licence}\nprovider=test\n\n"


def entry(i: int, model: str, name: str, w: float, d: float, h: float, creator: str) -> str:
    return (f"id#{i}={name}#{i}\nname#{i}={name}\ncategory#{i}=Test\nicon#{i}=/x.png\nmodel#{i}=/{model}\n"
            f"width#{i}={w}\ndepth#{i}={d}\nheight#{i}={h}\ncreator#{i}={creator}\n\n")


def write_sh3f(path: Path, licence: str, entries: list[str], files: dict[str, str]) -> None:
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("PluginFurnitureCatalog.properties",
                   (PROPS_HEAD.format(name=path.stem, licence=licence) + "".join(entries)).encode("latin-1"))
        for name, text in files.items():
            z.writestr(name, text.encode("utf-8"))


def make_source(root: Path) -> Path:
    """SRC/ as ``dpkg-deb -x sweethome3d-furniture_*.deb SRC/`` lays it out, with four tiny models."""
    furniture = root / "usr" / "share" / "sweethome3d" / "furniture"
    furniture.mkdir(parents=True)
    write_sh3f(furniture / "Scopia.sh3f", "Creative Commons Attribution 3.0 Unported license",
               [entry(1, "scopia/door/door.obj", "Door", 100, 16, 210, "Scopia"),
                entry(2, "scopia/puerta/puerta.obj", "Door", 100, 16, 210, "Scopia")],
               {"scopia/door/door.obj": door_obj("frame_door_Cube", "sweethome3d_opening_on_hinge_1_door",
                                                 "sweethome3d_opening_on_hinge_1_handle"),
                "scopia/puerta/puerta.obj": door_obj("marco", "puerta", "maneta")})
    write_sh3f(furniture / "BlendSwap-CC-0.sh3f", "Creative Commons Zero",
               [entry(1, "blendswap-cc-0/plasticCup/plasticCup.obj", "Plastic cup", 8, 8, 10, "chemsciguy")],
               {"blendswap-cc-0/plasticCup/plasticCup.obj": cup_obj(outside="Exterior", inside="Interior"),
                "blendswap-cc-0/plasticCup/BLENDSWAP_LICENSE.txt":
                    'Thank you for downloading "plastic_cup" by chemsciguy\nReleased under\n'
                    "Creative Commons Zero (Public Domain)\n"
                    "Downloaded from http://www.blendswap.com/blends/view/68191\n"})
    write_sh3f(furniture / "KatorLegaz.sh3f", "Creative Commons Attribution 3.0 United States",
               [entry(7, "katorlegaz/12-oz-glass/12-oz-glass.obj", "Glass", 7, 7, 9.7, "Kator Legaz")],
               {"katorlegaz/12-oz-glass/12-oz-glass.obj": cup_obj(outside="glass", inside="glass", obj="Glass")})
    return root


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    return make_source(tmp_path_factory.mktemp("src"))


def fake_render(vertices, faces, contact, affordance, *, view, size=224, seed=0):
    """Stands in for affviz.demo.render: a grey square with the contact points drawn, and boxes around them."""
    img = np.full((size, size, 3), 200, np.uint8)
    lo, hi = vertices.min(0), vertices.max(0)
    uv = ((contact[:, [0, 2]] - lo[[0, 2]]) / np.maximum(hi - lo, 1e-9)[[0, 2]] * (size - 1)).astype(int)
    img[size - 1 - uv[:, 1], uv[:, 0]] = (255, 0, 0)
    return Image.fromarray(img), (10.0, 10.0, 100.0 + view, 200.0), (50.0, 60.0, 180.0, 170.5 + seed % 3)


@pytest.fixture(scope="module")
def built(source, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("demo") / "demo"
    summary = build_demo(source, out, progress=False, selection=TINY, images=False)
    return out, summary


# --- the dataset --------------------------------------------------------------------------------------------
def test_demo_opens_as_a_native_dataset_with_labels_on_2048_points(built):
    out, summary = built
    ds = affviz.open_dataset(out)
    assert ds.format == "affviz" and not ds.problems
    assert sorted(ds.ids) == sorted(TINY_IDS)
    assert summary["samples"] == 4 and summary["classes"] == 2
    manifest = json.loads((out / "affviz.json").read_text())
    assert manifest["meta"]["up"] == "z" and manifest["meta"]["units"] == "m"
    for sid in ds.ids:
        s = ds.sample(sid)
        assert s.points.shape == (2048, 3) and s.points.dtype == np.float32
        assert s.meta["up"] == "z"
        assert s.mesh is not None and 0 < len(s.mesh.faces) <= demo_build.MAX_TRIANGLES
        assert s.labels, sid
        for aff, v in s.labels.items():
            assert v.shape == (2048,) and v.dtype == np.float32
            assert v.min() >= 0.0 and v.max() <= 1.0
            assert (v >= 0.5).any(), (sid, aff)
            assert ((v > 0.02) & (v < 0.48)).any(), f"{sid}/{aff}: expected a soft fall-off, got hard labels"


def test_demo_is_in_metres_z_up_at_the_catalogue_size(built):
    ds = affviz.open_dataset(built[0])
    door = ds.sample("door_scopia_door")
    ext = door.points.max(0) - door.points.min(0)
    assert ext[2] == pytest.approx(2.1, abs=0.02)        # catalogue height 210 cm, now along z
    assert ext[0] == pytest.approx(1.0, abs=0.02)
    assert door.points[:, 2].min() >= -1e-6              # standing on the floor
    cup = ds.sample("cup_katorlegaz_12-oz-glass")
    assert (cup.points.max(0) - cup.points.min(0))[2] == pytest.approx(0.097, abs=0.002)


def test_labels_follow_the_named_and_geometric_parts(built):
    ds = affviz.open_dataset(built[0])
    for sid in ("door_scopia_door", "door_scopia_puerta"):
        s = ds.sample(sid)
        assert set(s.labels) == {"open", "pull", "push"}
        handle = s.points[s.labels["pull"] >= 0.5]
        assert 0 < len(handle) < 300                          # the small handle, grown to at least 16 points
        assert np.all(np.abs(handle[:, 2] - 1.0) < 0.25)       # ... at handle height
        assert (s.labels["push"] >= 0.5).mean() > 0.4         # the panel
    for sid in ("cup_blendswap_plasticCup", "cup_katorlegaz_12-oz-glass"):
        s = ds.sample(sid)
        assert set(s.labels) == {"contain", "pour", "wrap_grasp"}
        r = np.hypot(s.points[:, 0], s.points[:, 1])
        wall = s.points[:, 2] > 0.01
        inside = s.labels["contain"] >= 0.5
        outside = s.labels["wrap_grasp"] >= 0.5
        assert np.median(r[inside & wall]) < np.median(r[outside & wall])  # inner wall vs outer wall
        top = s.points[s.labels["pour"] >= 0.5, 2]
        assert top.min() > 0.6 * s.points[:, 2].max()


def test_questions_are_fifteen_distinct_per_labelled_pair_in_laso_layout(built):
    out, _ = built
    with (out / "questions.csv").open(encoding="utf-8") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["Object", "Affordance", *(f"Question{i}" for i in range(15))]
    ds = affviz.open_dataset(out)
    pairs = {(ds.sample(s).object_class, a) for s in ds.ids for a in ds.sample(s).labelled_affordances()}
    assert {(r[0], r[1]) for r in rows[1:]} == pairs
    for r in rows[1:]:
        assert len(r) == 17 and len(set(r[2:])) == 15 and all(q.strip() for q in r[2:])
    s = ds.sample("door_scopia_door")
    assert len(s.questions["open"]) == 15
    assert all(t.question == questions(ds.sample(t.sample_id).object_class, t.affordance)[0] for t in ds.tasks())


def test_splits_are_by_instance_and_disjoint(built):
    ds = affviz.open_dataset(built[0])
    split = {sid: ds.sample(sid).split for sid in ds.ids}
    train = {s for s, v in split.items() if v == "train"}
    test = {s for s, v in split.items() if v == "test"}
    assert train and test and not train & test and train | test == set(ds.ids)
    for cls in ("door", "cup"):  # two instances per class: one each
        members = [s for s in ds.ids if ds.sample(s).object_class == cls]
        assert sorted(split[m] for m in members) == ["test", "train"]


def test_attribution_credits_every_model(built):
    text = (built[0] / "ATTRIBUTION.md").read_text(encoding="utf-8")
    for sid in TINY_IDS:
        assert f"`{sid}`" in text
    assert '"plastic_cup"' in text and "chemsciguy" in text and "http://www.blendswap.com/blends/view/68191" in text
    assert "Scopia Visual Interfaces Systems" in text and "Kator Legaz" in text
    assert "CC0-1.0" in text and "CC-BY-3.0-US" in text and "CC-BY-3.0." in text


def test_two_builds_are_byte_identical(source, built, tmp_path):
    again = tmp_path / "again"
    build_demo(source, again, progress=False, selection=TINY, images=False)
    files = sorted(p.relative_to(built[0]).as_posix() for p in built[0].rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again).as_posix() for p in again.rglob("*") if p.is_file())
    for rel in files:
        assert (built[0] / rel).read_bytes() == (again / rel).read_bytes(), rel


def test_images_come_from_the_renderer_and_tasks_show_another_instance(source, tmp_path, monkeypatch):
    monkeypatch.setattr(demo_build, "_renderer", lambda: fake_render)
    out = tmp_path / "with_images"
    summary = build_demo(source, out, progress=False, selection=TINY)
    manifest = json.loads((out / "affviz.json").read_text())
    ds = affviz.open_dataset(out)
    labelled = sum(len(ds.sample(s).labelled_affordances()) for s in ds.ids)
    assert summary["images"] == len(manifest["images"]) == labelled * demo_build.VIEWS_PER_IMAGE_SET
    for im in manifest["images"]:
        assert im["instance"] in ds.ids and len(im["subject_box"]) == 4 and len(im["object_box"]) == 4
        with Image.open(out / im["path"]) as img:
            assert img.format == "JPEG" and img.size == (224, 224)
    for task in ds.tasks():
        assert task.image is not None and task.image.meta["instance"] != task.sample_id
    # the 2D set is drawn from the rebuilt objects too (build-demo replaces the folder whole: it would be lost)
    pictures = affviz.open_dataset(out / "2d")
    assert pictures.format == "umd" and summary["images_2d"] == len(pictures) > 0
    again = tmp_path / "again"
    build_demo(source, again, progress=False, selection=TINY)
    for p in sorted(out.rglob("*.jpg")):
        assert p.read_bytes() == (again / p.relative_to(out)).read_bytes()


def test_without_a_renderer_images_are_skipped_and_said_so(source, tmp_path, monkeypatch):
    monkeypatch.setattr(demo_build, "_renderer", lambda: None)
    summary = build_demo(source, tmp_path / "d", progress=False, selection=TINY)
    assert summary["images"] == 0 and "render" in summary["images_skipped"]
    assert summary["images_2d"] == 0 and not (tmp_path / "d" / "2d").exists()


def test_rebuild_replaces_an_earlier_build_but_not_other_folders(source, tmp_path):
    out = tmp_path / "demo"
    build_demo(source, out, progress=False, selection=TINY[:2], images=False)
    build_demo(source, out, progress=False, selection=TINY, images=False)
    assert len(affviz.open_dataset(out)) == 4
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(FormatError, match="not empty"):
        build_demo(source, other, progress=False, selection=TINY, images=False)
    assert (other / "notes.txt").read_text() == "keep me"


def test_a_source_without_the_models_is_an_error_that_says_what_to_do(source, tmp_path):
    with pytest.raises(FormatError, match="dpkg-deb"):
        build_demo(tmp_path, tmp_path / "out", progress=False, selection=TINY, images=False)
    with pytest.raises(FormatError, match="not in the catalogues"):
        build_demo(source, tmp_path / "out", progress=False, images=False)  # the full selection


def test_main_builds_and_prints_a_summary(source, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(demo_build, "SELECTION", tuple(TINY))
    assert demo_build.main(["--source", str(source), "--out", str(tmp_path / "d"), "--quiet", "--no-images"]) == 0
    assert json.loads(capsys.readouterr().out)["samples"] == 4
    assert demo_build.main(["--source", str(tmp_path / "nothing"), "--out", str(tmp_path / "e"), "--quiet"]) == 2


# --- the pieces ---------------------------------------------------------------------------------------------
def test_every_pair_of_the_selection_has_fifteen_distinct_questions():
    pairs = {(s.cls, a) for s in SELECTION for a in s.affordances}
    assert len({s.cls for s in SELECTION}) >= 10 and len({a for _, a in pairs}) >= 10
    for cls, aff in sorted(pairs):
        qs = questions(cls, aff)
        assert len(qs) == NUM_QUESTIONS and len({q.lower() for q in qs}) == NUM_QUESTIONS, (cls, aff)
        assert all(q[0].isupper() and q.rstrip()[-1] in "?." for q in qs)
        assert qs[0].endswith("?") and "{" not in "".join(qs)
    assert questions("mug", "grasp") == questions("mug", "grasp")


def test_selection_has_two_or_more_instances_per_class_and_unique_ids():
    ids = [s.id for s in SELECTION]
    assert len(ids) == len(set(ids)) >= 24
    classes = {s.cls for s in SELECTION}
    assert all(sum(s.cls == c for s in SELECTION) >= 2 for c in classes)
    split = demo_build.assign_splits(SELECTION)
    for c in classes:
        members = [s.id for s in SELECTION if s.cls == c]
        n_test = sum(split[m] == "test" for m in members)
        assert n_test == (1 if len(members) <= 3 else 2) and n_test < len(members)


def test_obj_reader_triangulates_polygons_and_keeps_object_and_material_names():
    obj = read_obj(b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\no lid\nusemtl Metal\nf 1 2 3 4\n"
                   b"g grp\nusemtl Plastic\nf -1 -2 -3\n")
    assert obj.faces.tolist() == [[0, 1, 2], [0, 2, 3], [4, 3, 2]]
    assert obj.keys.tolist() == ["lid|Metal", "lid|Metal", "lid|Plastic"]


def test_properties_parser_reads_java_escapes_and_continuations():
    props = parse_properties("# c\nname#1=Caf\\u00e9 table\nwidth#1 = 80\nlong#1=a \\\n   b\nkey\\:x=1\n")
    assert props == {"name#1": "Café table", "width#1": "80", "long#1": "a b", "key:x": "1"}


def test_the_demo_package_imports_neither_torch_nor_viser():
    code = ("import sys, affviz.demo.build, affviz.demo.labels, affviz.demo.questions; "
            "print(sorted(m for m in ('torch', 'viser') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "[]"
