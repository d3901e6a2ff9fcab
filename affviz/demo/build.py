"""``affviz build-demo``: rebuild the demo dataset (``static/demo``) from Debian's ``sweethome3d-furniture``.

::

    apt-get download sweethome3d-furniture && dpkg-deb -x sweethome3d-furniture_*.deb SRC/
    affviz build-demo --source SRC --out static/demo

For every model of the selection (:mod:`affviz.demo.specs`): read its OBJ out of the ``.sh3f`` catalogue, keep
the wanted triangles, scale it to the catalogue's real size (metres, z up), name the parts of 2048 surface points
and turn them into soft affordance labels (:mod:`affviz.demo.labels`), decimate the mesh for display, and write
it all in the native affviz format, with LASO-style questions, PIADv2-style knowledge texts
(:mod:`affviz.demo.knowledge`), interaction images (when ``affviz.demo.render`` is there), instance splits and
``ATTRIBUTION.md``.

Each interaction image gets its depth and camera beside it (``<image>.depth.npz``, :mod:`affviz.models.lifting`);
``--add-depth DEMO`` writes only those for an already built demo, from its own files (see :func:`add_depth`).

Deterministic: every random draw is seeded by the sample id, everything is written in a fixed order, and no file
holds a timestamp (zip members are dated 1980-01-01), so two builds from the same package are byte-identical.
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import importlib.util
import io
import json
import re
import shutil
import sys
import time
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from affviz.core.affordances import CANONICAL
from affviz.core.surface import sample_surface
from affviz.core.errors import AffvizError, FormatError
from affviz.formats.ply import ply_bytes
from affviz.demo import labels as lab
from affviz.demo.knowledge import write_knowledge_csv
from affviz.demo.questions import NUM_QUESTIONS, questions
from affviz.demo.sh3d import (CATALOGUE_HOLDERS, LICENCE_URLS, PACKAGE_URL, CatalogueFiles, CatalogueModel,
                              ObjModel, find_catalogues, read_catalogue, read_obj, recentre, to_metres_z_up)
from affviz.demo.specs import SELECTION, ModelSpec

NUM_POINTS = 2048
MAX_TRIANGLES = 8000          # meshes kept for display are decimated to at most this
VIEWS_PER_IMAGE_SET = 3       # interaction images per (instance, affordance)
IMAGE_SIZE = 224
JPEG_QUALITY = 85
BUILDER = "affviz build-demo"
ZIP_DATE = (1980, 1, 1, 0, 0, 0)


# --- deterministic writers ----------------------------------------------------------------------------------
def _seed(*parts: str) -> int:
    return int.from_bytes(hashlib.sha256("/".join(parts).encode("utf-8")).digest()[:8], "little")


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """A compressed ``.npz`` like ``np.savez_compressed``, but with fixed member dates (numpy stamps the time)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            z.writestr(info, _npy_bytes(arr))


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """A binary little-endian PLY triangle mesh (float32 vertices, int32 indices)."""
    path.write_bytes(ply_bytes(vertices, faces=faces, comment="affviz demo mesh, metres, z up"))


def decimate(vertices: np.ndarray, faces: np.ndarray, max_triangles: int = MAX_TRIANGLES
             ) -> tuple[np.ndarray, np.ndarray]:
    """The mesh with at most ``max_triangles`` triangles (open3d quadric decimation), unchanged if smaller."""
    if len(faces) <= max_triangles:
        return vertices, faces
    import open3d as o3d  # lazily: only the builder needs it

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(faces, np.int32)))
    mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=max_triangles)
    mesh.remove_degenerate_triangles()
    mesh.remove_unreferenced_vertices()
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles, dtype=np.int64)


# --- one object ---------------------------------------------------------------------------------------------
@dataclass
class DemoObject:
    """What is stored for one sample: points (N, 3) and display mesh in metres (z up), soft labels per affordance."""

    spec: ModelSpec
    row: CatalogueModel
    points: np.ndarray
    labels: dict[str, np.ndarray]
    vertices: np.ndarray
    faces: np.ndarray
    triangles_source: int
    part_share: dict[str, float]
    seeded_nearest: list[str]       # affordances whose part was too small and got its nearest points as seeds


