"""PIAD (IAG-Net: Yang et al., ICCV 2023, "Grounding 3D Object Affordance from 2D Interactions") — docs/formats.md §2.

``Data/{Seen,Unseen}/`` holds six list files, one relative path per line: ``Img_{Train,Test}.txt`` (jpg),
``Box_{Train,Test}.txt`` (LabelMe json, aligned line by line with ``Img_*``) and ``Point_{Train,Test}.txt`` (point
txt). The reference loader opens the entries from its working folder, the parent of ``Data/``; entries are resolved
tolerantly (see ``PathResolver``).

- A **sample** is one point txt, id = its path relative to the dataset root (posix). Its class is token -2 of the
  file name split on ``_`` (``Point_Train_Bag_3.txt`` -> ``Bag``), so opening never parses a point file; they are
  parsed in ``read_sample``. Labels: all 17 score columns, canonical names.
- A point txt has 2048 lines ``shape_id class x y z s0 .. s16`` (space separated, trailing space); the scores are
  in ``COLUMNS`` order. ``parse_points`` reads one at numpy's C speed (the same ``shape_id class`` on every line is
  cut with one ``bytes.replace``, the rest goes to ``np.loadtxt``); a file it does not vouch for is read token by
  token, which gives the same values or names the bad line. Writing rewrites only the edited columns' tokens; every
  other byte stays as it was.
- An **image** line gives affordance = token -2 and object = token -3 of its name split on ``_``; its boxes come
  from the LabelMe json on the same line of ``Box_*.txt`` (read when first used: each json embeds the whole image).
- **Tasks.** test: line i of Img <-> Box <-> Point, id ``"test/{i}"`` (the official pairing). train: the reference
  pairs each image with random point clouds of its class; here the k-th image of a class (in ``Img_Train`` order)
  is paired with the (k mod n)-th of that class's n point clouds (in ``Point_Train`` order), id ``"train/{i}"`` with i
  the image's line in ``Img_Train.txt``.

What PIADv2 (piadv2.py) lays out the same way is written once here and used by it: finding the setting folder
(``detect_lists``, ``open_setting_dir``), ``PairedBackend`` (list files, problems, training pairs in turn, the soft
label check, writable paths), path resolution, LabelMe boxes and lazily boxed images.
"""
from __future__ import annotations

import io
import json
import os
import re
from collections.abc import Callable, Hashable, Iterable
from pathlib import Path, PurePosixPath
from typing import TypeVar

import numpy as np

from affviz.core.affordances import canonical
from affviz.core.errors import AffvizError, FormatError, Problem, ReadOnlyError
from affviz.core.images import check_image, image_size
from affviz.core.sample import Box, InteractionImage, Sample, Task
from affviz.formats.base import Backend, Changes, read_text_lines
from affviz.store import Store

NAME = "piad"
SETTINGS = ("Seen", "Unseen")
SPLITS = {"train": "Train", "test": "Test"}          # split name -> spelling in the list file names
POINT_LISTS = tuple(f"Point_{tag}.txt" for tag in SPLITS.values())   # any one marks a folder of list files
NUM_POINTS = 2048
# The 17 score columns, in file order, as PIAD spells them (no ``pull``; ``wrapgrasp`` without underscore).
COLUMNS = ("grasp", "contain", "lift", "open", "lay", "sit", "support", "wrapgrasp", "pour", "move", "display",
           "push", "listen", "wear", "press", "cut", "stab")
MAX_POINT_FILE = 64 * 1024 * 1024                     # the release's point files are ~0.4 MB
_FIRST_SCORE = 5                                      # shape_id, class, x, y, z come first
_TOKENS = _FIRST_SCORE + len(COLUMNS)
# The reference's class order (its ``number_dict``, which fixes the training class ranges of Point_Train.txt).
SEEN_CLASSES = ("Earphone", "Bag", "Chair", "Refrigerator", "Knife", "Dishwasher", "Keyboard", "Scissors", "Table",
                "StorageFurniture", "Bottle", "Bowl", "Microwave", "Display", "TrashCan", "Hat", "Clock", "Door",
                "Mug", "Faucet", "Vase", "Laptop", "Bed")
UNSEEN_CLASSES = ("Knife", "Refrigerator", "Earphone", "Bag", "Keyboard", "Chair", "Hat", "Door", "TrashCan", "Table",
                  "Faucet", "StorageFurniture", "Bottle", "Bowl", "Display", "Mug", "Clock",
                  # test-only classes of the Unseen setting
                  "Bed", "Dishwasher", "Microwave", "Scissors", "Vase", "Laptop")
_TOKEN = re.compile(rb"[^ \t\r\n]+")
K = TypeVar("K", bound=Hashable)   # what groups training images with point clouds


def detect(root: Path) -> bool:
    return detect_lists(Path(root), SETTINGS, POINT_LISTS)


