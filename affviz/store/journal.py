"""The edit journal: an append-only SQLite (WAL) log of every label edit, written before any dataset file.

Each row keeps the whole channel before and after the edit, so any edit can be reverted and a dataset file that
was never rewritten (crash, full disk) can be brought up to date from the journal.

The ``drafts`` table holds the viewer's *unsaved* work: per (session key, sample, affordance) the current values of
a channel being edited, replaced on every editing operation with the same durability as an edit (WAL,
``synchronous=FULL``) and deleted when the channel is saved or discarded, so a crash loses no acknowledged stroke.
"""
from __future__ import annotations

import shutil
import sqlite3
import tempfile
import threading
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from affviz.core.errors import ConflictError, FormatError, WriteError
from affviz.store.atomic import _write_error

PENDING = "pending"   # journaled, not yet in the dataset file
WRITTEN = "written"   # in the dataset file
DROPPED = "dropped"   # set aside by the user (``affviz journal --drop-pending``): never written, kept in the journal


class CorruptJournalError(FormatError):
    """``journal.sqlite`` is not a readable SQLite database (or is damaged inside)."""

    def __init__(self, path: Path, exc: Exception):
        super().__init__(f"the edit journal is damaged ({exc}); the dataset is opened read-only", file=path,
                         fix=f"`affviz journal {Path(path).parent.parent} --move-aside` keeps it as "
                             "journal.damaged-<time>.sqlite and starts a new one")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS edits (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    time REAL NOT NULL,
    author TEXT,
    note TEXT,
    tool TEXT,
    sample_id TEXT NOT NULL,
    affordance TEXT NOT NULL,
    num_points INTEGER NOT NULL,
    before BLOB,
    after BLOB NOT NULL,
    status TEXT NOT NULL,
    reverts INTEGER
);
CREATE INDEX IF NOT EXISTS edits_sample ON edits (sample_id, affordance);
CREATE INDEX IF NOT EXISTS edits_status ON edits (status);
CREATE TABLE IF NOT EXISTS drafts (
    session TEXT NOT NULL,
    sample_id TEXT NOT NULL,
    affordance TEXT NOT NULL,
    time REAL NOT NULL,
    author TEXT,
    tool TEXT,
    base_version INTEGER NOT NULL,
    operations INTEGER NOT NULL,
    num_points INTEGER NOT NULL,
    vals BLOB NOT NULL,
    PRIMARY KEY (session, sample_id, affordance)
);
"""


@dataclass(frozen=True)
class Edit:
    """One journaled label edit (values are fetched with ``Journal.values``).

    ``id`` numbers every edit of the dataset (any channel); ``version`` numbers the edits of its own channel
    (sample, affordance): 1 for the first, 2 for the next ... (0 is the channel as first opened). It is filled by
    ``Journal.channel_edits`` / ``Journal.version_of`` and None where not asked for."""

    id: int
    time: float
    author: str | None
    note: str | None
    tool: str | None
    sample_id: str
    affordance: str
    num_points: int
    status: str
    reverts: int | None
    version: int | None = None

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class Draft:
    """Unsaved values of one channel in one viewer session (values are fetched with ``Journal.draft_values``).

    ``base_version`` is the channel's version (``Journal.latest_id``) when the editing began: a save of the draft
    passes it as ``expected_version``. ``operations`` is how many editing operations it holds."""

    session: str
    sample_id: str
    affordance: str
    time: float
    author: str | None
    tool: str | None
    base_version: int
    operations: int
    num_points: int

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


_DRAFT_COLUMNS = "session, sample_id, affordance, time, author, tool, base_version, operations, num_points"


def _pack(values: np.ndarray | None) -> bytes | None:
    if values is None:
        return None
    return zlib.compress(np.ascontiguousarray(values, dtype="<f4").tobytes(), 1)


def _unpack(blob: bytes | None) -> np.ndarray | None:
    if blob is None:
        return None
    return _unpack_after(blob)


def _unpack_after(blob: bytes) -> np.ndarray:
    """The ``after`` column (NOT NULL: every edit has values after it)."""
    return np.frombuffer(zlib.decompress(blob), dtype="<f4").copy()


_COLUMNS = "id, time, author, note, tool, sample_id, affordance, num_points, status, reverts"
# One row of _COLUMNS, in the order of Edit's fields.
_EditRow = tuple[int, float, "str | None", "str | None", "str | None", str, str, int, str, "int | None"]


class Journal:
    """The journal of one dataset, at ``<dataset>/.affviz/journal.sqlite``. Thread-safe."""

    FILE = "journal.sqlite"

    def __init__(self, path: Path, *, read_only: bool = False):
        self.path = Path(path)
        self.read_only = read_only
        self._lock = threading.Lock()
        self._copy: Path | None = None
        if read_only:
            self._db = self._open_read_only()
            return
        try:
            self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=30)
            _while_locked(lambda: self._db.execute("PRAGMA journal_mode=WAL"))
        except sqlite3.DatabaseError as exc:
            if _damaged(exc):
                raise CorruptJournalError(self.path, exc) from None
            raise WriteError(f"cannot open the edit journal: {exc}", file=self.path,
                             fix="check that the dataset folder is writable and the disk not full") from exc
        try:
            self._db.execute("PRAGMA synchronous=FULL")  # a commit is on disk before append() returns
            _while_locked(lambda: self._db.executescript(_SCHEMA))
            self._db.execute("SELECT COUNT(*) FROM edits").fetchone()
        except sqlite3.DatabaseError as exc:
            self._db.close()
            if _damaged(exc):
                raise CorruptJournalError(self.path, exc) from None
            raise WriteError(f"cannot open the edit journal: {exc}", file=self.path,
                             fix="check that the dataset folder is writable and the disk not full") from exc

    def _open_read_only(self) -> sqlite3.Connection:
        """A read-only folder: SQLite cannot make the WAL's ``-shm`` file there, and ``immutable`` reads ignore the
        ``-wal`` file (where the newest edits may still be), so a journal with a WAL is read from a private copy."""
        target = self.path
        if Path(f"{self.path}-wal").exists():
            self._copy = Path(tempfile.mkdtemp(prefix="affviz-journal-"))
            try:
                for suffix in ("", "-wal"):
                    shutil.copyfile(f"{self.path}{suffix}", self._copy / f"{Journal.FILE}{suffix}")
            except OSError as exc:
                raise WriteError(f"cannot read the edit journal ({exc.strerror or exc})", file=self.path) from None
            target = self._copy / Journal.FILE
        uri = f"file:{target}?mode=ro" if self._copy else f"file:{target}?immutable=1"
        try:
            db = sqlite3.connect(uri, uri=True, check_same_thread=False)
            db.execute("SELECT COUNT(*) FROM edits").fetchone()
        except sqlite3.DatabaseError as exc:
            if _damaged(exc):
                raise CorruptJournalError(self.path, exc) from None
            raise WriteError(f"cannot read the edit journal: {exc}", file=self.path) from None
        return db

    @classmethod
    def existing(cls, folder: Path) -> Journal | None:
        """The journal in ``folder`` if there is one; opened read-only where the folder cannot be written."""
        path = Path(folder) / cls.FILE
        if not path.exists():
            return None
        try:
            return cls(path)
        except CorruptJournalError:
            raise
        except WriteError:
            return cls(path, read_only=True)

    def close(self) -> None:
        with self._lock:
            self._db.close()
        if self._copy is not None:
            shutil.rmtree(self._copy, ignore_errors=True)

    def _run(self, sql: str, args: tuple = (), *, write: bool = False) -> sqlite3.Cursor:
        if write and self.read_only:
            raise _write_error(PermissionError(13, "read-only file system"), self.path, "write the edit journal")
        try:
            return self._db.execute(sql, args)
        except sqlite3.DatabaseError as exc:
            if _damaged(exc):
                raise CorruptJournalError(self.path, exc) from None
            if not isinstance(exc, sqlite3.OperationalError):
                raise WriteError(f"edit journal error: {exc}", file=self.path) from exc
            if "disk" in str(exc) or "full" in str(exc):
                raise WriteError("cannot write the edit journal: the disk is full", file=self.path,
                                 fix="free some space and save again") from exc
            if "readonly" in str(exc):
                raise _write_error(PermissionError(13, "read-only"), self.path, "write the edit journal") from exc
            raise WriteError(f"edit journal error: {exc}", file=self.path) from exc

    def append(self, sample_id: str, affordance: str, before: np.ndarray | None, after: np.ndarray, *,
               author: str | None = None, note: str | None = None, tool: str | None = None,
               reverts: int | None = None, expected_version: int | None = None,
               conflict_file: Path | None = None, status: str = PENDING) -> Edit:
        """Durably record one edit (status pending) and return it. ``before``: the values in the dataset files,
        used where the channel has no edit yet (else its newest edit's values are the ``before``).

        ``expected_version``: refuse with ConflictError unless the channel's newest edit is still that one; the check
        and the append are one write transaction (``BEGIN IMMEDIATE``), so two processes cannot both pass it.
        ``status`` WRITTEN records a change the dataset's files hold already (one made outside affviz)."""
        now = time.time()
        with self._lock:
            self._run("BEGIN IMMEDIATE", write=True)
            try:
                latest = self._latest(sample_id, affordance)
                if latest:   # the channel's values now are its newest edit's, whichever process made it
                    before = _unpack(self._run("SELECT after FROM edits WHERE id = ?", (latest,)).fetchone()[0])
                if expected_version is not None:
                    if latest != expected_version:
                        raise ConflictError(
                            f"the {affordance!r} labels of {sample_id!r} were saved by someone else (edit #{latest}) "
                            f"since you started editing (from version {expected_version})",
                            file=conflict_file or self.path,
                            fix="reload to see their version, or save again to overwrite it")
                cur = self._run(
                    "INSERT INTO edits (time, author, note, tool, sample_id, affordance, num_points, before, after,"
                    " status, reverts) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (now, author, note, tool, sample_id, affordance, int(after.shape[0]), _pack(before),
                     _pack(after), status, reverts), write=True)
                edit_id = cur.lastrowid
                assert edit_id is not None  # set by every INSERT
                self._run("COMMIT", write=True)
            except BaseException:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                raise
        return Edit(edit_id, now, author, note, tool, sample_id, affordance, int(after.shape[0]), status, reverts)

    def mark_written(self, edit_ids: list[int]) -> None:
        self._mark(edit_ids, WRITTEN)

    def mark_dropped(self, edit_ids: list[int]) -> None:
        """Set pending edits aside: they are never written, and stay in the journal (``revert(id, to="after")``)."""
        self._mark(edit_ids, DROPPED)

    def _mark(self, edit_ids: list[int], status: str) -> None:
        if not edit_ids:
            return
        with self._lock:
            self._run("BEGIN", write=True)
            try:
                self._db.executemany("UPDATE edits SET status = ? WHERE id = ? AND status = ?",
                                     [(status, i, PENDING) for i in edit_ids])
                self._run("COMMIT")
            except BaseException:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                raise

    def max_id(self) -> int:
        """The newest edit's id (0 for an empty journal): when it moves, someone (any process) edited."""
        with self._lock:
            return int(self._run("SELECT MAX(id) FROM edits").fetchone()[0] or 0)

    def newest(self, sample_id: str, affordances: list[str] | None = None) -> dict[str, tuple[int, np.ndarray]]:
        """Per affordance of one sample: (id, values after) of its newest edit, whatever its status."""
        with self._lock:
            rows = self._run("SELECT e.affordance, e.id, e.after FROM edits e JOIN (SELECT affordance, MAX(id) AS m"
                             " FROM edits WHERE sample_id = ? AND status != ? GROUP BY affordance) n ON e.id = n.m",
                             (sample_id, DROPPED)).fetchall()
        return {aff: (i, _unpack_after(blob)) for aff, i, blob in rows if affordances is None or aff in affordances}

    def written_since(self, since: int) -> bool:
        """True when some edit newer than ``since`` was written into the dataset files (by any process)."""
        with self._lock:
            return self._run("SELECT 1 FROM edits WHERE id > ? AND status = ? LIMIT 1",
                             (since, WRITTEN)).fetchone() is not None

    def unsettled(self, since: int) -> set[tuple[str, str]]:
        """(sample, affordance) channels whose files may not hold their newest edit: an edit still pending, or one
        newer than ``since`` (the journal's newest id when the caller last read the files)."""
        with self._lock:
            rows = self._run("SELECT DISTINCT sample_id, affordance FROM edits WHERE status = ? OR (id > ? AND "
                             "status != ?)", (PENDING, since, DROPPED)).fetchall()
        return {(s, a) for s, a in rows}

    def edits(self, sample_id: str | None = None, *, status: str | None = None, since: int = 0) -> list[Edit]:
        sql = f"SELECT {_COLUMNS} FROM edits"
        args: list[object] = []
        conds = []
        if since:
            conds.append("id > ?")
            args.append(since)
        if sample_id is not None:
            conds.append("sample_id = ?")
            args.append(sample_id)
        if status is not None:
            conds.append("status = ?")
            args.append(status)
        if conds:
            sql += " WHERE " + " AND ".join(conds)
        with self._lock:
            rows = self._run(sql + " ORDER BY id", tuple(args)).fetchall()
        return [Edit(*r) for r in rows]

    def channel_edits(self, sample_id: str, affordance: str) -> list[Edit]:
        """Every edit of one channel, oldest first, each with its per-channel ``version`` (1, 2, 3 ...)."""
        with self._lock:
            rows: list[_EditRow] = self._run(f"SELECT {_COLUMNS} FROM edits WHERE sample_id = ? AND affordance = ?"
                                             " ORDER BY id", (sample_id, affordance)).fetchall()
        return [Edit(*r, version=k) for k, r in enumerate(rows, start=1)]

    def version_of(self, edit_id: int) -> int:
        """The per-channel version an edit made (its rank among its channel's edits); 0 for no edit (``edit_id`` 0)."""
        if not edit_id:
            return 0
        with self._lock:
            row = self._run("SELECT COUNT(*) FROM edits e JOIN edits x ON x.sample_id = e.sample_id AND "
                            "x.affordance = e.affordance AND x.id <= e.id WHERE e.id = ?", (edit_id,)).fetchone()
        return int(row[0])

    def get(self, edit_id: int) -> Edit | None:
        with self._lock:
            row = self._run(f"SELECT {_COLUMNS} FROM edits WHERE id = ?", (edit_id,)).fetchone()
        return Edit(*row) if row else None

    def latest_id(self, sample_id: str, affordance: str) -> int:
        """Id of the newest edit of one channel (0 if it was never edited): its version, for conflict checks."""
        with self._lock:
            return self._latest(sample_id, affordance)

    def _latest(self, sample_id: str, affordance: str) -> int:
        row = self._run("SELECT MAX(id) FROM edits WHERE sample_id = ? AND affordance = ? AND status != ?",
                        (sample_id, affordance, DROPPED)).fetchone()
        return int(row[0] or 0)

    def values(self, edit_id: int) -> tuple[np.ndarray | None, np.ndarray]:
        """(before, after) of an edit; ``before`` is None where the channel did not exist."""
        with self._lock:
            row = self._run("SELECT before, after FROM edits WHERE id = ?", (edit_id,)).fetchone()
        if row is None:
            raise KeyError(edit_id)
        return _unpack(row[0]), _unpack_after(row[1])

    def pending(self, *, upto: int | None = None) -> dict[tuple[str, str], tuple[list[int], np.ndarray]]:
        """Every (sample, affordance) with edits not yet in the dataset files (of ids <= ``upto``): the pending ids
        and the channel's **newest** values — those of its newest edit, pending or not. A pending edit never
        overrides a newer one (another process may have saved the channel since the one that left it pending)."""
        cond, args = ("status = ?", (PENDING,)) if upto is None else ("status = ? AND id <= ?", (PENDING, upto))
        with self._lock:
            rows = self._run(f"SELECT id, sample_id, affordance FROM edits WHERE {cond} ORDER BY id", args).fetchall()
            ids: dict[tuple[str, str], list[int]] = {}
            for edit_id, sid, aff in rows:
                ids.setdefault((sid, aff), []).append(edit_id)
            out = {}
            for (sid, aff), pend in ids.items():
                blob = self._run("SELECT after FROM edits WHERE id = (SELECT MAX(id) FROM edits WHERE sample_id = ?"
                                 " AND affordance = ? AND status != ?" + ("" if upto is None else " AND id <= ?") +
                                 ")", (sid, aff, DROPPED) + (() if upto is None else (upto,))).fetchone()[0]
                out[(sid, aff)] = (pend, _unpack_after(blob))
        return out

    # --- drafts: unsaved work of the viewer ---------------------------------------------------------------
    def put_draft(self, session: str, sample_id: str, affordance: str, values: np.ndarray, *, base_version: int,
                  operations: int, author: str | None = None, tool: str | None = None) -> Draft:
        """Durably store (replace) the unsaved values (N,) of one channel in one session; on disk when it returns."""
        now = time.time()
        arr = np.asarray(values).reshape(-1)
        with self._lock:
            self._run(
                "INSERT OR REPLACE INTO drafts (session, sample_id, affordance, time, author, tool, base_version,"
                " operations, num_points, vals) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (session, sample_id, affordance, now, author, tool, int(base_version), int(operations),
                 int(arr.shape[0]), np.ascontiguousarray(arr, dtype="<f4").tobytes()), write=True)
                # (raw float32, not compressed like edits: one row per channel, rewritten on every operation,
                # where zlib would cost 5x the fsync at 100k points)
        return Draft(session, sample_id, affordance, now, author, tool, int(base_version), int(operations),
                     int(arr.shape[0]))

    def drafts(self, sample_id: str | None = None, affordance: str | None = None, *,
               session: str | None = None) -> list[Draft]:
        """Stored drafts (of one sample / channel / session), newest first."""
        sql, conds, args = f"SELECT {_DRAFT_COLUMNS} FROM drafts", [], []
        for col, val in (("sample_id", sample_id), ("affordance", affordance), ("session", session)):
            if val is not None:
                conds.append(f"{col} = ?")
                args.append(val)
        if conds:
            sql += " WHERE " + " AND ".join(conds)
        with self._lock:
            try:
                rows = self._run(sql + " ORDER BY time DESC", tuple(args)).fetchall()
            except WriteError as exc:
                if "no such table" in str(exc):  # an older journal opened read-only: it has no drafts
                    return []
                raise
        return [Draft(*r) for r in rows]

    def draft_values(self, session: str, sample_id: str, affordance: str) -> np.ndarray | None:
        """The values (N,) float32 of one draft, or None when there is none."""
        with self._lock:
            row = self._run("SELECT vals FROM drafts WHERE session = ? AND sample_id = ? AND affordance = ?",
                            (session, sample_id, affordance)).fetchone()
        return np.frombuffer(row[0], dtype="<f4").copy() if row else None

    def discard_draft(self, session: str, sample_id: str, affordance: str) -> bool:
        """Delete one draft (durably); True when there was one."""
        with self._lock:
            cur = self._run("DELETE FROM drafts WHERE session = ? AND sample_id = ? AND affordance = ?",
                            (session, sample_id, affordance), write=True)
        return cur.rowcount > 0


def _damaged(exc: sqlite3.DatabaseError) -> bool:
    msg = str(exc).lower()
    return "not a database" in msg or "malformed" in msg or "corrupt" in msg or "file is encrypted" in msg


def _while_locked(step, *, seconds: float = 30.0):
    """Run ``step``, retrying while another process holds the database: two processes creating one journal at once
    make SQLite answer "database is locked" to the switch to WAL without waiting on its busy timeout."""
    deadline = time.monotonic() + seconds
    while True:
        try:
            return step()
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.02)
