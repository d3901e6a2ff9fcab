"""LASO (Li et al., CVPR 2024, "Language-guided Affordance Segmentation on 3D Object") — docs/formats.md §1.

One flat folder: ``anno_{split}.pkl`` (a list of ``{shape_id, class, affordance, mask}``, one per labelled
(shape, affordance) pair; the list order is the official sample index), ``objects_{split}.pkl``
(``{shape_id: (2048, 3)}``) and ``Affordance-Question.csv`` (``Object, Affordance, Question0..Question14``).

- A **sample** is one shape in one split, id ``"{split}/{shape_id}"``; its labels are the masks of its anno entries.
- A **task** is one anno entry, id ``"{split}/{list index}"``, in list order. Its question is ``Question0``, the
  protocol of val/test; train tasks get ``Question0`` too (training draws Question1..14 at random, which is no stable
  evaluation unit). All 15 questions are in ``Sample.questions``.
- ``setting="unseen"`` hides, in train only, the (affordance, class) pairs of the published unseen variant.
- Writing rewrites only ``anno_{split}.pkl``, replacing ``mask`` arrays in place (same dtype and shape; same list,
  keys, pickle protocol and numpy module names). Every entry of an edited (shape, affordance) gets the values.
  ``objects_*.pkl`` and the csv are never rewritten.

Opening loads each pickle once and builds index dicts; samples are built lazily in ``read_sample``.
"""
from __future__ import annotations

import csv
import re
from collections.abc import Mapping
from math import isfinite
from pathlib import Path
from typing import Any

import numpy as np

from affviz.core.affordances import canonical
from affviz.core.arrays import label_problem
from affviz.core.errors import AffvizError, FormatError, Problem, ReadOnlyError
from affviz.core.sample import Sample, Task
from affviz.formats._pickle import PickleStyle, dump_pickle, load_pickle, pickle_style, like_stored, sumsq
from affviz.formats.base import Backend, Changes, finite_points, narrowing
from affviz.store import Store

NAME = "laso"
SPLITS = ("train", "val", "test")
QUESTIONS_CSV = "Affordance-Question.csv"

# The release's class and affordance index orders (the reference loader's ``classes`` / ``afford_cl``).
CLASSES = ("bag", "bed", "bowl", "clock", "dishwasher", "display", "door", "earphone", "faucet", "hat",
           "storagefurniture", "keyboard", "knife", "laptop", "microwave", "mug", "refrigerator", "chair",
           "scissors", "table", "trashcan", "vase", "bottle")
AFFORDANCES = ("lay", "sit", "support", "grasp", "lift", "contain", "open", "wrap_grasp", "pour", "move", "display",
               "push", "pull", "listen", "wear", "press", "cut", "stab")

# The published "unseen" variant drops these (affordance: classes) pairs from train only.
UNSEEN_TRAIN_DROPS: dict[str, tuple[str, ...]] = {
    "contain": ("microwave", "vase", "mug", "trashcan"), "cut": ("scissors",), "display": ("display", "laptop"),
    "grasp": ("mug", "scissors", "earphone", "hat"), "move": ("table",),
    "open": ("microwave", "trashcan", "door", "bottle"), "pour": ("mug", "trashcan", "vase"),
    "press": ("keyboard",), "stab": ("scissors",), "support": ("chair", "bed"), "wrap_grasp": ("vase", "mug"),
}
_UNSEEN_PAIRS = frozenset((aff, cls) for aff, classes in UNSEEN_TRAIN_DROPS.items() for cls in classes)
_QUESTION_COL = re.compile(r"^Question(\d+)$")


def detect(root: Path) -> bool:
    root = Path(root)
    return (any((root / f"anno_{s}.pkl").is_file() for s in SPLITS)
            and any((root / f"objects_{s}.pkl").is_file() for s in SPLITS))


