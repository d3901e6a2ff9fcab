"""``python -m affviz.demo.build2d``: the demo's 2D set, ``static/demo/2d``, rendered from the bundled 3D demo.

::

    python -m affviz.demo.build2d --demo static/demo --out static/demo/2d

For every (object, labelled affordance) of the 3D demo, :data:`VIEWS` pictures of the object alone, staged and
seen as its interaction images are (:func:`affviz.demo.render.render_object`: the same renderer, viewpoint, pose,
seed and look, without the hand or person and its props), in the UMD layout (docs/formats.md, docs/demo.md)::

    <category>/<instance>/<instance>_<frame>_rgb.jpg      224 x 224, JPEG quality 90
    <category>/<instance>/<instance>_<frame>_label.mat    gt_label (uint8 class map) + affviz_<aff> float32
    classes.txt                                           the class numbers of gt_label
    instructions.csv                                      image,instruction,affordance,split
    instances.csv                                         instance,sample,class,split: the 3D sample of each

``<instance>`` is UMD's ``<class>_<NN>`` (``mug_01``: the class's instances numbered in the 3D manifest's order).

The masks come from the 3D labels: each 2x anti-aliasing sample that shows the object takes the label of the
labelled 3D point nearest to its surface point (distance along the face normal counted 3x, so the two sides of a
thin wall do not mix); an output pixel is object when at least 2 of its 4 samples are, and its value is their
mean (stored in steps of 1/25, values below 0.08 as 0).
Splits are the 3D samples': a test object's pictures are test. Deterministic and single-threaded; reads only
``static/demo`` (meshes, points, labels, manifest).
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from affviz.core.errors import AffvizError, FormatError
from affviz.demo.build import IMAGE_SIZE, _progress, _seed
from affviz.demo.questions import NOUNS

VIEWS = 2                 # pictures per (object, affordance): the first views of its interaction images
JPEG_QUALITY = 90
NORMAL_WEIGHT = 8.0       # extra weight of the squared distance along the normal (thin walls)
NEAREST = 16              # labelled points considered per sample
LEVELS = 25               # soft values are stored in steps of 1/25 and below FLOOR as 0: the .mat files compress
FLOOR = 0.08              # 6x better than with the labels' full float32 noise (the set stays well under 10 MB)
MIN_PIXELS = 30           # an affordance gets an instruction on a picture where it covers at least this many pixels
# UMD's own numbering of gt_label (canonical names); the demo's other affordances follow from 8.
UMD_CLASSES = ("grasp", "cut", "scoop", "contain", "pound", "support", "wrap_grasp")
UMD_SPELLING = {"wrap_grasp": "wrap-grasp"}
CATEGORIES = {
    "kitchen": ("mug", "cup", "bowl", "bottle", "kettle", "knife", "microwave"),
    "furniture": ("chair", "storagefurniture"),
    "fixtures": ("door", "faucet"),
    "household": ("bag", "hat", "trashcan", "vase"),
    "electronics": ("display", "laptop"),
}
# The instruction templates, IAG-Net style ("Use the knife to cut", "Grasp the mug"); {n}: the object's noun.
INSTRUCTIONS = {
    "grasp": ("Grasp the {n}", "Hold the {n}"),
    "wrap_grasp": ("Wrap your hand around the {n}", "Hold the {n} in your palm"),
    "cut": ("Use the {n} to cut", "Cut with the {n}"),
    "stab": ("Use the {n} to stab", "Pierce with the {n}"),
    "contain": ("Fill the {n}", "Put something in the {n}"),
    "pour": ("Pour from the {n}", "Use the {n} to pour"),
    "open": ("Open the {n}", "Get the {n} open"),
    "sit": ("Sit on the {n}", "Take a seat on the {n}"),
    "support": ("Lean on the {n}", "Rest on the {n}"),
    "lift": ("Lift the {n}", "Pick up the {n}"),
    "move": ("Move the {n}", "Push the {n} aside"),
    "display": ("Watch the {n}", "Look at the {n}"),
    "push": ("Push the {n}", "Push the {n} open"),
    "pull": ("Pull the {n}", "Pull the {n} open"),
    "wear": ("Wear the {n}", "Put on the {n}"),
    "press": ("Press the button on the {n}", "Use the {n}'s controls"),
    "listen": ("Listen with the {n}", "Put the {n} on your ears"),
}
MAT_HEADER = b"MATLAB 5.0 MAT-file, written by affviz.demo.build2d"


@dataclass
class DemoMesh:
    """One 3D demo sample as the 2D set needs it."""

    id: str
    cls: str
    instance: str            # the UMD-style folder name, <class>_<NN>
    split: str
    vertices: np.ndarray     # float64, as stored in meshes/<id>.ply
    faces: np.ndarray
    points: np.ndarray       # (N, 3) labelled points
    labels: dict[str, np.ndarray]


def category(cls: str) -> str:
    for name, members in CATEGORIES.items():
        if cls in members:
            return name
    return "other"


def class_table(vocabulary: Sequence[str]) -> list[str]:
    """Canonical affordance names by gt_label number (index 0 is the background): UMD's seven, then the others."""
    return ["background", *UMD_CLASSES, *(a for a in vocabulary if a not in UMD_CLASSES)]


