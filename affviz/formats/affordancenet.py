"""3D AffordanceNet (Deng et al., CVPR 2021) — docs/formats.md §4.

One folder of pickles, each a list of ``{shape_id, "semantic class", affordance, ...}`` dicts:

- ``full_shape_{split}_data.pkl``: ``full_shape = {coordinate (N, 3), label {name: (N,) or (N, 1)}}``. A sample per
  entry, id ``"{split}/{shape_id}"`` (``"{split}/{shape_id}#{index}"`` for every entry of a shape_id that repeats in
  its file). The only part affviz writes: ``label[name]`` arrays are replaced in place (same dtype and shape; same
  list, keys, pickle protocol and numpy module names).
- ``partial_{split}_data.pkl``: ``partial = {view_id: {coordinate, label}}``: read-only samples
  ``"partial/{split}/{shape_id}/{view_id}"`` in split ``"partial/{split}"``.
- ``rotate_{split}_data.pkl``: ``rotate = {"z" | "so3": {rot_id: 3x3}}``; entry i rotates entry i of
  ``full_shape_{split}_data.pkl``. Read-only samples ``"rotate/{split}/{shape_id}/{axis}/{rot_id}"`` in split
  ``"rotate/{split}"``, points ``(R @ P.T).T`` as the reference loader computes them, labels of that full shape.
- Anything else (``semi_label_*.pkl``, ``semi_unlabel_*.pkl``, ...) is ignored.

Label names are mapped to canonical ones (``displaY`` -> ``display``, ``openable`` -> ``open``...) and written back
under their stored names. Tasks: one per (sample, affordance) whose channel has at least one point >= 0.5 (the
field's binarisation; channels without a positive point have no AUC/aIoU), id ``"{split}/{index}/{affordance}"``
(``"partial/{split}/{index}/{view_id}/{aff}"``, ``"rotate/{split}/{index}/{axis}/{rot_id}/{aff}"``), no question.
"""
from __future__ import annotations

import re
from collections import Counter
from collections.abc import Iterable
from math import isfinite
from pathlib import Path
from typing import Any

import numpy as np

from affviz.core.affordances import canonical
from affviz.core.arrays import label_problem
from affviz.core.errors import AffvizError, FormatError, LabelError, Problem, ReadOnlyError
from affviz.core.sample import Sample, Task
from affviz.formats._pickle import PickleStyle, dump_pickle, load_pickle, pickle_style, like_stored, sumsq
from affviz.formats.base import Backend, Changes, finite_points, narrowing
from affviz.store import Store

NAME = "affordancenet"
PARTS = ("full", "partial", "rotate")
_FILE = re.compile(r"^(full_shape|partial|rotate)_(\w+?)_data\.pkl$")
_KIND = {"full_shape": "full", "partial": "partial", "rotate": "rotate"}
_SPLIT_ORDER = {"train": 0, "val": 1, "test": 2}
# The release's label names (column order) as stored, and in canonical spelling.
LABEL_NAMES = ("grasp", "contain", "lift", "openable", "layable", "sittable", "support", "wrap_grasp", "pourable",
               "move", "displaY", "pushable", "pull", "listen", "wear", "press", "cut", "stab")
AFFORDANCES = ("grasp", "contain", "lift", "open", "lay", "sit", "support", "wrap_grasp", "pour", "move", "display",
               "push", "pull", "listen", "wear", "press", "cut", "stab")


def _files(root: Path) -> dict[str, dict[str, Path]]:
    """kind -> split -> file, splits in train/val/test order then by name."""
    found: dict[str, dict[str, Path]] = {k: {} for k in PARTS}
    for p in sorted(Path(root).glob("*_data.pkl"), key=lambda p: p.name):
        m = _FILE.match(p.name)
        if m and p.is_file():
            found[_KIND[m.group(1)]][m.group(2)] = p
    return {k: dict(sorted(v.items(), key=lambda kv: (_SPLIT_ORDER.get(kv[0], 3), kv[0]))) for k, v in found.items()}


def detect(root: Path) -> bool:
    return any(_files(root).values())