def open(root: Path, *, setting: str = "Seen", verify: bool = False) -> PiadBackend:  # noqa: A001
    """Open a PIAD folder: the folder holding ``Data/``, ``Data/`` itself, or a setting folder (``Data/Seen``).

    ``setting``: ``"Seen"`` (default) or ``"Unseen"``; ignored when ``root`` is itself a folder of list files.
    ``verify``: parse every point txt and box json now (slow on the full release) so that broken files are left out
    and listed in ``problems``; by default they are parsed when first read and a broken one raises ``FormatError``.
    """
    root = Path(root)
    setting_dir = open_setting_dir(root, setting, SETTINGS, POINT_LISTS, lists="Point_Train.txt / Point_Test.txt",
                                   other_setting="open the folder holding Data/, or ")
    return PiadBackend(root, setting_dir, verify=verify)


class PairedBackend(Backend):
    """What PIAD and PIADv2 share: samples indexed from list files, lazily parsed, with problems recorded once."""
    up = "+y"   # ShapeNet / PartNet-derived objects, as the other official datasets: y-up

    root: Path
    setting: str

    def __init__(self, root: Path, setting_dir: Path):
        self.root = root
        self.setting_dir = setting_dir
        self.setting = setting_dir.name
        self.problems: list[Problem] = []
        self.resolver = PathResolver(root, setting_dir)
        self._files: dict[str, Path] = {}        # sample id -> file
        self._split: dict[str, str] = {}
        self._class: dict[str, str] = {}
        self._tasks: dict[str, list[Task]] = {}
        self._reported: set[tuple[str, str, str]] = set()

    # --- shared plumbing -------------------------------------------------------------------------------------
    def problem(self, message: str, *, file: Path | str | None, entry: object = None, fix: str | None = None) -> None:
        key = (str(file), str(entry), message)
        if key not in self._reported:          # a sample read twice reports its problem once
            self._reported.add(key)
            self.problems.append(Problem(message, file=file, entry=entry, fix=fix))

    def fail(self, message: str, *, file: Path, entry: object = None, fix: str | None = None) -> FormatError:
        """Record a problem and return the FormatError to raise (a sample whose file is broken cannot be read)."""
        self.problem(message, file=file, entry=entry, fix=fix)
        return FormatError(message, file=file, entry=entry, fix=fix)

    def sample_id(self, path: Path) -> str:
        name, root = str(path), str(self.root)
        rest = name[len(root) + 1:]
        if os.sep == "/" and root != "." and name.startswith(root + "/") and ".." not in rest.split("/"):
            return rest   # what the resolver joined under the root: already relative, normalised and posix
        return Path(os.path.relpath(path, self.root)).as_posix()

    def read_list(self, path: Path) -> list[str] | None:
        if not path.is_file():
            return None
        try:
            return read_text_lines(path)
        except (OSError, UnicodeDecodeError) as exc:
            raise FormatError(f"cannot read the list file ({exc})", file=path) from None

    def resolve_entry(self, line: str, *, list_file: Path, index: int) -> Path | None:
        path = self.resolver.resolve(line)
        if path is None:
            self.problem(f"names a missing file {line!r}; the entry is left out", file=list_file,
                         entry=f"line {index + 1}",
                         fix=f"restore the file, or remove the line (paths are tried relative to {self.root}, "
                             f"{list_file.parent} and the folder above Data/)")
        return path

    def add_sample(self, path: Path, split: str, cls: str) -> str:
        sid = self.sample_id(path)
        if sid not in self._files:             # the test lists repeat a point file once per paired image
            self._files[sid] = path
            self._split[sid] = split
            self._class[sid] = cls
        return sid

    def pair_in_turn(self, split: str, images: list[InteractionImage | None], group: Callable[[str], K],
                     image_group: Callable[[InteractionImage], K],
                     knowledge: list[dict | None] | None = None) -> tuple[list[Task], dict[K, int]]:
        """The training tasks of ``split``. The reference pairs each image with a random point cloud of its group;
        here, reproducibly, the k-th image of a group (in list order) goes with the (k mod n)-th of the group's n
        point clouds (in list order). ``group``: a sample id's group, ``image_group``: an image's. Returns the
        tasks (id ``"{split}/{i}"``, i the image's line) and, per group with images but no point cloud, how many."""
        pools: dict[K, list[str]] = {}
        for sid in self._files:
            if self._split[sid] == split:
                pools.setdefault(group(sid), []).append(sid)
        seen: dict[K, int] = {}
        unpaired: dict[K, int] = {}
        tasks = []
        for i, img in enumerate(images):
            if img is None:
                continue
            key = image_group(img)
            pool = pools.get(key)
            if not pool:
                unpaired[key] = unpaired.get(key, 0) + 1
                continue
            k = seen.get(key, 0)
            seen[key] = k + 1
            tasks.append(Task(id=f"{split}/{i}", sample_id=pool[k % len(pool)], affordance=img.affordance,
                              split=split, image=img, knowledge=knowledge[i] if knowledge is not None else None))
        return tasks, unpaired

    def image_problems(self, image_at: str, box_at: str | None = None) -> Callable[[FormatError, str], None]:
        """A ``LazyBoxImage``'s ``on_problem``: its problem is recorded at the list line that named the image
        (``image_at``) or, for its boxes, the box file (``box_at``, where another list names it), before the
        problem's own entry."""
        def report(exc: FormatError, kind: str) -> None:
            where = box_at if kind == "box" and box_at is not None else image_at
            self.problem(exc.problem, file=exc.file, entry=f"{where}, {exc.entry}" if exc.entry else where,
                         fix=exc.fix)
        return report

    def soft_labels(self, column: np.ndarray, *, name: str, unit: str, path: Path, where: Callable[[int], str],
                    fix: str) -> bool:
        """Whether ``column`` holds soft labels (finite, in [0, 1]); if not, the problem is recorded (the sample is
        shown without it) at ``where(i)`` of the first bad value. ``name`` / ``unit`` say what the column and its
        values are called in the format, ``fix`` what they should be."""
        nan = ~np.isfinite(column)
        if nan.any():
            self.problem(f"the {name} has NaN or infinite {unit}; the sample is shown without it", file=path,
                         entry=where(int(np.argmax(nan))))
            return False
        out = (column < 0) | (column > 1)
        if out.any():
            self.problem(f"the {name} has {int(out.sum())} {unit} outside [0, 1] (range [{column.min():g}, "
                         f"{column.max():g}]); the sample is shown without it", file=path,
                         entry=where(int(np.argmax(out))), fix=f"{fix}; fix the column (or label it again here)")
            return False
        return True

    def verify_all(self, images: Iterable[InteractionImage]) -> None:
        """Parse every sample (and box file) now; leave out the broken ones and the tasks that use them."""
        for sid in list(self._files):
            try:
                self.read_sample(sid)
            except AffvizError:
                for d in (self._files, self._split, self._class):
                    d.pop(sid, None)
        for split, tasks in self._tasks.items():
            self._tasks[split] = [t for t in tasks if t.sample_id in self._files]
        for img in images:
            if isinstance(img, LazyBoxImage):
                img.verify()   # reads the box file and the image, recording what is broken

    def target_files(self, sample_id: str, affordance: str) -> list[Path]:
        return [self._files[sample_id]]

    def writable_path(self, sample_id: str) -> Path:
        path = self._files[sample_id]
        if self.sample_id(path).startswith("../"):
            raise ReadOnlyError("the file lies outside the opened folder, where its backup would be kept", file=path,
                                fix="open a folder that holds it (e.g. "
                                    f"{os.path.commonpath([path.resolve(), self.root.resolve()])})")
        return path

    # --- Backend --------------------------------------------------------------------------------------------
    def sample_ids(self) -> list[str]:
        return list(self._files)

    def sample_split(self, sample_id: str) -> str:
        return self._split[sample_id]

    def sample_class(self, sample_id: str) -> str:
        return self._class[sample_id]

    def tasks(self, split: str | None = None) -> list[Task]:
        if split is not None:
            return list(self._tasks.get(split, []))
        return [t for s in self.splits for t in self._tasks.get(s, [])]


