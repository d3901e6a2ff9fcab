"""Articulated datasets (issue 13): a folder of PartNet-Mobility object folders, as ``affviz.articulated`` keeps them.

Layout (docs/formats.md §7)::

    D/<object_id>/mobility.urdf, textured_objs/, semantics.txt, meta.json    one object (affviz.articulated.partnet)
    D/<object_id>/actionability/<primitive>.npz                              a label (affviz.articulated.actionability)
    D/split.json   {"train": [ids], "test": [ids]}                           absent: every object is "test"

- A **sample** is one object, id = its folder's name, class = meta.json's ``model_cat`` (``"object"`` without one),
  split from split.json. Its points are the points its stored labels refer to (the ``points`` array of its first
  actionability file, with that file's joint state); an object with no label gets ``num_points`` surface points at
  joint state 0 (as modelled: drawers shut), ``ArticulatedDataset.surface(object_id, n=num_points, seed=seed)``.
- The **channels** are the primitives (pushing, pushing-up, pushing-left, pulling, pulling-up, pulling-left, and any
  other name an ``actionability/*.npz`` has): the ``values`` array of ``<primitive>.npz`` is the channel.
- The objects face **+x** (``front``; z up): the viewer's Front preset looks from +x, its default view from +x
  turned 30 degrees about z towards +y, a little above.
- ``Sample.mesh`` is the posed link meshes; ``Sample.meta`` holds the part structure (``Sample`` has no field for
  per-point part labels): ``point_links`` / ``point_parts`` (N,) str — each point's link and its part name from
  semantics.txt — plus ``parts`` (link → part name), ``joints`` (movable joints with their limits) and ``joint_state``.
- **Tasks**: one per (object, primitive) whose label has a point >= 0.5, id ``"{object_id}/{primitive}"``, no query.
- **Writing back** replaces only the ``values`` member of ``<primitive>.npz`` (same dtype and shape; every other
  member copied byte for byte). A primitive the object has no file for gets a new one holding the sample's points and
  links, ``values``, ``joint_names`` / ``qpos``, ``radius`` and ``trials`` = 0 (labelled by hand).
- An object whose URDF (or semantics.txt, meta.json) cannot be read is left out with a problem naming the file; a
  label file that is unreadable, holds another number of points, or other points than the sample's, is a problem
  and its channel is read-only.

numpy, trimesh (for the surface, when first read) and the standard library only: opening never loads SAPIEN.
"""
from __future__ import annotations

import io
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from affviz.articulated.actionability import RADIUS
from affviz.articulated.dataset import SPLITS, ArticulatedDataset
from affviz.articulated.partnet import ArticulatedObject, is_partnet_folder
from affviz.core.arrays import label_problem, read_npz_member
from affviz.core.errors import FormatError, LabelError, Problem
from affviz.core.sample import Mesh, Sample, Task
from affviz.formats.base import Backend, Changes, narrowing, replace_creating_folder
from affviz.store import Store

NAME = "partnet"
# affviz.articulated.sim.PRIMITIVES (not imported: that module loads SAPIEN), in its order.
PRIMITIVES = ("pushing", "pushing-up", "pushing-left", "pulling", "pulling-up", "pulling-left")
DEFAULT_NUM_POINTS = 10000
DEFAULT_CLASS = "object"
LABELS = "actionability"


def detect(root: Path) -> bool:
    """A folder (without an ``affviz.json`` manifest) holding at least one object folder with a mobility.urdf."""
    root = Path(root)
    if not root.is_dir() or (root / "affviz.json").is_file() or is_partnet_folder(root):
        return False
    try:
        return any(p.is_dir() and not p.name.startswith(".") and is_partnet_folder(p) for p in root.iterdir())
    except OSError:
        return False


def open(root: Path, *, num_points: int = DEFAULT_NUM_POINTS, seed: int = 0) -> PartnetBackend:  # noqa: A001
    """Open an articulated dataset folder. ``num_points`` / ``seed``: the surface points of an object that has no
    stored label (10000, 0: what ``write_actionability`` samples by default, so its labels fall on the same points)."""
    return PartnetBackend(Path(root), num_points=num_points, seed=seed)


