"""UMD part affordance dataset (Myers et al., ICRA 2015) as 2D samples — docs/formats.md §8.

Layout: ``<root>/<category>/<object>/<object>_<frame>_rgb.jpg`` (or ``.png``), ``..._depth.png`` (optional) and
``..._label.mat`` holding ``gt_label``, an (H, W) integer class map: 0 background, 1 grasp, 2 cut, 3 scoop,
4 contain, 5 pound, 6 support, 7 wrap-grasp (UMD's numbering; a ``classes.txt`` at the root, ``<number> <name>`` per
line, numbers them otherwise, e.g. with more affordances).

- A **sample** is one RGB image; its id is the image's path relative to the root without ``_rgb.<ext>``
  (``tools/knife_01/knife_01_00000001``), its class the object folder's name up to its first ``_`` (``knife``), its
  points the pixels (:class:`~affviz.core.sample.ImageGrid`). Opening reads only the image header and the ``.mat``
  variable headers (``scipy.io.whosmat``); a frame whose image is not an image, or whose ``.mat`` is unreadable,
  lacks ``gt_label`` or has it at another size than the image, is a problem naming the file and is left out.
- **Labels**: channel k is ``gt_label == k``, unless the ``.mat`` also holds ``affviz_<affordance>`` (H, W) float32
  (what affviz writes for a soft edit): then that is the channel.
- **Instructions, splits, tasks**: ``instructions.csv`` (:mod:`affviz.formats.instructions`), one task per row. Without
  it every image is in its hashed split and has one task per affordance its mask holds, with no question.
- **Writing** an edited channel rewrites its ``_label.mat`` through the store: ``gt_label`` gets class k where the new
  value is >= 0.5 and loses it where it fell below; a soft channel (values not all 0/1) is stored as
  ``affviz_<aff>``, a hard one removes that variable. Only those variables' elements of the MAT-file change: the
  header and every other variable keep their bytes.
"""
from __future__ import annotations

import io
import os
import re
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from affviz.core.affordances import canonical
from affviz.core.arrays import label_problem
from affviz.core.errors import FormatError, Problem, ReadOnlyError
from affviz.core.images import check_image, image_size
from affviz.core.sample import ImageGrid, Sample, Task
from affviz.formats.base import Backend, Changes
from affviz.formats.instructions import SPLITS, Instruction, image_split, read_instructions
from affviz.store import Store

NAME = "umd"
# UMD's class numbers 1..7 in gt_label, as UMD names them, and their canonical names.
UMD_NAMES = ("grasp", "cut", "scoop", "contain", "pound", "support", "wrap-grasp")
AFFORDANCES = ("grasp", "cut", "scoop", "contain", "pound", "support", "wrap_grasp")
CLASSES_FILE = "classes.txt"   # optional: "<number> <name>" per line, another numbering of gt_label's classes
GT = "gt_label"
SOFT = "affviz_"        # affviz_<canonical affordance>: a soft channel, float32 (H, W)
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
_RGB = re.compile(r"^(?P<stem>.+)_rgb(?P<ext>\.(?:jpe?g|png))$", re.IGNORECASE)
_SCAN = 64              # folders looked into per level when sniffing the layout
_MAT_HEADER = 128
_MI_MATRIX, _MI_COMPRESSED = 14, 15


def object_class(instance: str) -> str:
    """An object folder's class: its name up to the first ``_`` (UMD: ``knife_01``; the demo: ``mug_scopia_cup``)."""
    return instance.split("_", 1)[0] or instance


def soft_name(affordance: str) -> str:
    return f"{SOFT}{affordance}"


def detect(root: Path) -> bool:
    """A folder of category folders of object folders, one of which holds a ``*_label.mat``."""
    for category in _subfolders(Path(root))[:_SCAN]:
        for obj in _subfolders(category)[:_SCAN]:
            try:
                with os.scandir(obj) as it:
                    if any(e.name.endswith("_label.mat") for e in it):
                        return True
            except OSError:
                continue
    return False


def open(root: Path, *, verify: bool = False) -> UmdBackend:  # noqa: A001 - the format API's name
    """Open a UMD folder (the one holding ``tools/`` or other category folders). ``verify``: decode every image and
    read every ``.mat`` now, leaving out the broken ones (slow on the full release); by default an image is decoded
    only by the viewer and a ``.mat`` read when its sample is."""
    return UmdBackend(Path(root), verify=verify)