def _rotation_z(degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def _pose(spec: ModelSpec, parts: lab.PartModel) -> np.ndarray:
    """The rotation that puts the object in its class's canonical pose (applied after labelling)."""
    rot = np.eye(3)
    if spec.align_principal:
        if parts.knife is None:
            raise ValueError(f"{spec.id}: align_principal needs the knife features (set knife_handle)")
        # Lying flat: blade plane horizontal, tip towards -y (front), cutting edge towards +x.
        x_axis, y_axis = parts.knife.across, -parts.knife.along
        rot = np.stack([x_axis, y_axis, np.cross(x_axis, y_axis)])
    return _rotation_z(spec.yaw) @ rot


def load_model(files: CatalogueFiles, row: CatalogueModel, spec: ModelSpec) -> ObjModel:
    """The spec's triangles of a catalogue model, in metres, z up, centred, zero-area triangles dropped."""
    obj = read_obj(files.read(row.model), name=f"{files.path}:{row.model}")
    obj.vertices = to_metres_z_up(obj.vertices, row, uniform=spec.uniform_scale)
    keep = np.ones(len(obj.faces), bool)
    if spec.keep:
        rx = re.compile(spec.keep, re.IGNORECASE)
        keep &= np.array([rx.search(k) is not None for k in obj.keys])
    if spec.drop:
        rx = re.compile(spec.drop, re.IGNORECASE)
        keep &= np.array([rx.search(k) is None for k in obj.keys])
    if not keep.any():
        raise FormatError(f"{spec.id}: no triangle of {row.model} is kept by keep={spec.keep!r} drop={spec.drop!r}",
                          file=files.path, fix="fix the spec's keep/drop patterns in affviz/demo/specs.py")
    obj = obj.select(keep)
    _, area = lab.triangle_normals(obj.vertices, obj.faces)
    obj = obj.select(area > 0)
    obj.vertices = recentre(obj.vertices)
    return obj


def build_object(files: CatalogueFiles, row: CatalogueModel, spec: ModelSpec, *, num_points: int = NUM_POINTS
                 ) -> DemoObject:
    """Points, soft labels and display mesh of one spec."""
    obj = load_model(files, row, spec)
    parts = lab.PartModel(obj.vertices, obj.faces, obj.keys, spec.parts, spec.default,
                          knife_handle=spec.knife_handle)
    points, face_index = sample_surface(obj.vertices, obj.faces, num_points, seed=_seed(spec.id))
    point_parts = parts.parts(points, face_index)
    seeds, nearest = {}, []
    for aff, names in spec.affordances.items():
        s = lab.seed_points(point_parts, names, parts, points)
        if s.any() and np.isin(point_parts, list(names)).sum() < s.sum():
            nearest.append(aff)
        seeds[aff] = s
    labels = lab.soft_labels(seeds, lab.propagation_operator(points, parts.normals[face_index]))
    # Canonical pose, then centre again (x, y) with the floor at z = 0; the same motion for points and mesh.
    rot = _pose(spec, parts)
    vertices, points = obj.vertices @ rot.T, points @ rot.T
    lo, hi = vertices.min(0), vertices.max(0)
    shift = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    vertices, points = vertices - shift, points - shift
    v_show, f_show = decimate(vertices, obj.faces)
    part_names, counts = np.unique(point_parts.astype(str), return_counts=True)
    return DemoObject(spec, row, points.astype(np.float32), labels, v_show, f_show, len(obj.faces),
                      {str(n): round(int(c) / len(points), 4) for n, c in zip(part_names, counts)}, nearest)


# --- the dataset --------------------------------------------------------------------------------------------
def assign_splits(specs: Sequence[ModelSpec]) -> dict[str, str]:
    """Instance splits, per class: 1 test instance of 2 or 3, 2 of 4 (half of more); the rest train.

    Instances marked ``test`` in the selection go first; the others are taken from the end in id order.
    A class with one instance is train only.
    """
    by_class: dict[str, list[ModelSpec]] = {}
    for s in specs:
        by_class.setdefault(s.cls, []).append(s)
    split = {}
    for members in by_class.values():
        n = len(members)
        n_test = 0 if n < 2 else 1 if n <= 3 else n // 2
        order = sorted(members, key=lambda s: (not s.test, [-ord(c) for c in s.id]))
        test = {s.id for s in order[:n_test]}
        for s in members:
            split[s.id] = "test" if s.id in test else "train"
    return split


def _open_catalogues(source: Path, specs: Sequence[ModelSpec]
                     ) -> tuple[dict[str, CatalogueFiles], dict[tuple[str, str], CatalogueModel]]:
    paths = find_catalogues(source)
    if not paths:
        raise FormatError("no Sweet Home 3D catalogue (.sh3f) below this folder", file=source,
                          fix="extract the package first: apt-get download sweethome3d-furniture && "
                              "dpkg-deb -x sweethome3d-furniture_*.deb SRC/ (see docs/demo.md)")
    wanted = {s.catalogue for s in specs}
    files = {}
    rows: dict[tuple[str, str], CatalogueModel] = {}
    for path in paths:
        cat = CatalogueFiles(path)
        if cat.name not in wanted:
            cat.close()
            continue
        files[cat.name] = cat
        for row in read_catalogue(cat):
            rows.setdefault((row.catalogue, row.stem), row)  # the first row of a model folder
    missing = [f"{s.catalogue}/{s.stem}" for s in specs if (s.catalogue, s.stem) not in rows]
    if missing:
        for cat in files.values():
            cat.close()
        raise FormatError(f"{len(missing)} model(s) of the selection are not in the catalogues found "
                          f"({', '.join(sorted(files)) or 'none'}): {', '.join(missing[:8])}"
                          + (" ..." if len(missing) > 8 else ""), file=source,
                          fix="point --source at the folder where sweethome3d-furniture was extracted")
    return files, rows


def _progress(items: Iterable, *, enabled: bool, desc: str, total: int | None = None) -> Iterable:
    if not enabled:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=desc, total=total, unit="item", file=sys.stderr, leave=False)