class PiadBackend(PairedBackend):
    format = NAME

    def __init__(self, root: Path, setting_dir: Path, *, verify: bool = False):
        super().__init__(root, setting_dir)
        self.affordances = [canonical(c) for c in COLUMNS]   # type: ignore[misc]
        self._class_images: dict[tuple[str, str], list[InteractionImage]] = {}
        point_lines: dict[str, list[str | None]] = {}        # split -> sample id per Point list line
        images: dict[str, list[InteractionImage | None]] = {}
        for split, tag in SPLITS.items():
            lines = self._read_points(split, tag)
            if lines is not None:
                point_lines[split] = lines
                images[split] = self._read_images(split, tag)
        if not point_lines:
            raise FormatError("no Point_Train.txt or Point_Test.txt", file=setting_dir)
        self.splits = list(point_lines)
        order = SEEN_CLASSES if self.setting.lower() != "unseen" else UNSEEN_CLASSES
        self.classes = ordered_classes(self._class.values(), order)
        for split in self.splits:
            self._tasks[split] = (self._test_tasks(split, images[split], point_lines[split]) if split == "test"
                                  else self._train_tasks(split, images[split]))
        if verify:
            self.verify_all(im for ims in images.values() for im in ims if im is not None)
            self.classes = ordered_classes(self._class.values(), order)

    # --- opening --------------------------------------------------------------------------------------------
    def _read_points(self, split: str, tag: str) -> list[str | None] | None:
        list_file = self.setting_dir / f"Point_{tag}.txt"
        lines = self.read_list(list_file)
        if lines is None:
            return None
        out: list[str | None] = []
        for i, line in enumerate(lines):
            path = self.resolve_entry(line, list_file=list_file, index=i)
            tokens = PurePosixPath(line.replace("\\", "/")).name.split("_")
            if path is None:
                out.append(None)
                continue
            # The reference reads the class from the name; a name without it falls back to the class folder.
            cls = tokens[-2] if len(tokens) >= 3 else path.parent.name
            out.append(self.add_sample(path, split, cls))
        return out

    def _read_images(self, split: str, tag: str) -> list[InteractionImage | None]:
        img_list, box_list = self.setting_dir / f"Img_{tag}.txt", self.setting_dir / f"Box_{tag}.txt"
        img_lines = self.read_list(img_list)
        if img_lines is None:
            self.problem(f"is missing, so the {split} split has no images and no tasks", file=img_list)
            return []
        box_lines = self.read_list(box_list)
        if box_lines is None or len(box_lines) != len(img_lines):
            what = "is missing" if box_lines is None else (f"has {len(box_lines)} lines but {img_list.name} has "
                                                           f"{len(img_lines)}, so they cannot be paired by line")
            self.problem(f"{what}; the {split} images have no boxes", file=box_list)
            box_lines = None
        out: list[InteractionImage | None] = []
        for i, line in enumerate(img_lines):
            out.append(self._image(line, i, img_list, box_lines[i] if box_lines else None, box_list, split))
        return out

    def _image(self, line: str, i: int, img_list: Path, box_line: str | None, box_list: Path,
               split: str) -> InteractionImage | None:
        tokens = PurePosixPath(line.replace("\\", "/")).name.split("_")
        aff = canonical(tokens[-2]) if len(tokens) >= 3 else None
        if aff not in self.affordances:
            self.problem(f"the image name {line!r} has no PIAD affordance at token -2 "
                         f"({tokens[-2] if len(tokens) >= 3 else 'none'!r}); the image is left out", file=img_list,
                         entry=f"line {i + 1}", fix=f"name it Img_{SPLITS[split]}_<Object>_<affordance>_<n>.jpg "
                                                    f"with an affordance of {', '.join(COLUMNS)}")
            return None
        path = self.resolve_entry(line, list_file=img_list, index=i)
        if path is None:
            return None
        box_file = self.resolve_entry(box_line, list_file=box_list, index=i) if box_line is not None else None
        obj = tokens[-3] if len(tokens) >= 4 else None
        img = LazyBoxImage(path=path, affordance=aff, object_class=obj, box_file=box_file,
                           meta={"list_file": img_list.name, "line": i + 1},
                           on_problem=self.image_problems(f"{img_list.name} line {i + 1}",
                                                          box_at=f"{box_list.name} line {i + 1}"))
        self._class_images.setdefault((split, obj or ""), []).append(img)
        return img

    def _test_tasks(self, split: str, images: list[InteractionImage | None], points: list[str | None]) -> list[Task]:
        if len(images) != len(points):
            self.problem(f"has {len(points)} lines but Img_{SPLITS[split]}.txt has {len(images)}: test pairs are "
                         f"made by line, so the {split} tasks are left out", file=self.setting_dir /
                         f"Point_{SPLITS[split]}.txt", fix="make the Img, Box and Point lists the same length")
            return []
        tasks = []
        for i, (img, sid) in enumerate(zip(images, points)):
            if img is None or sid is None:
                continue
            if img.object_class and img.object_class != self._class[sid]:
                self.problem(f"pairs a {img.object_class} image with a {self._class[sid]} point cloud",
                             file=self.setting_dir / f"Point_{SPLITS[split]}.txt", entry=f"line {i + 1}")
            tasks.append(Task(id=f"{split}/{i}", sample_id=sid, affordance=img.affordance, split=split, image=img))
        return tasks

    def _train_tasks(self, split: str, images: list[InteractionImage | None]) -> list[Task]:
        tasks, unpaired = self.pair_in_turn(split, images, group=self._class.__getitem__,
                                            image_group=lambda img: img.object_class or "")
        for cls, n in unpaired.items():
            cls = cls or "?"
            self.problem(f"{n} {cls} images have no {cls} point cloud in Point_{SPLITS[split]}.txt; they have no task",
                         file=self.setting_dir / f"Img_{SPLITS[split]}.txt")
        return tasks

    # --- reading --------------------------------------------------------------------------------------------
    def read_sample(self, sample_id: str) -> Sample:
        path = self._files[sample_id]
        try:
            size = path.stat().st_size
            if size > MAX_POINT_FILE:   # read whole below: refuse what no 2048-line point file is
                raise self.fail(f"is {size / 1e6:.0f} MB; a PIAD point file ({NUM_POINTS} lines) is well under "
                                f"{MAX_POINT_FILE / 1e6:.0f} MB, so it was not read", file=path,
                                fix="restore the point file")
            data = path.read_bytes()
        except OSError as exc:
            raise self.fail(f"cannot read the point file ({exc.strerror or exc})", file=path) from None
        values, shape_id, stored_class = self._parse(data, path)
        points = np.ascontiguousarray(values[:, :3])
        check_finite(self, points, path, lambda i: f"line {i + 1}")
        columns = np.ascontiguousarray(values[:, 3:].T)    # one score column per row: each label is contiguous
        # All 17 columns checked at once; only one that fails goes through soft_labels, which records why.
        sound = (np.isfinite(columns) & (columns >= 0) & (columns <= 1)).all(axis=1)
        labels = {aff: columns[j] for j, aff in enumerate(self.affordances)
                  if sound[j] or self.soft_labels(columns[j], name=f"{COLUMNS[j]!r} column", unit="scores",
                                                  path=path, where=lambda i: f"line {i + 1}",
                                                  fix="scores are soft labels in [0, 1]")}
        split, cls = self._split[sample_id], self._class[sample_id]
        return Sample(id=sample_id, object_class=cls, split=split, points=points, labels=labels,
                      images=list(self._class_images.get((split, cls), [])),
                      meta={"shape_id": shape_id, "stored_class": stored_class, "file": str(path)})

    def _parse(self, data: bytes, path: Path) -> tuple[np.ndarray, str, str]:
        """(values (2048, 20) float32: x y z and the scores; shape id; stored class) of a point file's bytes.

        ``parse_points`` reads every well-formed file at numpy's C speed; anything it does not vouch for goes through
        ``_parse_exact``, token by token, which names the first bad line (or returns the same values, for the rare
        spelling only Python's ``float`` accepts, such as ``1_0``)."""
        fast = parse_points(data)
        if fast is not None:
            return fast
        return self._parse_exact(data, path)

    def _parse_exact(self, data: bytes, path: Path) -> tuple[np.ndarray, str, str]:
        lines = data.splitlines()
        while lines and not lines[-1].strip():
            lines.pop()
        if len(lines) != NUM_POINTS:
            raise self.fail(f"has {len(lines)} point lines, expected {NUM_POINTS} (one per point)", file=path,
                            fix="the file is truncated or not a PIAD point file; restore it")
        values = np.empty((len(lines), _TOKENS - 2), dtype=np.float64)
        for i, line in enumerate(lines):
            tokens = line.split()
            if len(tokens) != _TOKENS:
                raise self.fail(f"has {len(tokens)} values, expected {_TOKENS} (shape id, class, x y z, "
                                f"{len(COLUMNS)} scores)", file=path, entry=f"line {i + 1}")
            try:
                values[i] = [float(t) for t in tokens[2:]]
            except ValueError:
                raise self.fail("has a value that is not a number", file=path, entry=f"line {i + 1}") from None
        first = lines[0].split()
        return values.astype(np.float32), first[0].decode("utf-8", "replace"), first[1].decode("utf-8", "replace")

    # --- writing --------------------------------------------------------------------------------------------
    def check_writable(self, sample_id: str, affordance: str) -> None:
        if affordance not in self.affordances:
            raise ReadOnlyError(f"PIAD point files have no {affordance!r} column (their {len(COLUMNS)} score columns "
                                f"are {', '.join(COLUMNS)})", file=self._files.get(sample_id, self.root),
                                fix="edit one of those affordances, or keep these labels in another format")
        self.writable_path(sample_id)

    def write_labels(self, changes: Changes, store: Store) -> None:
        for sid, by_aff in changes.items():
            path = self.writable_path(sid)
            columns = {self.affordances.index(aff): np.asarray(v, dtype=np.float32) for aff, v in by_aff.items()}
            try:
                data = path.read_bytes()
            except OSError as exc:
                raise FormatError(f"cannot read the point file ({exc.strerror or exc})", file=path) from None
            new = rewrite_columns(data, columns, file=path)
            store.replace(path, lambda f, new=new: f.write(new))  # type: ignore[misc]  # mypy#15459


