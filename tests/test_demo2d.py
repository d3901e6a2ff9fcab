"""The demo's 2D set (``static/demo/2d``, UMD layout + ``instructions.csv``) and the renderer's per-pixel output.

Read with scipy / PIL / csv directly, so these do not depend on the UMD reader."""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.io as sio
from PIL import Image

from affviz.demo import build2d as b2
from affviz.demo.build import IMAGE_SIZE, JPEG_QUALITY, _seed
from affviz.demo.render import render_interaction, render_object
from affviz.demo.render.meshes import box_mesh

DEMO = Path(__file__).resolve().parents[1] / "static" / "demo"
ROOT = DEMO / "2d"


@pytest.fixture(scope="module")
def manifest():
    return json.loads((DEMO / "affviz.json").read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def rows():
    with (ROOT / "instructions.csv").open(encoding="utf-8", newline="") as f:
        reader = csv.DictReader(f)
        assert reader.fieldnames == ["image", "instruction", "affordance", "split"]
        return list(reader)


@pytest.fixture(scope="module")
def classes():
    lines = (ROOT / "classes.txt").read_text(encoding="utf-8").splitlines()
    table = [line.split(" ", 1) for line in lines]
    assert [int(i) for i, _ in table] == list(range(len(table)))
    return [name for _, name in table]


def _sample(manifest, sample_id):
    entry = next(e for e in manifest["samples"] if e["id"] == sample_id)
    return b2.load_sample(DEMO, entry, b2.instance_names(manifest)[sample_id])


@pytest.fixture(scope="module")
def instances():
    """instance folder name -> (3D sample id, split)."""
    with (ROOT / "instances.csv").open(encoding="utf-8", newline="") as f:
        return {Path(r["instance"]).name: (r["sample"], r["split"]) for r in csv.DictReader(f)}


def test_umd_numbering_first_then_the_demo_affordances(classes, manifest):
    assert classes[:8] == ["background", "grasp", "cut", "scoop", "contain", "pound", "support", "wrap-grasp"]
    extra = [a for a in manifest["affordances"] if a not in b2.UMD_CLASSES]
    assert classes[8:] == extra and len(set(classes)) == len(classes)


def test_every_image_has_its_mask_of_its_size_and_soft_labels_in_0_1(rows, classes):
    images = sorted(p for p in ROOT.rglob("*_rgb.jpg"))
    assert 100 <= len(images) <= 500
    ids = {r["image"] for r in rows}
    assert ids == {p.relative_to(ROOT).as_posix()[: -len("_rgb.jpg")] for p in images}
    names = [c.replace("-", "_") for c in classes]
    for image_id in sorted(ids):
        rel = Path(image_id)
        assert len(rel.parts) == 3 and rel.name.startswith(rel.parts[1] + "_")   # <category>/<instance>/<instance>_n
        with Image.open(ROOT / f"{image_id}_rgb.jpg") as im:
            assert im.format == "JPEG" and im.mode == "RGB"
            size = (im.height, im.width)
        mat = sio.loadmat(ROOT / f"{image_id}_label.mat")
        gt = mat["gt_label"]
        assert gt.shape == size and gt.dtype == np.uint8 and int(gt.max()) < len(classes)
        soft = {k[len("affviz_"):]: v for k, v in mat.items() if k.startswith("affviz_")}
        assert soft
        for aff, v in soft.items():
            assert aff in names and v.shape == size and v.dtype == np.float32
            assert v.min() >= 0 and v.max() <= 1
            # gt_label agrees with its channel: class k where the channel is >= 0.5 and highest
            k = names.index(aff)
            assert np.all(v[gt == k] >= 0.5)
        assert np.all((gt > 0) == np.any(np.stack(list(soft.values())) >= 0.5, axis=0))


def test_rows_name_known_affordances_with_an_instruction_and_the_split_of_the_3d_object(rows, classes, manifest,
                                                                                          instances):
    split = {e["id"]: e["split"] for e in manifest["samples"]}
    assert sorted(i for i, _ in instances.values()) == sorted(split)
    assert all(s == split[i] for i, s in instances.values())
    for r in rows:
        instance = instances[Path(r["image"]).parts[1]][0]
        assert r["affordance"] in classes[1:] and r["instruction"].strip()
        assert r["split"] == split[instance]
        mat = sio.loadmat(ROOT / f"{r['image']}_label.mat")
        assert int((mat["affviz_" + r["affordance"].replace("-", "_")] >= 0.5).sum()) >= b2.MIN_PIXELS
    test_objects = {i for i, s in split.items() if s == "test"}
    seen = {instances[Path(r["image"]).parts[1]][0] for r in rows}
    assert test_objects <= seen and seen == set(split)
    assert {r["split"] for r in rows if instances[Path(r["image"]).parts[1]][0] in test_objects} == {"test"}
    assert {r["split"] for r in rows} == {"train", "test"}
    assert any(r["instruction"] == "Use the knife to cut" for r in rows)
    assert any(r["instruction"] == "Grasp the mug" for r in rows)


def test_rebuilding_one_image_reproduces_the_bundled_files_and_the_mask_is_inside_the_silhouette(manifest):
    classes = b2.class_table(manifest["affordances"])
    s = _sample(manifest, "knife_blendswap_kitchenKnife")
    frame, aff, view = next(f for f in b2.frames(s) if f[1] == "cut")
    image_id = b2.image_id(s, frame)
    jpg, mat, masks = b2.render_frame(s, aff, view, classes)
    assert jpg == (ROOT / f"{image_id}_rgb.jpg").read_bytes()
    assert mat == (ROOT / f"{image_id}_label.mat").read_bytes()
    # the silhouette of the object alone, from the renderer
    r = render_object(s.vertices, s.faces, s.points[s.labels[aff] >= 0.5], aff, view=view, size=IMAGE_SIZE,
                      seed=_seed(s.id, aff, str(view)) % 2 ** 31)
    silhouette = r["obj_cov"] >= 0.5
    assert 500 < silhouette.sum() < 0.9 * silhouette.size
    stored = sio.loadmat(ROOT / f"{image_id}_label.mat")
    for a in s.labels:
        assert np.all(stored[f"affviz_{a}"][~silhouette] == 0)
    cut = stored["affviz_cut"] >= 0.5
    assert cut.sum() >= b2.MIN_PIXELS and stored["affviz_grasp"][cut].max() < 0.5   # blade, not the handle


@pytest.mark.parametrize("name", ["mug_katorlegaz_coffee-mug_grasp_0", "knife_blendswap_kitchenKnife_cut_1",
                                  "chair_katorlegaz_office-chair_sit_2"])
def test_the_3d_interaction_images_are_unchanged(manifest, name):
    entry = next(e for e in manifest["images"] if e["path"] == f"images/{name}.jpg")
    s = _sample(manifest, entry["instance"])
    aff, view = entry["affordance"], entry["view"]
    image, _, _ = render_interaction(s.vertices, s.faces, s.points[s.labels[aff] >= 0.5], aff, view=view,
                                     size=IMAGE_SIZE, seed=_seed(s.id, aff, str(view)) % 2 ** 31)
    buf = io.BytesIO()
    image.save(buf, format="JPEG", quality=JPEG_QUALITY, optimize=False, progressive=False, subsampling=2)
    assert buf.getvalue() == (DEMO / entry["path"]).read_bytes()


def _plate(thickness=0.004, n=2048, seed=0):
    """A thin upright plate (20 x 20 cm, normal along y) sampled on both faces; only the -y face is labelled."""
    V, F = box_mesh(np.array([0.0, 0.0, 0.1]), np.array([0.2, thickness, 0.2]))
    rng = np.random.default_rng(seed)
    side = rng.integers(0, 2, n)
    P = np.stack([rng.uniform(-0.1, 0.1, n), np.where(side == 0, -thickness / 2, thickness / 2),
                  rng.uniform(0, 0.2, n)], 1)
    return b2.DemoMesh("plate", "door", "door_01", "train", V, F, P, {"push": (side == 0).astype(np.float32)})


@pytest.mark.parametrize("view", [0, 1])
def test_masks_follow_the_hit_surface_point_and_keep_the_two_sides_of_a_thin_wall_apart(view, monkeypatch):
    plate = _plate()
    r = render_object(plate.vertices, plate.faces, plate.points[plate.labels["push"] >= 0.5], "push", view=view,
                      size=64, seed=3)
    corners, bary = r["sample_corners"], r["sample_bary"]
    on = corners[..., 0] >= 0
    hit = np.einsum("...k,...kj->...j", bary, plate.vertices[np.maximum(corners, 0)])
    front = on & (hit[..., 1] < -0.0019)     # samples on the labelled face
    back = on & (hit[..., 1] > 0.0019)
    assert front.sum() + back.sum() > 0.8 * on.sum() > 0
    mask = b2.soft_masks(plate, corners, bary)["push"]
    S = mask.shape[0]
    all_front = front.reshape(S, 2, S, 2).all((1, 3))
    all_back = back.reshape(S, 2, S, 2).all((1, 3))
    assert all_front.sum() + all_back.sum() > 50
    wrong = int((mask[all_front] != 1).sum() + (mask[all_back] != 0).sum())
    assert wrong <= 0.01 * (all_front.sum() + all_back.sum())
    assert np.all(mask[r["obj_cov"] < 0.5] == 0)
    # the plate is 4 mm thick, its labelled points ~6 mm apart: the plain nearest point is often the other side's
    monkeypatch.setattr(b2, "NORMAL_WEIGHT", 0.0)
    plain = b2.soft_masks(plate, corners, bary)["push"]
    plain_wrong = int((plain[all_front] != 1).sum() + (plain[all_back] != 0).sum())
    assert plain_wrong >= 0.1 * (all_front.sum() + all_back.sum()) > 10 * wrong


def test_a_build_is_deterministic_and_does_not_replace_a_foreign_folder(tmp_path, manifest):
    small = min(manifest["samples"], key=lambda e: (len(np.load(DEMO / e["labels"]).files), e["id"]))["id"]
    a = b2.build_2d(DEMO, tmp_path / "a", progress=False, ids=[small])
    b2.build_2d(DEMO, tmp_path / "b", progress=False, ids=[small])
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) == 2 * a["images"] + 3
    assert files == sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*") if p.is_file())
    for rel in files:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
        if rel.suffix in (".jpg", ".mat"):       # the bundled set was built the same way
            assert (tmp_path / "a" / rel).read_bytes() == (ROOT / rel).read_bytes(), rel
    b2.build_2d(DEMO, tmp_path / "a", progress=False, ids=[small])            # an earlier build: replaced
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(b2.FormatError, match="not an earlier 2D demo build"):
        b2.build_2d(DEMO, tmp_path / "other", progress=False, ids=[small])
    assert [p.name for p in (tmp_path / "other").iterdir()] == ["notes.txt"]