def _renderer():
    """``affviz.demo.render.render_interaction`` if that module exists (written separately), else None."""
    if importlib.util.find_spec("affviz.demo.render") is None:
        return None
    from affviz.demo.render import render_interaction

    return render_interaction


def _image_seed(instance: str, affordance: str, view: int) -> int:
    return _seed(instance, affordance, str(view)) % (2 ** 31)


def _jpeg_bytes(image) -> bytes:
    buf = io.BytesIO()
    image.convert("RGB").save(buf, format="JPEG", quality=JPEG_QUALITY, optimize=False, progressive=False,
                              subsampling=2)
    return buf.getvalue()


def _depth_bytes(depth: dict) -> bytes:
    """The ``<image>.depth.npz`` of a render's depth (:mod:`affviz.models.lifting`)."""
    from affviz.models.lifting import DepthMap, depth_file_bytes

    return depth_file_bytes(DepthMap(depth["depth"], depth["K"], depth["cam_to_world"]))


def _takes_depth(render) -> bool:
    import inspect

    try:
        return "with_depth" in inspect.signature(render).parameters
    except (TypeError, ValueError):
        return False


def _write_images(out: Path, objects: list[DemoObject], render, *, enabled: bool) -> list[dict]:
    """~3 views per (instance, labelled affordance); listed with their instance so tasks can pick another one.
    With a renderer that gives depth, each image's depth and camera go beside it (``<image>.depth.npz``)."""
    jobs = [(o, aff, view) for o in objects for aff in o.labels for view in range(VIEWS_PER_IMAGE_SET)]
    entries = []
    (out / "images").mkdir()
    depth_too = _takes_depth(render)
    for o, aff, view in _progress(jobs, enabled=enabled, desc="interaction images"):
        contact = o.points[o.labels[aff] >= 0.5].astype(np.float64)
        vertices = o.vertices.astype(np.float32).astype(np.float64)  # as stored in meshes/<id>.ply
        extra = {"with_depth": True} if depth_too else {}
        image, subject_box, object_box, *depth = render(vertices, np.asarray(o.faces, np.int64),
                                                        contact, aff, view=view, size=IMAGE_SIZE,
                                                        seed=_image_seed(o.spec.id, aff, view), **extra)
        rel = f"images/{o.spec.id}_{aff}_{view}.jpg"
        (out / rel).write_bytes(_jpeg_bytes(image))
        if depth:
            (out / f"{rel}.depth.npz").write_bytes(_depth_bytes(depth[0]))
        entries.append({"path": rel, "class": o.spec.cls, "affordance": aff, "instance": o.spec.id, "view": view,
                        "subject_box": [round(float(x), 1) for x in subject_box],
                        "object_box": [round(float(x), 1) for x in object_box]})
    return entries


