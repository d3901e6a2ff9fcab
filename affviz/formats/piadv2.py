"""PIADv2 (Shao et al., CVPR 2025, GREAT "Geometry-Intention Collaborative Inference ...") — docs/formats.md §3.

``Data/{Seen,Unseen_aff,Unseen_obj}/`` holds, per split (Seen: train, val, test; Unseen_*: train, test),
``Img_{split}.txt`` and ``Point_{split}.txt`` (one relative path per line) and ``hk_{split}.txt`` / ``ok_{split}.txt``
(one line per image: 3 comma-separated "human knowledge" phrases / one "object knowledge" sentence).

- Paths split on ``/`` give object = component -4 and affordance = component -2
  (``.../Point/train/Kettle/<source>/pour/x.npy``), for images and point files alike (GREAT's loader).
- A **sample** is one ``.npy`` file, id = its path relative to the dataset root (posix): an array (2048, 4) of xyz and
  one soft label column for its folder's affordance (GREAT reads ``[:, :3]`` / ``[:, 3:]`` and evaluates one column).
  Extra columns, if any, are kept untouched on save. Files are loaded in ``read_sample``, not at opening.
- **Tasks.** val/test: line i of Img <-> Point <-> hk <-> ok, id ``"{split}/{i}"`` (GREAT's evaluation pairing).
  train: GREAT pairs each image with random point clouds of the same object and affordance; here the k-th image of an
  (object, affordance) group (in ``Img_train`` order) is paired with the (k mod n)-th of the group's n point clouds
  (in ``Point_train`` order). ``Task.knowledge = {"human": [3 phrases], "object": sentence}``; the phrases are the
  line split on ``,`` exactly as GREAT's text encoder splits it (so ``",".join(human)`` is the line).
- PIADv2 has no boxes; an image with a LabelMe json of the same name beside it gets that json's boxes.
- Writing ``np.save``s the array back with the same dtype, shape, order and npy version, only the label column changed.
"""
from __future__ import annotations

import os
import re
from pathlib import Path, PurePosixPath

import numpy as np

from affviz.core.affordances import canonical
from affviz.core.arrays import read_npy
from affviz.core.errors import FormatError, ReadOnlyError
from affviz.core.sample import InteractionImage, Sample, Task
from affviz.formats.base import Changes
from affviz.formats.piad import (LazyBoxImage, PairedBackend, check_finite, detect_lists, open_setting_dir,
                                 ordered_classes)
from affviz.store import Store

NAME = "piadv2"
SETTINGS = ("Seen", "Unseen_aff", "Unseen_obj")
SPLITS = ("train", "val", "test")
POINT_LISTS = tuple(f"Point_{s}.txt" for s in SPLITS)   # any one marks a folder of list files
NUM_POINTS = 2048
LABEL_COLUMN = 3
MAX_COLUMNS = 64          # xyz, the label, and a few extra columns at most: a header claiming more is refused
# GREAT's 24 affordances, in its index order, as PIADv2 spells them.
AFFORDANCES = ("grasp", "contain", "lift", "open", "lay", "sit", "support", "wrapgrasp", "pour", "move", "display",
               "push", "listen", "wear", "press", "cut", "stab", "carry", "ride", "clean", "play", "beat", "speak",
               "pull")
# GREAT's Seen object order (its ``number_dict``, which fixes the training class ranges of Point_train.txt).
OBJECTS = ("Bag", "Microphone", "Toothbrush", "TrashCan", "Bicycle", "Guitar", "Glasses", "Hat", "Microwave",
           "Backpack", "Door", "Scissors", "Bowl", "Baseballbat", "Mop", "Dishwasher", "Bed", "Keyboard", "Clock",
           "Vase", "Knife", "Suitcase", "Hammer", "Refrigerator", "Chair", "Umbrella", "Bucket", "Display", "Earphone",
           "Motorcycle", "StorageFurniture", "Fork", "Broom", "Skateboard", "Tennisracket", "Laptop", "Table", "Bottle",
           "Faucet", "Kettle", "Surfboard", "Mug", "Spoon")
HUMAN_PHRASES = 3
# The header np.save writes for a little-endian C-order 2-D number array, e.g. {'descr': '<f4', 'fortran_order':
# False, 'shape': (2048, 4), }: read with one regex instead of numpy's literal_eval (most of a small file's load time).
_NPY_MAGIC = b"\x93NUMPY\x01\x00"
_NPY_HEADER = re.compile(rb"\{'descr': '([<|][fiu][1248])', 'fortran_order': False, 'shape': \((\d+), (\d+)\), \} *\n")
_NPY_FAST_MAX = 4096 + NUM_POINTS * MAX_COLUMNS * 8   # the largest file the fast path reads whole