def rewrite_columns(data: bytes, columns: dict[int, np.ndarray], *, file: Path) -> bytes:
    """``data`` (a point txt) with the score columns ``columns`` (index -> float32 (N,)) replaced.

    Only those tokens change: separators, trailing space, line endings and every other token stay byte-identical.
    A value whose float32 equals the old token's keeps the old token; a new one is written as ``str(np.float32)``,
    the way the release prints them.
    """
    out: list[bytes] = []
    row = 0
    n = len(next(iter(columns.values()))) if columns else 0
    for raw in data.splitlines(keepends=True):
        body = raw.rstrip(b"\r\n")
        if not body.strip():
            out.append(raw)
            continue
        spans = [m.span() for m in _TOKEN.finditer(body)]
        if len(spans) != _TOKENS or row >= n:
            raise FormatError(f"changed since it was opened: line {row + 1} does not match its {n} labels",
                              file=file, fix="re-open the dataset and save again")
        pieces, last = [], 0
        for col in sorted(columns):
            start, end = spans[_FIRST_SCORE + col]
            old, new = body[start:end], columns[col][row]
            try:
                same = np.float32(float(old)) == new
            except ValueError:
                same = False
            pieces += [body[last:start], old if same else str(new).encode("ascii")]
            last = end
        pieces.append(raw[last:])
        out.append(b"".join(pieces))
        row += 1
    if row != n:
        raise FormatError(f"changed since it was opened: it has {row} point lines, the labels have {n}", file=file,
                          fix="re-open the dataset and save again")
    return b"".join(out)