def _subfolders(folder: Path) -> list[Path]:
    try:
        with os.scandir(folder) as it:
            return sorted(Path(e.path) for e in it if not e.name.startswith(".") and e.is_dir())
    except OSError:
        return []


@dataclass
class _Frame:
    rgb: Path
    label: Path
    depth: Path | None
    category: str
    instance: str
    height: int
    width: int


class UmdBackend(Backend):
    format = NAME
    up = "-y"   # image rows grow downwards: the viewer shows the picture upright

    def __init__(self, root: Path, *, verify: bool = False):
        self.root = root
        self.problems: list[Problem] = []
        self._numbers = read_class_numbers(root, self.problems)   # canonical affordance -> its gt_label number
        self.affordances = list(self._numbers)
        self.splits = list(SPLITS)
        self._reported: set[tuple[str, str]] = set()
        self._left_out: set[str] = set()     # frames found but broken: an instruction naming one says so
        self._frames: dict[str, _Frame] = {}
        self._rows: dict[str, list[Instruction]] = {}   # read once the frames that open are known
        for category in _subfolders(root):
            for obj in _subfolders(category):
                self._scan_object(category.name, obj)
        if verify:
            for sid in list(self._frames):
                self._verify(sid)
        self.classes = sorted({object_class(f.instance) for f in self._frames.values()})
        self._rows = read_instructions(root, self._frames, self.problems, affordances=self.affordances,
                                       left_out=self._left_out)
        self._tasks: list[Task] | None = None

    # --- opening ------------------------------------------------------------------------------------------------
    def problem(self, message: str, *, file: Path | str, entry: object = None, fix: str | None = None) -> None:
        if (str(file), message) not in self._reported:    # a sample read twice reports its problem once
            self._reported.add((str(file), message))
            self.problems.append(Problem(message, file=file, entry=entry, fix=fix))

    def fail(self, message: str, *, file: Path, fix: str | None = None) -> FormatError:
        self.problem(message, file=file, fix=fix)
        return FormatError(message, file=file, fix=fix)

    def _scan_object(self, category: str, folder: Path) -> None:
        try:
            with os.scandir(folder) as it:
                names = sorted(e.name for e in it if e.is_file())
        except OSError as exc:
            self.problem(f"cannot list the folder ({exc.strerror or exc})", file=folder)
            return
        present = set(names)
        for name in names:
            m = _RGB.match(name)
            if m is None:
                continue
            stem = m["stem"]
            sid = Path(os.path.relpath(folder / stem, self.root)).as_posix()
            frame = self._frame(category, folder, name, stem, present)
            if sid in self._frames:
                self.problem(f"is a second RGB image of {sid!r} (after {self._frames[sid].rgb.name}); it is "
                             "ignored", file=folder / name)
            elif frame is None:
                self._left_out.add(sid)
            else:
                self._frames[sid] = frame

    def _frame(self, category: str, folder: Path, name: str, stem: str, present: set[str]) -> _Frame | None:
        """The frame of one RGB image, or None (with a problem) if it cannot be a sample."""
        rgb, label, depth = folder / name, folder / f"{stem}_label.mat", folder / f"{stem}_depth.png"
        if label.name not in present:
            self.problem("has no label file beside it; the image is left out", file=rgb,
                         fix=f"add {label.name} (gt_label: the class of each pixel)")
            return None
        size = image_size(rgb)
        if size is None:
            self.problem("is not an image affviz can read (JPEG, PNG); the sample is left out", file=rgb,
                         fix="restore the image")
            return None
        width, height = size
        if not self._check_mat_header(label, height, width):
            return None
        return _Frame(rgb, label, depth if depth.name in present else None, category, folder.name, height, width)

    def _check_mat_header(self, label: Path, height: int, width: int) -> bool:
        """The ``.mat`` lists a ``gt_label`` (and soft channels) of the image's size (variable headers only)."""
        from scipy.io import whosmat

        try:
            variables = {name: shape for name, shape, _ in whosmat(label)}
        except Exception as exc:  # noqa: BLE001 — scipy raises many kinds of errors on a broken file
            self.problem(f"is not a MAT-file scipy can read ({type(exc).__name__}: {exc}); the sample is left out",
                         file=label, fix="restore the file, saved by MATLAB as -v7 or by scipy.io.savemat")
            return False
        if GT not in variables:
            self.problem(f"holds no {GT!r} (it has {', '.join(sorted(variables)) or 'no variables'}); the sample "
                         "is left out", file=label, fix=f"{GT}: the (H, W) class map of the image")
            return False
        for name, shape in variables.items():
            if (name == GT or name.startswith(SOFT)) and tuple(shape) != (height, width):
                self.problem(f"{name!r} is {' x '.join(map(str, shape))} but the image is {height} x {width} "
                             "(rows x columns); the sample is left out", file=label,
                             fix="the mask must have one entry per pixel of the image")
                return False
        return True

    def _verify(self, sid: str) -> None:
        frame = self._frames[sid]
        try:
            check_image(frame.rgb)
            self.read_sample(sid)
        except FormatError as exc:
            self.problem(f"{exc.problem}; the sample is left out", file=exc.file or frame.label)
            del self._frames[sid]
            self._left_out.add(sid)

    # --- Backend --------------------------------------------------------------------------------------------------
    def sample_ids(self) -> list[str]:
        return list(self._frames)

    def sample_split(self, sample_id: str) -> str:
        return image_split(self._rows.get(sample_id), sample_id)

    def sample_class(self, sample_id: str) -> str:
        return object_class(self._frames[sample_id].instance)

    def read_sample(self, sample_id: str) -> Sample:
        frame = self._frames[sample_id]
        grid = ImageGrid(frame.rgb, frame.height, frame.width, depth=frame.depth)
        labels = {aff: mask.reshape(-1).astype(np.float32) for aff, mask in self._channels(frame).items()}
        questions: dict[str, list[str]] = {}
        for row in self._rows.get(sample_id, []):
            questions.setdefault(row.affordance, []).append(row.instruction)
        return Sample(id=sample_id, object_class=self.sample_class(sample_id), split=self.sample_split(sample_id),
                      points=grid.points(), labels=labels, questions=questions, grid=grid,
                      meta={"file": str(frame.label), "image": str(frame.rgb), "category": frame.category,
                            "object": frame.instance})

    def _channels(self, frame: _Frame) -> dict[str, np.ndarray]:
        """Each affordance's (H, W) channel as the file holds it: ``affviz_<aff>`` where it is usable, else
        ``gt_label == k`` (bool)."""
        mat = self._load(frame)
        gt = np.ascontiguousarray(mat[GT])   # MAT-files are column-major: row-major once, not per channel
        out: dict[str, np.ndarray] = {}
        for aff, k in self._numbers.items():
            soft = mat.get(soft_name(aff))
            why = "absent" if soft is None else \
                f"is {soft.shape}, not the image's {gt.shape}" if soft.shape != gt.shape else \
                label_problem(soft.reshape(-1), frame.height * frame.width)
            if soft is not None and why is not None:
                self.problem(f"{soft_name(aff)!r} {why}; the channel is read from {GT} instead", file=frame.label)
            out[aff] = np.ascontiguousarray(soft) if soft is not None and why is None else gt == k
        unknown = _unknown_classes(gt, [0, *self._numbers.values()])
        if unknown.any():
            self.problem(f"{int(unknown.sum())} pixels of {GT!r} hold a class number with no affordance (e.g. "
                         f"{gt[unknown].flat[0]:g}); they count as background", file=frame.label,
                         fix=f"number the classes as {CLASSES_FILE} does (UMD's 0..7 without one)")
        return out

    def _load(self, frame: _Frame) -> dict[str, np.ndarray]:
        """``gt_label`` (H, W) and the soft channels the ``.mat`` holds; FormatError naming the file if unusable."""
        from scipy.io import loadmat

        names = [GT, *(soft_name(a) for a in self.affordances)]
        try:
            mat = loadmat(frame.label, variable_names=names)
        except Exception as exc:  # noqa: BLE001 — scipy raises many kinds of errors on a broken file
            raise self.fail(f"cannot be read ({type(exc).__name__}: {exc})", file=frame.label,
                            fix="restore the file") from None
        gt = mat.get(GT)
        if not isinstance(gt, np.ndarray) or gt.dtype.kind not in "iufb" or gt.shape != (frame.height, frame.width):
            what = f"shape {gt.shape}, dtype {gt.dtype}" if isinstance(gt, np.ndarray) else "missing"
            raise self.fail(f"{GT!r} is not a {frame.height} x {frame.width} numeric class map ({what})",
                            file=frame.label, fix="the mask must have one class number per pixel of the image")
        return {k: v for k, v in mat.items() if not k.startswith("__")}

    def tasks(self, split: str | None = None) -> list[Task]:
        if self._tasks is None:
            self._tasks = self._make_tasks()
        return [t for t in self._tasks if split is None or t.split == split]

    def _make_tasks(self) -> list[Task]:
        out: list[Task] = []
        have_instructions = bool(self._rows) or (self.root / "instructions.csv").is_file()
        for sid in self._frames:
            if have_instructions:
                counts: dict[str, int] = {}
                for row in self._rows.get(sid, []):
                    n = counts[row.affordance] = counts.get(row.affordance, 0) + 1
                    out.append(_task(sid, row, n))
                continue
            try:
                channels = self._channels(self._frames[sid])
            except FormatError:
                continue      # recorded as a problem
            split = self.sample_split(sid)
            out += [Task(id=f"{sid}/{aff}", sample_id=sid, affordance=aff, split=split)
                    for aff, v in channels.items() if np.any(v >= 0.5)]
        return out

    # --- writing ------------------------------------------------------------------------------------------------
    def target_files(self, sample_id: str, affordance: str) -> list[Path]:
        return [self._frames[sample_id].label]

    def check_writable(self, sample_id: str, affordance: str) -> None:
        if affordance not in self._numbers:
            raise ReadOnlyError(f"these masks have no {affordance!r} class (their classes are "
                                f"{', '.join(self.affordances)})", file=self._frames[sample_id].label,
                                fix="edit one of those affordances")
        path = self._frames[sample_id].label
        try:
            with path.open("rb") as f:
                header = f.read(_MAT_HEADER)
        except OSError as exc:
            raise ReadOnlyError(f"cannot read the file ({exc.strerror or exc})", file=path) from None
        mat_v5_problem(header, file=path)
        from scipy.io import whosmat

        try:
            stored = {name: kind for name, _, kind in whosmat(path)}.get(GT)
        except Exception:  # noqa: BLE001 — read again and reported by the write itself
            stored = None
        if stored in _MATLAB_INTEGERS:
            _check_holds(np.dtype(_MATLAB_INTEGERS[stored]), self._numbers[affordance], affordance, path)

    def widening(self, sample_id: str, affordance: str, values: np.ndarray) -> str | None:
        if _is_hard(values):
            return None
        return (f"{GT} holds one class per pixel: the soft scores are stored beside it as {soft_name(affordance)} "
                "(float32)")

    def write_labels(self, changes: Changes, store: Store) -> None:
        from scipy.io import loadmat

        for sid, by_aff in changes.items():
            frame = self._frames[sid]
            path = frame.label
            for aff in by_aff:
                self.check_writable(sid, aff)
            try:
                data = path.read_bytes()
            except OSError as exc:
                raise FormatError(f"cannot read the file ({exc.strerror or exc})", file=path) from None
            try:   # mat_dtype: gt_label keeps its MATLAB class (a double map stays double)
                mat = loadmat(io.BytesIO(data), variable_names=[GT, *map(soft_name, self.affordances)],
                              mat_dtype=True)
                gt = mat[GT]
            except Exception as exc:  # noqa: BLE001 — scipy raises many kinds of errors on a broken file
                raise FormatError(f"cannot be read ({type(exc).__name__}: {exc})", file=path) from None
            if gt.shape != (frame.height, frame.width):
                raise FormatError(f"{GT!r} is {gt.shape}, the image {frame.height} x {frame.width}", file=path)
            new_gt = gt.copy()
            replace: dict[str, np.ndarray | None] = {}
            for aff, values in by_aff.items():
                k = self._numbers[aff]
                _check_holds(gt.dtype, k, aff, path)
                on = np.asarray(values, np.float32).reshape(frame.height, frame.width) >= 0.5
                new_gt[on] = k
                new_gt[(new_gt == k) & ~on] = 0
                # A hard channel is gt_label itself: a soft copy left behind would hide it when read.
                replace[soft_name(aff)] = (None if _is_hard(values) else
                                           np.asarray(values, np.float32).reshape(frame.height, frame.width))
            # Pixels a class gave up to an edited one: that class keeps them as a stored channel, or it would change
            # without an edit of its own (nothing in the journal to undo it by).
            for aff, k in self._numbers.items():
                taken = (gt == k) & (new_gt != k)
                if aff not in by_aff and taken.any() and soft_name(aff) not in mat:
                    replace[soft_name(aff)] = (gt == k).astype(np.float32)
            if not np.array_equal(new_gt, gt):
                replace[GT] = new_gt
            new = rewrite_mat(data, replace, file=path)
            if new != data:
                store.replace(path, lambda f, new=new: f.write(new))  # type: ignore[misc]  # mypy#15459