def frames(sample: DemoMesh) -> list[tuple[int, str, int]]:
    """(frame number, staged affordance, view) of a sample's pictures, in frame order."""
    jobs = [(aff, view) for aff in sample.labels for view in range(VIEWS)]
    return [(i + 1, aff, view) for i, (aff, view) in enumerate(jobs)]


def image_id(sample: DemoMesh, frame: int) -> str:
    """The 2D sample id: ``<category>/<instance>/<instance>_<frame>`` (UMD's 8-digit frame numbers)."""
    return f"{category(sample.cls)}/{sample.instance}/{sample.instance}_{frame:08d}"


def instance_names(manifest: dict) -> dict[str, str]:
    """3D sample id -> ``<class>_<NN>``, numbered per class in manifest order (the same for a partial build)."""
    count: dict[str, int] = {}
    names = {}
    for e in manifest["samples"]:
        count[e["class"]] = count.get(e["class"], 0) + 1
        names[e["id"]] = f"{e['class']}_{count[e['class']]:02d}"
    return names


def read_manifest(demo: Path) -> dict:
    try:
        return json.loads((demo / "affviz.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise FormatError(f"not the 3D demo dataset: {exc}", file=demo / "affviz.json",
                          fix="point --demo at static/demo (affviz build-demo builds it)") from exc


def load_sample(demo: Path, entry: dict, instance: str) -> DemoMesh:
    """A manifest entry's mesh (trimesh, unprocessed: the stored vertex order), points and labels."""
    import trimesh  # lazily, as the native format does

    mesh = trimesh.load(demo / entry["mesh"], file_type="ply", process=False)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise FormatError("not a triangle mesh", file=demo / entry["mesh"],
                          fix="rebuild the 3D demo: affviz build-demo (docs/demo.md)")
    with np.load(demo / entry["labels"]) as z:
        labels = {k: z[k] for k in z.files}
    return DemoMesh(entry["id"], entry["class"], instance, entry["split"], np.asarray(mesh.vertices, np.float64),
                    np.asarray(mesh.faces, np.int64), np.load(demo / entry["points"]).astype(np.float64), labels)


def soft_masks(sample: DemoMesh, corners: np.ndarray, bary: np.ndarray) -> dict[str, np.ndarray]:
    """Per affordance, the (H, W) float32 mask of a picture from its 2x samples (see the module doc)."""
    from scipy.spatial import cKDTree

    on = corners[..., 0] >= 0
    c, b = corners[on], bary[on].astype(np.float64)
    tri = sample.vertices[c]                                    # (n, 3 corners, xyz)
    hit = np.einsum("nk,nkj->nj", b, tri)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    k = min(NEAREST, len(sample.points))
    _, idx = cKDTree(sample.points).query(hit, k=k)
    idx = idx.reshape(len(hit), k)
    d = sample.points[idx] - hit[:, None, :]
    along = np.einsum("nkj,nj->nk", d, normal)
    best = idx[np.arange(len(hit)), np.argmin((d * d).sum(-1) + NORMAL_WEIGHT * along * along, axis=1)]
    S2 = on.shape[0]
    S = S2 // 2
    count = on.reshape(S, 2, S, 2).sum((1, 3))
    seen = count >= 2
    out = {}
    for aff, values in sample.labels.items():
        grid = np.zeros(on.shape, np.float64)
        grid[on] = values[best]
        total = grid.reshape(S, 2, S, 2).sum((1, 3))
        value = np.round(np.where(seen, total / np.maximum(count, 1), 0.0) * LEVELS) / LEVELS
        out[aff] = np.where(value < FLOOR, 0.0, value).astype(np.float32)
    return out


def gt_label(masks: dict[str, np.ndarray], classes: Sequence[str]) -> np.ndarray:
    """UMD's class map: the affordance with the highest value >= 0.5 (ties: the lower class number), else 0."""
    shape = next(iter(masks.values())).shape
    stack = np.zeros((len(classes),) + shape, np.float32)
    for aff, m in masks.items():
        stack[classes.index(aff)] = np.where(m >= 0.5, m, 0)
    return np.argmax(stack, axis=0).astype(np.uint8)


def mat_bytes(variables: dict[str, np.ndarray]) -> bytes:
    """A compressed MATLAB 5 file; scipy stamps the time into the 116-byte header text, so it is replaced."""
    from scipy.io import savemat

    buf = io.BytesIO()
    savemat(buf, variables, do_compression=True, oned_as="column")
    data = bytearray(buf.getvalue())
    data[:116] = MAT_HEADER.ljust(116, b" ")
    return bytes(data)


def jpeg_bytes(image: Image.Image) -> bytes:
    buf = io.BytesIO()
    image.save(buf, format="JPEG", quality=JPEG_QUALITY, optimize=False, progressive=False, subsampling=2)
    return buf.getvalue()


def render_frame(sample: DemoMesh, affordance: str, view: int, classes: Sequence[str]
                 ) -> tuple[bytes, bytes, dict[str, np.ndarray]]:
    """One picture: (JPEG bytes, .mat bytes, the soft masks). The seed is the interaction image's."""
    from affviz.demo.render import render_object

    contact = sample.points[sample.labels[affordance] >= 0.5]
    r = render_object(sample.vertices, sample.faces, contact, affordance, view=view, size=IMAGE_SIZE,
                      seed=_seed(sample.id, affordance, str(view)) % (2 ** 31))
    masks = soft_masks(sample, r["sample_corners"], r["sample_bary"])
    variables: dict[str, np.ndarray] = {"gt_label": gt_label(masks, classes)}
    variables.update({f"affviz_{aff}": m for aff, m in masks.items()})
    return jpeg_bytes(r["image"]), mat_bytes(variables), masks


def instruction(sample: DemoMesh, affordance: str, image: str) -> str:
    templates = INSTRUCTIONS.get(affordance, ("Use the {n} to " + affordance.replace("_", " "),))
    return templates[_seed(image, affordance) % len(templates)].format(n=NOUNS.get(sample.cls, (sample.cls,))[0])


def _is_previous_build(out: Path) -> bool:
    try:
        return (out / "classes.txt").read_text(encoding="utf-8").startswith("0 background\n") and \
            (out / "instructions.csv").is_file()
    except OSError:
        return False


def build_2d(demo: Path, out: Path, *, progress: bool = True, ids: Sequence[str] | None = None) -> dict:
    """Write the 2D set of the 3D demo ``demo`` into ``out`` (new, empty, or an earlier 2D build, replaced whole);
    ``ids``: only these samples (default all). Returns a summary: counts, bytes, seconds."""
    start = time.perf_counter()
    demo, out = Path(demo), Path(out)
    manifest = read_manifest(demo)
    if out.exists() and any(out.iterdir()) and not _is_previous_build(out):
        raise FormatError("the output folder is not empty and is not an earlier 2D demo build; not replacing it",
                          file=out, fix="choose an empty or new folder")
    entries = [e for e in manifest["samples"] if ids is None or e["id"] in ids]
    classes = class_table(manifest["affordances"])
    stage = out.parent / f".{out.name}.building"
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    names = instance_names(manifest)
    samples = [load_sample(demo, e, names[e["id"]]) for e in entries]
    jobs = [(s, f, aff, view) for s in samples for f, aff, view in frames(s)]
    rows = []
    for s, frame, aff, view in _progress(jobs, enabled=progress, desc="2D demo images", total=len(jobs)):
        jpg, mat, masks = render_frame(s, aff, view, classes)
        iid = image_id(s, frame)
        (stage / iid).parent.mkdir(parents=True, exist_ok=True)
        (stage / f"{iid}_rgb.jpg").write_bytes(jpg)
        (stage / f"{iid}_label.mat").write_bytes(mat)
        # the staged affordance first, then the others the picture shows
        for a in [aff] + [a for a in s.labels if a != aff]:
            if int((masks[a] >= 0.5).sum()) >= MIN_PIXELS:
                rows.append((iid, instruction(s, a, iid), UMD_SPELLING.get(a, a), s.split))
    with (stage / "instructions.csv").open("w", encoding="utf-8", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["image", "instruction", "affordance", "split"])
        w.writerows(rows)
    with (stage / "instances.csv").open("w", encoding="utf-8", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["instance", "sample", "class", "split"])
        w.writerows((f"{category(s.cls)}/{s.instance}", s.id, s.cls, s.split) for s in samples)
    (stage / "classes.txt").write_text("".join(f"{i} {UMD_SPELLING.get(c, c)}\n" for i, c in enumerate(classes)),
                                       encoding="utf-8")
    if out.exists():
        shutil.rmtree(out)
    stage.rename(out)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {"out": str(out), "objects": len(samples), "images": len(jobs), "instructions": len(rows),
            "splits": {sp: sum(1 for r in rows if r[3] == sp) for sp in ("train", "test")},
            "bytes": size, "seconds": round(time.perf_counter() - start, 1)}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m affviz.demo.build2d", description=__doc__.split("\n\n")[0])
    p.add_argument("--demo", type=Path, default=Path("static/demo"), help="the 3D demo dataset (default static/demo)")
    p.add_argument("--out", type=Path, default=None, help="the 2D set to (re)build (default: <demo>/2d)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    try:
        summary = build_2d(args.demo, args.out or args.demo / "2d", progress=not args.quiet)
    except AffvizError as exc:
        print(f"affviz.demo.build2d: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
