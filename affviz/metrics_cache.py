"""Computed dataset metrics kept on disk: the viewer's per-task metric rows survive a restart.

One SQLite file per dataset: ``<dataset>/.affviz/metrics.sqlite`` beside the edit journal when that folder can be
written, else ``affviz.paths.user_cache()/metrics/<sha256 of the dataset's real path>.sqlite`` (``~/.cache/affviz`` by
default) for a read-only dataset or a ``--read-only`` server (nothing written in the dataset). A row is keyed by

- the model's name and its **fingerprint** (:func:`fingerprint`: the sha256 of its checkpoint file, or of a
  manifest — names, sizes, modification times — of a checkpoint or prediction folder), so another checkpoint is
  another key;
- the seeds the prediction was averaged over, the task's split and its id;

and stores the **label version** of the task's channel (:meth:`affviz.formats.Dataset.label_version`: the journal
id of its newest edit, 0 if never edited). A row whose channel was edited since is stale and scored again — only
that task's. Rows are committed a batch at a time as the scoring goes (SQLite: each commit is atomic), so scoring
that was interrupted resumes from what was stored. A file that SQLite cannot read is moved aside with a warning and
a new one is started: a cache is never a reason not to score.
"""
from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import sys
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

FILE = "metrics.sqlite"
HASH_CHUNK = 1 << 20   # bytes read at a time when hashing a checkpoint

_SCHEMA = """
CREATE TABLE IF NOT EXISTS rows (
    model TEXT NOT NULL, fingerprint TEXT NOT NULL, seeds TEXT NOT NULL, split TEXT NOT NULL, task TEXT NOT NULL,
    label_version INTEGER NOT NULL, row TEXT NOT NULL,
    PRIMARY KEY (model, fingerprint, seeds, split, task))
"""

_fingerprints: dict[tuple, str] = {}   # (path, size, mtime) -> its hash: a checkpoint is hashed once per process
_fingerprints_lock = threading.Lock()


def _manifest(folder: Path) -> str:
    """sha256 of a folder's files: relative name, size and modification time of each (a prediction folder holds
    thousands of arrays; their bytes are not read)."""
    h = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file() and ".affviz" not in p.parts):
        st = path.stat()
        h.update(f"{path.relative_to(folder).as_posix()}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return "manifest:" + h.hexdigest()


def path_fingerprint(path: Path) -> str:
    """The sha256 of a checkpoint file's bytes, or a folder's manifest (:func:`_manifest`); cached per process by
    (path, size, modification time)."""
    path = Path(os.path.realpath(path))
    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns)
    with _fingerprints_lock:
        known = _fingerprints.get(key)
    if known is not None:
        return known
    if path.is_dir():
        out = _manifest(path)
    else:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            while chunk := f.read(HASH_CHUNK):
                h.update(chunk)
        out = "sha256:" + h.hexdigest()
    with _fingerprints_lock:
        _fingerprints[key] = out
    return out


def fingerprint(model: object, spec: str) -> str:
    """What identifies a loaded model's weights: its ``checkpoint`` (a file or folder; the built-in models and the
    ports set it) or a prediction folder's ``root``, hashed (:func:`path_fingerprint`); a model with neither (code
    without weights) is identified by its spec alone."""
    for attr in ("checkpoint", "root"):
        where = getattr(model, attr, None)
        if isinstance(where, (str, Path)) and Path(where).exists():
            return path_fingerprint(Path(where))
    return "spec:" + hashlib.sha256(spec.encode()).hexdigest()


def default_path(root: Path, *, in_dataset: bool = True) -> Path:
    """Where the metrics of the dataset at ``root`` are kept (see the module's docstring); ``in_dataset`` False
    (a ``--read-only`` server: nothing is written in the dataset's folder): the user's cache."""
    meta = Path(root) / ".affviz"
    if in_dataset and ((meta.is_dir() and os.access(meta, os.W_OK)) or
                       (not meta.exists() and os.access(root, os.W_OK))):
        return meta / FILE
    from affviz.paths import user_cache

    return user_cache("metrics", hashlib.sha256(os.path.realpath(root).encode()).hexdigest()[:32] + ".sqlite")


