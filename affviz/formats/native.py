"""The native affviz format: a folder with an ``affviz.json`` manifest, or a plain folder of meshes / point clouds.

The user-facing specification is docs/native-format.md. In short::

    affviz.json          {"format": "affviz", "version": 1, "samples": [{"id", "class", "split", "points",
                          "mesh", "labels", "meta"}], "affordances": [...], "questions": "...csv", "images": [...],
                          "knowledge": "...csv"}
    points/<id>.npy      (N, 3) or (N, >=3) coordinates as stored (.npz, .ply, .xyz/.txt/.pts, .pcd read too)
    meshes/<id>.glb      anything trimesh loads; without a points file, N points are sampled from its surface
    labels/<id>.npz      one (N,) float array per affordance, named by the affordance
    knowledge.csv        class,affordance,human,object: PIADv2's two knowledge texts per (class, affordance)

Knowledge text is per (class, affordance), not per image as PIADv2's hk/ok lines are: the native format's images
are renders or photos grouped by pair, and the texts describe the interaction and the object's geometry, which are
the pair's. Each task of a pair gets ``Task.knowledge`` and each image ``image.meta["knowledge"]`` (a fresh dict each,
so a consumer that edits one changes no other); a bad row is a problem and the rest of the dataset opens.

A folder without a manifest opens as one sample per geometry file; its first save writes the manifest. Geometry
is read lazily (trimesh and open3d are imported only when a sample needs them); opening reads the manifest, the
point files (to leave out broken samples up front, see ``check_points``) and the label archives.
"""
from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import re
import zipfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, BinaryIO

import numpy as np

from affviz.core import surface
from affviz.core.affordances import CANONICAL, canonical
from affviz.core.arrays import MAX_ARRAY_BYTES, label_problem, read_npy, read_npz_member
from affviz.core.errors import FormatError, LabelError, Problem, ReadOnlyError
from affviz.core.sample import InteractionImage, Mesh, Sample, Task
from affviz.formats.base import Backend, Changes, finite_points, front_axis, replace_creating_folder, up_axis
from affviz.formats.piad import LazyBoxImage
from affviz.store import Store

NAME = "affviz"
MANIFEST = "affviz.json"
VERSION = 1
DEFAULT_NUM_POINTS = 2048
DEFAULT_SPLIT = "all"

POINT_SUFFIXES = frozenset({".npy", ".npz", ".ply", ".xyz", ".txt", ".pts", ".pcd"})
MESH_SUFFIXES = frozenset({".obj", ".glb", ".gltf", ".ply", ".stl", ".off"})
# What a plain folder scan picks up. Not .txt: READMEs and the official formats' list files are .txt.
SCAN_SUFFIXES = (POINT_SUFFIXES | MESH_SUFFIXES) - {".txt"}

_MESH_FIX = "re-export it as OBJ, GLB or PLY, or give the sample a points file"
_AFF_NAME = re.compile(r"[a-z0-9][a-z0-9_\-]*")
KNOWLEDGE_COLUMNS = ("class", "affordance", "human", "object")
HUMAN_PHRASES = 3                    # GREAT's and QueryMe's text encoders take exactly 3 interaction phrases
MAX_KNOWLEDGE_BYTES = 64 << 20       # read whole; a few hundred bytes per pair
_KNOWLEDGE_FIX = ("one row per (class, affordance): class,affordance,\"phrase one, phrase two, phrase three\","
                  "\"One sentence on the object's geometry.\" (UTF-8, phrases without commas inside them)")


# --- small helpers -----------------------------------------------------------------------------------------
def _aff_name(name: str) -> str:
    """Canonical spelling of an affordance name; names affviz does not know are kept, lower-cased."""
    return canonical(name) or name.strip().lower()


def _seed(sample_id: str) -> int:
    # Not hash(): Python salts string hashes per process; the sampled points must be the same in every run.
    return int.from_bytes(hashlib.sha256(sample_id.encode("utf-8")).digest()[:8], "little")


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int, *, seed: int) -> np.ndarray:
    """The (count, 3) float32 points of a mesh-only sample: :func:`affviz.core.surface.sample_surface`."""
    return surface.sample_surface(vertices, faces, count, seed=seed)[0].astype(np.float32)


def _ply_has_faces(path: Path) -> bool:
    """Whether a PLY header declares faces (a mesh) or not (a point cloud). Reads the header only."""
    try:
        with path.open("rb") as f:
            head = f.read(1 << 16)
    except OSError:
        return False
    head = head.split(b"end_header", 1)[0]
    m = re.search(rb"^element\s+face\s+(\d+)", head, re.MULTILINE)
    return bool(m and int(m.group(1)) > 0)


def _walk_geometry(root: Path) -> Iterator[Path]:
    """Geometry files under ``root`` in sorted order, skipping hidden files and folders (``.affviz/``, ``.git``)."""
    for folder, dirs, files in os.walk(root):
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and d != "__pycache__")
        for name in sorted(files):
            if not name.startswith(".") and Path(name).suffix.lower() in SCAN_SUFFIXES:
                yield Path(folder) / name


def _class_from_path(rel: PurePosixPath) -> str:
    if len(rel.parts) > 1:
        return rel.parts[-2]
    return re.sub(r"[\d_\-\s]+$", "", rel.stem) or rel.stem


def _safe_rel(sample_id: str) -> str:
    """A relative file name derived from a sample id that stays inside its folder and is not hidden."""
    parts = [re.sub(r"[^\w.\-]+", "_", p).lstrip(".") or "_" for p in sample_id.split("/") if p not in ("", ".", "..")]
    return "/".join(parts) or "_"


