"""Lifting interaction images to 3D (affviz.models.lifting): the demo's stored depth puts the object's pixels on its
surface; the depth file round-trips and refuses bad input; a depth model from a local folder; the bad-input
messages name the file, the sizes and the choices."""
from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy.spatial import cKDTree

from affviz.core.errors import AffvizError, FormatError
from affviz.core.surface import sample_surface
from affviz.demo import build as demo_build
from affviz.models.lifting import (DepthMap, DepthModel, LiftUnavailable, depth_path, encode_depth, lift,
                                   read_depth, write_depth)
from affviz.models.registry import ModelError

DEMO = Path(__file__).resolve().parents[1] / "static" / "demo"
MAX_DEPTH_BYTES = 5_000_000
# several classes and stagings: plain grips, a re-posed knife (stood on its edge), a tilted vessel (pour), a
# seated person, a lifted bag, a worn hat, a door with a standing person, a screen
IMAGES = ["mug_katorlegaz_coffee-mug_grasp_0", "knife_blendswap_kitchenKnife_cut_0", "bottle_scopia_wine_bottle_pour_0",
          "chair_blendswap_antiqueChair_sit_0", "bag_blendswap_handbag_lift_0", "hat_scopia_chapeau_wear_0",
          "door_scopia_door_push_2", "display_blendswap_led_tv_display_0"]


@pytest.fixture(scope="module")
def manifest() -> dict:
    return json.loads((DEMO / "affviz.json").read_text(encoding="utf-8"))


