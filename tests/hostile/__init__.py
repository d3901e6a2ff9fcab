"""The hostile-input corpus: every bad file affviz has been shown, built in the official layouts at test time.

Each ``Case`` writes one small dataset (through the ``tests/fixtures`` builders, never through affviz) and then breaks
it the way a hostile tester did: corrupt and truncated pickles, ``.npy`` headers that lie, labels outside [0, 1],
broken LabelMe files, images that are not images (or are 400 Mpixel), boxes without area or outside the image,
0- and 1-point clouds, bad prediction folders and models returning nonsense. ``build`` returns a ``Built``: where the
dataset is and what affviz must say about it (``Expect``). ``tests/test_hostile_inputs.py`` runs them all.

``new`` marks the regression cases: those a past affviz got wrong (a traceback, or silence).
"""
from __future__ import annotations

import json
import pickle
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from affviz.core.errors import FormatError
from tests.fixtures import affordancenet as fx_an
from tests.fixtures import laso as fx_laso
from tests.fixtures import native as fx_native
from tests.fixtures import piad as fx_piad
from tests.fixtures import piadv2 as fx_piadv2


@dataclass
class Expect:
    """One thing affviz must report. ``kind``:

    - ``open``: ``open_dataset`` raises this ``error`` (an AffvizError subclass);
    - ``problem``: a ``Problem`` in ``ds.problems`` (and ``affviz info``'s list) once ``affviz info`` has run;
    - ``read``: ``ds.sample(sample)`` raises a FormatError (the lazily read formats);
    - ``skip``: ``affviz eval`` skips ``task`` with a reason;
    - ``model``: opening the model (a prediction folder) raises an AffvizError;
    - ``box``: the image of ``task`` has ``value`` as its ``which`` box (normalised corners, no problem needed).

    ``file`` is the name of the file the message must name; ``entry`` a text the entry must contain (None: the message
    need not name one); ``words`` a text the message must contain.
    """

    kind: str
    file: str = ""
    entry: str | None = None
    words: str = ""
    error: type | None = None
    sample: str | None = None
    task: str | None = None
    which: str | None = None              # ``box``: "subject" or "object" ...
    image: int = 0                        # ... of ``sample``'s image ``image`` (or of ``task``'s image)
    value: Any = None
    max_peak_mb: float | None = None      # ``skip``: evaluating must not allocate more (the file is not read whole)


@dataclass
class Built:
    dataset: Path
    expect: list[Expect]
    model: Any = None                     # for ``skip`` / ``model``: a model object or a prediction folder
    split: str | None = None
    watch: list[Path] = field(default_factory=list)   # folders besides the dataset that must not change


@dataclass
class Case:
    name: str
    group: str                            # the figures row it counts in
    build: Callable[[Path], Built]
    new: bool = True                      # a regression case: a past affviz failed it

    def __repr__(self) -> str:
        return self.name


CASES: list[Case] = []


def case(name: str, group: str, *, new: bool = True):
    def register(fn: Callable[[Path], Built]) -> Callable[[Path], Built]:
        CASES.append(Case(name, group, fn, new))
        return fn
    return register


# --- writing bad files ----------------------------------------------------------------------------------------------
def dump(path: Path, obj: Any) -> None:
    with open(path, "wb") as f:
        pickle.dump(obj, f, protocol=4)


def npy_header(path: Path, shape: tuple[int, ...], dtype: str = "<f4", *, data: bytes = b"",
               sparse: bool = False) -> None:
    """A .npy file whose header states ``shape``: followed by ``data`` only, or (``sparse``) by a hole of exactly the
    stated size, so the file is valid and that large without using the disk."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": dtype, "fortran_order": False, "shape": shape})
        f.write(data)
        if sparse:
            f.truncate(f.tell() + int(np.prod(shape)) * np.dtype(dtype).itemsize)


def _chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def huge_png(path: Path, width: int = 20000, height: int = 20000) -> None:
    """A ~100-byte PNG whose header says ``width`` x ``height`` (400 Mpixel): a decompression bomb's header."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    data = b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(b"\0" * 64)) + \
        _chunk(b"IEND", b"")
    path.write_bytes(data)