def _box(value: Any) -> tuple[float, float, float, float] | None:
    if isinstance(value, (list, tuple)) and len(value) == 4 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in value):
        x1, y1, x2, y2 = (float(x) for x in value)
        if np.isfinite((x1, y1, x2, y2)).all():   # JSON readers accept NaN and Infinity
            return (x1, y1, x2, y2)
    raise ValueError(f"a box is [x1, y1, x2, y2] of finite numbers, got {value!r}")


def _label_count(shape: tuple[int, ...], n: int) -> str | None:
    count = int(np.prod(shape, dtype=np.float64)) if shape else 1
    return None if count == n else f"has {count} values, expected {n} (one per point)"


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


# --- reading geometry --------------------------------------------------------------------------------------
def _points_header(shape: tuple[int, ...], dtype: np.dtype) -> str | None:
    """Why a .npy header cannot be points (checked before the data is read), or None."""
    if len(shape) != 2 or shape[1] < 3 or dtype.kind not in "fiu":
        return "expected (N, 3) numbers, one row of x y z per point"
    return None


def read_points(path: Path) -> np.ndarray:
    """The points of a point file, (N, 3) float array (extra columns dropped). Raises FormatError naming the file."""
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            pts = read_npy(path, expect=_points_header)   # the header is checked before the data is read
        elif suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                key = next((k for k in ("points", "xyz") if k in z.files), None)
                if key is None:
                    raise FormatError(f"no 'points' or 'xyz' array in it (it has {z.files})", file=path,
                                      fix="store the coordinates under the name 'points'")
                pts = read_npz_member(z, key, name=path, expect=_points_header)
        elif suffix == ".ply":
            import trimesh  # lazily: importing trimesh costs more than opening a dataset should

            geometry = trimesh.load(path, file_type="ply", process=False)
            if not isinstance(geometry, (trimesh.Trimesh, trimesh.PointCloud)):
                raise FormatError(f"holds a {type(geometry).__name__}, not a point cloud or a mesh", file=path)
            pts = np.asarray(geometry.vertices)
        elif suffix == ".pcd":
            import open3d  # lazily, and only for .pcd

            pts = np.asarray(open3d.io.read_point_cloud(path).points)
            if len(pts) == 0:
                raise FormatError("open3d read no points from it", file=path, fix="check the file, or save it as PLY")
        elif suffix in (".xyz", ".txt", ".pts"):
            if path.stat().st_size > MAX_ARRAY_BYTES:   # read whole below
                raise FormatError(f"is {path.stat().st_size / 1e9:.1f} GB of text; affviz reads point text files up "
                                  f"to {MAX_ARRAY_BYTES / 1e9:.1f} GB", file=path, fix="store the points as .npy")
            text = path.read_text(encoding="utf-8-sig").replace(",", " ")
            pts = np.loadtxt(io.StringIO(text), comments="#", ndmin=2, dtype=np.float64)
        else:
            raise FormatError(f"not a point file type affviz reads ({', '.join(sorted(POINT_SUFFIXES))})", file=path)
    except FormatError:
        raise
    except Exception as exc:  # numpy, zipfile, trimesh and open3d raise many kinds for unreadable files
        raise FormatError(f"cannot read the points ({exc})", file=path,
                          fix="check the file; points are .npy, .npz, .ply, .xyz/.txt/.pts or .pcd") from exc
    if pts.ndim != 2 or pts.shape[1] < 3 or not np.issubdtype(pts.dtype, np.number):
        raise FormatError(f"points have shape {pts.shape} and dtype {pts.dtype}, expected (N, 3) numbers",
                          file=path, fix="store one row of x y z per point")
    return pts[:, :3]


def read_mesh(path: Path) -> Mesh:
    """A triangle mesh through trimesh (scenes are flattened into one mesh, quads triangulated)."""
    try:
        import trimesh  # lazily, see read_points

        tm = trimesh.load_mesh(path, process=False)  # process=False: keep vertices as stored
    except Exception as exc:
        raise FormatError(f"trimesh cannot read this mesh ({exc})", file=path, fix=_MESH_FIX) from exc
    if len(tm.faces) == 0:
        raise FormatError("trimesh read no triangles from this mesh", file=path, fix=_MESH_FIX)
    return Mesh(np.asarray(tm.vertices, dtype=np.float32), np.asarray(tm.faces, dtype=np.int64), path)


# --- the backend -------------------------------------------------------------------------------------------
@dataclass
class _Entry:
    id: str
    object_class: str
    split: str
    raw: dict            # its dict in the manifest (a synthetic one while a plain folder has no manifest on disk)
    points: Path | None
    mesh: Path | None
    labels: Path | None
    meta: dict[str, Any]
    num_points: int | None = None                                # known once the points were read
    keys: dict[str, str] = field(default_factory=dict)           # canonical affordance -> array name in the npz
    bad: dict[str, str] = field(default_factory=dict)            # canonical affordance -> why it is left out
    labels_error: str | None = None                              # why the labels file cannot be rewritten
    listed: bool = False                                         # keys read from the labels file
    positive: set[str] | None = None                             # affordances with a point >= 0.5 (tasks cache)