def _attribution(objects: list[DemoObject]) -> str:
    groups = [("CC-BY-3.0", "Creative Commons Attribution 3.0 Unported"),
              ("CC-BY-3.0-US", "Creative Commons Attribution 3.0 United States"),
              ("CC0-1.0", "CC0 1.0 Universal (public domain; no attribution required, credited anyway)")]
    lines = [
        "# Attribution",
        "",
        ("The objects of this demo dataset are 3D models of the Sweet Home 3D furniture libraries as packaged by "
         "Debian (`sweethome3d-furniture`), converted to OBJ by Emmanuel Puybaret (eTeks), "
         f"<{PACKAGE_URL}>."),
        "",
        ("Changes made for affviz: parts of some models extracted, rescaled to the catalogue's real size (metres, "
         "z up), meshes decimated to at most 8000 triangles, 2048 surface points sampled, affordance labels derived "
         "from the part names. The labels, questions and images are affviz's own."),
        "",
    ]
    for licence, title in groups:
        members = [o for o in objects if o.row.licence == licence]
        if not members:
            continue
        lines += [f"## {title}", "", f"Licence: <{LICENCE_URLS[licence]}>", ""]
        for o in members:
            r = o.row
            work = f'"{r.title}" ({r.name})' if r.title and r.title != r.name else f'"{r.name}"'
            source = r.url or f"Sweet Home 3D furniture library {r.catalogue}, {PACKAGE_URL}"
            holder = CATALOGUE_HOLDERS.get(r.catalogue)
            by = f"{r.author} (copyright {holder})" if holder else r.author
            lines.append(f"- `{o.spec.id}`: {work} by {by}. Source: {source}. "
                         f"File: `{r.catalogue}.sh3f/{r.model}`. Licence: {licence}.")
        lines.append("")
    return "\n".join(lines)


def _sample_meta(o: DemoObject) -> dict:
    r, s = o.row, o.spec
    size = (o.vertices.max(0) - o.vertices.min(0)).astype(float)
    meta: dict[str, object] = {
            "name": r.name, "source": f"{r.catalogue}.sh3f/{r.model}", "licence": r.licence, "author": r.author,
            "title": r.title, "url": r.url, "up": "z", "units": "m", "size_m": [round(float(x), 4) for x in size],
            "triangles": o.triangles_source, "triangles_shown": int(len(o.faces)), "parts": o.part_share,
            "affordance_parts": {a: list(p) for a, p in s.affordances.items() if a in o.labels},
            "part_rules": [[p.part, p.names, p.where] for p in s.parts] + [[s.default, None, None]]}
    if s.keep or s.drop:
        meta["triangles_kept"] = {"keep": s.keep, "drop": s.drop}
    if o.seeded_nearest:
        meta["small_parts_seeded_by_nearest_points"] = o.seeded_nearest
    if s.notes:
        meta["notes"] = s.notes
    return {k: v for k, v in meta.items() if v is not None}


def _package_version(source: Path) -> str | None:
    """The Debian package version, from ``changelog.Debian.gz`` when the package was extracted with dpkg-deb."""
    import gzip

    for path in sorted(source.rglob("changelog.Debian.gz")):
        try:
            first = gzip.decompress(path.read_bytes()).decode("utf-8", "replace").splitlines()[0]
        except (OSError, IndexError):
            continue
        m = re.match(r"sweethome3d-furniture \(([^)]+)\)", first)
        if m:
            return m.group(1)
    return None