# --- reading point files fast --------------------------------------------------------------------------------------
# Bytes numpy's text reader takes for spaces where ``bytes.split`` does not (file/group/record/unit separators; NEL
# and NBSP are outside ASCII): a file holding one is read the exact way, so both ways always see the same tokens.
_READER_ONLY_SPACES = (b"\x1c", b"\x1d", b"\x1e", b"\x1f")
_SPACE = rb"[ \t\x0b\x0c]"
_WHITESPACE = b" \t\n\x0b\x0c"   # what bytes.strip strips (\r is gone by then)
_HEAD = re.compile(rb"%s*[^ \t\n\x0b\x0c]+%s+[^ \t\n\x0b\x0c]+%s+" % (_SPACE, _SPACE, _SPACE))   # shape id, class


def parse_points(data: bytes) -> tuple[np.ndarray, str, str] | None:
    """(values (2048, 20) float32: x y z and the 17 scores; shape id; class) of a PIAD point file, read at numpy's C
    speed — or None where this cannot vouch for the file, and the caller reads it token by token (which names the
    bad line, or reads the rare spelling only Python's ``float`` takes, e.g. ``1_0``).

    The values equal ``np.loadtxt(file, usecols=range(2, 22)).astype(np.float32)`` and ``float()`` of each token:
    any run of spaces / tabs, leading spaces, trailing spaces, CRLF or CR line ends, trailing blank lines, exponents.
    The release writes one shape per file, so every line starts with the same ``shape_id class`` bytes: they are cut
    from every line (one ``bytes.replace``) and the 20 numeric columns go to ``np.loadtxt``, which refuses a ragged
    row or a token that is not a number. A file whose lines start differently is left to the exact reader.
    """
    if not data.isascii() or any(c in data for c in _READER_ONLY_SPACES):
        return None
    if b"\r" in data:                       # CRLF or CR line ends, split as bytes.splitlines splits them
        data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    end = len(data)
    while end and data[end - 1] in _WHITESPACE:   # trailing blank lines (and the last line's trailing spaces)
        end -= 1
    if data.count(b"\n", 0, end) != NUM_POINTS - 1:
        return None
    head = _HEAD.match(data)
    if head is None:
        return None
    prefix = head.group()
    numbers = data.replace(b"\n" + prefix, b"\n")
    if len(data) - len(numbers) != (NUM_POINTS - 1) * len(prefix):   # a line that starts otherwise
        return None
    numbers = numbers[len(prefix):]
    try:   # skips blank lines, so a blank line in the middle shows as a missing row
        values = np.loadtxt(io.BytesIO(numbers), dtype=np.float32, comments=None, ndmin=2)
    except ValueError:
        return None
    if values.shape != (NUM_POINTS, _TOKENS - 2):
        return None
    shape_id, cls = prefix.split()
    return values, shape_id.decode("ascii"), cls.decode("ascii")