class NativeBackend(Backend):
    format = NAME

    def __init__(self, root: Path, *, num_points: int = DEFAULT_NUM_POINTS, check_points: bool = True,
                 affordances: Sequence[str] = ()):
        self.root = Path(root)
        self.num_points = int(num_points)
        self.problems = []
        self._seen: set[tuple] = set()
        self._claimed: set[Path] = set()
        self._dirty = False  # the in-memory manifest names files the one on disk does not (yet)
        self.manifest_path = self.root / MANIFEST
        self._on_disk = self.manifest_path.is_file()
        self._text: str | None   # the manifest file's text, as read (None: no file yet)
        if self._on_disk:
            self._text, self._manifest = self._read_manifest()
        else:
            self._text, self._manifest = None, self._scan()
        self.name = str(self._manifest.get("name") or self.root.resolve().name)
        self._entries: dict[str, _Entry] = {}
        self._load_samples()
        meta = self._manifest.get("meta")   # the dataset's "up", else its first sample's, else z-up
        first = next(iter(self._entries.values()), None)
        self.up = up_axis((meta.get("up") if isinstance(meta, dict) else None)
                          or (first.meta.get("up") if first is not None else None))
        self.front = front_axis((meta.get("front") if isinstance(meta, dict) else None)
                                or (first.meta.get("front") if first is not None else None), self.up)
        if check_points:
            self._check_all_points()
        for e in self._entries.values():  # one read of each labels file: names, and checks where N is known
            if e.num_points is not None:
                self._load_labels(e, e.num_points)
            else:
                self._list_labels(e)
        self.affordances = self._vocabulary(affordances)
        self._questions = self._load_questions()
        self._images = self._load_images()
        self._knowledge = self._load_knowledge()
        self.classes = list(dict.fromkeys(e.object_class for e in self._entries.values()))
        self.splits = list(dict.fromkeys(e.split for e in self._entries.values()))

    # --- opening -----------------------------------------------------------------------------------------
    def _problem(self, message: str, *, file: Path | str | None = None, entry: object = None,
                 fix: str | None = None) -> Problem:
        p = Problem(message, file=file if file is not None else self.manifest_path, entry=entry, fix=fix)
        key = (p.file, str(p.entry), p.message)
        if key not in self._seen:  # samples are re-read; report each problem once
            self._seen.add(key)
            self.problems.append(p)
        return p

    def _read_manifest(self) -> tuple[str, dict]:
        path = self.manifest_path
        try:
            text = path.read_text(encoding="utf-8-sig")
            manifest = json.loads(text)
        except UnicodeDecodeError as exc:
            raise FormatError(f"not UTF-8 text ({exc})", file=path, fix="save the manifest as UTF-8 JSON") from exc
        except json.JSONDecodeError as exc:
            raise FormatError(f"not valid JSON: {exc.msg}", file=path, entry=f"line {exc.lineno} column {exc.colno}",
                              fix="fix the JSON syntax (a JSON linter shows where)") from exc
        except RecursionError:
            raise FormatError("its JSON is nested too deeply to read", file=path,
                              fix="a manifest is an object of samples, a few levels deep") from None
        except OSError as exc:
            raise FormatError(f"cannot read the manifest ({exc.strerror})", file=path) from exc
        if not isinstance(manifest, dict):
            raise FormatError(f"the manifest must be a JSON object, got {type(manifest).__name__}", file=path,
                              fix='start it with {"format": "affviz", "version": 1, "samples": [...]}')
        fmt, version = manifest.get("format", NAME), manifest.get("version", VERSION)
        if fmt != NAME:
            raise FormatError(f"'format' is {fmt!r}, expected {NAME!r}", file=path,
                              fix=f'set "format": "{NAME}" if this is an affviz manifest')
        if not isinstance(version, int) or isinstance(version, bool):
            raise FormatError(f"'version' must be a whole number, got {version!r}", file=path, entry="version",
                              fix=f'use "version": {VERSION}')
        if version > VERSION:
            raise FormatError(f"manifest version {version} is newer than this affviz reads ({VERSION})", file=path,
                              fix="upgrade affviz")
        if not isinstance(manifest.get("samples", []), list):
            raise FormatError("'samples' must be a list", file=path, entry="samples")
        return text, manifest

    def _scan(self) -> dict:
        """The manifest a plain folder implies: one sample per geometry file (written on the first save)."""
        samples = []
        for path in sorted(_walk_geometry(self.root), key=lambda p: p.relative_to(self.root).as_posix()):
            rel = PurePosixPath(path.relative_to(self.root).as_posix())
            suffix = path.suffix.lower()
            is_mesh = suffix in MESH_SUFFIXES and (suffix != ".ply" or _ply_has_faces(path))
            samples.append({"id": rel.with_suffix("").as_posix(), "class": _class_from_path(rel).lower(),
                            "split": DEFAULT_SPLIT, "mesh" if is_mesh else "points": rel.as_posix()})
        return {"format": NAME, "version": VERSION, "name": self.root.resolve().name, "samples": samples}

    def _path(self, value: Any, *, what: str) -> Path | None:
        if value is None:
            return None
        if not isinstance(value, str) or not value:
            raise ValueError(f"'{what}' must be a path relative to the dataset folder, got {value!r}")
        path = self.root / value
        if not path.is_file():
            raise ValueError(f"its {what} file {value} does not exist")
        return path

    def _load_samples(self) -> None:
        labels_owner: dict[Path, str] = {}
        for i, raw in enumerate(self._manifest.get("samples", [])):
            where = f"samples[{i}]"
            if not isinstance(raw, dict) or not isinstance(raw.get("id"), str) or not raw["id"]:
                self._problem("a sample needs an 'id' string", entry=where, fix='give it "id": "<unique name>"')
                continue
            sid = raw["id"]
            where = f"sample {sid!r}"
            if sid in self._entries:
                first = self._entries[sid]
                # Without a manifest on disk, name the clashing file (two files differing only in extension).
                src = self.manifest_path if self._on_disk else self.root / str(raw.get("points") or raw.get("mesh"))
                self._problem(f"duplicate sample id (also {self._rel(first.points or first.mesh or self.root)}); "
                              "this one is left out", file=src, entry=where,
                              fix="give every sample its own id (rename a file, or edit the ids in affviz.json)")
                continue
            try:
                points = self._path(raw.get("points"), what="points")
                mesh = self._path(raw.get("mesh"), what="mesh")
                labels = self._path(raw.get("labels"), what="labels")
                if points is None and mesh is None:
                    raise ValueError("it has neither a 'points' nor a 'mesh' file")
                cls, split, meta = raw.get("class"), raw.get("split", DEFAULT_SPLIT), raw.get("meta", {})
                if cls is None:
                    cls = _class_from_path(PurePosixPath(raw.get("points") or raw["mesh"]))
                if not isinstance(cls, str) or not isinstance(split, str) or not isinstance(meta, dict):
                    raise ValueError("'class' and 'split' must be strings and 'meta' an object")
                cls = cls.strip().lower()  # classes match case-insensitively (LASO's csv: "Mug" rows, "mug" shapes)
            except ValueError as exc:
                self._problem(f"{exc}; the sample is left out", entry=where,
                              fix="fix the path (relative to the dataset folder) or the entry")
                continue
            e = _Entry(sid, cls, split, raw, points, mesh, labels, dict(meta))
            if points is None:
                e.num_points = self.num_points  # sampled from the mesh
            if labels is not None:
                owner = labels_owner.setdefault(labels.resolve(), sid)
                if owner != sid:
                    e.labels_error = f"its labels file is also the labels file of sample {owner!r}"
                    self._problem(f"{e.labels_error}; it is opened without labels", entry=where,
                                  fix="give every sample its own labels file")
                    e.labels = None
            self._entries[sid] = e

    def _check_all_points(self) -> None:
        for sid in list(self._entries):
            e = self._entries[sid]
            if e.points is None:
                continue
            try:
                e.num_points = len(self._points_from_file(e))
            except FormatError as exc:
                self._problem(f"{exc.problem}; the sample is left out", file=exc.file, entry=f"sample {sid!r}",
                              fix=exc.fix)
                del self._entries[sid]

    def _points_from_file(self, e: _Entry) -> np.ndarray:
        assert e.points is not None
        pts = read_points(e.points)
        found: list[Problem] = []
        if not finite_points(pts, file=e.points, entry=f"sample {e.id!r}", problems=found):
            p = found[0]
            self._problem(p.message, file=p.file, entry=p.entry, fix=p.fix)
            raise FormatError(p.message, file=p.file, entry=p.entry, fix=p.fix)
        return pts

    def _open_labels(self, e: _Entry) -> Any:
        """The labels file as an open NpzFile (None if it is broken, which is recorded once); names listed."""
        if e.labels is None or e.labels_error is not None:
            return None
        try:
            z = np.load(e.labels, allow_pickle=False)
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError("it is not an .npz archive")
        except Exception as exc:  # noqa: BLE001 - a broken file is reported as the sample's problem
            e.labels_error = f"cannot read the labels file ({exc})"
            self._problem(f"{e.labels_error}; the sample is opened without labels", file=e.labels,
                          entry=f"sample {e.id!r}", fix="fix or remove the file (an .npz written by numpy.savez)")
            return None
        if not e.listed:
            self._list_keys(e, z.files)
        return z

    def _list_labels(self, e: _Entry) -> None:
        """The affordance names in a labels file (its zip directory only)."""
        z = self._open_labels(e)
        if z is not None:
            z.close()

    def _list_keys(self, e: _Entry, names: list[str]) -> None:
        e.listed = True
        for key in names:
            aff = _aff_name(key)
            if aff in e.keys:
                self._problem(f"arrays {e.keys[aff]!r} and {key!r} are both {aff!r}; {key!r} is left out",
                              file=e.labels, entry=f"sample {e.id!r}", fix="remove or rename one")
            else:
                e.keys[aff] = key

    def _load_labels(self, e: _Entry, n: int) -> dict[str, np.ndarray]:
        """Valid label channels of a sample, float32 (n,). Channels that are not are reported and left out."""
        z = self._open_labels(e)
        if z is None or e.labels is None:
            return {}
        out: dict[str, np.ndarray] = {}
        where = f"sample {e.id!r}"
        bad: dict[str, str] = {}
        with z:
            for aff, key in e.keys.items():
                why: str | None
                try:   # the member's header is checked first: a huge claimed shape is refused unread
                    arr = read_npz_member(z, key, name=e.labels,
                                          expect=lambda shape, dtype, n=n: _label_count(shape, n))  # type: ignore[misc]  # mypy#15459
                except FormatError as exc:  # object arrays (pickles), corrupt members, wrong sizes
                    why = exc.problem
                except Exception as exc:  # noqa: BLE001 — zipfile raises many kinds for corrupt archives
                    why = f"cannot read it ({exc})"
                else:
                    why = label_problem(arr, n)
                if why is not None:
                    bad[aff] = why
                    self._problem(f"labels {key!r}: {why}; this affordance is left out", file=e.labels, entry=where,
                                  fix=f"store {n} values in [0, 1], one per point, in the points' order")
                else:
                    out[aff] = arr.reshape(-1).astype(np.float32)
        e.bad = bad
        e.positive = {a for a, v in out.items() if np.any(v >= 0.5)}
        return out

    def _vocabulary(self, extra: Sequence[str]) -> list[str]:
        declared = self._manifest.get("affordances")
        if declared is not None and not (isinstance(declared, list) and all(isinstance(a, str) for a in declared)):
            self._problem("'affordances' must be a list of names; ignored", entry="affordances")
            declared = None
        names = [_aff_name(a) for a in declared] if declared is not None else list(CANONICAL)
        for e in self._entries.values():
            names += e.keys
        names += [_aff_name(a) for a in extra]
        return [a for a in dict.fromkeys(names) if a]

    def _load_questions(self) -> dict[tuple[str, str], list[str]]:
        rel = self._manifest.get("questions")
        if rel is None:
            return {}
        try:
            path = self._path(rel, what="questions")
        except ValueError as exc:
            self._problem(f"{exc}; no questions", entry="questions", fix="fix the path or remove 'questions'")
            return {}
        assert path is not None
        try:
            with path.open(encoding="utf-8-sig", newline="") as f:
                rows = list(csv.reader(f))
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise FormatError(f"cannot read the questions csv ({exc})", file=path,
                              fix="save it as UTF-8 csv with columns Object, Affordance, Question0..") from exc
        if not rows:
            return {}
        header = [h.strip().lower() for h in rows[0]]
        if "object" not in header or "affordance" not in header:
            raise FormatError(f"the header {rows[0]} lacks an 'Object' or 'Affordance' column", file=path,
                              entry="line 1", fix="use LASO's columns: Object, Affordance, Question0, ..., Question14")
        obj, aff = header.index("object"), header.index("affordance")
        qcols = sorted((int(m.group(1)), i) for i, h in enumerate(header) if (m := re.fullmatch(r"question(\d+)", h)))
        out: dict[tuple[str, str], list[str]] = {}
        for line, row in enumerate(rows[1:], start=2):
            if not any(c.strip() for c in row):
                continue
            if len(row) <= max(obj, aff):
                self._problem("row is too short; left out", file=path, entry=f"line {line}")
                continue
            key = (row[obj].strip().lower(), _aff_name(row[aff]))
            if key in out:
                self._problem(f"a second row for {key[0]!r}, {key[1]!r}; the first is used", file=path,
                              entry=f"line {line}")
                continue
            out[key] = [row[i].strip() for _, i in qcols if i < len(row) and row[i].strip()]
        return out

    def _load_images(self) -> list[InteractionImage]:
        items = self._manifest.get("images", [])
        if not isinstance(items, list):
            self._problem("'images' must be a list; no images", entry="images")
            return []
        out: list[InteractionImage] = []
        for i, item in enumerate(items):
            where = f"images[{i}]"
            try:
                if not isinstance(item, dict):
                    raise ValueError("an image is an object with 'path', 'class' and 'affordance'")
                path = self._path(item.get("path"), what="image")
                cls = item.get("class")
                if cls is None and item.get("instance") in self._entries:
                    cls = self._entries[item["instance"]].object_class
                if path is None or not isinstance(cls, str) or not isinstance(item.get("affordance"), str):
                    raise ValueError("an image needs 'path', 'class' and 'affordance'")
            except ValueError as exc:
                self._problem(f"{exc}; the image is left out", entry=where)
                continue
            boxes = {}
            for name in ("subject_box", "object_box"):
                try:
                    boxes[name] = _box(item[name]) if item.get(name) is not None else None
                except ValueError as exc:
                    self._problem(f"{name}: {exc}; the box is left out", entry=where)
                    boxes[name] = None
                box = boxes[name]
                if box is not None and (box[2] < box[0] or box[3] < box[1]):   # normalised, and said
                    ordered = (min(box[0], box[2]), min(box[1], box[3]), max(box[0], box[2]), max(box[1], box[3]))
                    boxes[name] = ordered
                    self._problem(f"{name} {list(item[name])} has its corners in reverse order; it is read as "
                                  f"{list(ordered)}", entry=where, fix="write boxes as [x1, y1, x2, y2] with "
                                                                          "x1 <= x2 and y1 <= y2")
            meta = {k: v for k, v in item.items() if k not in ("path", "class", "affordance", *boxes)}
            # Boxes are checked against the image's size (its header) when first used, or by ``affviz info``.
            out.append(LazyBoxImage(path=path, affordance=_aff_name(item["affordance"]),
                                    object_class=cls.strip().lower(), meta=meta,
                                    boxes=(boxes["subject_box"], boxes["object_box"]),
                                    on_problem=lambda exc, kind, where=where: self._problem(  # type: ignore[misc]  # mypy#15459
                                        exc.problem, file=self.manifest_path if kind == "box" else exc.file,
                                        entry=where, fix=exc.fix)))
        return out

    def _load_knowledge(self) -> dict[tuple[str, str], dict[str, Any]]:
        """(class, affordance) -> {"human": [3 phrases], "object": sentence} from the ``knowledge`` csv; every image
        of a pair gets its own copy in ``meta["knowledge"]``. Each bad row is a problem at its line, and left out."""
        rel = self._manifest.get("knowledge")
        if rel is None:
            return {}
        if not isinstance(rel, str) or not rel:
            self._problem(f"'knowledge' must be the path of a csv, got {rel!r}; no knowledge text", entry="knowledge",
                          fix='e.g. "knowledge": "knowledge.csv"')
            return {}
        path = self.root / rel
        try:
            size = path.stat().st_size if path.is_file() else None
            data = path.read_bytes() if size is not None and size <= MAX_KNOWLEDGE_BYTES else None
        except OSError as exc:
            self._problem(f"cannot read the knowledge file ({exc.strerror}); no knowledge text", file=path)
            return {}
        if size is None:
            self._problem(f"its knowledge file {rel} does not exist; no knowledge text", entry="knowledge",
                          fix="fix the path (relative to the dataset folder) or remove 'knowledge'")
            return {}
        if data is None:
            self._problem(f"is {size / 1e6:.0f} MB; affviz reads knowledge files up to {MAX_KNOWLEDGE_BYTES >> 20} MB; "
                          "no knowledge text", file=path, fix="one row per (class, affordance) is a few kB")
            return {}
        try:
            text = data.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            bad_line = data[:exc.start].count(b"\n") + 1
            self._problem(f"not UTF-8 text (byte {exc.start} of the file); no knowledge text", file=path,
                          entry=f"line {bad_line}", fix="save the csv as UTF-8")
            return {}
        out: dict[tuple[str, str], dict[str, Any]] = {}
        first_line: dict[tuple[str, str], int] = {}
        classes = {e.object_class for e in self._entries.values()} | {im.object_class for im in self._images}
        reader = csv.reader(io.StringIO(text, newline=""))
        header: list[str] | None = None
        line = start = 1

        def row_problem(message: str, fix: str = _KNOWLEDGE_FIX) -> None:
            self._problem(f"{message}; the row is left out", file=path, entry=f"line {start}", fix=fix)

        try:
            for row in reader:
                # A row starts on the line after the previous one ended (a quoted field may span lines).
                line, start = reader.line_num + 1, line
                if not any(c.strip() for c in row):
                    continue
                if header is None:
                    header = [h.strip().lower() for h in row]
                    missing = [c for c in KNOWLEDGE_COLUMNS if c not in header]
                    if missing:
                        self._problem(f"the header {row} lacks the column(s) {', '.join(missing)}; no knowledge text",
                                      file=path, entry=f"line {start}", fix=f"start the csv with the line "
                                                                            f"{','.join(KNOWLEDGE_COLUMNS)}")
                        return {}
                    cols = [header.index(c) for c in KNOWLEDGE_COLUMNS]
                    continue
                if len(row) <= max(cols):
                    row_problem(f"the row has {len(row)} fields, fewer than the {len(header)} columns")
                    continue
                cls, aff, human, sentence = (row[i].strip() for i in cols)
                key = (cls.lower(), _aff_name(aff))
                if key[0] not in classes:
                    row_problem(f"no sample or image has the class {cls!r}",
                                fix=f"use one of the dataset's classes: {', '.join(sorted(c for c in classes if c))}")
                    continue
                if key[1] not in self.affordances:
                    row_problem(f"{aff!r} is not an affordance of this dataset",
                                fix=f"use one of {', '.join(self.affordances)}")
                    continue
                phrases = [p.strip() for p in human.split(",")]
                if len(phrases) != HUMAN_PHRASES or not all(phrases):
                    empty = " (some empty)" if not all(phrases) else ""
                    row_problem(f"the human field {human!r} splits on ',' into {len(phrases)} phrases{empty}, "
                                f"expected {HUMAN_PHRASES} non-empty ones")
                    continue
                if not sentence:
                    row_problem("the object field is empty")
                    continue
                if key in out:
                    self._problem(f"a second row for {key[0]!r}, {key[1]!r} (the first is on line {first_line[key]}); "
                                  "the first is used", file=path, entry=f"line {start}",
                                  fix="keep one row per (class, affordance)")
                    continue
                out[key], first_line[key] = {"human": phrases, "object": sentence}, start
        except csv.Error as exc:   # e.g. a NUL byte; the rows before it are kept
            self._problem(f"cannot read the csv from here on ({exc}); the rows after it are left out", file=path,
                          entry=f"line {reader.line_num}", fix=_KNOWLEDGE_FIX)
        if header is None:
            self._problem("the knowledge csv is empty; no knowledge text", file=path, fix=_KNOWLEDGE_FIX)
        for im in self._images:
            found = self._knowledge_of(out, im.object_class or "", im.affordance)
            if found is not None:
                im.meta["knowledge"] = found
        return out

    @staticmethod
    def _knowledge_of(table: dict[tuple[str, str], dict[str, Any]], cls: str, aff: str) -> dict[str, Any] | None:
        k = table.get((cls, aff))
        return {"human": list(k["human"]), "object": k["object"]} if k is not None else None

    def knowledge(self, object_class: str, affordance: str) -> dict[str, Any] | None:
        """The knowledge text of a (class, affordance): ``{"human": [3 phrases], "object": sentence}`` (a fresh copy),
        or None when the knowledge csv has no row for it."""
        return self._knowledge_of(self._knowledge, object_class.strip().lower(), _aff_name(affordance))

    # --- reading -----------------------------------------------------------------------------------------
    def sample_ids(self) -> list[str]:
        return list(self._entries)

    def sample_split(self, sample_id: str) -> str:
        return self._entries[sample_id].split

    def sample_class(self, sample_id: str) -> str:
        return self._entries[sample_id].object_class

    def _geometry(self, e: _Entry, *, with_mesh: bool) -> tuple[np.ndarray, Mesh | None]:
        """(points, mesh). An unreadable mesh is fatal only when the points come from it."""
        mesh = None
        if e.mesh is not None and (with_mesh or e.points is None):
            try:
                mesh = read_mesh(e.mesh)
            except FormatError as exc:
                self._problem(exc.problem, file=exc.file, entry=f"sample {e.id!r}", fix=exc.fix)
                if e.points is None:
                    raise FormatError(exc.problem, file=exc.file, entry=f"sample {e.id!r}", fix=exc.fix) from exc
        if e.points is not None:
            return self._points_from_file(e), mesh
        assert mesh is not None
        try:
            return sample_surface(mesh.vertices, mesh.faces, self.num_points, seed=_seed(e.id)), mesh
        except ValueError as exc:
            raise FormatError(str(exc), file=e.mesh, entry=f"sample {e.id!r}", fix=_MESH_FIX) from exc

    def read_sample(self, sample_id: str) -> Sample:
        e = self._entries[sample_id]
        points, mesh = self._geometry(e, with_mesh=True)
        e.num_points = len(points)
        cls = e.object_class
        return Sample(
            id=e.id, object_class=e.object_class, split=e.split,
            points=np.ascontiguousarray(points, dtype=np.float32),
            labels=self._load_labels(e, len(points)),
            questions={a: list(q) for (c, a), q in self._questions.items() if c == cls},
            images=[im for im in self._images if im.object_class == cls],
            mesh=mesh, meta=dict(e.meta))

    def _labelled(self, e: _Entry, order: dict[str, int]) -> list[str]:
        if e.labels is None or e.labels_error is not None:
            return []
        if e.positive is None:
            if e.num_points is None:  # check_points=False: the point count is only known from the file
                e.num_points = len(self._points_from_file(e))
            self._load_labels(e, e.num_points)
        return sorted(e.positive or (), key=lambda a: order.get(a, len(order)))

    def tasks(self, split: str | None = None) -> list[Task]:
        """One task per (sample, affordance with a point >= 0.5), in sample then vocabulary order.

        Query: the (class, affordance)'s Question0, and its first image showing another instance (else any), and
        its knowledge text (the ``knowledge`` csv's row).
        """
        out = []
        order = {a: i for i, a in enumerate(self.affordances)}
        for e in self._entries.values():
            if split is not None and e.split != split:
                continue
            try:
                labelled = self._labelled(e, order)
            except FormatError:
                continue  # recorded as a problem; the sample cannot be evaluated
            cls = e.object_class
            for aff in labelled:
                questions = self._questions.get((cls, aff), [])
                images = [im for im in self._images if im.object_class == cls and im.affordance == aff]
                image = next((im for im in images if im.meta.get("instance") != e.id), images[0] if images else None)
                out.append(Task(id=f"{e.id}/{aff}", sample_id=e.id, affordance=aff, split=e.split,
                                question=questions[0] if questions else None, image=image,
                                knowledge=self.knowledge(cls, aff)))
        return out

    # --- writing -----------------------------------------------------------------------------------------
    def _inside_root(self, path: Path) -> bool:
        return path.resolve().is_relative_to(self.root.resolve())

    def check_writable(self, sample_id: str, affordance: str) -> None:
        e = self._entries[sample_id]
        where = dict(entry=f"sample {sample_id!r}, affordance {affordance!r}")
        if e.labels_error is not None:
            raise ReadOnlyError(f"cannot save labels: {e.labels_error}", file=e.labels or self.manifest_path,
                                **where, fix="fix the labels file or the manifest entry, then reopen")
        if e.labels is not None and not self._inside_root(e.labels):
            raise ReadOnlyError("the labels file lies outside the dataset folder; affviz writes only inside it",
                                file=e.labels, **where, fix="move the labels file into the dataset folder")
        if affordance in e.bad:
            key = e.keys.get(affordance, affordance)
            raise LabelError(f"the stored array {key!r} is unusable ({e.bad[affordance]}); not overwriting it",
                             file=e.labels, **where, fix="fix or remove that array in the file, then reopen")

    def target_files(self, sample_id: str, affordance: str) -> list[Path]:
        e = self._entries[sample_id]
        return [self.manifest_path, e.labels or self.root / "labels", *([] if e.points else [self.root / "points"])]

    def widening(self, sample_id: str, affordance: str, values: np.ndarray) -> str | None:
        e = self._entries[sample_id]
        key = e.keys.get(affordance)
        if e.labels is None or key is None:
            return None
        try:
            with np.load(e.labels, allow_pickle=False) as z:
                stored = z[key]
        except Exception:  # noqa: BLE001 — unreadable: check_writable has refused it already
            return None
        if np.issubdtype(stored.dtype, np.floating):
            return None
        return f"{e.labels.name}: {key!r} stored as {stored.dtype}, which cannot hold soft scores: widened to float32"

    def _new_file(self, folder: str, sample_id: str, suffix: str) -> Path:
        """A path for a file affviz adds: never one that exists or that another sample already names."""
        taken = {self.manifest_path.resolve(), *self._claimed}
        for e in self._entries.values():
            taken.update(p.resolve() for p in (e.points, e.mesh, e.labels) if p is not None)
        base = f"{folder}/{_safe_rel(sample_id)}"
        path, n = self.root / f"{base}{suffix}", 1
        while path.exists() or path.resolve() in taken:
            path, n = self.root / f"{base}-{n}{suffix}", n + 1
        self._claimed.add(path.resolve())
        return path

    def _rel(self, path: Path) -> str:
        """The posix path relative to the dataset folder, as the manifest holds it (absolute if outside)."""
        try:
            return path.resolve().relative_to(self.root.resolve()).as_posix()
        except ValueError:
            return str(path)

    def _write_manifest(self, store: Store) -> None:
        indent: int | str | None = 2
        if self._text is not None:  # keep the file's own indentation (a one-line manifest stays one line)
            m = re.search(r"\n([ \t]+)\S", self._text)
            indent = m.group(1) if m else (None if "\n" not in self._text.strip() else 2)
        text = json.dumps(self._manifest, indent=indent, ensure_ascii=False) + "\n"
        replace_creating_folder(store, self.manifest_path, lambda f: f.write(text.encode("utf-8")))
        self._text, self._on_disk, self._dirty = text, True, False

    @staticmethod
    def _write_npz(src: Path | None, updates: dict[str, np.ndarray]) -> Callable[[BinaryIO], None]:
        """A writer of ``src`` with ``updates`` replaced or added; every other member is copied byte for byte."""
        def write(f: BinaryIO) -> None:
            todo = dict(updates)
            compress = zipfile.ZIP_STORED
            with zipfile.ZipFile(f, "w", allowZip64=True) as out:
                if src is not None:
                    with zipfile.ZipFile(src) as old:
                        for info in old.infolist():
                            key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                            compress = max(compress, info.compress_type)
                            data = _npy_bytes(todo.pop(key)) if key in todo else old.read(info)
                            member = zipfile.ZipInfo(info.filename, info.date_time)
                            member.external_attr = info.external_attr
                            out.writestr(member, data, compress_type=info.compress_type)
                for key, arr in todo.items():  # new channels, compressed like the rest of the file
                    out.writestr(f"{key}.npy", _npy_bytes(arr), compress_type=compress)
        return write

    def add_affordance(self, name: str, store: Store) -> str:
        """Add ``name`` to the manifest's ``affordances`` list (written at once; a plain folder gets its manifest).
        Returns the stored name; a name already there is returned as it is."""
        if not isinstance(name, str) or not name.strip():
            raise LabelError("give an affordance name (e.g. 'hang')")
        aff = re.sub(r"\s+", "_", _aff_name(name))
        if len(aff) > 64 or not _AFF_NAME.fullmatch(aff):
            raise LabelError(f"{name.strip()[:80]!r} is not an affordance name: use letters, digits, '_' and '-' "
                             "(at most 64 characters)", fix="e.g. 'hang' or 'wrap_grasp'")
        if aff in self.affordances:
            return aff
        declared = self._manifest.get("affordances")
        if not isinstance(declared, list):   # until now the vocabulary was implied: write it out, with the new name
            self._manifest["affordances"] = declared = list(self.affordances)
        declared.append(aff)
        self._write_manifest(store)
        self.affordances.append(aff)
        return aff

    def write_labels(self, changes: Changes, store: Store) -> None:
        for sid, channels in changes.items():  # journal replays reach here without Dataset's check
            for aff in channels:
                self.check_writable(sid, aff)
        if not self._on_disk:
            # First save of a plain folder: list what was found before adding any file, so that a crash in
            # between can never make an added points/labels file look like another scanned sample.
            self._write_manifest(store)
        declared = self._manifest.get("affordances")
        self._claimed = set()  # names given out by a failed call that wrote nothing are free again
        for sid, channels in changes.items():
            e = self._entries[sid]
            if e.points is None:
                # Labels are per point: pin the sampled points the labels were drawn on.
                pts, _ = self._geometry(e, with_mesh=False)
                path = self._new_file("points", sid, ".npy")
                replace_creating_folder(store, path, lambda f, pts=pts: np.save(f, pts, allow_pickle=False))  # type: ignore[misc]  # mypy#15459
                e.points, e.raw["points"], self._dirty = path, self._rel(path), True
            src = e.labels
            old: dict[str, np.ndarray] = {}
            if src is not None:
                with np.load(src, allow_pickle=False) as z:
                    old = {k: z[k] for k in z.files if _aff_name(k) in channels}
            updates = {}
            for aff, values in channels.items():
                key = e.keys.get(aff, aff)
                prev = old.get(key)
                if prev is not None and np.issubdtype(prev.dtype, np.floating):  # keep the file's dtype and shape
                    updates[key] = values.astype(prev.dtype).reshape(prev.shape)
                else:
                    updates[key] = np.asarray(values, dtype=np.float32)
            path = src or self._new_file("labels", sid, ".npz")
            replace_creating_folder(store, path, self._write_npz(src, updates))
            if src is None:
                e.labels, e.raw["labels"], self._dirty = path, self._rel(path), True
            for aff in channels:
                e.keys.setdefault(aff, aff)
                if isinstance(declared, list) and aff not in {_aff_name(a) for a in declared}:
                    declared.append(aff)
                    self._dirty = True
            e.positive = None
        if self._dirty:  # kept set when this fails, so the retry of the pending edits writes it
            self._write_manifest(store)


def detect(root: Path) -> bool:
    """An ``affviz.json`` manifest, or at least one mesh / point-cloud file anywhere below (hidden folders skipped)."""
    root = Path(root)
    return (root / MANIFEST).is_file() or next(_walk_geometry(root), None) is not None


def open(root: Path, *, num_points: int = DEFAULT_NUM_POINTS, check_points: bool = True,  # noqa: A001 - the registry's name
         affordances: Sequence[str] = ()) -> NativeBackend:
    """Open a native affviz folder (with ``affviz.json``) or a plain folder of meshes and point clouds.

    ``num_points``: points sampled from the surface of a sample that has a mesh but no points file (2048).
    ``check_points``: read every points file on opening and leave out samples whose points are unreadable or not
    finite (True); with False those are found when the sample is read (``FormatError``).
    ``affordances``: extra affordance names to offer for labelling, beyond the manifest's and the label files'.
    """
    return NativeBackend(Path(root), num_points=num_points, check_points=check_points, affordances=affordances)