class MetricsCache:
    """The stored metric rows of one dataset (see the module's docstring). Thread-safe; one connection."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        self._db: sqlite3.Connection | None = None

    @classmethod
    def for_dataset(cls, root: Path, *, in_dataset: bool = True) -> MetricsCache:
        return cls(default_path(root, in_dataset=in_dataset))

    def _connect(self) -> sqlite3.Connection | None:
        """The open database, made on first use; a damaged file is moved aside (warned) and started anew; None when
        nothing can be written there (the scoring goes on without a cache)."""
        if self._db is not None:
            return self._db
        for attempt in range(2):
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
                db.execute("PRAGMA journal_mode=WAL")
                db.execute(_SCHEMA)
                db.execute("SELECT COUNT(*) FROM rows").fetchone()
                self._db = db
                return db
            except sqlite3.DatabaseError as exc:
                if attempt == 0 and self.path.exists():
                    aside = self.path.with_name(f"{self.path.stem}.damaged-{time.strftime('%Y%m%d-%H%M%S')}"
                                                f"{self.path.suffix}")
                    print(f"affviz: warning: the metrics cache {self.path} cannot be read ({exc}); moved it to "
                          f"{aside.name} and starting a new one", file=sys.stderr)
                    for suffix in ("", "-wal", "-shm"):
                        if Path(f"{self.path}{suffix}").exists():
                            os.replace(f"{self.path}{suffix}", f"{aside}{suffix}")
                    continue
                print(f"affviz: warning: no metrics cache at {self.path}: {exc}", file=sys.stderr)
            except OSError as exc:
                print(f"affviz: warning: no metrics cache at {self.path}: {exc}", file=sys.stderr)
                return None
        return None

    @staticmethod
    def _seeds(seeds: Sequence[int]) -> str:
        return ",".join(str(int(s)) for s in seeds)

    def load(self, model: str, fingerprint: str, seeds: Sequence[int]) -> dict[str, tuple[int, dict]]:
        """Every stored row of (model, fingerprint, seeds): task id -> (label version, row)."""
        with self._lock:
            db = self._connect()
            if db is None:
                return {}
            try:
                got = db.execute("SELECT task, label_version, row FROM rows WHERE model = ? AND fingerprint = ? AND "
                                 "seeds = ?", (model, fingerprint, self._seeds(seeds))).fetchall()
            except sqlite3.DatabaseError as exc:
                print(f"affviz: warning: cannot read the metrics cache {self.path}: {exc}", file=sys.stderr)
                return {}
        out = {}
        for task, version, text in got:
            try:
                out[task] = (int(version), json.loads(text))
            except ValueError:
                continue   # a row that does not parse is scored again
        return out

    def store(self, model: str, fingerprint: str, seeds: Sequence[int],
              rows: Iterable[tuple[int, Mapping]]) -> None:
        """Keep ``(label version, row)`` pairs (each row has its ``task`` and ``split``), in one transaction."""
        values = [(model, fingerprint, self._seeds(seeds), str(row["split"]), str(row["task"]), int(version),
                   json.dumps(dict(row), default=float)) for version, row in rows]
        if not values:
            return
        with self._lock:
            db = self._connect()
            if db is None:
                return
            try:
                with db:
                    db.execute("BEGIN")
                    db.executemany("INSERT OR REPLACE INTO rows VALUES (?, ?, ?, ?, ?, ?, ?)", values)
            except sqlite3.DatabaseError as exc:
                print(f"affviz: warning: cannot write the metrics cache {self.path}: {exc}", file=sys.stderr)

    def close(self) -> None:
        with self._lock:
            if self._db is not None:
                self._db.close()
                self._db = None