# --- helpers shared with PIADv2 ------------------------------------------------------------------------------------
def _listdir(folder: Path) -> set[str]:
    try:
        return set(os.listdir(folder))   # exact names, even on a case-insensitive file system
    except OSError:
        return set()


def _setting_name(setting: str, settings: tuple[str, ...], root: Path) -> str:
    for s in settings:
        if str(setting).lower() == s.lower():
            return s
    raise AffvizError(f"unknown setting {setting!r}", file=root, fix=f"use setting= one of {', '.join(settings)}")


def has_lists(folder: Path, point_lists: tuple[str, ...]) -> bool:
    """Whether ``folder`` holds one of the list files ``point_lists`` (by exact name)."""
    names = _listdir(folder)
    return any(name in names for name in point_lists)


def find_setting_dir(root: Path, settings: tuple[str, ...], point_lists: tuple[str, ...]) -> Path | None:
    """The folder holding the list files: ``root/Data/<setting>``, ``root/<setting>`` (root is ``Data/``), or
    ``root`` itself; with no ``settings`` only ``root`` is tried."""
    candidates = [root / "Data" / s for s in settings] + [root / s for s in settings] + ([] if settings else [root])
    for candidate in candidates:
        if has_lists(candidate, point_lists):
            return candidate
    return None


def detect_lists(root: Path, settings: tuple[str, ...], point_lists: tuple[str, ...]) -> bool:
    """A format's ``detect``: some setting folder under ``root``, or ``root`` itself, holds its point lists."""
    return find_setting_dir(root, settings, point_lists) is not None or has_lists(root, point_lists)