def detect(root: Path) -> bool:
    return detect_lists(Path(root), SETTINGS, POINT_LISTS)


def open(root: Path, *, setting: str = "Seen", verify: bool = False) -> Piadv2Backend:  # noqa: A001
    """Open a PIADv2 folder: the folder holding ``Data/``, ``Data/`` itself, or a setting folder (``Data/Seen``).

    ``setting``: ``"Seen"`` (default), ``"Unseen_aff"`` or ``"Unseen_obj"``; ignored when ``root`` is itself a folder
    of list files. ``verify``: load every ``.npy`` now so that broken files are left out and listed in ``problems``;
    by default they are loaded when first read and a broken one raises ``FormatError``.
    """
    root = Path(root)
    setting_dir = open_setting_dir(root, setting, SETTINGS, POINT_LISTS, lists="Point_{train,val,test}.txt")
    return Piadv2Backend(root, setting_dir, verify=verify)


def _components(line: str) -> tuple[str, str] | None:
    """(object, own affordance spelling) of a list entry: path components -4 and -2."""
    parts = line.replace("\\", "/").split("/")
    return (parts[-4], parts[-2]) if len(parts) >= 4 else None


class Piadv2Backend(PairedBackend):
    format = NAME

    def __init__(self, root: Path, setting_dir: Path, *, verify: bool = False):
        super().__init__(root, setting_dir)
        self.affordances = [canonical(a) for a in AFFORDANCES]   # type: ignore[misc]
        self._aff: dict[str, str] = {}                           # sample id -> canonical affordance
        self._dtype: dict[str, np.dtype] = {}
        self._group_images: dict[tuple[str, str, str], list[InteractionImage]] = {}
        self.splits = [s for s in SPLITS if (setting_dir / f"Point_{s}.txt").is_file()]
        all_images: list[InteractionImage] = []
        for split in self.splits:
            points = self._read_points(split)
            images = self._read_images(split)
            knowledge = self._read_knowledge(split, len(images))
            all_images += [im for im in images if im is not None]
            self._tasks[split] = (self._train_tasks(split, images, knowledge) if split == "train"
                                  else self._paired_tasks(split, images, points, knowledge))
        self.classes = ordered_classes(self._class.values(), OBJECTS)
        if verify:
            self.verify_all(all_images)
            self.classes = ordered_classes(self._class.values(), OBJECTS)

    # --- opening --------------------------------------------------------------------------------------------
    def _entry(self, line: str, i: int, list_file: Path) -> tuple[Path, str, str] | None:
        """(file, object, canonical affordance) of a list entry, or None (problem recorded)."""
        comp = _components(line)
        aff = canonical(comp[1]) if comp else None
        if comp is None or aff not in self.affordances:
            self.problem(f"{line!r} has no PIADv2 affordance folder at path component -2 "
                         f"({comp[1] if comp else 'none'!r}); the entry is left out", file=list_file,
                         entry=f"line {i + 1}", fix=f"use .../<Object>/<source>/<affordance>/<file> with an affordance "
                                                    f"of {', '.join(AFFORDANCES)}")
            return None
        path = self.resolve_entry(line, list_file=list_file, index=i)
        return (path, comp[0], aff) if path is not None else None

    def _read_points(self, split: str) -> list[str | None]:
        list_file = self.setting_dir / f"Point_{split}.txt"
        out: list[str | None] = []
        for i, line in enumerate(self.read_list(list_file) or []):
            entry = self._entry(line, i, list_file)
            if entry is None:
                out.append(None)
                continue
            sid = self.add_sample(entry[0], split, entry[1])
            self._aff.setdefault(sid, entry[2])
            out.append(sid)
        return out

    def _read_images(self, split: str) -> list[InteractionImage | None]:
        list_file = self.setting_dir / f"Img_{split}.txt"
        lines = self.read_list(list_file)
        if lines is None:
            self.problem(f"is missing, so the {split} split has no images and no tasks", file=list_file)
            return []
        out: list[InteractionImage | None] = []
        for i, line in enumerate(lines):
            entry = self._entry(line, i, list_file)
            if entry is None:
                out.append(None)
                continue
            path, obj, aff = entry
            beside = path.with_suffix(".json")   # no boxes in PIADv2; a LabelMe file beside the image is used
            img = LazyBoxImage(path=path, affordance=aff, object_class=obj,
                               box_file=beside if self.resolver.listed(str(beside)) else None,
                               meta={"list_file": list_file.name, "line": i + 1},
                               on_problem=self.image_problems(f"{list_file.name} line {i + 1}"))
            self._group_images.setdefault((split, obj, aff), []).append(img)
            out.append(img)
        return out

    def _read_knowledge(self, split: str, n: int) -> list[dict | None]:
        hk_file, ok_file = self.setting_dir / f"hk_{split}.txt", self.setting_dir / f"ok_{split}.txt"
        hk, ok = _text_lines(hk_file), _text_lines(ok_file)
        for path, lines in ((hk_file, hk), (ok_file, ok)):
            if lines is None:
                self.problem(f"is missing; the {split} tasks have no knowledge text", file=path)
            elif len(lines) != n:
                self.problem(f"has {len(lines)} lines but Img_{split}.txt has {n}: knowledge is paired with images "
                             f"by line, so the {split} tasks have none", file=path,
                             fix="make the hk, ok and Img lists the same length")
        if hk is None or ok is None or len(hk) != n or len(ok) != n:
            return [None] * n
        out: list[dict | None] = []
        for i, (h, o) in enumerate(zip(hk, ok)):
            phrases = h.split(",")
            if len(phrases) != HUMAN_PHRASES:
                self.problem(f"has {len(phrases)} comma-separated phrases, expected {HUMAN_PHRASES}; the task has no "
                             "knowledge text", file=hk_file, entry=f"line {i + 1}")
                out.append(None)
            else:
                out.append({"human": phrases, "object": o})
        return out

    def _paired_tasks(self, split: str, images: list[InteractionImage | None], points: list[str | None],
                      knowledge: list[dict | None]) -> list[Task]:
        if len(images) != len(points):
            self.problem(f"has {len(points)} lines but Img_{split}.txt has {len(images)}: {split} pairs are made by "
                         f"line, so the {split} tasks are left out", file=self.setting_dir / f"Point_{split}.txt",
                         fix="make the Img, Point, hk and ok lists the same length")
            return []
        tasks = []
        point_list = self.setting_dir / f"Point_{split}.txt"
        for i, (img, sid) in enumerate(zip(images, points)):
            if img is None or sid is None:
                continue
            if img.affordance != self._aff[sid]:
                self.problem(f"pairs a {img.affordance} image with a {self._aff[sid]} point cloud; the task is "
                             "left out",
                             file=point_list, entry=f"line {i + 1}")
                continue
            if img.object_class != self._class[sid]:
                self.problem(f"pairs a {img.object_class} image with a {self._class[sid]} point cloud",
                             file=point_list, entry=f"line {i + 1}")
            tasks.append(Task(id=f"{split}/{i}", sample_id=sid, affordance=img.affordance, split=split, image=img,
                              knowledge=knowledge[i]))
        return tasks

    def _train_tasks(self, split: str, images: list[InteractionImage | None],
                     knowledge: list[dict | None]) -> list[Task]:
        tasks, unpaired = self.pair_in_turn(split, images, group=lambda sid: (self._class[sid], self._aff[sid]),
                                            image_group=lambda img: (img.object_class or "", img.affordance),
                                            knowledge=knowledge)
        for (obj, aff), n in unpaired.items():
            self.problem(f"{n} {obj}/{aff} images have no {obj} point cloud under a {aff} folder in "
                         f"Point_{split}.txt; they have no task", file=self.setting_dir / f"Img_{split}.txt")
        return tasks

    # --- reading --------------------------------------------------------------------------------------------
    def read_sample(self, sample_id: str) -> Sample:
        path = self._files[sample_id]
        aff = self._aff[sample_id]
        expected = f"expected ({NUM_POINTS}, 4) numbers: xyz and the {aff!r} label column"

        def expect(shape: tuple[int, ...], dtype: np.dtype) -> str | None:   # checked before the data is read
            if len(shape) != 2 or shape[0] != NUM_POINTS or not LABEL_COLUMN < shape[1] <= MAX_COLUMNS \
                    or dtype.kind not in "fiu":
                return expected
            return None

        try:
            arr = _plain_npy(path)
            if arr is None:   # any other header, or a file the checks below must describe
                arr = read_npy(path, expect=expect)
        except FormatError as exc:
            raise self.fail(f"cannot read the .npy file: {exc.problem}", file=path,
                            fix=exc.fix or "restore the file (it is truncated or not a numpy array)") from None
        self._dtype[sample_id] = arr.dtype
        points = arr[:, :3].astype(np.float32)
        check_finite(self, points, path, lambda i: f"row {i}")
        split, cls = self._split[sample_id], self._class[sample_id]
        column = arr[:, LABEL_COLUMN].astype(np.float32)
        labels = ({aff: column} if self.soft_labels(column, name=f"{aff!r} label column", unit="values", path=path,
                                                    where=lambda i: f"row {i}", fix="labels are soft scores in [0, 1]")
                  else {})
        return Sample(id=sample_id, object_class=cls, split=split, points=points, labels=labels,
                      images=list(self._group_images.get((split, cls, aff), [])),
                      meta={"file": str(path), "columns": int(arr.shape[1]),
                            "source": PurePosixPath(sample_id).parts[-3] if len(PurePosixPath(sample_id).parts) >= 3
                            else None})

    # --- writing --------------------------------------------------------------------------------------------
    def check_writable(self, sample_id: str, affordance: str) -> None:
        own = self._aff[sample_id]
        path = self._files[sample_id]
        if affordance != own:
            raise ReadOnlyError(f"holds only the {own!r} label column (its folder's affordance), not {affordance!r}",
                                file=path, fix=f"edit {own!r} here; {affordance!r} labels of this object live in the "
                                               f".npy files under a {affordance!r} folder")
        dtype = self._dtype.get(sample_id)
        if dtype is not None and dtype.kind != "f":
            raise ReadOnlyError(f"stores {dtype} values, which cannot hold soft labels", file=path,
                                fix="convert the file to float32 first")
        self.writable_path(sample_id)

    def write_labels(self, changes: Changes, store: Store) -> None:
        for sid, by_aff in changes.items():
            path = self.writable_path(sid)
            values = np.asarray(by_aff[self._aff[sid]], dtype=np.float32)
            try:
                with path.open("rb") as f:
                    version = np.lib.format.read_magic(f)
                    f.seek(0)
                    arr = np.lib.format.read_array(f, allow_pickle=False)
            except (OSError, ValueError, EOFError) as exc:
                raise FormatError(f"cannot read the .npy file ({exc})", file=path) from None
            if arr.ndim != 2 or arr.shape[0] != len(values) or arr.shape[1] <= LABEL_COLUMN or arr.dtype.kind != "f":
                raise FormatError(f"changed since it was opened: it holds {arr.shape} {arr.dtype}", file=path,
                                  fix="re-open the dataset and save again")
            old = arr[:, LABEL_COLUMN]
            # Keep the stored value wherever it already reads as the new float32 (a float64 file keeps its digits).
            arr[:, LABEL_COLUMN] = np.where(old.astype(np.float32) == values, old, values.astype(arr.dtype))
            store.replace(path, lambda f, arr=arr, version=version:  # type: ignore[misc]  # mypy#15459
                          np.lib.format.write_array(f, arr, version=version, allow_pickle=False))