def read_class_numbers(root: Path, problems: list[Problem]) -> dict[str, int]:
    """Canonical affordance -> its number in ``gt_label``: UMD's (1 grasp … 7 wrap-grasp), or those of
    ``classes.txt`` at the root (``<number> <name>`` per line, 0 background; a line that does not parse or names an
    unknown affordance is a problem and skipped: its pixels count as background)."""
    path = root / CLASSES_FILE
    if not path.is_file():
        return {aff: k for k, aff in enumerate(AFFORDANCES, start=1)}
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        problems.append(Problem(f"cannot be read ({exc}); UMD's class numbers are used", file=path))
        return {aff: k for k, aff in enumerate(AFFORDANCES, start=1)}
    numbers: dict[str, int] = {}
    for line_no, line in enumerate(lines, start=1):
        parts = line.split(maxsplit=1)
        if not parts:
            continue
        entry = f"line {line_no}"
        if len(parts) != 2 or not parts[0].isdigit():
            problems.append(Problem(f"{line.strip()!r} is not '<number> <name>'; the line is skipped", file=path,
                                    entry=entry))
            continue
        number, name = int(parts[0]), parts[1].strip()
        if number == 0:
            continue      # background
        aff = canonical(name)
        if aff is None or aff in numbers or number in numbers.values():
            why = "an affordance affviz does not know" if aff is None else "a second time"
            problems.append(Problem(f"names {name!r} ({number}), {why}; the line is skipped and its pixels count "
                                    "as background", file=path, entry=entry))
            continue
        numbers[aff] = number
    return dict(sorted(numbers.items(), key=lambda item: item[1]))