def _is_previous_build(out: Path) -> bool:
    try:
        manifest = json.loads((out / "affviz.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(manifest, dict) and (manifest.get("meta") or {}).get("builder") == BUILDER


def build_demo(source: Path, out: Path, *, progress: bool = True, selection: Sequence[ModelSpec] | None = None,
               images: bool | None = None) -> dict:
    """Build the demo dataset from an extracted ``sweethome3d-furniture`` package into ``out``; return a summary.

    ``source``: a folder with the package's ``.sh3f`` catalogues anywhere below it (``dpkg-deb -x`` output) or
    unzipped catalogue folders. ``out`` must be empty, missing, or an earlier build (it is replaced whole; the
    new dataset is written next to it first). ``selection``: the models (default: :data:`specs.SELECTION`).
    ``images``: render interaction images, and the 2D set ``out/2d`` (:mod:`affviz.demo.build2d`) with the same
    renderer (default: when ``affviz.demo.render`` exists).
    The summary: counts, bytes on disk, seconds, and whether images were made.
    """
    start = time.perf_counter()
    source, out = Path(source), Path(out)
    specs = list(SELECTION if selection is None else selection)
    ids = [s.id for s in specs]
    if len(set(ids)) != len(ids):
        raise ValueError("the selection has duplicate ids")
    if out.exists() and any(out.iterdir()) and not _is_previous_build(out):
        raise FormatError("the output folder is not empty and is not an earlier demo build; not replacing it",
                          file=out, fix="choose an empty or new folder")
    render = _renderer() if images is not False else None
    if images and render is None:
        raise FormatError("interaction images were asked for, but affviz.demo.render is not there", file=out)

    files, rows = _open_catalogues(source, specs)
    stage = out.parent / f".{out.name}.building"
    if stage.exists():
        shutil.rmtree(stage)
    for sub in ("points", "labels", "meshes"):
        (stage / sub).mkdir(parents=True)
    try:
        objects = []
        for spec in _progress(specs, enabled=progress, desc="demo objects"):
            o = build_object(files[spec.catalogue], rows[(spec.catalogue, spec.stem)], spec)
            order = [a for a in CANONICAL if a in o.labels] + sorted(a for a in o.labels if a not in CANONICAL)
            o.labels = {a: o.labels[a] for a in order}
            np.save(stage / "points" / f"{spec.id}.npy", o.points, allow_pickle=False)
            write_npz(stage / "labels" / f"{spec.id}.npz", o.labels)
            write_ply(stage / "meshes" / f"{spec.id}.ply", o.vertices, o.faces)
            objects.append(o)
    finally:
        for cat in files.values():
            cat.close()

    splits = assign_splits(specs)
    present = {a for o in objects for a in o.labels}
    vocabulary = [a for a in CANONICAL if a in present] + sorted(present - set(CANONICAL))
    class_order = list(dict.fromkeys(o.spec.cls for o in objects))
    pairs = sorted({(o.spec.cls, a) for o in objects for a in o.labels},
                   key=lambda p: (class_order.index(p[0]), vocabulary.index(p[1])))
    with (stage / "questions.csv").open("w", encoding="utf-8", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["Object", "Affordance", *(f"Question{i}" for i in range(NUM_QUESTIONS))])
        for cls, aff in pairs:
            w.writerow([cls, aff, *questions(cls, aff)])
    write_knowledge_csv(stage / "knowledge.csv", pairs)   # the image models' hk/ok texts, per pair

    image_entries: list[dict] = []
    if render is not None:
        image_entries = _write_images(stage, objects, render, enabled=progress)
    (stage / "ATTRIBUTION.md").write_text(_attribution(objects), encoding="utf-8")

    meta = {"builder": BUILDER, "source": "Debian package sweethome3d-furniture (Sweet Home 3D furniture libraries)",
            "source_version": _package_version(source), "up": "z", "front": "-y", "units": "m",
            "num_points": NUM_POINTS, "max_triangles": MAX_TRIANGLES,
            "labels": "soft scores in [0, 1]: points on the affordance's parts (from the OBJ object/material names "
                      "or documented geometric rules) propagated over a 12-nearest-neighbour graph of the 2048 "
                      "points as 3D AffordanceNet does; see docs/demo.md",
            "attribution": "ATTRIBUTION.md"}
    manifest = {
        "format": "affviz", "version": 1, "name": "affviz demo: Sweet Home 3D furniture",
        "meta": {k: v for k, v in meta.items() if v is not None},
        "affordances": vocabulary,
        "samples": [{"id": o.spec.id, "class": o.spec.cls, "split": splits[o.spec.id],
                     "points": f"points/{o.spec.id}.npy", "mesh": f"meshes/{o.spec.id}.ply",
                     "labels": f"labels/{o.spec.id}.npz", "meta": _sample_meta(o)} for o in objects],
        "questions": "questions.csv",
        "knowledge": "knowledge.csv",
        "images": image_entries,
    }
    (stage / "affviz.json").write_text(json.dumps(manifest, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")

    if out.exists():
        shutil.rmtree(out)
    stage.rename(out)
    pictures = 0
    if render is not None:   # the 2D set is drawn from these objects by the same renderer: rebuilt with them
        from affviz.demo.build2d import build_2d

        pictures = int(build_2d(out, out / "2d", progress=progress).get("images", 0))
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {
        "out": str(out), "samples": len(objects), "classes": len({o.spec.cls for o in objects}),
        "affordances": len(vocabulary), "pairs": len(pairs), "questions": len(pairs) * NUM_QUESTIONS,
        "splits": {sp: sum(1 for v in splits.values() if v == sp) for sp in ("train", "test")},
        "images": len(image_entries), "images_2d": pictures,
        "images_skipped": None if render is not None else (
            "affviz.demo.render is not there yet" if images is None else "images=False"),
        "bytes": size, "seconds": round(time.perf_counter() - start, 1),
    }


def add_depth(demo: Path, *, progress: bool = True) -> dict:
    """Write ``<image>.depth.npz`` (depth + camera, :mod:`affviz.models.lifting`) beside every interaction image of
    an already built demo, re-rendering each image from the demo's own files (meshes, points, labels: the same
    inputs the build used; the asset package is not needed). Each re-render must give the stored JPEG byte for
    byte, else the depth would not be the picture's and a :class:`FormatError` names the image (nothing of it is
    written). Existing depth files are replaced (atomically). Returns counts, bytes and seconds."""
    from affviz.demo.build2d import load_sample   # (build2d imports this module)
    from affviz.models.lifting import depth_path
    from affviz.store.atomic import write_bytes

    start = time.perf_counter()
    demo = Path(demo)
    render = _renderer()
    if render is None or not _takes_depth(render):
        raise FormatError("adding depth needs the renderer affviz.demo.render, which is not there", file=demo)
    try:
        manifest = json.loads((demo / "affviz.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise FormatError(f"not a built demo: affviz.json cannot be read ({exc})", file=demo / "affviz.json",
                          fix="give the folder written by affviz build-demo, e.g. static/demo") from exc
    samples = {s["id"]: s for s in manifest.get("samples", [])}
    entries = manifest.get("images") or []
    if not entries:
        raise FormatError("this demo has no interaction images to add depth to", file=demo / "affviz.json",
                          fix="build it with images first (affviz build-demo --source SRC --out DEMO)")
    cache: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, dict]] = {}
    written = size = 0
    for e in _progress(entries, enabled=progress, desc="depth"):
        s = samples.get(e["instance"])
        if s is None:
            raise FormatError(f"image {e['path']} names instance {e['instance']!r}, which is not a sample",
                              file=demo / "affviz.json")
        if e["instance"] not in cache:
            m = load_sample(demo, s, e["instance"])
            cache[e["instance"]] = (m.vertices, m.faces, m.points, m.labels)
        vertices, faces, points, labels = cache[e["instance"]]
        aff, view = e["affordance"], int(e["view"])
        contact = points[labels[aff] >= 0.5].astype(np.float64)
        image, _, _, depth = render(vertices, faces, contact, aff, view=view, size=IMAGE_SIZE,
                                    seed=_image_seed(e["instance"], aff, view), with_depth=True)
        if _jpeg_bytes(image) != (demo / e["path"]).read_bytes():
            raise FormatError(f"re-rendering {e['path']} does not give the stored picture, so its depth would not "
                              "match it", file=demo / e["path"],
                              fix="rebuild the whole demo (affviz build-demo --source SRC --out DEMO)")
        data = _depth_bytes(depth)
        write_bytes(depth_path(demo / e["path"]), data)
        written += 1
        size += len(data)
    return {"demo": str(demo), "depth_files": written, "bytes": size,
            "seconds": round(time.perf_counter() - start, 1)}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="affviz build-demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--source", type=Path,
                   help="where sweethome3d-furniture was extracted (dpkg-deb -x sweethome3d-furniture_*.deb SRC/)")
    p.add_argument("--out", type=Path, help="the dataset folder to (re)build, e.g. static/demo")
    p.add_argument("--no-images", action="store_true", help="skip the interaction images")
    p.add_argument("--add-depth", type=Path, metavar="DEMO_FOLDER",
                   help="only write <image>.depth.npz beside every image of this built demo (no --source needed)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    if args.add_depth is None and (args.source is None or args.out is None):
        p.error("--source and --out are required (or --add-depth DEMO_FOLDER)")
    try:
        if args.add_depth is not None:
            summary = add_depth(args.add_depth, progress=not args.quiet)
        else:
            summary = build_demo(args.source, args.out, progress=not args.quiet,
                                 images=False if args.no_images else None)
    except AffvizError as exc:
        print(f"affviz build-demo: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