@dataclass
class _Geometry:
    points: np.ndarray          # (N, 3) float32
    links: np.ndarray           # (N,) str
    qpos: dict[str, float]
    source: Path | None         # the label file the points come from (None: sampled here)


def _write_npz(src: Path, key: str, arr: np.ndarray) -> Callable[[BinaryIO], None]:
    """A writer of ``src`` with member ``key`` replaced by ``arr``; every other member is copied byte for byte."""
    def write(f: BinaryIO) -> None:
        buf = io.BytesIO()
        np.save(buf, arr, allow_pickle=False)
        with zipfile.ZipFile(src) as old, zipfile.ZipFile(f, "w", allowZip64=True) as out:
            for info in old.infolist():
                data = buf.getvalue() if info.filename in (key, f"{key}.npy") else old.read(info)
                member = zipfile.ZipInfo(info.filename, info.date_time)
                member.external_attr = info.external_attr
                out.writestr(member, data, compress_type=info.compress_type)
    return write


def _new_npz(arrays: dict[str, Any]) -> Callable[[BinaryIO], None]:  # Any: savez's stub types **kwds as bool
    def write(f: BinaryIO) -> None:
        np.savez_compressed(f, **arrays)
    return write


class PartnetBackend(Backend):
    format = NAME
    up = "+z"   # PartNet-Mobility's mobility.urdf poses objects z-up (SAPIEN's frame)
    front = "+x"   # the objects face +x (scripts/make_articulated_demo.py turns them so): doors and drawers seen
    view_turn = 30.0   # the default view also shows a side, so a drawer sliding out is seen

    def __init__(self, root: Path, *, num_points: int = DEFAULT_NUM_POINTS, seed: int = 0):
        self.root = root
        self.problems: list[Problem] = []
        self._num_points, self._seed = int(num_points), int(seed)
        self._data = ArticulatedDataset(root)     # FormatError (no object folder, unusable split.json): stops
        self._objects: dict[str, ArticulatedObject] = {}
        for oid in self._data.ids:
            try:
                self._objects[oid] = self._data.object(oid)
            except FormatError as exc:
                self.problems.append(Problem(f"{exc.problem}; object {oid!r} is left out", file=exc.file,
                                             entry=exc.entry, fix=exc.fix))
        if not self._objects:
            raise FormatError("none of its object folders can be read (see the problems above)", file=root,
                              fix=str(self.problems[0]) if self.problems else None)
        self._ids = [oid for oid in self._data.ids if oid in self._objects]
        stored = {oid: self._stored_names(oid) for oid in self._ids}
        extra = sorted({n for names in stored.values() for n in names} - set(PRIMITIVES))
        self.affordances = [*PRIMITIVES, *extra]
        self._files: dict[str, dict[str, Path]] = {
            oid: {p: self._data.actionability_file(oid, p) for p in self.affordances if p in names}
            for oid, names in stored.items()}
        self.classes = sorted({self.sample_class(oid) for oid in self._ids})
        self.splits = [s for s in SPLITS if any(self._data.split(oid) == s for oid in self._ids)]
        self._geometry: dict[str, _Geometry] = {}
        self._bad: dict[tuple[str, str], str] = {}     # (object, primitive) -> why its file cannot be written
        self._reported: set[tuple[str, str]] = set()

    def _stored_names(self, oid: str) -> list[str]:
        folder = self._data.folder / oid / LABELS
        if not folder.is_dir():
            return []
        return sorted(p.stem for p in folder.glob("*.npz") if not p.name.startswith(".") and p.is_file())

    def _problem(self, key: tuple[str, str], message: str, *, file: Path, fix: str | None = None) -> None:
        self._bad[key] = message
        if key not in self._reported:   # a sample read again (cache, reopen) does not repeat its problems
            self._reported.add(key)
            self.problems.append(Problem(message, file=file, entry=f"object {key[0]!r}", fix=fix))

    # --- reading --------------------------------------------------------------------------------------------
    def sample_ids(self) -> list[str]:
        return list(self._ids)

    def sample_split(self, sample_id: str) -> str:
        return self._data.split(sample_id)

    def sample_class(self, sample_id: str) -> str:
        return self._objects[sample_id].category or DEFAULT_CLASS

    def _points_of(self, oid: str) -> _Geometry:
        """The sample's points: those of its first readable label file, else sampled on its surface at rest."""
        if oid in self._geometry:
            return self._geometry[oid]
        obj = self._objects[oid]
        for prim, path in self._files[oid].items():
            try:
                with np.load(path, allow_pickle=False) as z:
                    points = read_npz_member(z, "points", name=path)
                    links = read_npz_member(z, "links", name=path)
                    names = read_npz_member(z, "joint_names", name=path)
                    qpos = read_npz_member(z, "qpos", name=path)
            except (FormatError, OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
                why = exc.problem if isinstance(exc, FormatError) else str(exc)
                self._problem((oid, prim), f"cannot read the label file ({why}); the {prim!r} channel is left out",
                              file=path, fix="write it again with affviz.articulated.actionability")
                continue
            n = len(points) if points.ndim == 2 else -1
            if n < 2 or points.shape[1] != 3 or links.shape != (n,) or names.shape != qpos.shape \
                    or points.dtype.kind != "f" or qpos.dtype.kind not in "fiu" or not np.isfinite(points).all():
                self._problem((oid, prim), f"its points are not (N, 3) finite numbers with one link name each "
                              f"(points {points.shape}, links {links.shape}); the {prim!r} channel is left out",
                              file=path, fix="write it again with affviz.articulated.actionability")
                continue
            state = dict(zip(names.astype(str).tolist(), qpos.astype(float).tolist()))
            strange = sorted(set(state) - {j.name for j in obj.movable_joints}) + \
                sorted(set(links.astype(str).tolist()) - {lk.name for lk in obj.links})
            if strange:
                self._problem((oid, prim), f"names {strange[0]!r}, which is no movable joint or link of the object; "
                              f"the {prim!r} channel is left out", file=path,
                              fix="write it again with affviz.articulated.actionability")
                continue
            geo = _Geometry(points.astype(np.float32), links.astype(str), state, path)
            break
        else:
            state = {j.name: 0.0 for j in obj.movable_joints}
            points, links = self._data.surface(oid, state, n=self._num_points, seed=self._seed)
            geo = _Geometry(points, links.astype(str), state, None)
        self._geometry[oid] = geo
        return geo

    def _labels(self, oid: str) -> dict[str, np.ndarray]:
        geo = self._points_of(oid)
        out: dict[str, np.ndarray] = {}
        for prim, path in self._files[oid].items():
            if (oid, prim) in self._bad:
                continue
            try:
                with np.load(path, allow_pickle=False) as z:
                    values = read_npz_member(z, "values", name=path)
                    points = geo.points if path == geo.source else read_npz_member(z, "points", name=path)
            except (FormatError, OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
                why = exc.problem if isinstance(exc, FormatError) else str(exc)
                self._problem((oid, prim), f"cannot read the label file ({why}); the {prim!r} channel is left out",
                              file=path, fix="write it again with affviz.articulated.actionability")
                continue
            if points.shape != geo.points.shape or not np.array_equal(points.astype(np.float32), geo.points):
                self._problem((oid, prim), f"labels other points than the object's other labels ({len(points)} points "
                              f"vs {len(geo.points)} in {geo.source.name if geo.source else 'the surface sample'}); "
                              f"the {prim!r} channel is left out", file=path,
                              fix="write every label of an object with the same n, seed and joint state")
                continue
            fault = label_problem(values, len(geo.points))
            if fault is not None:
                self._problem((oid, prim), f"its values {fault}; the {prim!r} channel is left out", file=path,
                              fix="labels are soft scores in [0, 1], one per point")
                continue
            out[prim] = np.asarray(values, dtype=np.float32).reshape(-1)
        return out

    def read_sample(self, sample_id: str) -> Sample:
        obj = self._objects[sample_id]
        geo = self._points_of(sample_id)
        labels = self._labels(sample_id)
        meshes = self._data.link_meshes(sample_id)
        vertices, faces, _ = meshes.posed(geo.qpos)
        parts = obj.parts
        meta = {
            "object_id": sample_id, "folder": str(obj.folder), "urdf": str(obj.urdf),
            "joint_state": dict(geo.qpos), "points_from": str(geo.source) if geo.source else "surface",
            "parts": dict(parts),
            "joints": [{"name": j.name, "kind": j.kind, "parent": j.parent, "child": j.child, "axis": j.axis,
                        "lower": j.limit_lower, "upper": j.limit_upper, "part": j.semantic}
                       for j in obj.movable_joints],
            "point_links": geo.links,
            "point_parts": np.array([parts.get(lk) or "" for lk in geo.links.tolist()], dtype=str),
        }
        return Sample(id=sample_id, object_class=self.sample_class(sample_id), split=self.sample_split(sample_id),
                      points=geo.points, labels=labels,
                      mesh=Mesh(vertices.astype(np.float32), faces, path=obj.urdf), meta=meta)

    def tasks(self, split: str | None = None) -> list[Task]:
        """One per (object, primitive) with a point >= 0.5, in object then primitive order; no query."""
        out = []
        for oid in self._ids:
            if not self._files[oid] or (split is not None and self.sample_split(oid) != split):
                continue
            try:
                labels = self._labels(oid)
            except FormatError:
                continue   # the object's surface cannot be read: a problem when the sample is read
            out += [Task(id=f"{oid}/{p}", sample_id=oid, affordance=p, split=self.sample_split(oid))
                    for p, v in labels.items() if np.any(v >= 0.5)]
        return out

    # --- writing --------------------------------------------------------------------------------------------
    def _path(self, sample_id: str, affordance: str) -> Path:
        return self._data.actionability_file(sample_id, affordance)

    def check_writable(self, sample_id: str, affordance: str) -> None:
        self._labels(sample_id)   # finds the unusable files
        why = self._bad.get((sample_id, affordance))
        if why is not None:
            raise LabelError(f"the stored label is unusable ({why}); not overwriting it",
                             file=self._path(sample_id, affordance), entry=f"object {sample_id!r}",
                             fix="fix or move the file aside, then reopen")

    def target_files(self, sample_id: str, affordance: str) -> list[Path]:
        # This channel's file, then the object's other label files: Dataset watches these for outside changes.
        own = self._path(sample_id, affordance)
        return [own, *(p for p in self._files[sample_id].values() if p != own)]

    def widening(self, sample_id: str, affordance: str, values: np.ndarray) -> str | None:
        path = self._files[sample_id].get(affordance)
        if path is None:
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                why = narrowing(read_npz_member(z, "values", name=path), values)
        except (FormatError, OSError, ValueError, EOFError, zipfile.BadZipFile):
            return None    # check_writable refuses it
        return f"{path.name}: 'values' {why}" if why else None

    def write_labels(self, changes: Changes, store: Store) -> None:
        for sid, channels in changes.items():   # journal replays reach here without Dataset's check
            for aff in channels:
                self.check_writable(sid, aff)
        for sid, channels in changes.items():
            geo = self._points_of(sid)
            for aff, values in channels.items():
                values = np.asarray(values, dtype=np.float32).reshape(-1)
                path = self._path(sid, aff)
                if aff in self._files[sid]:
                    with np.load(path, allow_pickle=False) as z:
                        old = read_npz_member(z, "values", name=path)
                    if old.size != len(values):
                        raise FormatError(f"changed since it was opened: 'values' has {old.size} values, expected "
                                          f"{len(values)}", file=path, fix="re-open the dataset and save again")
                    new = values.astype(old.dtype).reshape(old.shape) if old.dtype.kind == "f" else values
                    store.replace(path, _write_npz(path, "values", new))
                else:
                    arrays = {"points": geo.points, "links": geo.links, "values": values,
                              "joint_names": np.array(list(geo.qpos), dtype=str),
                              "qpos": np.array(list(geo.qpos.values()), dtype=np.float64),
                              "radius": np.float64(RADIUS), "trials": np.int64(0)}
                    replace_creating_folder(store, path, _new_npz(arrays))
                    self._files[sid][aff] = path
                    if geo.source is None:
                        geo.source = path
