"""IIT-AFF (Nguyen et al., IROS 2017) — docs/formats.md §9.

```
<root>/rgb/<stem>.jpg                       the images (.jpg, .jpeg or .png)
<root>/affordances_labels/<stem>.txt        H lines of W integers, one per pixel: 0 background, 1 contain, 2 cut,
                                            3 display, 4 engine, 5 grasp, 6 hit, 7 pound, 8 support, 9 w-grasp
<root>/affordances_labels/<stem>.<aff>.npy  (optional) a soft channel, float32 (H, W), affviz writes it
<root>/object_labels/<stem>.txt             one line per object: ``class x1 y1 x2 y2`` (class 1..10)
<root>/instructions.csv                     (optional) the instruction layer (affviz.formats.instructions)
```

- A **sample** is one image, id = its stem (``00_00000001``); its points are its pixels (``Sample.grid``). Opening
  lists the three folders and reads ``instructions.csv``; an image and its mask are read in ``read_sample``
  (``verify=True`` reads all of them at opening).
- **Labels**: one soft channel per affordance present, channel k = ``(mask == k)``, unless
  ``<stem>.<aff>.npy`` (the dataset's own spelling, ``w-grasp``) is there: then that is the channel.
- **Objects** (``Sample.meta["objects"]``): class name, class number and box of each line of the object file; the
  sample's class is its first object's.
- **Tasks**: one per row of ``instructions.csv`` (question = the instruction); without the file, one per
  (image, affordance with a pixel), no question.
- **Writing back** rewrites the text mask token by token (separators, line endings and the final newline kept):
  pixels whose edited value is >= 0.5 get the class, pixels of the class whose value fell below 0.5 get 0. Every
  channel then reads back exactly what it holds: a channel the mask cannot hold (soft values, or pixels another
  class took over) is written to its ``.npy`` beside the mask.
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from affviz.core.affordances import canonical
from affviz.core.arrays import label_problem, read_npy
from affviz.core.errors import AffvizError, FormatError, LabelError, Problem
from affviz.core.images import MAX_PIXELS, check_image, image_size
from affviz.core.sample import ImageGrid, Sample, Task
from affviz.formats.base import Backend, Changes
from affviz.formats.instructions import Instruction, image_split, instructions_path, read_instructions
from affviz.store import Store

NAME = "iitaff"
IMAGES, MASKS, OBJECTS = "rgb", "affordances_labels", "object_labels"
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
# Class k of the text masks (k = index + 1), in the dataset's own spelling.
AFFORDANCE_NAMES = ("contain", "cut", "display", "engine", "grasp", "hit", "pound", "support", "w-grasp")
# Class k of the object files (k = index + 1).
OBJECT_CLASSES = ("bowl", "tvm", "pan", "hammer", "knife", "cup", "drill", "racket", "spatula", "bottle")
SPLIT_ORDER = ("train", "val", "test")
_TOKEN = re.compile(rb"\S+")
_DIGITS_ONLY = np.zeros(256, bool)
_DIGITS_ONLY[list(b"0123456789 \t\r\n\v\f")] = True


def _canonical(name: str) -> str:
    # Until every IIT-AFF name is in affviz.core.affordances, an unknown one is its own canonical name.
    return canonical(name) or ("wrap_grasp" if name == "w-grasp" else name)


AFFORDANCES = tuple(_canonical(n) for n in AFFORDANCE_NAMES)
_OWN = dict(zip(AFFORDANCES, AFFORDANCE_NAMES))      # canonical -> stored spelling (file names)


def _listdir(folder: Path) -> list[str]:
    try:
        return sorted(os.listdir(folder))
    except OSError:
        return []


def detect(root: Path) -> bool:
    return (Path(root) / IMAGES).is_dir() and (Path(root) / MASKS).is_dir()


def open(root: Path, *, verify: bool = False) -> IitAffBackend:  # noqa: A001 - the format module API
    """Open an IIT-AFF folder. ``verify``: read every image and mask now (otherwise when a sample is first read),
    leaving out the broken ones with a problem each."""
    return IitAffBackend(Path(root), verify=verify)


class _Mask:
    """A parsed text mask: the class per pixel, and the file's bytes (what the byte-exact rewrite edits)."""

    __slots__ = ("classes", "data")

    def __init__(self, classes: np.ndarray, data: bytes):
        self.classes = classes      # (H, W) uint8
        self.data = data


