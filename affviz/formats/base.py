"""What a format module provides: a ``Backend`` that reads one dataset folder and writes edited labels back.

A format module defines ``NAME``, ``detect(root) -> bool`` and ``open(root, **options) -> Backend``. The generic
``Dataset`` (dataset.py) adds everything else: validation, the journal, pending edits, history and reverts.
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import numpy as np

from affviz.core.errors import Problem, ReadOnlyError, WriteError
from affviz.core.sample import Sample, Task
from affviz.store import Store

Changes = dict[str, dict[str, np.ndarray]]  # sample_id -> canonical affordance -> float32 (N,)


def up_axis(value: object, default: str = "+z") -> str:
    """An up axis as a dataset may write it ("z", "+Y", " -x") → "+z" / "+y" / "-x"; ``default`` when unreadable."""
    up = str(value).strip().lower() if value is not None else ""
    up = up if up[:1] in "+-" else f"+{up}"
    return up if up in ("+x", "-x", "+y", "-y", "+z", "-z") else default


def front_axis(value: object, up: str) -> str:
    """The way a dataset's objects face, written like an up axis ("x", "-Y") → "+x" / "-y"; "" (the viewer's
    usual front for ``up``) when unreadable or along the up axis (a front must be level)."""
    front = up_axis(value, "")
    return front if front and front[1] != up[1:2] else ""


class Backend:
    """Reads one dataset folder in one format. Subclasses fill the attributes and implement the methods."""

    format: str = ""
    root: Path
    up: str = "+z"              # the axis that points up in the stored points: "+x" ... "-z"
    front: str = ""             # the way the objects face ("+x" ... "-z"); "": the viewer's usual (-y for z-up)
    view_turn: float = 0.0      # degrees the default view turns about up from the front towards the side
    affordances: list[str]      # canonical names, in the format's own order
    classes: list[str]
    splits: list[str]
    problems: list[Problem]

    def sample_ids(self) -> list[str]:
        """Every sample id, in a stable order (the format's own order where it has one)."""
        raise NotImplementedError

    def read_sample(self, sample_id: str) -> Sample:
        """The sample as the files hold it (no journal edits applied)."""
        raise NotImplementedError

    def sample_split(self, sample_id: str) -> str:
        """Cheap split lookup (no geometry loaded)."""
        return self.read_sample(sample_id).split

    def sample_class(self, sample_id: str) -> str:
        return self.read_sample(sample_id).object_class

    def tasks(self, split: str | None = None) -> list[Task]:
        raise NotImplementedError

    def check_writable(self, sample_id: str, affordance: str) -> None:
        """Raise (ReadOnlyError, LabelError) if labels of this (sample, affordance) cannot be written back."""

    def target_files(self, sample_id: str, affordance: str) -> list[Path]:
        """The files a save of this channel rewrites (checked before the edit is journaled: no links, none outside
        the dataset folder)."""
        return []

    def widening(self, sample_id: str, affordance: str, values: np.ndarray) -> str | None:
        """Why the stored array's dtype must widen to hold ``values`` (said in the edit's note), or None."""
        return None

    def write_labels(self, changes: Changes, store: Store) -> None:
        """Rewrite the files holding these labels through ``store.replace`` and update the in-memory copy."""
        raise ReadOnlyError(f"the {self.format} format is read-only", file=self.root)


def narrowing(stored: object, values: np.ndarray) -> str | None:
    """Why ``values`` do not survive being stored in the dtype of ``stored`` (an int or bool mask cannot hold soft
    scores: uint8 turns 0.6 into 0), or None when they do. Writers then store float32 instead."""
    if not isinstance(stored, np.ndarray) or stored.dtype.kind == "f":
        return None
    if stored.dtype.kind in "iub" and np.array_equal(values.astype(stored.dtype).astype(np.float32), values):
        return None
    return f"stored as {stored.dtype}, which cannot hold soft scores: widened to float32"


def read_text_lines(path: Path) -> list[str]:
    """Lines of a text list file without their line endings, skipping blank lines; tolerant of a UTF-8 BOM."""
    text = Path(path).read_text(encoding="utf-8-sig")
    return [line.strip() for line in text.splitlines() if line.strip()]


MIN_POINTS = 2   # fewer points cannot be normalised (no radius), evaluated (no AUC) or framed by the camera


def finite_points(points: np.ndarray, *, file: Path | str, entry: object, problems: list[Problem]) -> bool:
    """Record a problem and return False if the points are not (N, 3) finite numbers, N >= ``MIN_POINTS``."""
    if points.ndim != 2 or points.shape[1] < 3:
        problems.append(Problem(f"points have shape {points.shape}, expected (N, 3)", file=file, entry=entry))
        return False
    if points.shape[0] < MIN_POINTS:   # nothing to show, no radius to normalise by, no AUC
        n = points.shape[0]
        problems.append(Problem(f"the point cloud has {n} point{'' if n == 1 else 's'}; a sample needs at least "
                                f"{MIN_POINTS}, so it is left out", file=file, entry=entry,
                                fix="store the object's points (2048 in the official datasets)"))
        return False
    bad = ~np.isfinite(points[:, :3]).all(axis=1)
    if bad.any():
        problems.append(Problem(f"{int(bad.sum())} of {len(points)} points have NaN or infinite coordinates "
                                f"(first at point {int(np.argmax(bad))})", file=file, entry=entry,
                                fix="fix or remove those points; the sample is left out"))
        return False
    return True


def replace_creating_folder(store: Store, path: Path, write: Callable[[BinaryIO], object]) -> None:
    """``store.replace(path, write)``, first creating ``path``'s folder when the save writes a file's first copy;
    ReadOnlyError / WriteError naming the folder when it cannot be made."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except PermissionError as exc:
        raise ReadOnlyError(f"cannot create the folder: {exc.strerror}", file=path.parent,
                            fix="make the dataset folder writable") from exc
    except OSError as exc:
        raise WriteError(f"cannot create the folder: {exc.strerror}", file=path.parent) from exc
    store.replace(path, write)