def _plain_npy(path: Path) -> np.ndarray | None:
    """The (2048, 4..64) array of a ``.npy`` file as ``np.save`` writes it (version 1.0, little-endian, C order, a
    number dtype, exactly the bytes its header states), read in one call; None for anything else, which
    ``read_npy`` reads or describes (truncated, too large, objects, another shape)."""
    try:
        with path.open("rb") as f:
            if os.fstat(f.fileno()).st_size > _NPY_FAST_MAX:
                return None
            data = f.read()   # sized by the file: asking for the maximum would allocate it on every call
    except OSError:
        return None
    if not data.startswith(_NPY_MAGIC) or len(data) < 10:
        return None
    start = 10 + int.from_bytes(data[8:10], "little")
    m = _NPY_HEADER.fullmatch(data, 10, start)
    if m is None:
        return None
    dtype, rows, cols = np.dtype(m[1].decode("ascii")), int(m[2]), int(m[3])
    if rows != NUM_POINTS or not LABEL_COLUMN < cols <= MAX_COLUMNS \
            or len(data) - start != rows * cols * dtype.itemsize:
        return None
    return np.frombuffer(data, dtype, offset=start).reshape(rows, cols)


def _text_lines(path: Path) -> list[str] | None:
    """Lines without their endings, as GREAT reads them (not stripped: the phrases go to the tokenizer as they are);
    trailing blank lines are dropped."""
    if not path.is_file():
        return None
    try:
        lines = [line.rstrip("\r") for line in path.read_text(encoding="utf-8-sig").split("\n")]
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(f"cannot read the knowledge file ({exc})", file=path) from None
    while lines and not lines[-1].strip():
        lines.pop()
    return lines