def parse_mask(data: bytes, *, height: int, width: int, file: Path | str, image: str) -> np.ndarray:
    """The (H, W) uint8 class map of a text mask; FormatError naming ``file`` and the line for a wrong row count,
    a ragged row, a token that is not an integer, or a class outside 0..9. ``image``: what sets H x W (said in the
    messages)."""
    lines = data.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()               # a final newline (or a blank line) after the last row
    fix = f"the mask must have {height} lines of {width} integers 0..{len(AFFORDANCE_NAMES)}, like {image}"
    if len(lines) != height:
        raise FormatError(f"has {len(lines)} rows, expected {height} to match {image} ({width} x {height})",
                          file=file, fix=fix)
    for i, line in enumerate(lines):
        n = len(line.split())
        if n != width:
            raise FormatError(f"has {n} values, expected {width} to match {image} ({width} x {height})", file=file,
                              entry=f"line {i + 1}", fix=fix)
    values: np.ndarray | None = None
    if _DIGITS_ONLY[np.frombuffer(data, np.uint8)].all():
        # Only digits and white space (every release mask): numpy's parser reads exactly the tokens split() sees.
        values = np.fromstring(data, dtype=np.int64, sep=" ")
    tokens = data.split() if values is None else []
    if values is None:
        try:
            values = np.array(tokens).astype(np.int64) if tokens else np.zeros(0, np.int64)
        except (ValueError, OverflowError):
            pass
    if values is None:
        for i, token in enumerate(tokens):
            try:
                int(token)
            except ValueError:
                shown = token.decode("utf-8", "replace")
                raise FormatError(f"has {shown!r} at column {i % width + 1}, which is not an integer class", file=file,
                                  entry=f"line {i // width + 1}", fix=fix) from None
        raise FormatError("has a value that is not an integer class", file=file, fix=fix)
    bad = (values < 0) | (values > len(AFFORDANCE_NAMES))
    if bad.any():
        i = int(np.argmax(bad))
        raise FormatError(f"has class {int(values[i])} at column {i % width + 1}; IIT-AFF classes are 0 (background) "
                          f"to {len(AFFORDANCE_NAMES)} ({', '.join(AFFORDANCE_NAMES)})", file=file,
                          entry=f"line {i // width + 1}", fix=fix)
    return values.astype(np.uint8).reshape(height, width)


def rewrite_mask(data: bytes, old: np.ndarray, classes: np.ndarray, *, file: Path | str) -> bytes:
    """``data`` (a text mask that parses to ``old``, (H, W)) holding ``classes`` (H, W) instead: only the tokens
    whose class changed are replaced; every separator, line ending, the final newline (or its absence) and every
    unchanged token stay byte-identical."""
    height, width = classes.shape
    changed_rows = set(np.flatnonzero((old != classes).any(axis=1)).tolist())
    out: list[bytes] = []
    row = 0
    for raw in data.splitlines(keepends=True):
        if not raw.strip():
            out.append(raw)
            continue
        if row >= height:
            raise FormatError(f"changed since it was opened: more than {height} rows", file=file,
                              fix="re-open the dataset and save again")
        if row not in changed_rows:
            out.append(raw)
            row += 1
            continue
        spans = [m.span() for m in _TOKEN.finditer(raw)]
        if len(spans) != width:
            raise FormatError(f"changed since it was opened: {len(spans)} values, expected {width}", file=file,
                              entry=f"line {row + 1}", fix="re-open the dataset and save again")
        pieces, last = [], 0
        for col in np.flatnonzero(old[row] != classes[row]).tolist():
            start, end = spans[col]
            pieces += [raw[last:start], str(int(classes[row, col])).encode("ascii")]
            last = end
        pieces.append(raw[last:])
        out.append(b"".join(pieces))
        row += 1
    if row != height:
        raise FormatError(f"changed since it was opened: {row} rows, expected {height}", file=file,
                          fix="re-open the dataset and save again")
    return b"".join(out)