def open_setting_dir(root: Path, setting: str, settings: tuple[str, ...], point_lists: tuple[str, ...], *,
                     lists: str, other_setting: str = "") -> Path:
    """The folder of list files a format's ``open`` reads: setting ``setting``'s (any case), else ``root`` itself.

    Raises AffvizError for a setting the format has not, FormatError where no folder holds the lists: its fix names
    the settings that are there (after ``other_setting``), else the folders to open. ``lists`` names the lists.
    """
    name = _setting_name(setting, settings, root)
    setting_dir = find_setting_dir(root, (name,), point_lists) or find_setting_dir(root, (), point_lists)
    if setting_dir is None:
        found = [s for s in settings if find_setting_dir(root, (s,), point_lists)]
        folders = [f"Data/{s}" for s in settings]
        raise FormatError(f"no Data/{name} folder with {lists} lists", file=root,
                          fix=f"{other_setting}choose setting= one of {found}" if found else
                          f"open the folder holding {', '.join(folders[:-1])} or {folders[-1]}")
    return setting_dir


class PathResolver:
    """Finds the file a list entry names. The reference opens entries relative to its working folder (the parent of
    ``Data/``); copies of the data are often opened elsewhere or with ``Data/`` renamed, so each entry is tried
    relative to the opened folder, the list file's folder, the folder above ``Data/``, and with a leading
    ``Data/`` or ``Data/<setting>/`` replaced by the folder it stands for. The strategy that last worked goes first.
    """

    def __init__(self, root: Path, list_dir: Path):
        self.root, self.list_dir = root, list_dir
        self._order = list(range(5))
        # Candidates are joined as strings and only the one found becomes a Path: the lists of the full releases
        # name tens of thousands of files, and pathlib's parsing was most of the time to open them.
        self._bases = [str(root), str(list_dir), str(list_dir.parent.parent), str(list_dir.parent), str(list_dir)]
        self._listed: dict[str, frozenset[str]] = {}   # folder -> the names of the files in it, read once

    def listed(self, path: str) -> bool:
        """Whether the folder of ``path`` holds a file of that exact name: one ``scandir`` per folder instead of a
        ``stat`` per entry (the release keeps thousands of files in each of a few hundred folders)."""
        folder, name = os.path.split(path)
        names = self._listed.get(folder)
        if names is None:
            try:
                with os.scandir(folder or ".") as it:
                    names = frozenset(e.name for e in it if e.is_file())
            except OSError:
                names = frozenset()
            self._listed[folder] = names
        return name in names

    def _is_file(self, path: str) -> bool:
        # A name the listing lacks is stat'ed too: a case-insensitive file system finds it under another spelling.
        return self.listed(path) or os.path.isfile(path)

    def _candidate(self, strategy: int, parts: list[str]) -> str | None:
        if strategy <= 2:
            return os.path.join(self._bases[strategy], *parts)
        if strategy == 3 and len(parts) > 1 and parts[0] == "Data":
            return os.path.join(self._bases[3], *parts[1:])
        if strategy == 4 and len(parts) > 2 and parts[0] == "Data":
            return os.path.join(self._bases[4], *parts[2:])
        return None

    def resolve(self, entry: str) -> Path | None:
        rel = entry.replace("\\", "/")
        if rel.startswith("/"):
            return Path(rel) if self._is_file(rel) else None
        parts = [part for part in rel.split("/") if part and part != "."]   # as PurePosixPath reads it
        if not parts:
            return None
        for k, strategy in enumerate(self._order):
            path = self._candidate(strategy, parts)
            if path is not None and self._is_file(path):
                if k:
                    self._order.insert(0, self._order.pop(k))
                return Path(path)
        return None


def check_finite(backend: PairedBackend, points: np.ndarray, path: Path, where: Callable[[int], str]) -> None:
    """Raise (and record) a FormatError naming (``where(i)``) the first point with a NaN or infinite coordinate."""
    if np.isfinite(points).all():   # nearly always: one reduction, no per-point pass
        return
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise backend.fail(f"{int(bad.sum())} of {len(points)} points have NaN or infinite coordinates; the sample "
                           "cannot be shown", file=path, entry=where(int(np.argmax(bad))),
                           fix="fix or remove those points")


def ordered_classes(found: Iterable[str], order: Iterable[str]) -> list[str]:
    """The reference's class order for the classes present, then any others in order of appearance."""
    present = dict.fromkeys(found)
    known = [c for c in order if c in present]
    return known + [c for c in present if c not in known]


