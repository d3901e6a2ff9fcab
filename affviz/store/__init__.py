"""Everything that writes: the journal, atomic replacement, backups of originals and the write lock.

A dataset's bookkeeping lives in ``<dataset>/.affviz/``: ``journal.sqlite`` (every edit), ``originals/`` (the first
version of every file affviz rewrote, at the same relative path) and ``lock``.
"""
from __future__ import annotations

import collections
import contextlib
import fcntl
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

from affviz.core.errors import ReadOnlyError
from affviz.store.atomic import _write_error, backup_once, remove_stale_temps, remove_stale_temps_below, replace_file
from affviz.store.journal import DROPPED, PENDING, WRITTEN, CorruptJournalError, Draft, Edit, Journal
from affviz.store.writeback import WRITE_BACK_DELAY_S, WriteBack

__all__ = ["Store", "Journal", "Edit", "Draft", "PENDING", "WRITTEN", "DROPPED", "CorruptJournalError",
           "replace_file", "WriteBack", "WRITE_BACK_DELAY_S"]

META_DIR = ".affviz"


class Store:
    """The write side of one dataset folder. Creates ``.affviz/`` only when something is first written.

    Several processes may share one dataset: the journal is the one place they meet (SQLite serialises its writes),
    and ``write_lock`` lets one of them at a time rewrite the dataset's files."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.meta = self.root / META_DIR
        self._journal: Journal | None = None
        self.journal_error: CorruptJournalError | None = None   # a damaged journal: the dataset is read-only
        self.replaced: collections.Counter[Path] = collections.Counter()   # dataset files rewritten by this object
        self._open_existing()
        if self._journal is not None and not self._journal.read_only:
            self._remove_stale_temps()

    def _open_existing(self) -> None:
        try:
            self._journal = Journal.existing(self.meta) if self.meta.is_dir() else None
        except CorruptJournalError as exc:
            self._journal, self.journal_error = None, exc

    def _remove_stale_temps(self) -> None:
        """Temp files of a killed writer: removed when no writer is at work (the write lock is free right now)."""
        try:
            f = open(self.meta / "lock", "a+b")
        except OSError:
            return
        with f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                return   # another process is writing: its temp files are live
            try:
                remove_stale_temps_below(self.root)
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    @property
    def journal(self) -> Journal | None:
        """The journal if one exists (opening a dataset never creates it; one another process creates later is
        picked up)."""
        if self._journal is None and self.journal_error is None and (self.meta / Journal.FILE).exists():
            self._open_existing()
        return self._journal

    def ensure_journal(self) -> Journal:
        if self.journal_error is not None:
            err = self.journal_error
            raise ReadOnlyError(err.problem, file=err.file, fix=err.fix)
        journal = self.journal
        if journal is not None and journal.read_only:
            raise ReadOnlyError("read-only: the dataset folder cannot be written", file=self.meta,
                                fix="make it writable, or copy the dataset to a writable place")
        if self._journal is None:
            try:
                self.meta.mkdir(exist_ok=True)
            except OSError as exc:
                raise _write_error(exc, self.meta, "create the edit journal folder") from exc
            if not os.access(self.meta, os.W_OK):
                raise ReadOnlyError("the dataset folder is read-only", file=self.meta,
                                    fix="make it writable, or copy the dataset to a writable place")
            self._journal = Journal(self.meta / Journal.FILE)
        return self._journal

    def move_journal_aside(self) -> Path | None:
        """Rename a (damaged) journal to ``journal.damaged-<time>.sqlite`` beside it — nothing is deleted — so the
        next save starts a new one. Returns the new name (None when there was no journal)."""
        path = self.meta / Journal.FILE
        if not path.exists():
            return None
        if self._journal is not None:
            self._journal.close()
        stamp = time.strftime("%Y%m%d-%H%M%S")
        target = self.meta / f"journal.damaged-{stamp}.sqlite"
        try:
            for suffix in ("", "-wal", "-shm"):
                if Path(f"{path}{suffix}").exists():
                    os.replace(f"{path}{suffix}", f"{target}{suffix}")
        except OSError as exc:
            raise _write_error(exc, path, "move the journal aside") from exc
        self._journal, self.journal_error = None, None
        return target

    @contextlib.contextmanager
    def read_lock(self) -> Iterator[None]:
        """Shared across processes: no writer is half-way through rewriting files while it is held. A no-op where
        nothing was ever written (no lock file) or the folder is read-only."""
        try:
            f = open(self.meta / "lock", "rb")
        except OSError:
            yield
            return
        with f:
            fcntl.flock(f, fcntl.LOCK_SH)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def check_target(self, path: Path) -> None:
        """Raise ReadOnlyError if ``path`` may not be replaced: a symbolic link (replacing it would cut the link and
        leave its target stale), or a file that lies outside the dataset folder through a linked folder."""
        path = Path(path)
        if path.is_symlink():
            raise ReadOnlyError(f"it is a symbolic link (to {os.readlink(path)}); affviz replaces files atomically, "
                                "which would cut the link", file=path,
                                fix="replace the link by a copy of the file (cp --remove-destination TARGET LINK) "
                                    "to edit it in this dataset")
        if not path.resolve().is_relative_to(self.root.resolve()):
            raise ReadOnlyError("it lies outside the dataset folder (through a linked folder); affviz writes only "
                                "inside it", file=path, fix="copy the folder into the dataset to edit it here")

    @contextlib.contextmanager
    def write_lock(self) -> Iterator[None]:
        """Exclusive across processes: only one writer rewrites this dataset's files at a time."""
        self.ensure_journal()
        with open(self.meta / "lock", "a+b") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def replace(self, path: Path, write: Callable[[BinaryIO], object]) -> None:
        """Atomically replace a dataset file, keeping a one-time backup of its original. Call under ``write_lock``."""
        path = Path(path)
        self.check_target(path)
        remove_stale_temps(path.parent)
        rel = path.resolve().relative_to(self.root.resolve())
        backup_once(path, self.meta / "originals" / rel)
        replace_file(path, write)
        self.replaced[path] += 1

    def close(self) -> None:
        if self._journal is not None:
            self._journal.close()
            self._journal = None