def open(root: Path, *, parts: Iterable[str] = PARTS, trusted: bool = False) -> AffordanceNetBackend:  # noqa: A001
    """Open a 3D AffordanceNet folder.

    ``parts``: which files to load, any of ``"full"``, ``"partial"``, ``"rotate"`` (the partial files are several
    times the size of the full ones: ``parts=("full", "rotate")`` opens much faster). ``trusted``: unpickle with
    plain ``pickle`` (allows classes other than numpy arrays and builtins).
    """
    return AffordanceNetBackend(Path(root), parts=tuple(parts), trusted=trusted)


class _Cloud:
    """A validated (coordinate, label) pair of one entry: where it is and which channels are usable."""

    __slots__ = ("coordinate", "label", "channels", "positive")

    def __init__(self, coordinate: np.ndarray, label: dict, channels: dict[str, str]):
        self.coordinate = coordinate
        self.label = label
        self.channels = channels          # canonical -> stored name, in stored order
        self.positive: list[str] | None = None   # channels with a point >= 0.5, computed by the first tasks()

    def positives(self) -> list[str]:
        if self.positive is None:
            self.positive = [aff for aff, name in self.channels.items()
                             if (a := np.asarray(self.label[name])).size and a.max() >= 0.5]
        return self.positive


class AffordanceNetBackend(Backend):
    format = NAME
    up = "+y"   # ShapeNet / PartNet objects are y-up

    def __init__(self, root: Path, *, parts: tuple[str, ...] = PARTS, trusted: bool = False):
        unknown = [p for p in parts if p not in PARTS]
        if unknown:
            raise AffvizError(f"unknown 3D AffordanceNet part(s) {unknown}", file=root,
                              fix=f"choose from {', '.join(PARTS)}")
        self.root = root
        self.problems: list[Problem] = []
        files = _files(root)
        if not files["full"] and not files["partial"]:
            raise FormatError("no full_shape_{split}_data.pkl or partial_{split}_data.pkl", file=root,
                              fix="point at the 3D AffordanceNet folder holding full_shape_train_data.pkl")
        self._lists: dict[tuple[str, str], list] = {}       # (kind, split) -> the loaded list
        self._style: dict[str, PickleStyle] = {}             # full split -> how its file was pickled
        # sample id -> (kind, split, index, cloud, extra); extra: view id, or (axis, rot_id, 3x3, full sample id)
        self._samples: dict[str, tuple[str, str, int, _Cloud, Any]] = {}
        self._full_index: dict[tuple[str, int], str] = {}    # (split, index) -> full sample id
        self._class: dict[str, str] = {}
        self._by_split: dict[str, list[str]] = {}            # split name -> sample ids
        self._tasks: dict[str, list[Task]] = {}
        self._unknown: dict[tuple[Path, str], dict[int, None]] = {}  # unknown label name -> entries
        self._affs: dict[str, None] = {}
        self._plans: dict[tuple, list[tuple[Any, str]]] = {}
        self.splits = []

        for split, path in files["full"].items():
            if "full" in parts:
                self._open_full(split, path, trusted)
        for split, path in files["partial"].items():
            if "partial" in parts:
                self._open_partial(split, path, trusted)
        for split, path in files["rotate"].items():
            if "rotate" not in parts:
                continue
            if split not in files["full"] or "full" not in parts:
                self.problems.append(Problem(f"its rotations apply to full_shape_{split}_data.pkl, which is "
                                             f"{'not loaded' if split in files['full'] else 'missing'}; the "
                                             "rotated samples are left out", file=path,
                                             fix=f"put full_shape_{split}_data.pkl beside it"))
                continue
            self._open_rotate(split, path, trusted)
        for (path, name), entries in self._unknown.items():
            self.problems.append(Problem(
                f"label {name!r} is not a known affordance; that channel is left out of {len(entries)} "
                f"entr{'y' if len(entries) == 1 else 'ies'}", file=path, entry=next(iter(entries)),
                fix="rename it to one of the release's names: " + ", ".join(LABEL_NAMES)))
        self.affordances = list(self._affs) or list(AFFORDANCES)
        self.classes = list(dict.fromkeys(self._class.values()))

    # --- opening -------------------------------------------------------------------------------------------
    def _load(self, kind: str, split: str, path: Path, trusted: bool) -> list:
        data = load_pickle(path, list, "entries (dicts)", trusted=trusted)
        self._lists[(kind, split)] = data
        return data

    def _header(self, e: Any, path: Path, i: int, key: str) -> tuple[str, str, Any] | None:
        """(shape_id, class, e[key]) of an entry, or None with a Problem."""
        if not isinstance(e, dict):
            self.problems.append(Problem(f"is a {type(e).__name__}, expected a dict; the entry is left out",
                                         file=path, entry=i))
            return None
        lost = [k for k in ("shape_id", "semantic class", key) if k not in e]
        if lost:
            self.problems.append(Problem(f"has no {', '.join(map(repr, lost))}; the entry is left out", file=path,
                                         entry=i, fix=f"each entry needs 'shape_id', 'semantic class' and '{key}'"))
            return None
        return str(e["shape_id"]), str(e["semantic class"]), e[key]

    def _cloud(self, data: Any, path: Path, entry: object, index: int) -> _Cloud | None:
        """Validate {coordinate, label}: None (with a Problem) if the points are unusable; bad channels left out."""
        if not isinstance(data, dict) or "coordinate" not in data or not isinstance(data.get("label"), dict):
            self.problems.append(Problem("has no 'coordinate' array and 'label' dict; it is left out", file=path,
                                         entry=entry))
            return None
        pts = data["coordinate"]
        if not isinstance(pts, np.ndarray) or pts.dtype.kind not in "fiu":
            self.problems.append(Problem(f"coordinate is a {type(pts).__name__}, expected an (N, 3) float array; "
                                         "it is left out", file=path, entry=entry))
            return None
        if (pts.ndim != 2 or pts.shape[1] < 3 or pts.shape[0] < 2 or
                (pts.dtype.kind == "f" and not isfinite(sumsq(pts)))) and \
                not finite_points(pts, file=path, entry=entry, problems=self.problems):
            return None
        n = pts.shape[0]
        label = data["label"]
        names = tuple(label)
        plan = self._plans.get(names)
        if plan is None:
            plan = self._plans[names] = self._plan(names, path, entry)
        if len(plan) != len(names):
            for name in names:
                if canonical(str(name)) is None:
                    self._unknown.setdefault((path, str(name)), {})[index] = None
        channels: dict[str, str] = {}
        for name, aff in plan:
            why = label_problem(label[name], n)   # a float array in range: one reduction
            if why:
                self.problems.append(Problem(f"label {name!r} {why}; that channel is left out", file=path,
                                             entry=entry, fix=f"store {n} scores in [0, 1], one per point"))
                continue
            channels[aff] = name
        return _Cloud(pts, label, channels)

    def _plan(self, names: tuple, path: Path, entry: object) -> list[tuple[Any, str]]:
        """(stored name, canonical name) of the usable channels of a label dict with these keys (computed once per
        distinct key tuple: every entry of a release has the same 18)."""
        plan: dict[str, Any] = {}
        for name in names:
            aff = canonical(str(name))
            if aff is None:
                continue
            if aff in plan:
                self.problems.append(Problem(f"labels {plan[aff]!r} and {name!r} both mean {aff!r}; the first is "
                                             "used", file=path, entry=entry))
                continue
            plan[aff] = name
            self._affs[aff] = None
        return [(name, aff) for aff, name in plan.items()]

    def _add(self, sid: str, kind: str, split: str, index: int, cloud: _Cloud, extra: Any, cls: str) -> None:
        self._samples[sid] = (kind, split, index, cloud, extra)
        self._class[sid] = cls
        self._by_split.setdefault(split if kind == "full" else f"{kind}/{split}", []).append(sid)

    def _keys(self, data: list) -> list[str]:
        """Per entry the shape key of its sample id: shape_id, or shape_id#index if it repeats in the file."""
        ids = [str(e.get("shape_id")) if isinstance(e, dict) else "" for e in data]
        counts = Counter(ids)
        return [s if counts[s] == 1 else f"{s}#{i}" for i, s in enumerate(ids)]

    def _open_full(self, split: str, path: Path, trusted: bool) -> None:
        data = self._load("full", split, path, trusted)
        self._style[split] = pickle_style(path)
        self.splits.append(split)
        for i, (e, key) in enumerate(zip(data, self._keys(data))):
            head = self._header(e, path, i, "full_shape")
            if head is None:
                continue
            cloud = self._cloud(head[2], path, i, i)
            if cloud:
                sid = f"{split}/{key}"
                self._add(sid, "full", split, i, cloud, None, head[1])
                self._full_index[(split, i)] = sid

    def _open_partial(self, split: str, path: Path, trusted: bool) -> None:
        data = self._load("partial", split, path, trusted)
        self.splits.append(f"partial/{split}")
        for i, (e, key) in enumerate(zip(data, self._keys(data))):
            head = self._header(e, path, i, "partial")
            if head is None:
                continue
            if not isinstance(head[2], dict):
                self.problems.append(Problem(f"'partial' is a {type(head[2]).__name__}, expected a dict of views",
                                             file=path, entry=i))
                continue
            for view, view_data in head[2].items():
                cloud = self._cloud(view_data, path, f"{i} view {view!r}", i)
                if cloud:
                    self._add(f"partial/{split}/{key}/{view}", "partial", split, i, cloud, view, head[1])

    def _open_rotate(self, split: str, path: Path, trusted: bool) -> None:
        data = self._load("rotate", split, path, trusted)
        full = self._lists[("full", split)]
        self.splits.append(f"rotate/{split}")
        if len(data) != len(full):
            self.problems.append(Problem(f"has {len(data)} entries but full_shape_{split}_data.pkl has {len(full)}; "
                                         "rotations pair with full shapes by list index", file=path,
                                         fix="use the rotate file that came with that full-shape file"))
        for i, e in enumerate(data):
            if not isinstance(e, dict) or "rotate" not in e:
                self.problems.append(Problem("has no 'rotate' dict; the entry is left out", file=path, entry=i))
                continue
            full_sid = self._full_index.get((split, i))
            if full_sid is None:
                continue                      # an unusable full shape was reported with its own file
            rotations, cls = e["rotate"], self._class[full_sid]
            if "shape_id" in e and str(e["shape_id"]) != str(full[i].get("shape_id")):
                shape_id = str(e["shape_id"])
                self.problems.append(Problem(f"shape_id {shape_id!r} differs from {full[i].get('shape_id')!r} at "
                                             f"the same index of full_shape_{split}_data.pkl; its rotations are "
                                             "left out", file=path, entry=i,
                                             fix="rotations pair with full shapes by list index: keep both files "
                                                 "in the release's order"))
                continue
            if not isinstance(rotations, dict):
                self.problems.append(Problem(f"'rotate' is a {type(rotations).__name__}, expected "
                                             "{axis: {rot_id: 3x3}}", file=path, entry=i))
                continue
            _, _, _, cloud, _ = self._samples[full_sid]
            key = full_sid.split("/", 1)[1]
            for axis, mats in rotations.items():
                for rot_id, mat in (mats.items() if isinstance(mats, dict) else ()):
                    r = np.asarray(mat) if isinstance(mat, (np.ndarray, list, tuple)) else None
                    if r is None or r.shape != (3, 3) or r.dtype.kind not in "fiu" or not np.isfinite(r).all():
                        self.problems.append(Problem("rotation is not a finite 3x3 matrix; it is left out", file=path,
                                                     entry=f"{i} {axis!r} {rot_id!r}"))
                        continue
                    self._add(f"rotate/{split}/{key}/{axis}/{rot_id}", "rotate", split, i, cloud,
                              (axis, rot_id, r, full_sid), cls)

    # --- reading -------------------------------------------------------------------------------------------
    def sample_ids(self) -> list[str]:
        return list(self._samples)

    def sample_split(self, sample_id: str) -> str:
        kind, split = self._samples[sample_id][:2]
        return split if kind == "full" else f"{kind}/{split}"

    def sample_class(self, sample_id: str) -> str:
        return self._class[sample_id]

    def read_sample(self, sample_id: str) -> Sample:
        kind, split, index, cloud, extra = self._samples[sample_id]
        labels = {aff: np.asarray(cloud.label[name], dtype=np.float32).reshape(-1)
                  for aff, name in cloud.channels.items()}
        entry = self._lists[("full" if kind == "rotate" else kind, split)][index]
        file = f"{'full_shape' if kind == 'full' else kind}_{split}_data.pkl"
        meta: dict[str, Any] = {"kind": kind, "shape_id": str(entry["shape_id"]), "index": index, "file": file,
                                "label_names": dict(cloud.channels), "affordance": list(entry.get("affordance") or [])}
        points = cloud.coordinate
        if kind == "partial":
            meta["view_id"] = extra
        elif kind == "rotate":
            axis, rot_id, r, full_sid = extra
            r32 = r.astype(np.float32)
            # The reference loader: datas = (np.matmul(r_matrix, datas.T)).T, both in float32.
            points = np.matmul(r32, points.astype(np.float32).T).T
            meta.update(axis=axis, rot_id=rot_id, rotation=r32, full_sample=full_sid,
                        file=f"rotate_{split}_data.pkl")
        return Sample(id=sample_id, object_class=self._class[sample_id], split=self.sample_split(sample_id),
                      points=points, labels=labels, meta=meta)

    def tasks(self, split: str | None = None) -> list[Task]:
        out: list[Task] = []
        for s in ([split] if split is not None else self.splits):
            if s not in self._tasks:
                self._tasks[s] = self._make_tasks(s)
            out += self._tasks[s]
        return out

    def _make_tasks(self, split: str) -> list[Task]:
        out = []
        for sid in self._by_split.get(split, ()):
            kind, sp, index, cloud, extra = self._samples[sid]
            if kind == "full":
                where = f"{sp}/{index}"
            elif kind == "partial":
                where = f"partial/{sp}/{index}/{extra}"
            else:
                where = f"rotate/{sp}/{index}/{extra[0]}/{extra[1]}"
            out += [Task(id=f"{where}/{aff}", sample_id=sid, affordance=aff, split=split) for aff in cloud.positives()]
        return out

    # --- writing -------------------------------------------------------------------------------------------
    def check_writable(self, sample_id: str, affordance: str) -> None:
        kind, split, index, cloud, extra = self._samples[sample_id]
        if kind == "rotate":
            raise ReadOnlyError(
                f"rotated samples derive from entry {index} of full_shape_{split}_data.pkl (its points rotated, its "
                "labels); they have no labels of their own", file=self.root / f"rotate_{split}_data.pkl",
                entry=sample_id, fix=f"edit the full shape {extra[3]!r} instead")
        if kind == "partial":
            full = f"{split}/{self._lists[('partial', split)][index]['shape_id']}"
            raise ReadOnlyError(
                "partial views are separate point clouds with labels of their own, stored apart from the full "
                "shapes; affviz writes full-shape labels only", file=self.root / f"partial_{split}_data.pkl",
                entry=sample_id, fix=f"edit the full shape {full!r} instead" if full in self._samples
                else f"edit the full shape in split {split!r} instead")
        if affordance not in cloud.channels:
            raise LabelError(
                f"this shape stores no {affordance!r} channel (3D AffordanceNet stores a fixed set of label "
                f"channels per shape: {', '.join(cloud.channels) or 'none usable'})",
                file=self.root / f"full_shape_{split}_data.pkl", entry=index,
                fix="edit one of the stored channels")

    def target_files(self, sample_id: str, affordance: str) -> list[Path]:
        return [self.root / f"full_shape_{self._samples[sample_id][1]}_data.pkl"]

    def widening(self, sample_id: str, affordance: str, values: np.ndarray) -> str | None:
        _, split, index, cloud, _ = self._samples[sample_id]
        name = cloud.channels.get(affordance)
        why = narrowing(cloud.label[name], values) if name is not None else None
        return f"full_shape_{split}_data.pkl entry {index}: label {name!r} {why}" if why else None

    def write_labels(self, changes: Changes, store: Store) -> None:
        by_split: dict[str, list[tuple[dict, str, np.ndarray]]] = {}
        for sid, affs in changes.items():
            for aff, values in affs.items():
                self.check_writable(sid, aff)
                _, split, _, cloud, _ = self._samples[sid]
                by_split.setdefault(split, []).append((cloud.label, cloud.channels[aff], values))
                cloud.positive = None
        for split, edits in by_split.items():
            data, path = self._lists[("full", split)], self.root / f"full_shape_{split}_data.pkl"
            old = [(label, name, label[name]) for label, name, _ in edits]
            try:
                for label, name, values in edits:
                    label[name] = like_stored(values, label[name])
                store.replace(path, lambda f, data=data, style=self._style[split]: dump_pickle(data, f, style))  # type: ignore[misc]  # mypy#15459
            except BaseException:
                for label, name, value in reversed(old):  # the file is unchanged: so is the in-memory copy
                    label[name] = value
                raise
            self._tasks.clear()