def _unknown_classes(gt: np.ndarray, known: list[int]) -> np.ndarray:
    """Where ``gt`` holds none of the ``known`` class numbers (a table lookup for unsigned maps: np.isin sorts)."""
    if gt.dtype.kind in "ub" and gt.size:
        table = np.ones(max(int(gt.max()), *known) + 1, bool)
        table[known] = False
        return table[gt.astype(np.intp, copy=False)]
    return ~np.isin(gt, known)


_MATLAB_INTEGERS = {"logical": "bool", "int8": "int8", "uint8": "uint8", "int16": "int16", "uint16": "uint16",
                    "int32": "int32", "uint32": "uint32", "int64": "int64", "uint64": "uint64"}


def _check_holds(dtype: np.dtype, k: int, affordance: str, path: Path) -> None:
    """ReadOnlyError if a class map of ``dtype`` cannot hold class number ``k`` (uint8 and 300; a logical map)."""
    if dtype.kind in "iub":
        low, high = (0, 1) if dtype.kind == "b" else (np.iinfo(dtype).min, np.iinfo(dtype).max)
        if not low <= k <= high:
            raise ReadOnlyError(f"{GT!r} is stored as {dtype}, which cannot hold class {k} ({affordance})",
                                file=path, fix=f"store {GT} as uint16 or double")


