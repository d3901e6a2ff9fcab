"""The instruction layer of the 2D formats (UMD, IIT-AFF): ``instructions.csv`` at the dataset root.

The VL variants of UMD and IIT-AFF that IAG-Net 2D evaluates on are not public, so affviz reads its own layout
(docs/formats.md §8): a CSV with the header ``image,instruction,affordance,split``, one row per instruction.
``image`` is the sample id (the image's path relative to the root without its suffix, e.g.
``tools/knife_01/knife_01_00000001``); ``affordance`` is the dataset's own name (``wrap-grasp``, ``w-grasp``) and
is mapped to the canonical one; ``split`` may be left out or empty, and the image then gets :func:`hashed_split`.

A row naming a missing image or an unknown affordance, or without an instruction, is a :class:`Problem` naming
``instructions.csv``, its line number and the value; the row is skipped and nothing is written.
"""
from __future__ import annotations

import csv
import hashlib
from collections.abc import Callable, Collection, Iterable
from pathlib import Path
from typing import NamedTuple

from affviz.core.affordances import canonical
from affviz.core.errors import Problem

FILENAME = "instructions.csv"
SPLITS = ("train", "val", "test")
COLUMNS = ("image", "instruction", "affordance", "split")
_REQUIRED = ("image", "instruction", "affordance")


class Instruction(NamedTuple):
    """One row of ``instructions.csv``: canonical affordance, the instruction, its split, its line number (1 is
    the header)."""

    affordance: str
    instruction: str
    split: str
    line: int


def hashed_split(sample_id: str, seed: int = 0) -> str:
    """The split of an image without a given one: 80 % train, 10 % val, 10 % test (the paper's random 80/10/10),
    from a hash of the id — the same in every run and process (not ``hash()``, which Python salts)."""
    digest = hashlib.sha256(f"{seed}:{sample_id}".encode()).digest()
    fraction = int.from_bytes(digest[:8], "little") / 2**64
    return "train" if fraction < 0.8 else "val" if fraction < 0.9 else "test"


def instructions_path(root: str | Path) -> Path:
    return Path(root) / FILENAME


def read_instructions(root: str | Path, sample_ids: Collection[str], problems: list[Problem], *,
                      affordances: Iterable[str] | None = None, left_out: Collection[str] = (),
                      to_canonical: Callable[[str], str | None] = canonical) -> dict[str, list[Instruction]]:
    """The instructions of each sample id, in file order: ``{sample_id: [Instruction, ...]}``.

    ``sample_ids``: the images the dataset has (a row naming another is skipped with a problem). ``affordances``:
    the canonical names the dataset labels (None: any name ``to_canonical`` knows). ``left_out``: images the format
    found but left out (their own problem says why), so a row naming one says so. Returns ``{}`` when the file
    does not exist (a dataset opens without instructions); an unreadable file is one problem, and ``{}``.
    """
    path = instructions_path(root)
    if not path.is_file():
        return {}
    known = set(affordances) if affordances is not None else None
    ids = set(sample_ids)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        problems.append(Problem(f"cannot read the instructions ({exc})", file=path,
                                fix="save it as UTF-8 CSV with the header image,instruction,affordance,split"))
        return {}
    reader = csv.reader(text.splitlines())
    header = [h.strip().lower() for h in next(reader, [])]
    missing = [c for c in _REQUIRED if c not in header]
    if missing:
        problems.append(Problem(f"the header lacks the column{'s' if len(missing) > 1 else ''} "
                                f"{', '.join(missing)}", file=path, entry="line 1",
                                fix="the first line must be: image,instruction,affordance,split"))
        return {}
    col = {name: header.index(name) for name in COLUMNS if name in header}
    out: dict[str, list[Instruction]] = {}
    for line, row in enumerate(reader, start=2):
        if not any(cell.strip() for cell in row):
            continue
        cells = {name: (row[i].strip() if i < len(row) else "") for name, i in col.items()}
        image, text_, name = cells["image"], cells["instruction"], cells["affordance"]
        entry = f"line {line}"
        if image in left_out:
            problems.append(Problem(f"names the image {image!r}, which is left out (its own problem says why); the "
                                    "row is skipped", file=path, entry=entry))
            continue
        if image not in ids:
            problems.append(Problem(f"names the image {image!r}, which the dataset does not have; the row is "
                                    "skipped", file=path, entry=entry,
                                    fix="use the image's path relative to the dataset folder without its suffix"))
            continue
        aff = to_canonical(name) if name else None
        if aff is None or (known is not None and aff not in known):
            problems.append(Problem(f"names the affordance {name!r}, which this dataset does not label; the row "
                                    "is skipped", file=path, entry=entry,
                                    fix=f"use one of {', '.join(sorted(known))}" if known else None))
            continue
        if not text_:
            problems.append(Problem("has no instruction; the row is skipped", file=path, entry=entry))
            continue
        split = cells.get("split", "").lower()
        if split and split not in SPLITS:
            problems.append(Problem(f"names the split {cells['split']!r}; the row is skipped", file=path,
                                    entry=entry, fix=f"use one of {', '.join(SPLITS)}, or leave it empty"))
            continue
        out.setdefault(image, []).append(Instruction(aff, text_, split, line))
    # An image has one split: the first its rows give, else the hashed one; rows without a split take it.
    for image, rows in out.items():
        given = next((r.split for r in rows if r.split), "") or hashed_split(image)
        out[image] = [r._replace(split=r.split or given) for r in rows]
    return out


def image_split(rows: list[Instruction] | None, sample_id: str) -> str:
    """An image's split: the first split its rows give, else :func:`hashed_split`."""
    return rows[0].split if rows else hashed_split(sample_id)