def open(root: Path, *, setting: str = "seen", trusted: bool = False) -> LasoBackend:  # noqa: A001
    """Open a LASO folder.

    ``setting``: ``"seen"`` (the release as is) or ``"unseen"`` (train without the pairs in ``UNSEEN_TRAIN_DROPS``).
    ``trusted``: unpickle with plain ``pickle`` (allows classes other than numpy arrays and builtins).
    """
    return LasoBackend(Path(root), setting=setting, trusted=trusted)


class LasoBackend(Backend):
    format = NAME
    up = "+y"   # ShapeNet / PartNet objects are y-up

    def __init__(self, root: Path, *, setting: str = "seen", trusted: bool = False):
        if str(setting).lower() not in ("seen", "unseen"):
            raise AffvizError(f"unknown LASO setting {setting!r}", file=root, fix='use setting="seen" or "unseen"')
        self.root = root
        self.setting = str(setting).lower()
        self.problems: list[Problem] = []
        self._reported: set[tuple] = set()
        self._anno: dict[str, list] = {}
        self._objects: dict[str, dict] = {}
        self._style: dict[str, PickleStyle] = {}
        # sample id -> (split, shape_id, class); sample id -> canonical affordance -> anno indices (first is read)
        self._samples: dict[str, tuple[str, str, str]] = {}
        self._entries: dict[str, dict[str, list[int]]] = {}
        self._tasks: dict[str, list[tuple[int, str, str]]] = {}   # split -> (index, sample id, affordance)
        self._classes_seen: dict[str, None] = {}
        self._affs_seen: dict[str, None] = {}

        self.splits = []
        for split in SPLITS:
            anno_path, obj_path = root / f"anno_{split}.pkl", root / f"objects_{split}.pkl"
            if anno_path.is_file() != obj_path.is_file():
                have, missing = (anno_path, obj_path) if anno_path.is_file() else (obj_path, anno_path)
                self.problems.append(Problem(f"{missing.name} is missing, so the {split} split is left out",
                                             file=have, fix=f"put {missing.name} beside it"))
                continue
            if anno_path.is_file():
                self.splits.append(split)
        if not self.splits:
            raise FormatError("no split has both anno_{split}.pkl and objects_{split}.pkl", file=root,
                              fix="point at the LASO folder holding anno_train.pkl and objects_train.pkl")
        self._questions, self._question_extra = self._read_questions(root / QUESTIONS_CSV)
        for split in self.splits:
            self._open_split(split, trusted)
        self._check_questions()
        self.classes = [c for c in CLASSES if c in self._classes_seen] + \
                       [c for c in self._classes_seen if c not in CLASSES]
        self.affordances = list(AFFORDANCES) + [a for a in self._affs_seen if a not in AFFORDANCES]

    # --- opening -------------------------------------------------------------------------------------------
    def _read_questions(self, path: Path) -> tuple[dict[tuple[str, str], list[str]], dict[tuple[str, str], dict]]:
        """(object, affordance) -> [Question0, Question1, ...] and -> the row's extra columns."""
        if not path.is_file():
            self.problems.append(Problem("the question file is missing; tasks have no question", file=path,
                                         fix=f"put the release's {QUESTIONS_CSV} in the dataset folder"))
            return {}, {}
        try:
            with path.open(newline="", encoding="utf-8-sig") as f:
                reader = csv.DictReader(f)
                rows = [(reader.line_num, row) for row in reader]
                header = list(reader.fieldnames or [])
        except (UnicodeDecodeError, csv.Error) as exc:
            raise FormatError(f"cannot read it as a UTF-8 csv ({exc})", file=path,
                              fix=f"restore the release's {QUESTIONS_CSV}") from None
        missing = [c for c in ("Object", "Affordance", "Question0") if c not in header]
        if missing:
            raise FormatError(f"has no column {', '.join(missing)} (columns: {', '.join(map(str, header))})",
                              file=path, fix="LASO's question csv has columns Object, Affordance, Question0..14")
        qcols = sorted((c for c in header if _QUESTION_COL.match(c)), key=lambda c: int(c[len("Question"):]))
        extra = [c for c in header if c not in qcols and c not in ("Object", "Affordance")]
        questions: dict[tuple[str, str], list[str]] = {}
        extras: dict[tuple[str, str], dict] = {}
        for line, row in rows:
            obj, aff = (row.get("Object") or "").strip().lower(), (row.get("Affordance") or "").strip()
            key = (obj, canonical(aff) or aff.lower())
            if key in questions:
                self.problems.append(Problem(f"a second row for ({obj}, {aff}); the first is used", file=path,
                                             entry=f"line {line}"))
                continue
            questions[key] = [row.get(c) or "" for c in qcols]   # positions kept: [k] is Question{k}
            extras[key] = {c: row.get(c) for c in extra}
        if not questions:
            self.problems.append(Problem("the question file has no rows; tasks have no question", file=path))
        return questions, extras

    def _open_split(self, split: str, trusted: bool) -> None:
        anno_path, obj_path = self.root / f"anno_{split}.pkl", self.root / f"objects_{split}.pkl"
        anno = load_pickle(anno_path, list, "anno entries (dicts)", trusted=trusted)
        objects = load_pickle(obj_path, dict, "shape_id -> (N, 3) points", trusted=trusted)
        self._anno[split], self._objects[split] = anno, objects
        self._style[split] = pickle_style(anno_path)
        problems, oname = self.problems, obj_path.name
        unseen = self.setting == "unseen" and split == "train"
        shapes: dict[Any, tuple[str, str, int] | None] = {}  # shape_id -> (sample id, key, points) or None
        affs: dict[Any, str | None] = {}         # stored name -> canonical, so canonical() runs once per name
        tasks = self._tasks[split] = []
        samples, entries, affs_seen = self._samples, self._entries, self._affs_seen

        # One pass over the ~16k entries: each check is a dict lookup or one BLAS reduction.
        for i, e in enumerate(anno):
            try:
                shape_id, cls, aff_name, mask = e["shape_id"], e["class"], e["affordance"], e["mask"]
                aff = affs.get(aff_name, "")
                shape: tuple[str, str, int] | tuple[()] | None = shapes.get(shape_id, ())  # (): not seen yet
            except (KeyError, TypeError, IndexError):  # not a dict, a key missing, an unhashable value
                self._bad_entry(e, anno_path, i)
                continue
            if aff == "":
                aff = affs[aff_name] = canonical(str(aff_name))
            if aff is None:
                problems.append(Problem(f"unknown affordance {aff_name!r}; the entry is left out", file=anno_path,
                                        entry=i, fix=f"use one of {', '.join(AFFORDANCES)}"))
                continue
            if type(cls) is not str:
                cls = str(cls)
            if unseen and (aff, cls.lower()) in _UNSEEN_PAIRS:
                continue
            if shape == ():
                key = str(shape_id)
                n = self._check_points(objects, key, obj_path, anno_path, i)
                shape = shapes[shape_id] = None if n is None else (f"{split}/{key}", key, n)
            if not shape:  # None: its points are unusable (said once)
                continue
            sid, key, n = shape
            # The shape rule of core.arrays.label_problem, inline: the range is checked when the sample is read.
            if type(mask) is not np.ndarray or mask.size != n or mask.dtype.kind != "f" or mask.ndim > 2 or \
                    (mask.ndim == 2 and 1 not in mask.shape):
                if not self._odd_mask(mask, n, anno_path, i, f"{oname}[{key!r}]"):
                    continue
            elif not isfinite(sumsq(mask)) and not np.isfinite(mask).all():
                problems.append(Problem("mask has NaN or infinite values; the entry is left out", file=anno_path,
                                        entry=i, fix="replace them with scores in [0, 1]"))
                continue
            info = samples.get(sid)
            if info is None:
                samples[sid] = (split, key, cls)
                entries[sid] = {aff: [i]}
            else:
                if info[2] != cls:
                    problems.append(Problem(f"class {cls!r} differs from {info[2]!r} of the shape's earlier "
                                            f"entries; {info[2]!r} is used", file=anno_path, entry=i))
                same = entries[sid].setdefault(aff, [])
                if same:
                    problems.append(Problem(f"a second entry for ({key}, {aff}) after entry {same[0]}; "
                                            "the first is shown and a save writes all of them", file=anno_path,
                                            entry=i))
                same.append(i)
            affs_seen[aff] = None
            tasks.append((i, sid, aff))
        for split_, _, cls in samples.values():
            if split_ == split:
                self._classes_seen[cls] = None

    def _report(self, problem: Problem) -> None:
        """Record a problem found while reading a sample, once (samples are read again and again)."""
        key = (problem.file, problem.entry, problem.message)
        if key not in self._reported:
            self._reported.add(key)
            self.problems.append(problem)

    def _bad_entry(self, e: Any, anno_path: Path, i: int) -> None:
        if not isinstance(e, dict):
            msg = f"is a {type(e).__name__}, expected a dict; the entry is left out"
        else:
            lost = [k for k in ("shape_id", "class", "affordance", "mask") if k not in e]
            msg = f"has no {', '.join(lost)}; the entry is left out"
        self.problems.append(Problem(msg, file=anno_path, entry=i,
                                     fix="each entry is a dict with shape_id, class, affordance and mask"))

    def _odd_mask(self, mask: Any, n: int, anno_path: Path, i: int, points_name: str) -> bool:
        """Masks that are not float arrays: True if still usable (a list, an int array), else a Problem."""
        why = label_problem(mask, n)
        if why:
            self.problems.append(Problem(f"mask {why}, to match {points_name}; the entry is left out",
                                         file=anno_path, entry=i, fix="replace it with scores in [0, 1], one per "
                                                                     "point of the shape"))
            return False
        return True

    def _check_points(self, objects: Mapping, shape_key: str, obj_path: Path, anno_path: Path,
                      entry: int) -> int | None:
        """The number of points of a referenced shape, or None (with a Problem) if it cannot be used."""
        pts = objects.get(shape_key)
        if pts is None:
            self.problems.append(Problem(f"shape {shape_key!r} is not in {obj_path.name}; its entries are left out",
                                         file=anno_path, entry=entry, fix=f"add its points to {obj_path.name}"))
            return None
        if not isinstance(pts, np.ndarray) or pts.dtype.kind not in "fiu":
            self.problems.append(Problem(f"points are a {type(pts).__name__}, expected an (N, 3) float array; "
                                         "the shape is left out", file=obj_path, entry=shape_key))
            return None
        # One reduction finds any NaN/inf; finite_points then writes the detailed problem.
        if pts.ndim != 2 or pts.shape[1] < 3 or pts.shape[0] < 2 or \
                (pts.dtype.kind == "f" and not isfinite(sumsq(pts))):
            if not finite_points(pts, file=obj_path, entry=shape_key, problems=self.problems):
                return None
        return int(pts.shape[0])

    def _check_questions(self) -> None:
        if not self._questions:
            return
        missing: dict[tuple[str, str], tuple[str, int]] = {}
        for split in self.splits:
            for i, sid, aff in self._tasks[split]:
                key = (self._samples[sid][2].lower(), aff)
                if key not in self._questions and key not in missing:
                    missing[key] = (split, i)
        for (obj, aff), (split, i) in missing.items():
            self.problems.append(Problem(
                f"no question row for (object {obj!r}, affordance {aff!r}), first used by anno_{split}.pkl entry "
                f"{i}; those tasks have no question", file=self.root / QUESTIONS_CSV, entry=f"({obj}, {aff})",
                fix="add a row with Object, Affordance and Question0..14"))

    # --- reading -------------------------------------------------------------------------------------------
    def sample_ids(self) -> list[str]:
        return list(self._samples)

    def sample_split(self, sample_id: str) -> str:
        return self._samples[sample_id][0]

    def sample_class(self, sample_id: str) -> str:
        return self._samples[sample_id][2]

    def read_sample(self, sample_id: str) -> Sample:
        split, shape_key, cls = self._samples[sample_id]
        anno = self._anno[split]
        labels: dict[str, np.ndarray] = {}
        questions: dict[str, list[str]] = {}
        extra: dict[str, dict[str, Any]] = {}
        entries = self._entries[sample_id]
        for aff, idx in entries.items():
            mask = anno[idx[0]]["mask"]
            # Values outside [0, 1] are found here, not at opening: the check costs as much as the rest of the
            # opening loop (see ``affviz bench laso-open``); ``affviz info`` reads every sample and lists them all.
            if isinstance(mask, np.ndarray) and (why := label_problem(mask, mask.size)):
                self._report(Problem(f"mask {why}; the sample is shown without its {aff!r} "
                                     "labels", file=self.root / f"anno_{split}.pkl", entry=idx[0],
                                     fix="store scores in [0, 1]; or label it again here and save (that writes "
                                         "every entry of the pair)"))
                continue
            labels[aff] = np.asarray(mask, dtype=np.float32).reshape(-1)
            key = (cls.lower(), aff)
            if key in self._questions:
                questions[aff] = list(self._questions[key])
                if self._question_extra.get(key):
                    extra[aff] = dict(self._question_extra[key])
        meta: dict[str, Any] = {"shape_id": shape_key, "file": f"anno_{split}.pkl",
                                "entries": {a: list(i) for a, i in entries.items()}}
        if extra:
            meta["question_columns"] = extra
        return Sample(id=sample_id, object_class=cls, split=split, points=self._objects[split][shape_key],
                      labels=labels, questions=questions, meta=meta)

    def tasks(self, split: str | None = None) -> list[Task]:
        out = []
        for s in ([split] if split is not None else self.splits):
            for i, sid, aff in self._tasks.get(s, ()):
                qs = self._questions.get((self._samples[sid][2].lower(), aff))
                out.append(Task(id=f"{s}/{i}", sample_id=sid, affordance=aff, split=s,
                                question=(qs[0] or None) if qs else None))
        return out

    # --- writing -------------------------------------------------------------------------------------------
    def check_writable(self, sample_id: str, affordance: str) -> None:
        entries = self._entries[sample_id]
        if affordance not in entries:
            split, shape_key, _ = self._samples[sample_id]
            have = ", ".join(entries) or "none"
            raise ReadOnlyError(
                f"LASO stores one anno entry per labelled (shape, affordance) pair, and shape {shape_key} has no "
                f"{affordance!r} entry (its entries: {have})", file=self.root / f"anno_{split}.pkl",
                entry=sample_id, fix="edit one of its affordances; affviz does not add entries to LASO's anno "
                                     "lists (that would change the official task list)")

    def target_files(self, sample_id: str, affordance: str) -> list[Path]:
        return [self.root / f"anno_{self._samples[sample_id][0]}.pkl"]

    def widening(self, sample_id: str, affordance: str, values: np.ndarray) -> str | None:
        split = self._samples[sample_id][0]
        for i in self._entries[sample_id].get(affordance, ()):
            why = narrowing(self._anno[split][i]["mask"], values)
            if why:
                return f"anno_{split}.pkl entry {i}: mask {why}"
        return None

    def write_labels(self, changes: Changes, store: Store) -> None:
        by_split: dict[str, dict[int, np.ndarray]] = {}
        for sid, affs in changes.items():
            for aff, values in affs.items():
                self.check_writable(sid, aff)
                for i in self._entries[sid][aff]:
                    by_split.setdefault(self._samples[sid][0], {})[i] = values
        for split, edits in by_split.items():
            anno, path = self._anno[split], self.root / f"anno_{split}.pkl"
            old = {i: anno[i]["mask"] for i in edits}
            try:
                for i, values in edits.items():
                    anno[i]["mask"] = like_stored(values, old[i])
                store.replace(path, lambda f, anno=anno, style=self._style[split]: dump_pickle(anno, f, style))  # type: ignore[misc]  # mypy#15459
            except BaseException:
                for i, mask in old.items():  # the file is unchanged: so is the in-memory copy
                    anno[i]["mask"] = mask
                raise