def _task(sid: str, row: Instruction, n: int) -> Task:
    return Task(id=f"{sid}/{row.affordance}/{n}", sample_id=sid, affordance=row.affordance, split=row.split,
                question=row.instruction)


def _is_hard(values: np.ndarray) -> bool:
    v = np.asarray(values)
    return bool(np.all((v == 0) | (v == 1)))


# --- MAT-file v5 elements: rewrite some variables, keep the others' bytes ----------------------------------------
def mat_v5_problem(header: bytes, *, file: Path) -> None:
    """Raise ReadOnlyError unless ``header`` starts a little-endian MAT v5 file without subsystem data (what
    :func:`rewrite_mat` edits in place)."""
    if len(header) < _MAT_HEADER or header[126:128] != b"IM" or header[124:126] != b"\x00\x01":
        kind = "a big-endian MAT-file" if header[126:128] == b"MI" else "not a MAT v5 file (v4, or v7.3/HDF5?)"
        raise ReadOnlyError(f"is {kind}; affviz writes labels into little-endian MAT v5 files (-v7) only",
                            file=file, fix="save it again with scipy.io.savemat or MATLAB's save -v7")
    if header[116:124].strip(b" \x00"):
        raise ReadOnlyError("holds MATLAB subsystem data (objects), which affviz cannot rewrite around",
                            file=file, fix="save gt_label alone with save -v7")