def _object_mask(entry: dict, sample: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pixels mostly covered by the object (rendered again, object coverage >= 0.75), mesh vertices, faces."""
    from affviz.demo.render import render_debug

    mesh = trimesh.load(DEMO / sample["mesh"], file_type="ply", process=False)
    V = np.asarray(mesh.vertices, np.float32).astype(np.float64)
    F = np.asarray(mesh.faces, np.int64)
    points = np.load(DEMO / sample["points"])
    with np.load(DEMO / sample["labels"]) as z:
        label = z[entry["affordance"]]
    r = render_debug(V, F, points[label >= 0.5].astype(np.float64), entry["affordance"], view=entry["view"],
                     size=demo_build.IMAGE_SIZE,
                     seed=demo_build._image_seed(entry["instance"], entry["affordance"], entry["view"]))
    return r["obj_cov"] >= 0.75, V, F


def test_a_demo_image_lifted_with_its_depth_puts_the_object_pixels_on_its_surface(manifest):
    samples = {s["id"]: s for s in manifest["samples"]}
    by_path = {Path(e["path"]).stem: e for e in manifest["images"]}
    classes, report = set(), []
    for name in IMAGES:
        entry = by_path[name]
        path = DEMO / entry["path"]
        with Image.open(path) as im:
            image = im.convert("RGB")
        stored = read_depth(depth_path(path), image_size=image.size)
        # every pixel with depth comes out when max_points allows (the file beside the image is found by its path)
        everything = lift(image, image_path=path, max_points=10**6)
        assert everything.shape == (int(stored.valid.sum()), 6) and everything.dtype == np.float32
        mask, V, F = _object_mask(entry, samples[entry["instance"]])
        on_object = mask & stored.valid
        assert on_object.sum() >= 300, name
        # the object's pixels alone: depth elsewhere cleared, lifted through the same function
        only = DepthMap(np.where(on_object, stored.depth, 0), stored.K, stored.cam_to_world)
        cloud = lift(image, depth=only, max_points=10**6)
        dense, _ = sample_surface(V, F, 300_000, seed=0)
        dist, _ = cKDTree(dense).query(cloud[:, :3].astype(np.float64))
        diagonal = float(np.linalg.norm(V.max(0) - V.min(0)))
        mean = float(dist.mean()) / diagonal
        report.append(f"{name}: mean {100 * mean:.3f}% of the diagonal over {len(cloud)} object pixels "
                      f"({on_object.sum() / max(mask.sum(), 1):.0%} of the object's pixels have depth)")
        assert mean < 0.02, report[-1]
        assert on_object.sum() >= 0.95 * mask.sum(), report[-1]
        classes.add(entry["class"])
    print("\n".join(report))
    assert len(classes) >= 6


def test_the_demo_ships_a_depth_file_for_every_image_within_the_size_bound(manifest):
    total = 0
    for e in manifest["images"]:
        p = depth_path(DEMO / e["path"])
        assert p.is_file(), f"{p} is missing: run python -m affviz.demo.build --add-depth static/demo"
        total += p.stat().st_size
    assert total <= MAX_DEPTH_BYTES, f"the demo's depth files take {total} bytes"
    # a few of them decode at their image's size, with geometry and a finite camera
    for e in manifest["images"][::97]:
        d = read_depth(depth_path(DEMO / e["path"]), image_size=(224, 224))
        assert d.depth.dtype == np.float32 and d.valid.sum() > 1000 and np.isfinite(d.cam_to_world).all()


def _random_depth(rng, H=40, W=56) -> DepthMap:
    yy, xx = np.mgrid[0:H, 0:W]
    depth = (1.5 + 0.3 * np.sin(xx / 7.0) + 0.01 * yy + 0.05 * rng.random((H, W))).astype(np.float32)
    depth[:5] = 0
    depth[10, 10:20] = np.nan
    depth[12, 3] = np.inf
    depth[30:, 40:] = 7.5           # a jump far behind
    K = np.array([[60.0, 0, (W - 1) / 2], [0, 60.0, (H - 1) / 2], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = trimesh.transformations.rotation_matrix(0.4, [0.2, 1, 0.3])[:3, :3]
    T[:3, 3] = [0.1, -2, 0.7]
    return DepthMap(depth, K, T)


def test_a_depth_map_round_trips_within_its_relative_step(tmp_path):
    dm = _random_depth(np.random.default_rng(0))
    path = tmp_path / "x.jpg.depth.npz"
    write_depth(path, dm)
    back = read_depth(path, image_size=dm.size)
    assert back.depth.dtype == np.float32 and back.depth.shape == dm.depth.shape
    assert (back.valid == dm.valid).all()
    rel = np.abs(back.depth[dm.valid] / dm.depth[dm.valid] - 1)
    assert rel.max() <= 0.5e-3 + 1e-6          # half of the 0.1% log step
    assert (back.depth[~dm.valid] == 0).all()
    np.testing.assert_array_equal(back.K, dm.K)
    np.testing.assert_array_equal(back.cam_to_world, dm.cam_to_world)
    # the same depth gives the same bytes (the demo's build is reproducible) and no temp file is left
    first = path.read_bytes()
    write_depth(path, dm)
    assert path.read_bytes() == first and sorted(p.name for p in tmp_path.iterdir()) == ["x.jpg.depth.npz"]


def test_nan_and_missing_depth_pixels_are_not_lifted_and_the_geometry_is_the_pinhole_one():
    dm = _random_depth(np.random.default_rng(1))
    rgb = np.random.default_rng(2).integers(0, 256, (*dm.depth.shape, 3), dtype=np.uint8)
    cloud = lift(rgb, depth=dm, max_points=10**6)
    assert cloud.shape == (int(dm.valid.sum()), 6) and np.isfinite(cloud).all()
    assert cloud[:, 3:].min() >= 0 and cloud[:, 3:].max() <= 1
    # back in the camera, every point projects onto its pixel at its depth
    T = dm.cam_to_world
    cam = (cloud[:, :3].astype(np.float64) - T[:3, 3]) @ T[:3, :3]
    uvw = cam @ dm.K.T
    u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    vv, uu = np.nonzero(dm.valid)
    np.testing.assert_allclose(u, uu, atol=1e-3)
    np.testing.assert_allclose(v, vv, atol=1e-3)
    np.testing.assert_allclose(cam[:, 2], dm.depth[vv, uu], rtol=1e-5)
    np.testing.assert_allclose(cloud[:, 3:] * 255, rgb[vv, uu], atol=0.01)


def test_more_pixels_than_max_points_give_a_seeded_subset_without_repetition():
    dm = _random_depth(np.random.default_rng(3))
    rgb = np.full((*dm.depth.shape, 3), 0.5)
    a = lift(rgb, depth=dm, max_points=500, seed=7)
    b = lift(rgb, depth=dm, max_points=500, seed=7)
    c = lift(rgb, depth=dm, max_points=500, seed=8)
    assert a.shape == (500, 6) and (a == b).all() and not (a == c).all()
    assert len(np.unique(a[:, :3], axis=0)) == 500


def test_a_depth_map_of_another_size_than_the_image_names_both_sizes(tmp_path):
    dm = _random_depth(np.random.default_rng(4))           # 56 x 40
    image = tmp_path / "x.png"
    Image.new("RGB", (64, 48)).save(image)
    write_depth(depth_path(image), dm)
    with pytest.raises(FormatError) as err:
        lift(image)
    msg = str(err.value)
    assert "56x40" in msg and "64x48" in msg and "x.png.depth.npz" in msg
    with pytest.raises(FormatError, match="56x40.*64x48"):
        lift(Image.new("RGB", (64, 48)), depth=dm)


def test_an_image_without_depth_and_no_depth_model_names_the_choices(tmp_path):
    image = tmp_path / "scene.jpg"
    Image.new("RGB", (32, 24)).save(image)
    with pytest.raises(LiftUnavailable) as err:
        lift(image)
    msg = str(err.value)
    assert isinstance(err.value, AffvizError)
    for needle in ("scene.jpg", "scene.jpg.depth.npz", "write_depth", "--depth-model", 'hoi_source="image"',
                   "--add-depth"):
        assert needle in msg, needle
    with pytest.raises(LiftUnavailable, match="without its path"):
        lift(np.zeros((24, 32, 3), np.uint8))


def _npz(path: Path, arrays: dict) -> None:
    np.savez_compressed(path, **arrays)


def test_a_corrupt_or_incomplete_depth_file_is_refused_with_its_name(tmp_path):
    good = encode_depth(_random_depth(np.random.default_rng(5)))
    p = tmp_path / "garbage.depth.npz"
    p.write_bytes(b"this is not a zip archive at all")
    with pytest.raises(FormatError, match="garbage.depth.npz.*not a readable .npz"):
        read_depth(p)
    whole = tmp_path / "whole.depth.npz"
    write_depth(whole, _random_depth(np.random.default_rng(5)))
    cut = tmp_path / "truncated.depth.npz"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    with pytest.raises(FormatError, match="truncated.depth.npz"):
        read_depth(cut)
    with pytest.raises(FormatError, match="does not exist"):
        read_depth(tmp_path / "absent.depth.npz")
    bad = {
        "lacks K": {k: v for k, v in good.items() if k != "K"},
        "K holds NaN": {**good, "K": np.full((3, 3), np.nan)},
        "K must be 3x3": {**good, "K": np.eye(4)},
        "depth_code must be uint8": {**good, "depth_code": good["depth_code"].astype(np.int32)},
        "depth_min must be": {**good, "depth_min": np.array(-1.0)},
        "version": {**good, "version": np.array(9, np.int32)},
    }
    for i, (needle, arrays) in enumerate(bad.items()):
        path = tmp_path / f"bad{i}.depth.npz"
        _npz(path, arrays)
        with pytest.raises(FormatError) as err:
            read_depth(path)
        assert needle in str(err.value) and path.name in str(err.value), (needle, str(err.value))
    # a depth file beside an image is read (and refused) on the way: no silent fall-back to "no depth"
    image = tmp_path / "y.jpg"
    Image.new("RGB", (56, 40)).save(image)
    shutil.copy(p, depth_path(image))
    with pytest.raises(FormatError, match="y.jpg.depth.npz"):
        lift(image)
    assert zipfile.is_zipfile(whole)


def test_a_depth_model_from_a_local_folder_lifts_an_image(tiny_dpt):
    model = DepthModel(tiny_dpt)
    image = Image.open(DEMO / "images" / "mug_katorlegaz_coffee-mug_grasp_0.jpg").convert("RGB")
    dm = model.predict(image)
    assert dm.depth.shape == (224, 224) and dm.depth.dtype == np.float32 and dm.valid.all()
    assert 1 - 1e-4 <= dm.depth.min() and dm.depth.max() <= 10 + 1e-3      # relative depth mapped to [1, 10]
    np.testing.assert_allclose(dm.K[0, 0], 112 / np.tan(np.radians(30)))    # the 60 degree pinhole
    cloud = lift(image, depth_model=model, max_points=2048)
    assert cloud.shape == (2048, 6) and cloud.dtype == np.float32 and np.isfinite(cloud).all()
    # a stored depth map wins over the model
    stored = lift(image, depth_model=model, image_path=DEMO / "images" / "mug_katorlegaz_coffee-mug_grasp_0.jpg",
                  max_points=2048)
    assert not np.allclose(stored[:, :3].mean(0), cloud[:, :3].mean(0))


def test_a_bad_depth_model_folder_says_what_is_missing(tmp_path, tiny_dpt):
    with pytest.raises(ModelError, match="does not exist"):
        DepthModel(tmp_path / "nowhere")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ModelError) as err:
        DepthModel(empty)
    for needle in ("empty", "config.json", "preprocessor_config.json", "model.safetensors"):
        assert needle in str(err.value)
    broken = tmp_path / "broken"
    shutil.copytree(tiny_dpt, broken)
    (broken / "model.safetensors").write_bytes(b"not weights")
    with pytest.raises(ModelError, match="not a loadable depth-estimation model"):
        DepthModel(broken)
    (broken / "config.json").write_text("{not json")
    with pytest.raises(ModelError, match="config.json is not readable JSON"):
        DepthModel(broken)


def test_add_depth_rewrites_the_shipped_files_and_refuses_an_image_it_cannot_reproduce(tmp_path, manifest, capsys):
    """--add-depth on a one-instance copy of the demo gives the shipped depth files byte for byte."""
    instance = manifest["images"][0]["instance"]
    sample = next(s for s in manifest["samples"] if s["id"] == instance)
    images = [e for e in manifest["images"] if e["instance"] == instance][:2]
    demo = tmp_path / "demo"
    for rel in [sample["mesh"], sample["points"], sample["labels"], *(e["path"] for e in images)]:
        (demo / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(DEMO / rel, demo / rel)
    (demo / "affviz.json").write_text(json.dumps({**manifest, "samples": [sample], "images": images}))
    assert demo_build.main(["--add-depth", str(demo), "--quiet"]) == 0
    for e in images:
        assert depth_path(demo / e["path"]).read_bytes() == depth_path(DEMO / e["path"]).read_bytes()
    # the full build writes the same depth beside the same pictures (one affordance of that instance, 3 views)
    from types import SimpleNamespace

    from affviz.demo.render import render_interaction

    mesh = trimesh.load(DEMO / sample["mesh"], file_type="ply", process=False)
    with np.load(DEMO / sample["labels"]) as z:
        label = z[images[0]["affordance"]]
    obj = SimpleNamespace(spec=SimpleNamespace(id=instance, cls=sample["class"]),
                          labels={images[0]["affordance"]: label}, points=np.load(DEMO / sample["points"]),
                          vertices=np.asarray(mesh.vertices),
                          faces=np.asarray(mesh.faces))
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    entries = demo_build._write_images(fresh, [obj], render_interaction, enabled=False)
    assert len(entries) == demo_build.VIEWS_PER_IMAGE_SET
    for e in entries:
        assert (fresh / e["path"]).read_bytes() == (DEMO / e["path"]).read_bytes()
        assert depth_path(fresh / e["path"]).read_bytes() == depth_path(DEMO / e["path"]).read_bytes()
    # a picture that is not what the renderer draws: refused, named, and its depth not written
    other = demo / images[1]["path"]
    depth_path(other).unlink()
    Image.new("RGB", (224, 224), (200, 10, 10)).save(other, format="JPEG")
    with pytest.raises(FormatError, match="does not give the stored picture"):
        demo_build.add_depth(demo, progress=False)
    assert not depth_path(other).exists()
    from affviz.cli import main as affviz_main

    assert affviz_main(["build-demo", "--add-depth", str(demo)]) == 2
    assert images[1]["path"] in capsys.readouterr().err and not depth_path(other).exists()