def _is_hard(values: np.ndarray) -> bool:
    return bool(np.all((values == 0) | (values == 1)))


class IitAffBackend(Backend):
    format = NAME
    up = "-y"      # image rows go down: the viewer looks at the picture upright

    def __init__(self, root: Path, *, verify: bool = False):
        self.root = root
        self.problems: list[Problem] = []
        self._reported: set[tuple] = set()
        self.affordances = list(AFFORDANCES)
        self.classes = list(OBJECT_CLASSES)
        image_dir, mask_dir, object_dir = root / IMAGES, root / MASKS, root / OBJECTS
        if not image_dir.is_dir() or not mask_dir.is_dir():
            raise FormatError(f"no {IMAGES}/ and {MASKS}/ folders", file=root,
                              fix="point at the IIT-AFF folder holding rgb/, affordances_labels/, object_labels/")
        mask_names = set(_listdir(mask_dir))
        self._objects_listed = object_dir.is_dir()
        object_names = set(_listdir(object_dir))
        self._images: dict[str, Path] = {}
        for name in _listdir(image_dir):
            stem, suffix = os.path.splitext(name)
            if suffix.lower() not in IMAGE_SUFFIXES or not (image_dir / name).is_file():
                continue
            if stem in self._images:
                self.problem(f"is a second image of {stem!r} (after {self._images[stem].name}); it is left out",
                             file=image_dir / name, fix="keep one image per stem")
                continue
            if f"{stem}.txt" not in mask_names:
                self.problem(f"is missing: {IMAGES}/{name} has no affordance mask, so it is left out",
                             file=mask_dir / f"{stem}.txt", fix=f"restore the mask of {IMAGES}/{name}")
                continue
            if self._objects_listed and f"{stem}.txt" not in object_names:
                self.problem(f"is missing: {IMAGES}/{name} has no object boxes", file=object_dir / f"{stem}.txt")
            self._images[stem] = image_dir / name
        if not self._images:
            raise FormatError(f"no image of {IMAGES}/ has a mask in {MASKS}/", file=root,
                              fix=f"put <stem>.jpg in {IMAGES}/ and <stem>.txt in {MASKS}/")
        # Soft channels affviz wrote: <stem>.<aff>.npy, in the dataset's own spelling.
        self._soft: dict[str, dict[str, Path]] = {}
        by_name = {own: aff for aff, own in _OWN.items()}
        for name in sorted(mask_names):
            if not name.endswith(".npy"):
                continue
            stem, _, own = name[:-4].rpartition(".")
            if stem in self._images and own in by_name:
                self._soft.setdefault(stem, {})[by_name[own]] = mask_dir / name
            elif stem in self._images:
                self.problem(f"names no IIT-AFF affordance ({own!r}); it is not read", file=mask_dir / name,
                             fix=f"name it {stem}.<affordance>.npy with one of {', '.join(AFFORDANCE_NAMES)}")
        self._instructions: dict[str, list[Instruction]] = read_instructions(
            root, list(self._images), self.problems, affordances=self.affordances)
        self._objects: dict[str, list[dict[str, Any]]] = {}
        self._positive: dict[str, list[str]] = {}     # channels with a pixel >= 0.5 (tasks without instructions)
        self._bad_soft: dict[tuple[str, str], str] = {}
        self._task_list: list[Task] | None = None
        if verify:
            for stem in list(self._images):
                try:
                    self.read_sample(stem)
                    check_image(self._images[stem])
                except FormatError as exc:
                    self.problem(exc.problem, file=exc.file, entry=exc.entry, fix=exc.fix)
                    del self._images[stem]
        present = {self.sample_split(sid) for sid in self._images}
        self.splits = [s for s in SPLIT_ORDER if s in present]

    # --- plumbing -------------------------------------------------------------------------------------------
    def problem(self, message: str, *, file: Path | str | None, entry: object = None, fix: str | None = None) -> None:
        key = (str(file), str(entry), message)
        if key not in self._reported:          # a sample read twice reports its problem once
            self._reported.add(key)
            self.problems.append(Problem(message, file=file, entry=entry, fix=fix))

    def _mask_path(self, stem: str) -> Path:
        return self.root / MASKS / f"{stem}.txt"

    def _soft_path(self, stem: str, aff: str) -> Path:
        return self.root / MASKS / f"{stem}.{_OWN[aff]}.npy"

    def _size(self, stem: str) -> tuple[int, int]:
        """(height, width) of the image from its header; FormatError naming the file when it is not an image."""
        path = self._images[stem]
        size = image_size(path)
        if size is None:
            check_image(path)      # raises, saying why
            raise FormatError("is not an image affviz can read", file=path)
        w, h = size
        if w * h > MAX_PIXELS:     # its points and channels would not fit in memory: the same limit as read_image
            raise FormatError(f"the image is {w} x {h} pixels ({w * h / 1e6:.1f} Mpixel); affviz reads images up to "
                              f"{MAX_PIXELS / 1e6:g} Mpixel", file=path, fix="scale the image and its mask down")
        return h, w

    def _read_mask(self, stem: str, height: int, width: int) -> _Mask:
        path = self._mask_path(stem)
        limit = height * (width * 12 + 2) + 1024    # no mask of this size needs more (digits, separators)
        try:
            size = path.stat().st_size
            if size > limit:
                raise FormatError(f"is {size / 1e6:.1f} MB, far more than a {width} x {height} mask needs; it was not "
                                  "read", file=path, fix=f"restore the mask of {self._images[stem].name}")
            data = path.read_bytes()
        except OSError as exc:
            raise FormatError(f"cannot read the mask ({exc.strerror or exc})", file=path) from None
        return _Mask(parse_mask(data, height=height, width=width, file=path,
                                image=f"{IMAGES}/{self._images[stem].name}"), data)

    def _read_soft(self, stem: str, aff: str, height: int, width: int) -> np.ndarray | None:
        """The soft channel of ``<stem>.<aff>.npy`` as (H*W,) float32, or None (a problem says why) if unusable."""
        path = self._soft[stem][aff]

        def expect(shape: tuple[int, ...], dtype: np.dtype) -> str | None:
            if dtype.kind not in "fiub":
                return f"holds {dtype}, expected float32 scores"
            return None if shape == (height, width) else f"has shape {shape}, expected ({height}, {width})"

        why: str | None
        try:
            arr = read_npy(path, expect=expect)
        except FormatError as exc:
            why = exc.problem
        else:
            why = label_problem(arr.reshape(-1), height * width)
            if why is None:
                self._bad_soft.pop((stem, aff), None)
                return np.asarray(arr, dtype=np.float32).reshape(-1)
        self._bad_soft[(stem, aff)] = why
        self.problem(f"the soft {_OWN[aff]!r} channel {why}; the text mask's channel is shown instead", file=path,
                     fix="store (H, W) float32 scores in [0, 1], or move the file aside")
        return None

    def _read_objects(self, stem: str) -> list[dict[str, Any]]:
        if stem in self._objects:
            return self._objects[stem]
        path = self.root / OBJECTS / f"{stem}.txt"
        objects: list[dict[str, Any]] = []
        try:
            text = path.read_text(encoding="utf-8-sig") if path.is_file() else ""
        except (OSError, UnicodeDecodeError) as exc:
            self.problem(f"cannot read the object boxes ({exc})", file=path)
            text = ""
        for i, line in enumerate(text.splitlines()):
            tokens = line.split()
            if not tokens:
                continue
            try:
                k, box = int(tokens[0]), tuple(float(t) for t in tokens[1:])
            except ValueError:
                k, box = 0, ()
            if not 1 <= k <= len(OBJECT_CLASSES) or len(box) != 4:
                self.problem(f"is not 'class x1 y1 x2 y2' with a class 1..{len(OBJECT_CLASSES)}; the object is left "
                             "out", file=path, entry=f"line {i + 1}",
                             fix=f"classes: {', '.join(f'{j + 1} {c}' for j, c in enumerate(OBJECT_CLASSES))}")
                continue
            objects.append({"class": OBJECT_CLASSES[k - 1], "class_id": k, "box": box})
        self._objects[stem] = objects
        return objects

    # --- Backend --------------------------------------------------------------------------------------------
    def sample_ids(self) -> list[str]:
        return list(self._images)

    def sample_split(self, sample_id: str) -> str:
        return image_split(self._instructions.get(sample_id), sample_id)

    def sample_class(self, sample_id: str) -> str:
        objects = self._read_objects(sample_id)
        return objects[0]["class"] if objects else "object"

    def read_sample(self, sample_id: str) -> Sample:
        stem = sample_id
        try:
            height, width = self._size(stem)
            mask = self._read_mask(stem, height, width)
        except FormatError as exc:     # listed with the dataset's problems too (affviz info shows them)
            self.problem(exc.problem, file=exc.file, entry=exc.entry, fix=exc.fix)
            raise
        labels = self._channels(stem, mask.classes)
        self._positive[stem] = [a for a, v in labels.items() if np.any(v >= 0.5)]
        questions: dict[str, list[str]] = {}
        for row in self._instructions.get(stem, []):
            questions.setdefault(row.affordance, []).append(row.instruction)
        grid = ImageGrid(self._images[stem], height, width)
        meta = {"image": str(self._images[stem]), "mask_file": str(self._mask_path(stem)),
                "object_file": str(self.root / OBJECTS / f"{stem}.txt"), "objects": self._read_objects(stem),
                "soft_files": {a: str(p) for a, p in self._soft.get(stem, {}).items()}}
        return Sample(id=sample_id, object_class=self.sample_class(stem), split=self.sample_split(stem),
                      points=grid.points(), labels=labels, questions=questions, meta=meta, grid=grid)

    def _channels(self, stem: str, classes: np.ndarray) -> dict[str, np.ndarray]:
        """Every channel with a pixel in the mask or a soft file, in the format's order, (H*W,) float32."""
        height, width = classes.shape
        flat = classes.reshape(-1)
        present = set(np.unique(flat).tolist())
        out: dict[str, np.ndarray] = {}
        for k, aff in enumerate(self.affordances, start=1):
            soft = self._read_soft(stem, aff, height, width) if aff in self._soft.get(stem, {}) else None
            if soft is not None:
                out[aff] = soft
            elif k in present:
                out[aff] = (flat == k).astype(np.float32)
        return out

    def tasks(self, split: str | None = None) -> list[Task]:
        if self._task_list is None:
            self._task_list = self._make_tasks()
        return [t for t in self._task_list if split is None or t.split == split]

    def _make_tasks(self) -> list[Task]:
        out: list[Task] = []
        have_instructions = bool(self._instructions) or instructions_path(self.root).is_file()
        for stem in self._images:
            if have_instructions:   # an image the file does not name has no task
                seen: dict[str, int] = {}
                for row in self._instructions.get(stem, []):
                    n = seen[row.affordance] = seen.get(row.affordance, 0) + 1
                    out.append(Task(id=f"{stem}/{row.affordance}/{n}", sample_id=stem, affordance=row.affordance,
                                    split=row.split, question=row.instruction))
                continue
            if stem not in self._positive:
                try:
                    self.read_sample(stem)
                except AffvizError as exc:
                    self.problem(f"{exc.problem}; the image has no task", file=exc.file, entry=exc.entry, fix=exc.fix)
                    continue
            split = self.sample_split(stem)
            out += [Task(id=f"{stem}/{aff}", sample_id=stem, affordance=aff, split=split)
                    for aff in self._positive[stem]]
        return out

    # --- writing --------------------------------------------------------------------------------------------
    def check_writable(self, sample_id: str, affordance: str) -> None:
        if affordance not in self.affordances:
            raise LabelError(f"IIT-AFF masks have no {affordance!r} class (their classes are "
                             f"{', '.join(AFFORDANCE_NAMES)})", file=self._mask_path(sample_id),
                             fix="edit one of those affordances")
        why = self._bad_soft.get((sample_id, affordance))
        if why is not None:
            raise LabelError(f"the stored soft channel {why}; not overwriting it",
                             file=self._soft_path(sample_id, affordance), fix="fix or move the file aside, then reopen")

    def target_files(self, sample_id: str, affordance: str) -> list[Path]:
        # The mask, this channel's soft file, then the other channels' (a save may write one when the mask can no
        # longer hold that channel); Dataset also watches these for changes made outside affviz.
        soft = [self._soft_path(sample_id, a) for a in self.affordances]
        own = self._soft_path(sample_id, affordance) if affordance in _OWN else None
        return [self._mask_path(sample_id), *([own] if own else []), *(p for p in soft if p != own)]

    def widening(self, sample_id: str, affordance: str, values: np.ndarray) -> str | None:
        if _is_hard(values) or affordance in self._soft.get(sample_id, {}):
            return None
        return (f"{MASKS}/{sample_id}.txt holds one class per pixel: the soft scores go to "
                f"{sample_id}.{_OWN[affordance]}.npy (float32) beside it, the mask takes those >= 0.5")

    def write_labels(self, changes: Changes, store: Store) -> None:
        for sid, channels in changes.items():   # journal replays reach here without Dataset's check
            for aff in channels:
                self.check_writable(sid, aff)
        for sid, channels in changes.items():
            self._write_sample(sid, channels, store)
        self._task_list = None

    def _write_sample(self, stem: str, channels: dict[str, np.ndarray], store: Store) -> None:
        height, width = self._size(stem)
        mask = self._read_mask(stem, height, width)
        before = self._channels(stem, mask.classes)   # what each channel reads as now
        classes = mask.classes.reshape(-1).copy()
        wanted = dict(before)
        for aff, values in channels.items():
            values = np.asarray(values, dtype=np.float32).reshape(-1)
            if values.size != classes.size:
                raise FormatError(f"changed since it was opened: it has {classes.size} pixels, the labels "
                                  f"{values.size}", file=self._mask_path(stem),
                                  fix="re-open the dataset and save again")
            k = self.affordances.index(aff) + 1
            on = values >= 0.5
            classes[on] = k
            classes[(classes == k) & ~on] = 0
            wanted[aff] = values
        # Each channel must read back as wanted: where the mask no longer says so, its soft file does.
        soft_writes: list[tuple[str, np.ndarray]] = []
        for aff, values in wanted.items():
            k = self.affordances.index(aff) + 1
            if (stem, aff) in self._bad_soft and aff not in channels:
                continue   # its unreadable soft file is left as it is (check_writable refuses to edit it)
            path = self._soft.get(stem, {}).get(aff)
            if path is not None:
                if aff in channels:
                    soft_writes.append((aff, values))
            elif not np.array_equal((classes == k).astype(np.float32), values):
                soft_writes.append((aff, values))
        new_classes = classes.reshape(height, width)
        for aff, values in soft_writes:
            path = self._soft_path(stem, aff)
            dtype = self._soft_dtype(stem, aff)
            arr = values.reshape(height, width).astype(dtype)
            store.replace(path, _npy_writer(arr))
            self._soft.setdefault(stem, {})[aff] = path
        if not np.array_equal(new_classes, mask.classes):
            new = rewrite_mask(mask.data, mask.classes, new_classes, file=self._mask_path(stem))
            store.replace(self._mask_path(stem), lambda f, new=new: f.write(new))  # type: ignore[misc]  # mypy#15459
        self._positive.pop(stem, None)

    def _soft_dtype(self, stem: str, aff: str) -> np.dtype:
        """The stored soft file's float dtype (never narrowed), float32 for a new one."""
        path = self._soft.get(stem, {}).get(aff)
        if path is not None:
            try:
                arr = read_npy(path)
            except FormatError:
                return np.dtype(np.float32)
            if arr.dtype.kind == "f":
                return arr.dtype
        return np.dtype(np.float32)


def _npy_writer(arr: np.ndarray):
    def write(f: BinaryIO) -> None:
        np.save(f, arr, allow_pickle=False)
    return write


__all__ = ["NAME", "detect", "open", "IitAffBackend", "parse_mask", "rewrite_mask"]