def mat_elements(data: bytes, *, file: Path) -> list[tuple[str, int, int, bool]]:
    """The top-level variables of a little-endian MAT v5 file: (name, start, end, compressed), in file order."""
    out = []
    pos = _MAT_HEADER
    while pos + 8 <= len(data):
        kind, nbytes = struct.unpack_from("<II", data, pos)
        end = pos + 8 + nbytes
        if kind not in (_MI_MATRIX, _MI_COMPRESSED) or end > len(data):
            raise FormatError(f"has a broken data element at byte {pos}", file=file, fix="restore the file")
        body = data[pos + 8:end]
        if kind == _MI_COMPRESSED:
            try:
                inner = zlib.decompressobj().decompress(body, 4096)
            except zlib.error:
                raise FormatError(f"has a broken compressed element at byte {pos}", file=file) from None
            name = _matrix_name(inner[8:], file=file, at=pos)
        else:
            name = _matrix_name(body, file=file, at=pos)
        out.append((name, pos, end, kind == _MI_COMPRESSED))
        pos = end
    return out


def _matrix_name(body: bytes, *, file: Path, at: int) -> str:
    """The array name of a miMATRIX element's body: its third sub-element (after array flags and dimensions)."""
    try:
        pos = 0
        for _ in range(2):
            pos = _sub_element(body, pos)[1]
        return _sub_element(body, pos)[0].decode("latin-1")
    except (struct.error, IndexError):
        raise FormatError(f"has a data element without a readable name at byte {at}", file=file) from None


def _sub_element(body: bytes, pos: int) -> tuple[bytes, int]:
    first, second = struct.unpack_from("<II", body, pos)
    if first >> 16:    # the small format: size in the upper half of the tag, data in its second half
        return body[pos + 4:pos + 4 + (first >> 16)], pos + 8
    return body[pos + 8:pos + 8 + second], pos + 8 + (second + 7) // 8 * 8


def rewrite_mat(data: bytes, replace: dict[str, np.ndarray | None], *, file: Path) -> bytes:
    """``data`` with the variables of ``replace`` written anew (None: removed), in place where they were, the others'
    bytes and the header kept. New variables go at the end, compressed like the file's ``gt_label``."""
    from scipy.io import savemat

    mat_v5_problem(data[:_MAT_HEADER], file=file)
    elements = mat_elements(data, file=file)
    compressed = next((c for name, _, _, c in elements if name == GT), True)

    def element(name: str, array: np.ndarray, compress: bool) -> bytes:
        buf = io.BytesIO()
        savemat(buf, {name: array}, do_compression=compress)
        return buf.getvalue()[_MAT_HEADER:]

    parts = [data[:_MAT_HEADER]]
    done = set()
    for name, start, end, comp in elements:
        if name in replace:
            done.add(name)
            array = replace[name]
            if array is not None:
                parts.append(element(name, array, comp))
        else:
            parts.append(data[start:end])
    for name, array in replace.items():
        if name not in done and array is not None:
            parts.append(element(name, array, compressed))
    parts.append(data[elements[-1][2] if elements else _MAT_HEADER:])   # padding after the last element, if any
    return b"".join(parts)