def noise_jpeg(path: Path, size: tuple[int, int] = (64, 48), *, seed: int = 0) -> bytes:
    import io

    from PIL import Image

    rng = np.random.default_rng(seed)
    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(buf, format="JPEG")
    path.write_bytes(buf.getvalue())
    return buf.getvalue()


def deep_json(depth: int = 100_000) -> str:
    return "[" * depth + "]" * depth


# --- LASO -----------------------------------------------------------------------------------------------------------
def _laso(tmp: Path) -> tuple[Path, dict]:
    root = tmp / "laso"
    return root, fx_laso.make_laso(root)


@case("laso/corrupt-pickle", "LASO", new=False)
def _(tmp):
    root, _w = _laso(tmp)
    (root / "anno_train.pkl").write_bytes(np.random.default_rng(0).bytes(5000))
    return Built(root, [Expect("open", "anno_train.pkl", words="unpickle", error=FormatError)])


@case("laso/truncated-pickle", "LASO", new=False)
def _(tmp):
    root, _w = _laso(tmp)
    raw = (root / "objects_train.pkl").read_bytes()
    (root / "objects_train.pkl").write_bytes(raw[: len(raw) // 2])
    return Built(root, [Expect("open", "objects_train.pkl", words="truncated", error=FormatError)])


@case("laso/mask-wrong-length", "LASO", new=False)
def _(tmp):
    root, w = _laso(tmp)
    anno = w["anno"]["train"]
    anno[4]["mask"] = anno[4]["mask"][:1024]
    dump(root / "anno_train.pkl", anno)
    return Built(root, [Expect("problem", "anno_train.pkl", "4", "1024 values")])


@case("laso/nan-points", "LASO", new=False)
def _(tmp):
    root, w = _laso(tmp)
    shape_id = w["anno"]["val"][0]["shape_id"]
    w["objects"]["val"][shape_id][17, 1] = np.nan
    dump(root / "objects_val.pkl", w["objects"]["val"])
    return Built(root, [Expect("problem", "objects_val.pkl", shape_id, "NaN")])


@case("laso/missing-question-row", "LASO", new=False)
def _(tmp):
    root, _w = _laso(tmp)
    fx_laso.write_questions(root / "Affordance-Question.csv", skip=(("mug", "pour"),))
    return Built(root, [Expect("problem", "Affordance-Question.csv", "mug, pour", "no question row")])


@case("laso/mask-above-one", "LASO")
def _(tmp):
    root, w = _laso(tmp)
    anno = w["anno"]["test"]
    anno[1]["mask"] = anno[1]["mask"] * 3
    dump(root / "anno_test.pkl", anno)
    return Built(root, [Expect("problem", "anno_test.pkl", "1", "outside [0, 1]")])


@case("laso/mask-negative", "LASO")
def _(tmp):
    root, w = _laso(tmp)
    anno = w["anno"]["val"]
    anno[0]["mask"] = anno[0]["mask"] - 0.5
    dump(root / "anno_val.pkl", anno)
    return Built(root, [Expect("problem", "anno_val.pkl", "0", "outside [0, 1]")])


def _laso_tiny_cloud(tmp: Path, n: int) -> Built:
    root, w = _laso(tmp)
    shape_id = w["anno"]["train"][2]["shape_id"]
    w["objects"]["train"][shape_id] = w["objects"]["train"][shape_id][:n].copy()
    for e in w["anno"]["train"]:
        if e["shape_id"] == shape_id:
            e["mask"] = e["mask"][:n].copy()
    dump(root / "objects_train.pkl", w["objects"]["train"])
    dump(root / "anno_train.pkl", w["anno"]["train"])
    return Built(root, [Expect("problem", "objects_train.pkl", shape_id, f"has {n} point")])


@case("laso/zero-point-cloud", "LASO")
def _(tmp):
    return _laso_tiny_cloud(tmp, 0)


@case("laso/one-point-cloud", "LASO")
def _(tmp):
    return _laso_tiny_cloud(tmp, 1)


# --- 3D AffordanceNet -----------------------------------------------------------------------------------------------
def _an(tmp: Path) -> tuple[Path, dict]:
    root = tmp / "an"
    return root, fx_an.make_affordancenet(root, shapes_per_split={"train": 3, "val": 2, "test": 2}, views=1,
                                          rotations=1, semi=False)


@case("affordancenet/corrupt-pickle", "3D AffordanceNet", new=False)
def _(tmp):
    root, _w = _an(tmp)
    (root / "full_shape_train_data.pkl").write_bytes(np.random.default_rng(1).bytes(4000))
    return Built(root, [Expect("open", "full_shape_train_data.pkl", words="unpickle",
                               error=FormatError)])


@case("affordancenet/truncated-pickle", "3D AffordanceNet", new=False)
def _(tmp):
    root, _w = _an(tmp)
    raw = (root / "partial_val_data.pkl").read_bytes()
    (root / "partial_val_data.pkl").write_bytes(raw[: len(raw) // 3])
    return Built(root, [Expect("open", "partial_val_data.pkl", words="truncated", error=FormatError)])


@case("affordancenet/nan-coordinates", "3D AffordanceNet", new=False)
def _(tmp):
    root, w = _an(tmp)
    w["full"]["val"][1]["full_shape"]["coordinate"][5, 0] = np.inf
    dump(root / "full_shape_val_data.pkl", w["full"]["val"])
    return Built(root, [Expect("problem", "full_shape_val_data.pkl", "1", "NaN or infinite")])


@case("affordancenet/label-wrong-length", "3D AffordanceNet", new=False)
def _(tmp):
    root, w = _an(tmp)
    label = w["full"]["test"][0]["full_shape"]["label"]
    label["cut"] = label["cut"][:100]
    dump(root / "full_shape_test_data.pkl", w["full"]["test"])
    return Built(root, [Expect("problem", "full_shape_test_data.pkl", "0", "100 values")])


@case("affordancenet/label-above-one", "3D AffordanceNet")
def _(tmp):
    root, w = _an(tmp)
    label = w["full"]["train"][0]["full_shape"]["label"]
    label["grasp"] = np.full_like(label["grasp"], 2.0)
    dump(root / "full_shape_train_data.pkl", w["full"]["train"])
    return Built(root, [Expect("problem", "full_shape_train_data.pkl", "0", "'grasp' is not soft labels")])


@case("affordancenet/label-negative", "3D AffordanceNet")
def _(tmp):
    root, w = _an(tmp)
    view = w["partial"]["val"][1]["partial"][0]["label"]
    view["stab"] = view["stab"] - 1.0
    dump(root / "partial_val_data.pkl", w["partial"]["val"])
    return Built(root, [Expect("problem", "partial_val_data.pkl", "1 view 0", "outside [0, 1]")])


def _an_tiny_cloud(tmp: Path, n: int) -> Built:
    root, w = _an(tmp)
    full = w["full"]["test"][1]["full_shape"]
    full["coordinate"] = full["coordinate"][:n].copy()
    full["label"] = {k: v[:n].copy() for k, v in full["label"].items()}
    dump(root / "full_shape_test_data.pkl", w["full"]["test"])
    return Built(root, [Expect("problem", "full_shape_test_data.pkl", "1", f"has {n} point")])


@case("affordancenet/zero-point-cloud", "3D AffordanceNet")
def _(tmp):
    return _an_tiny_cloud(tmp, 0)


@case("affordancenet/one-point-cloud", "3D AffordanceNet")
def _(tmp):
    return _an_tiny_cloud(tmp, 1)


# --- PIAD -----------------------------------------------------------------------------------------------------------
def _piad(tmp: Path) -> fx_piad.PiadFixture:
    return fx_piad.build_piad(tmp / "piad")


def _labelme_with(fx: fx_piad.PiadFixture, split: str, line: int, **boxes) -> Path:
    """Rewrite the LabelMe file of Box list ``line`` (0-based) with other corner points for some boxes."""
    path = fx.boxes[split][line]
    data = json.loads(path.read_text())
    for shape in data["shapes"]:
        if shape["label"] in boxes:
            shape["points"] = boxes[shape["label"]]
    path.write_text(json.dumps(data, indent=2))
    return path


@case("piad/point-file-wrong-lines", "PIAD", new=False)
def _(tmp):
    fx = _piad(tmp)
    sid = fx.train_ids[2]
    fx.points[sid].write_text(fx_piad.point_txt("ab" * 16, "Chair",
                                                fx_piad.point_values(np.random.default_rng(1), n=2000)))
    name = fx.points[sid].name
    return Built(fx.root, [Expect("read", name, None, "2000 point lines", sample=sid),
                           Expect("problem", name, None, "2000 point lines")])


@case("piad/nan-coordinates", "PIAD", new=False)
def _(tmp):
    fx = _piad(tmp)
    sid = fx.train_ids[0]
    values = fx.arrays[sid].copy()
    values[41, 1] = np.nan
    fx.points[sid].write_text(fx_piad.point_txt("cd" * 16, "Bag", values))
    name = fx.points[sid].name
    return Built(fx.root, [Expect("read", name, "line 42", "NaN", sample=sid),
                           Expect("problem", name, "line 42", "NaN")])


@case("piad/empty-point-file", "PIAD", new=False)
def _(tmp):
    fx = _piad(tmp)
    sid = fx.test_ids[0]
    fx.points[sid].write_bytes(b"")
    name = fx.points[sid].name
    return Built(fx.root, [Expect("read", name, None, "0 point lines", sample=sid),
                           Expect("problem", name, None, "0 point lines")])


def _piad_scores(tmp: Path, value: float) -> Built:
    fx = _piad(tmp)
    sid = fx.test_ids[1]
    values = fx.arrays[sid].copy()
    values[9, 3 + fx_piad.COLUMNS.index("grasp")] = value
    fx.points[sid].write_text(fx_piad.point_txt("ef" * 16, "Mug", values))
    return Built(fx.root, [Expect("problem", fx.points[sid].name, "line 10", "outside [0, 1]")])


@case("piad/scores-above-one", "PIAD")
def _(tmp):
    return _piad_scores(tmp, 1.5)


@case("piad/scores-negative", "PIAD")
def _(tmp):
    return _piad_scores(tmp, -0.25)


@case("piad/labelme-not-json", "PIAD")
def _(tmp):
    fx = _piad(tmp)
    fx.boxes["test"][2].write_text('{"version": "3.16.7", "shapes": [')
    return Built(fx.root, [Expect("problem", fx.boxes["test"][2].name, "Box_Test.txt line 3", "not valid JSON")])


@case("piad/labelme-a-list", "PIAD")
def _(tmp):
    fx = _piad(tmp)
    fx.boxes["train"][1].write_text("[1, 2, 3]")
    return Built(fx.root, [Expect("problem", fx.boxes["train"][1].name, "Box_Train.txt line 2", "'shapes'")])


@case("piad/labelme-deeply-nested", "PIAD")
def _(tmp):
    fx = _piad(tmp)
    fx.boxes["test"][0].write_text(deep_json())
    return Built(fx.root, [Expect("problem", fx.boxes["test"][0].name, "Box_Test.txt line 1", "nested too deeply")])


@case("piad/box-reversed-corners", "PIAD", new=False)
def _(tmp):
    fx = _piad(tmp)   # the fixture's subject boxes are given bottom-right first: PIAD's reader sorts them
    _labelme_with(fx, "test", 1, object=[[25.75, 22.0], [6.0, 8.0]])
    return Built(fx.root, [Expect("box", task="test/1", which="object", value=(6.0, 8.0, 25.75, 22.0)),
                           Expect("box", task="test/1", which="subject", value=(4.0, 2.5, 30.5, 20.25))])


@case("piad/box-zero-area", "PIAD")
def _(tmp):
    fx = _piad(tmp)
    path = _labelme_with(fx, "test", 1, object=[[6.0, 8.0], [6.0, 22.0]])
    return Built(fx.root, [Expect("problem", path.name, "Box_Test.txt line 2", "object box (6, 8, 6, 22) has no area")])


@case("piad/box-outside-image", "PIAD")
def _(tmp):
    fx = _piad(tmp)
    path = _labelme_with(fx, "train", 0, subject=[[100.0, 80.0], [200.0, 150.0]])
    return Built(fx.root, [Expect("problem", path.name, "Box_Train.txt line 1", "outside the 32 x 24 image")])


@case("piad/image-not-an-image", "PIAD")
def _(tmp):
    fx = _piad(tmp)
    fx.images["test"][0].write_bytes(b"this is not a jpeg, it is a note")
    name = fx.images["test"][0].name
    return Built(fx.root, [Expect("problem", name, "Img_Test.txt line 1", "not an image"),
                           Expect("skip", name, None, "not an image", task="test/0")],
                 model=_plugin("colour"), split="test")


@case("piad/image-truncated", "PIAD")
def _(tmp):
    fx = _piad(tmp)
    data = noise_jpeg(fx.images["train"][2])
    fx.images["train"][2].write_bytes(data[: len(data) * 2 // 3])
    name = fx.images["train"][2].name
    return Built(fx.root, [Expect("problem", name, "Img_Train.txt line 3", "truncated")])


@case("piad/image-400-megapixel", "PIAD")
def _(tmp):
    fx = _piad(tmp)
    huge_png(fx.images["test"][1])
    name = fx.images["test"][1].name
    return Built(fx.root, [Expect("problem", name, "Img_Test.txt line 2", "large"),
                           Expect("skip", name, None, "large", task="test/1")],
                 model=_plugin("colour"), split="test")


# --- PIADv2 ---------------------------------------------------------------------------------------------------------
def _piadv2(tmp: Path) -> fx_piadv2.Piadv2Fixture:
    return fx_piadv2.build_piadv2(tmp / "piadv2")


@case("piadv2/npy-header-claims-huge-shape", "PIADv2")
def _(tmp):
    fx = _piadv2(tmp)
    sid = fx.ids["train"][2]
    npy_header(fx.points[sid], (2048, 1_000_000_000), data=b"\0" * 256)
    name = fx.points[sid].name
    return Built(fx.root, [Expect("read", name, None, "(2048, 1000000000)", sample=sid),
                           Expect("problem", name, None, "(2048, 1000000000)")])


@case("piadv2/npy-truncated", "PIADv2", new=False)
def _(tmp):
    fx = _piadv2(tmp)
    sid = fx.ids["train"][3]
    fx.points[sid].write_bytes(fx.points[sid].read_bytes()[:500])
    name = fx.points[sid].name
    return Built(fx.root, [Expect("read", name, None, "cannot read the .npy", sample=sid),
                           Expect("problem", name, None, "cannot read the .npy")])


@case("piadv2/npy-wrong-shape", "PIADv2", new=False)
def _(tmp):
    fx = _piadv2(tmp)
    sid = fx.ids["val"][1]
    np.save(fx.points[sid], np.zeros((1024, 4), np.float32))
    name = fx.points[sid].name
    return Built(fx.root, [Expect("read", name, None, "expected (2048, 4)", sample=sid)])


@case("piadv2/npy-zero-points", "PIADv2", new=False)
def _(tmp):
    fx = _piadv2(tmp)
    sid = fx.ids["test"][0]
    np.save(fx.points[sid], np.zeros((0, 4), np.float32))
    name = fx.points[sid].name
    return Built(fx.root, [Expect("read", name, None, "expected (2048, 4)", sample=sid)])


@case("piadv2/nan-coordinates", "PIADv2", new=False)
def _(tmp):
    fx = _piadv2(tmp)
    sid = fx.ids["val"][0]
    arr = fx.arrays[sid].copy()
    arr[17, 2] = np.nan
    np.save(fx.points[sid], arr)
    name = fx.points[sid].name
    return Built(fx.root, [Expect("read", name, "row 17", "NaN", sample=sid)])


@case("piadv2/label-above-one", "PIADv2")
def _(tmp):
    fx = _piadv2(tmp)
    sid = fx.ids["test"][1]
    arr = fx.arrays[sid].copy()
    arr[3, 3] = 4.0
    np.save(fx.points[sid], arr)
    return Built(fx.root, [Expect("problem", fx.points[sid].name, "row 3", "outside [0, 1]")])


@case("piadv2/image-not-an-image", "PIADv2")
def _(tmp):
    fx = _piadv2(tmp)
    fx.images["val"][1].write_bytes(b"GIF89a but not really")
    return Built(fx.root, [Expect("problem", fx.images["val"][1].name, "Img_val.txt line 2", "image")])


# --- the native format ----------------------------------------------------------------------------------------------
def _native(tmp: Path) -> tuple[Path, dict]:
    root = tmp / "native"
    return root, fx_native.build_native(root)


def _manifest(root: Path, change: Callable[[dict], None]) -> None:
    m = json.loads((root / "affviz.json").read_text())
    change(m)
    (root / "affviz.json").write_text(json.dumps(m, indent=2) + "\n")


@case("native/nan-points", "native", new=False)
def _(tmp):
    root, built = _native(tmp)
    pts = built["points"]["mug_1"].copy()
    pts[7, 1] = np.nan
    np.save(root / "points/mug_1.npy", pts)
    return Built(root, [Expect("problem", "mug_1.npy", "mug_1", "NaN")])


@case("native/label-wrong-length", "native", new=False)
def _(tmp):
    root, built = _native(tmp)
    np.savez(root / "labels/mug_1.npz", grasp=fx_native.soft(1, n=1024), contain=built["labels"]["mug_1"]["contain"])
    return Built(root, [Expect("problem", "mug_1.npz", "mug_1", "1024")])


@case("native/labels-outside-range", "native", new=False)
def _(tmp):
    root, _built = _native(tmp)
    np.savez(root / "labels/knife_1.npz", cut=fx_native.soft(1) * 3, hang=fx_native.soft(2))
    return Built(root, [Expect("problem", "knife_1.npz", "knife_1", "expected [0, 1]")])


@case("native/manifest-not-json", "native", new=False)
def _(tmp):
    root, _built = _native(tmp)
    (root / "affviz.json").write_text('{"format": "affviz", "samples": [\n  {"id": "a",,}\n]}')
    return Built(root, [Expect("open", "affviz.json", "line 2", "not valid JSON", error=FormatError)])


@case("native/manifest-deeply-nested", "native")
def _(tmp):
    root, _built = _native(tmp)
    (root / "affviz.json").write_text('{"format": "affviz", "samples": ' + deep_json() + "}")
    return Built(root, [Expect("open", "affviz.json", None, "nested too deeply", error=FormatError)])


@case("native/npy-header-claims-huge-shape", "native", new=False)
def _(tmp):
    root, _built = _native(tmp)
    npy_header(root / "points/bag_1.npy", (10_000_000_000, 6), "<f8", data=b"\0" * 512)
    return Built(root, [Expect("problem", "bag_1.npy", "bag_1", "")])


@case("native/labels-header-claims-huge-shape", "native", new=False)
def _(tmp):
    root, built = _native(tmp)
    import io
    import zipfile

    head = io.BytesIO()
    np.lib.format.write_array_header_1_0(head, {"descr": "<f4", "fortran_order": False, "shape": (4_000_000_000,)})
    with zipfile.ZipFile(root / "labels/mug_1.npz", "w") as z:
        z.writestr("grasp.npy", head.getvalue() + b"\0" * 64)
        buf = io.BytesIO()
        np.save(buf, built["labels"]["mug_1"]["contain"])
        z.writestr("contain.npy", buf.getvalue())
    return Built(root, [Expect("problem", "mug_1.npz", "mug_1", "'grasp'")])


@case("native/labels-member-not-an-array", "native")
def _(tmp):
    root, _built = _native(tmp)
    import zipfile

    with zipfile.ZipFile(root / "labels/knife_1.npz", "a") as z:
        z.writestr("notes", b"not an array")       # np.load lists it as an array named 'notes'
    return Built(root, [Expect("problem", "knife_1.npz", "knife_1", "'notes'")])


def _native_tiny_cloud(tmp: Path, n: int) -> Built:
    root, built = _native(tmp)
    np.save(root / "points/bag_1.npy", built["points"]["bag_1"][:n])
    return Built(root, [Expect("problem", "bag_1.npy", "bag_1", f"has {n} point")])


@case("native/zero-point-cloud", "native")
def _(tmp):
    return _native_tiny_cloud(tmp, 0)


@case("native/one-point-cloud", "native")
def _(tmp):
    return _native_tiny_cloud(tmp, 1)


@case("native/box-reversed-corners", "native")
def _(tmp):
    root, _built = _native(tmp)
    _manifest(root, lambda m: m["images"][0].update(subject_box=[110, 220, 10, 20]))
    return Built(root, [Expect("problem", "affviz.json", "images[0]", "reverse order"),
                        Expect("box", sample="mug_1", image=0, which="subject", value=(10.0, 20.0, 110.0, 220.0))])


@case("native/box-zero-area", "native")
def _(tmp):
    root, _built = _native(tmp)
    _manifest(root, lambda m: m["images"][0].update(object_box=[50, 60, 50, 100]))
    return Built(root, [Expect("problem", "affviz.json", "images[0]", "object box (50, 60, 50, 100) has no area")])


@case("native/box-outside-image", "native")
def _(tmp):
    root, _built = _native(tmp)
    noise_jpeg(root / "images/mug_grasp_a.jpg", (64, 48))   # its subject box [10, 20, 110, 220] leaves it
    return Built(root, [Expect("problem", "affviz.json", "images[0]", "reaches outside the 64 x 48 image")])


@case("native/image-not-an-image", "native")
def _(tmp):
    root, _built = _native(tmp)   # the fixture's images are not JPEGs at all
    return Built(root, [Expect("problem", "knife_cut.jpg", "images[2]", "image")])


@case("native/image-400-megapixel", "native")
def _(tmp):
    root, _built = _native(tmp)
    huge_png(root / "images/mug_grasp_b.jpg")
    return Built(root, [Expect("problem", "mug_grasp_b.jpg", "images[1]", "large")])


# --- prediction folders (affviz eval --model DIR) --------------------------------------------------------------------
def _predictions(tmp: Path, broken: Callable[[Path], None] | None = None) -> tuple[Path, Path]:
    """A LASO dataset and a complete folder of saved test predictions (written with numpy), then ``broken``."""
    root, w = _laso(tmp)
    preds = tmp / "preds"
    rng = np.random.default_rng(3)
    for i, _e in enumerate(w["anno"]["test"]):
        (preds / "test").mkdir(parents=True, exist_ok=True)
        np.save(preds / "test" / f"{i}.npy", rng.random(2048).astype(np.float32))
    (preds / "affviz-predictions.json").write_text(json.dumps({"model": "mine", "seeds": [0, 1, 2]}))
    if broken is not None:
        broken(preds)
    return root, preds


@case("predictions/manifest-is-a-list", "prediction folders")
def _(tmp):
    root, preds = _predictions(tmp, lambda p: (p / "affviz-predictions.json").write_text("[1, 2]"))
    return Built(root, [Expect("model", "affviz-predictions.json", None, "expected an object")], model=preds,
                 split="test", watch=[preds])


@case("predictions/manifest-seeds-not-a-list", "prediction folders")
def _(tmp):
    root, preds = _predictions(tmp, lambda p: (p / "affviz-predictions.json").write_text('{"seeds": 5}'))
    return Built(root, [Expect("model", "affviz-predictions.json", "seeds", "'seeds'")], model=preds,
                 split="test", watch=[preds])


@case("predictions/npy-header-claims-huge-shape", "prediction folders")
def _(tmp):
    root, preds = _predictions(tmp, lambda p: npy_header(p / "test" / "0.npy", (10_000_000_000,), data=b"\0" * 64))
    return Built(root, [Expect("skip", "0.npy", "test/0", "10000000000", task="test/0")], model=preds,
                 split="test", watch=[preds])


@case("predictions/npy-256mb-not-read-whole", "prediction folders")
def _(tmp):
    root, preds = _predictions(tmp, lambda p: npy_header(p / "test" / "1.npy", (64 * 2**20,), sparse=True))
    return Built(root, [Expect("skip", "1.npy", "test/1", "2048 points", task="test/1", max_peak_mb=64)],
                 model=preds, split="test", watch=[preds])


@case("predictions/complex-dtype", "prediction folders")
def _(tmp):
    root, preds = _predictions(
        tmp, lambda p: np.save(p / "test" / "2.npy", (np.full(2048, 0.5) + 0.5j).astype(np.complex64)))
    return Built(root, [Expect("skip", "2.npy", "test/2", "complex", task="test/2")], model=preds, split="test",
                 watch=[preds])


@case("predictions/scores-above-one", "prediction folders")
def _(tmp):
    root, preds = _predictions(tmp, lambda p: np.save(p / "test" / "3.npy", np.full(2048, 1.5, np.float32)))
    return Built(root, [Expect("skip", "3.npy", "test/3", "outside [0, 1]", task="test/3")], model=preds,
                 split="test", watch=[preds])


@case("predictions/nan", "prediction folders", new=False)
def _(tmp):
    root, preds = _predictions(tmp, lambda p: np.save(p / "test" / "4.npy", np.full(2048, np.nan, np.float32)))
    return Built(root, [Expect("skip", "4.npy", "test/4", "NaN", task="test/4")], model=preds, split="test",
                 watch=[preds])


@case("predictions/wrong-length", "prediction folders", new=False)
def _(tmp):
    root, preds = _predictions(tmp, lambda p: np.save(p / "test" / "5.npy", np.zeros(7, np.float32)))
    return Built(root, [Expect("skip", "5.npy", "test/5", "7 scores", task="test/5")], model=preds, split="test",
                 watch=[preds])


@case("predictions/npz-scores-negative", "prediction folders")
def _(tmp):
    def npz(p: Path) -> None:
        arrays = {f"test/{f.stem}": np.load(f) for f in sorted((p / "test").glob("*.npy"))}
        arrays["test/0"] = -arrays["test/0"]
        np.savez(p / "predictions.npz", **arrays)
        for f in (p / "test").glob("*.npy"):
            f.unlink()
        (p / "test").rmdir()

    root, preds = _predictions(tmp, npz)
    return Built(root, [Expect("skip", "predictions.npz", "test/0", "outside [0, 1]", task="test/0")],
                 model=preds, split="test", watch=[preds])


# --- models returning nonsense (affviz eval --model module:factory) ---------------------------------------------------
class BadModel:
    """A text model whose answer is ``make(points)``: what a buggy plugin returns."""

    inputs = frozenset({"text"})

    def __init__(self, name: str, make: Callable[[np.ndarray], Any]):
        self.name, self._make = name, make

    def predict(self, points, *, text=None, image=None, boxes=None, knowledge=None, seed=0):
        return self._make(np.asarray(points))


def _model_case(tmp: Path, name: str, make: Callable[[np.ndarray], Any], words: str) -> Built:
    root, _w = _laso(tmp)
    return Built(root, [Expect("skip", "", "test/0", words, task="test/0")], model=BadModel(name, make),
                 split="test")


@case("model/scores-above-one", "models")
def _(tmp):
    return _model_case(tmp, "above", lambda p: np.full(len(p), 2.0, np.float32), "not in [0, 1]")


@case("model/scores-negative", "models")
def _(tmp):
    return _model_case(tmp, "negative", lambda p: -np.linspace(0, 1, len(p)), "not in [0, 1]")


@case("model/complex-scores", "models")
def _(tmp):
    return _model_case(tmp, "complex", lambda p: np.full(len(p), 0.5 + 0.5j), "complex")


@case("model/nan-scores", "models", new=False)
def _(tmp):
    return _model_case(tmp, "nan", lambda p: np.full(len(p), np.nan), "NaN")


@case("model/wrong-length", "models", new=False)
def _(tmp):
    return _model_case(tmp, "short", lambda p: np.zeros(len(p) // 2), "wrong length")


# --- helpers ----------------------------------------------------------------------------------------------------------
def _plugin(name: str):
    from tests import plugin_models

    return getattr(plugin_models, name)()