def read_labelme_boxes(path: Path) -> tuple[Box | None, Box | None]:
    """(subject box, object box) of a LabelMe json: its shapes labelled ``subject`` / ``object`` (the last of each
    wins, as in the reference), each (x1, y1, x2, y2) sorted from its corner points. Raises FormatError."""
    try:
        data = json.loads(Path(path).read_bytes())
    except OSError as exc:
        raise FormatError(f"cannot read the box file ({exc.strerror or exc})", file=path) from None
    except ValueError as exc:
        raise FormatError(f"is not valid JSON ({exc})", file=path, fix="restore the LabelMe file") from None
    except RecursionError:
        raise FormatError("is not a LabelMe file: its JSON is nested too deeply to read", file=path,
                          fix="restore the LabelMe file") from None
    shapes = data.get("shapes") if isinstance(data, dict) else None
    if not isinstance(shapes, list):
        raise FormatError("has no 'shapes' list; not a LabelMe file", file=path)
    boxes: dict[str, Box] = {}
    for i, shape in enumerate(shapes):
        label = shape.get("label") if isinstance(shape, dict) else None
        if label not in ("subject", "object"):
            continue
        try:
            pts = np.asarray(shape.get("points"), dtype=np.float64).reshape(-1, 2)
        except (TypeError, ValueError):
            raise FormatError("has a box whose points are not [x, y] pairs", file=path, entry=f"shape {i}") from None
        if len(pts) < 2 or not np.isfinite(pts).all():
            raise FormatError("has a box without two finite corners", file=path, entry=f"shape {i}")
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        boxes[label] = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    return boxes.get("subject"), boxes.get("object")


class LazyBoxImage(InteractionImage):
    """An interaction image whose boxes are read from ``box_file`` (or given, ``boxes=``) on first access: opening
    never parses the thousands of LabelMe files (each embeds its image as base64). Assigning a box sets it.

    Problems go to ``on_problem(error, kind)`` (``kind`` "box" or "image"), each once: a broken box file (the image
    then has no boxes), a box without area or reaching outside the image (kept as stored: the reference models get
    what the dataset says), and — from :meth:`verify`, which ``affviz info`` and ``verify=True`` call — an image
    file that is not an image, too large, or truncated.
    """

    def __init__(self, *, on_problem: Callable[[FormatError, str], object] | None = None,
                 boxes: tuple[Box | None, Box | None] | None = None, **fields):
        super().__init__(**fields)
        self._on_problem = on_problem
        self._given = boxes
        self._boxes: tuple[Box | None, Box | None] | None = None
        self._verified = False

    def _report(self, exc: FormatError, kind: str) -> None:
        if self._on_problem is not None:
            self._on_problem(exc, kind)

    def _load(self) -> tuple[Box | None, Box | None]:
        if self._boxes is None:
            boxes: tuple[Box | None, Box | None] = self._given or (None, None)
            if self._given is None and self.box_file is not None:
                try:
                    boxes = read_labelme_boxes(self.box_file)
                except FormatError as exc:
                    self._report(FormatError(f"{exc.problem}; the image is shown without boxes", file=exc.file,
                                             entry=exc.entry, fix=exc.fix), "box")
            self._boxes = boxes
            if boxes != (None, None):
                self._check_boxes(boxes)
        return self._boxes

    def _check_boxes(self, boxes: tuple[Box | None, Box | None]) -> None:
        size = image_size(self.path)
        where = self.box_file or self.path
        for name, box in zip(("subject", "object"), boxes):
            if box is None:
                continue
            why = box_problem(box, size)
            if why:
                self._report(FormatError(f"the {name} box {_fmt_box(box)} {why}; it is kept as stored", file=where,
                                         fix="correct the box (x1, y1, x2, y2 in the image's pixels)"), "box")

    def verify(self) -> None:
        """Read the boxes and check the image file in full (decodes it); problems are reported, once."""
        self._load()
        if not self._verified:
            self._verified = True
            try:
                check_image(self.path)
            except FormatError as exc:
                self._report(exc, "image")

    def _set(self, index: int, value: Box | None) -> None:
        if "_boxes" not in self.__dict__:      # the dataclass __init__ assigning its defaults
            return
        boxes = list(self._load())
        boxes[index] = value
        self._boxes = (boxes[0], boxes[1])

    subject_box = property(lambda self: self._load()[0], lambda self, v: self._set(0, v))
    object_box = property(lambda self: self._load()[1], lambda self, v: self._set(1, v))


# --- image files ----------------------------------------------------------------------------------------------------
BOX_TOLERANCE = 1.0   # pixels a box may reach past the image's edge (annotation tools snap to the border)


def _fmt_box(box: Box) -> str:
    return "(" + ", ".join(f"{v:g}" for v in box) + ")"


def box_problem(box: Box, size: tuple[int, int] | None) -> str | None:
    """Why a box (x1, y1, x2, y2, corners sorted) is suspect: no area, or outside an image of ``size`` (w, h)."""
    x1, y1, x2, y2 = box
    if not x2 > x1 or not y2 > y1:
        return "has no area"
    if size is not None:
        w, h = size
        t = BOX_TOLERANCE
        if x2 <= 0 or y2 <= 0 or x1 >= w or y1 >= h:
            return f"lies outside the {w} x {h} image"
        if x1 < -t or y1 < -t or x2 > w + t or y2 > h + t:
            return f"reaches outside the {w} x {h} image"
    return None


