"""The exceptions affviz raises. Every message says what is wrong, where (file and entry) and what to do."""
from __future__ import annotations

import os


class AffvizError(Exception):
    """Base class of every error affviz raises on purpose.

    Attributes: ``file`` (the file at fault, or None), ``entry`` (which entry in it: list index, key, line number),
    ``problem`` (what is wrong) and ``fix`` (what the user can do).
    """

    def __init__(self, problem: str, *, file: str | os.PathLike | None = None, entry: object = None,
                 fix: str | None = None):
        self.problem = problem
        self.file = str(file) if file is not None else None
        self.entry = entry
        self.fix = fix
        where = self.file or ""
        if entry is not None:
            where = f"{where} entry {entry}" if where else f"entry {entry}"
        msg = f"{where}: {problem}" if where else problem
        if fix:
            msg = f"{msg} — {fix}"
        super().__init__(msg)


class FormatError(AffvizError):
    """A dataset file cannot be read: corrupt, truncated, or not in the layout its format requires."""


class UnknownFormatError(AffvizError):
    """No known dataset format matches the folder (or the ``format=`` name is unknown)."""


class LabelError(AffvizError):
    """Label values handed to ``save_labels`` are unusable: wrong length, NaN, outside [0, 1]."""


class UnknownAffordanceError(AffvizError):
    """An affordance name that is neither canonical nor one of the format's own spellings."""


class UnknownSampleError(AffvizError, KeyError):
    """No sample with that id or index."""

    __str__ = Exception.__str__


class ReadOnlyError(AffvizError):
    """The dataset, or this part of it, cannot be written (read-only folder or a derived, read-only view)."""


class ConflictError(AffvizError):
    """The labels changed since the caller read them (another tab or process saved first); nothing was written."""


class WriteError(AffvizError):
    """Writing a dataset file or the journal failed (disk full, I/O error). Nothing was written half-way."""


class Problem:
    """Something wrong found while opening a dataset that did not stop it from opening (shown by ``affviz info``)."""

    __slots__ = ("file", "entry", "message", "fix")

    def __init__(self, message: str, *, file: str | os.PathLike | None = None, entry: object = None,
                 fix: str | None = None):
        self.file = str(file) if file is not None else None
        self.entry = entry
        self.message = message
        self.fix = fix

    def __str__(self) -> str:
        return str(AffvizError(self.message, file=self.file, entry=self.entry, fix=self.fix))

    __repr__ = __str__

    def as_dict(self) -> dict:
        return {"file": self.file, "entry": self.entry, "message": self.message, "fix": self.fix}
