"""``Dataset``: the one API over every format — indexing, tasks, and the single write path ``save_labels``.

Writing has two speeds. By default ``save_labels`` journals the edit and rewrites the format's file before it returns
(a script sees its change in the files at once). ``coalesce_writes(delay)`` — what ``affviz serve`` turns on — keeps
the journal write synchronous (durable when the save returns) and hands the file rewrite to one
:class:`~affviz.store.writeback.WriteBack`: written within ``delay`` seconds, on ``write_back_soon()`` (the viewer's
sample switch), on ``flush()`` and on ``close()`` / exit, several saves of one file costing one rewrite.
"""
from __future__ import annotations

import dataclasses
import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from affviz.core.arrays import label_problem
from affviz.core.errors import (AffvizError, LabelError, Problem, ReadOnlyError, UnknownAffordanceError,
                                UnknownSampleError, WriteError)
from affviz.core.metrics import POSITIVE
from affviz.core.sample import Sample, Task
from affviz.formats.base import Backend
from affviz.store import PENDING, WRITE_BACK_DELAY_S, WRITTEN, Draft, Edit, Store, WriteBack

_CACHE_SIZE = 64
_FILE_VALUES_SIZE = 256   # samples whose label values as the files held them are kept (to see outside changes)
OUTSIDE = "outside affviz"  # the tool (and author) of a change found in the files that no affviz process journaled


def _stat(path: Path) -> tuple | None:
    """What tells a rewritten file apart (None: it does not exist)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_mtime_ns, st.st_size, st.st_ino)


def _kept(exc: AffvizError) -> AffvizError:
    """The same error, saying that the edit is safe in the journal (and how to set it aside if it cannot be
    written here)."""
    fix = exc.fix
    if isinstance(exc, ReadOnlyError):
        fix = f"{fix}; or set the edit aside with `affviz journal DATASET --drop-pending`" if fix else \
            "`affviz journal DATASET --drop-pending` sets the edit aside"
    return type(exc)(exc.problem + "; the edit is kept in the journal and written by the next save", file=exc.file,
                     entry=exc.entry, fix=fix)


def _labelled(values: np.ndarray | None) -> bool:
    """Whether a channel makes a task: a point at or above the field's positive threshold."""
    return values is not None and bool(np.any(values >= POSITIVE))


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.flags.writeable:
        a = a.copy()
        a.setflags(write=False)
    return a


class Dataset(Sequence):
    """A dataset folder opened in one format. Samples load lazily; labels are read-only arrays (copy to edit).

    Edits go through ``save_labels``: journaled durably first, then written back into the format's own files.
    Journaled edits that never reached the files (a crash, a full disk) are shown on re-opening and written by
    the next save or ``flush()``.
    """

    def __init__(self, backend: Backend, *, reopen: Callable[[], Backend] | None = None,
                 store: Store | None = None, files_at: int | None = None):
        self._backend = backend
        self._reopen = reopen            # builds a fresh backend from the files (after another process wrote them)
        self._store = store or Store(backend.root)
        self._ids = list(backend.sample_ids())
        self._index = {sid: i for i, sid in enumerate(self._ids)}
        self._lock = threading.RLock()
        self._cache: OrderedDict[str, Sample] = OrderedDict()
        journal = self._store.journal
        # The journal's newest edit id when the backend read the files: every edit up to it that is marked written
        # is in what the backend holds; newer ones, and pending ones, are read from the journal.
        self._files_at = files_at if files_at is not None else (journal.max_id() if journal else 0)
        self._seen = -1                                   # the journal's newest id when _unsettled was computed
        self._unsettled: set[tuple[str, str]] = set()
        self._mine: set[int] = set()                      # ids of the edits this object journaled
        # The files holding each sample's labels, as they were when the backend read them: a file another program
        # rewrote since is noticed (``refresh``) before its samples are shown or edited.
        self._files: dict[str, list[Path]] = {}
        self._marks: dict[Path, tuple | None] = {}
        self._file_values: OrderedDict[str, dict[str, np.ndarray]] = OrderedDict()
        self._write_back: WriteBack | None = None         # set by coalesce_writes: file rewrites deferred
        self._mark_all()
        if self._store.journal_error is not None:
            backend.problems.append(Problem(self._store.journal_error.problem, file=self._store.journal_error.file,
                                            fix=self._store.journal_error.fix))

    @classmethod
    def load(cls, root: Path, open_backend: Callable[[], Backend]) -> Dataset:
        """Open with ``open_backend`` while no other process is half-way through rewriting the files, so what it
        reads and the journal agree; later saves re-open the same way when another process wrote the files."""
        store = Store(root)
        with store.read_lock():
            journal = store.journal
            files_at = journal.max_id() if journal is not None else 0
            backend = open_backend()
        return cls(backend, reopen=open_backend, store=store, files_at=files_at)

    # --- reading -------------------------------------------------------------------------------------------
    format = property(lambda self: self._backend.format)
    up = property(lambda self: self._backend.up, doc="the axis that points up in the points: '+x' ... '-z'")
    front = property(lambda self: self._backend.front,
                     doc="the way the objects face: '+x' ... '-z'; '': the viewer's usual front for up")
    view_turn = property(lambda self: float(self._backend.view_turn),
                         doc="degrees the viewer's default view turns about up from the front towards the side")
    root = property(lambda self: self._backend.root)
    affordances = property(lambda self: list(self._backend.affordances))
    classes = property(lambda self: list(self._backend.classes))
    splits = property(lambda self: list(self._backend.splits))
    problems = property(lambda self: list(self._backend.problems))
    ids = property(lambda self: list(self._ids))

    def __len__(self) -> int:
        return len(self._ids)

    def __iter__(self) -> Iterator[Sample]:
        for sid in self._ids:
            yield self.sample(sid)

    def __getitem__(self, key):
        if isinstance(key, slice):
            return [self.sample(sid) for sid in self._ids[key]]
        if isinstance(key, (int, np.integer)):
            try:
                return self.sample(self._ids[key])
            except IndexError:
                raise UnknownSampleError(f"sample index {key} is out of range (0..{len(self) - 1})") from None
        return self.sample(key)

    def __contains__(self, sample_id: object) -> bool:
        return sample_id in self._index

    def __repr__(self) -> str:
        return f"<Dataset {self.format} {str(self.root)!r}: {len(self)} samples, splits {self.splits}>"

    def sample(self, sample_id: str) -> Sample:
        """The sample with journal edits applied (from every process sharing the dataset). Cached; labels and points
        are read-only arrays."""
        if sample_id not in self._index:
            raise UnknownSampleError(f"no sample {sample_id!r}", file=self.root,
                                     fix="see Dataset.ids for the sample ids")
        with self._lock:
            self._follow_files([sample_id])
            self._follow_journal()
            if sample_id in self._cache:
                self._cache.move_to_end(sample_id)
                return self._cache[sample_id]
            s = self._backend.read_sample(sample_id)
            s.points = _frozen(s.points.astype(np.float32, copy=False))
            s.labels = {a: _frozen(v) for a, v in s.labels.items()}
            self._file_values[sample_id] = dict(s.labels)
            self._file_values.move_to_end(sample_id)
            if len(self._file_values) > _FILE_VALUES_SIZE:
                self._file_values.popitem(last=False)
            affs = [aff for sid, aff in self._unsettled if sid == sample_id]
            journal = self._store.journal  # there is one where a channel is unsettled
            if affs and journal is not None:
                for aff, (_, values) in journal.newest(sample_id, affs).items():
                    s.labels[aff] = _frozen(values)
            self._cache[sample_id] = s
            if len(self._cache) > _CACHE_SIZE:
                self._cache.popitem(last=False)
            return s

    def _follow_journal(self) -> None:
        """When the journal moved on (an edit here or in another process), forget the cached samples and find the
        channels whose values must come from the journal. One indexed query when nothing changed."""
        journal = self._store.journal
        if journal is None:
            return
        newest = journal.max_id()
        if newest != self._seen:
            self._unsettled = {k for k in journal.unsettled(self._files_at) if k[0] in self._index}
            self._seen = newest
            self._cache.clear()  # not just one id: derived samples (e.g. rotated copies) share labels

    # --- files changed on disk ----------------------------------------------------------------------------
    def _files_of(self, sample_id: str) -> list[Path]:
        if sample_id not in self._files:
            aff = self._backend.affordances[0] if self._backend.affordances else ""
            try:
                self._files[sample_id] = list(self._backend.target_files(sample_id, aff))
            except Exception:  # noqa: BLE001 — a read-only format may not say: nothing to watch
                self._files[sample_id] = []
        return self._files[sample_id]

    def _mark_all(self) -> None:
        """Remember every label file as it is now (called when the backend has just read them)."""
        self._files.clear()
        self._marks = {p: _stat(p) for sid in self._ids for p in self._files_of(sid)}

    def _remark(self, sample_ids) -> None:
        for sid in sample_ids:
            for p in self._files_of(sid):
                self._marks[p] = _stat(p)

    def _moved_files(self, sample_ids) -> bool:
        return any(_stat(p) != self._marks.get(p) for sid in sample_ids for p in self._files_of(sid))

    def refresh(self, sample_ids: Sequence[str] | None = None) -> list[str]:
        """Notice what changed outside this object: label files of these samples (all, with None) that another
        program rewrote are read again, and each channel whose values they changed becomes a journaled edit (tool
        and author ``"outside affviz"``, status written), so it has a version: a save begun from the old values is
        refused as a conflict, and History can undo it. ``sample()`` does this for the sample it returns; edits of
        other affviz processes are followed through the journal. Returns those of ``sample_ids`` whose files had
        changed."""
        with self._lock:
            asked = self._ids if sample_ids is None else [sid for sid in sample_ids if sid in self._index]
            moved = [sid for sid in asked if self._moved_files([sid])]
            if moved:
                self._follow_files(moved)
            return moved

    def _follow_files(self, sample_ids, *, locked: bool = False) -> bool:
        if self._reopen is None or not self._moved_files(sample_ids):
            return False
        journal = self._store.journal
        record = journal is not None and not journal.read_only
        if locked:
            self._adopt_files(record)
        else:   # the write lock: no affviz writer is half-way, and two processes do not both record one change
            with (self._store.write_lock() if record else self._store.read_lock()):
                self._adopt_files(record)
        return True

    def _adopt_files(self, record: bool) -> None:
        """Read the files again (under the dataset's lock) and journal the channels an outside program changed."""
        moved = {p for p, mark in self._marks.items() if _stat(p) != mark}
        self._reload_backend()
        journal = self._store.journal
        if not record or journal is None:
            self._files_at = journal.max_id() if journal is not None else 0
            self._seen = -1
            return
        for sid in [sid for sid in self._ids if moved & set(self._files_of(sid))]:
            self._record_outside(sid, journal)
        self._files_at, self._seen = journal.max_id(), -1

    def _record_outside(self, sid: str, journal) -> None:
        """Journal the channels of ``sid`` whose values in the files are neither what this object read there
        before nor the journal's newest (which another affviz process wrote)."""
        before_files = self._file_values.pop(sid, None)
        try:
            now = {a: np.asarray(v, np.float32) for a, v in self._backend.read_sample(sid).labels.items()}
        except AffvizError:
            return
        newest = journal.newest(sid, list(now))
        waiting = {e.affordance for e in journal.edits(sid, status=PENDING)}
        for aff, values in now.items():
            if aff in newest:
                current = newest[aff][1]
                if before_files is not None and aff in before_files and np.array_equal(before_files[aff], values):
                    continue    # the files did not change for this channel (it may have a pending edit)
                if before_files is None and aff in waiting:
                    continue    # its newest edit is not in the files yet: the files cannot tell an outside change
            elif before_files is not None and aff in before_files:
                current = np.asarray(before_files[aff], np.float32)
            else:
                continue        # never read here: nothing here was based on it
            if current.shape == values.shape and np.array_equal(current, values):
                continue
            journal.append(sid, aff, current, values, author=OUTSIDE, tool=OUTSIDE, status=WRITTEN,
                           note="the dataset's files were changed on disk by another program")

    def split_of(self, sample_id: str) -> str:
        return self._backend.sample_split(sample_id)

    def class_of(self, sample_id: str) -> str:
        return self._backend.sample_class(sample_id)

    def tasks(self, split: str | None = None) -> list[Task]:
        """The (sample, affordance, query) units the field evaluates on, in the format's official order."""
        if split is not None and split not in self.splits:
            raise AffvizError(f"no split {split!r}", file=self.root, fix=f"choose one of {self.splits}")
        return self._backend.tasks(split)

    # --- writing -------------------------------------------------------------------------------------------
    def resolve_affordance(self, name: str) -> str:
        for candidate in (name, name.strip().lower()):
            if candidate in self._backend.affordances:
                return candidate
        from affviz.core.affordances import canonical

        c = canonical(name)
        if c is not None and c in self._backend.affordances:
            return c
        problem = (f"this {self.format} dataset stores no {c!r} labels" if c is not None
                   else f"unknown affordance {name!r}")
        raise UnknownAffordanceError(problem, file=self.root,
                                     fix=f"use one of {', '.join(self._backend.affordances)}")

    def label_version(self, sample_id: str, affordance: str) -> int:
        """The journal id of one channel's newest edit (0 if never edited): what ``expected_version`` takes.
        ``channel_version`` gives the channel's own version number (1, 2, 3 ...) that the viewer shows."""
        journal = self._store.journal
        return journal.latest_id(sample_id, self.resolve_affordance(affordance)) if journal is not None else 0

    def channel_version(self, sample_id: str, affordance: str) -> int:
        """One channel's version: how many journaled edits it has had (0: as first opened)."""
        return len(self.channel_history(sample_id, affordance))

    def channel_history(self, sample_id: str, affordance: str) -> list[Edit]:
        """The edits of one channel, oldest first, each with its ``version`` (1, 2, 3 ...) and journal ``id``."""
        journal = self._store.journal
        if journal is None:
            return []
        return journal.channel_edits(sample_id, self.resolve_affordance(affordance))

    def save_labels(self, sample_id: str, affordance: str, values, *, author: str | None = None,
                    note: str | None = None, tool: str | None = None, write: bool = True,
                    expected_version: int | None = None) -> Edit:
        """Replace one sample's soft labels for one affordance.

        ``values`` (N,) numbers in [0, 1], N = the sample's number of points. The edit is in the journal (durable)
        before anything else happens; with ``write`` (the default) the dataset file is then rewritten atomically —
        before this returns, or, after ``coalesce_writes``, later and coalesced with other saves (``write=False``:
        journaled only, written by the next ``flush()``).
        Raises LabelError / UnknownAffordanceError / ReadOnlyError before anything is written, and WriteError if
        the file could not be rewritten (the edit then stays in the journal and is written by ``flush()``).
        ``expected_version`` (from ``label_version``): refuse with ConflictError if someone saved since.
        """
        return self._save(sample_id, affordance, values, author=author, note=note, tool=tool, write=write,
                          expected_version=expected_version)

    def _save(self, sample_id, affordance, values, *, author, note, tool, write, reverts=None,
              expected_version=None) -> Edit:
        sample = self.sample(sample_id)
        aff = self.resolve_affordance(affordance)
        arr = self._check_values(sample, aff, values)
        self._check_write(sample_id, aff)
        widened = self._backend.widening(sample_id, aff, arr)
        if widened:   # never narrow silently: the note of the edit says the stored dtype changes
            note = f"{note}; {widened}" if note else widened
        with self._lock:
            journal = self._store.ensure_journal()
            # Check, before and append are one journal transaction: another process cannot save in between.
            before = self.sample(sample_id).labels.get(aff)
            edit = journal.append(sample_id, aff, before, arr, author=author,
                                  note=note, tool=tool, reverts=reverts, expected_version=expected_version,
                                  conflict_file=self.root)
            self._mine.add(edit.id)
            edit = dataclasses.replace(edit, version=journal.version_of(edit.id))
        if write:
            # A save that makes the channel labelled or unlabelled changes the tasks, which the formats that derive
            # them from the labels (the native format, for one) read from the files: written at once. Others may wait.
            retasks = _labelled(before) != _labelled(arr)
            if retasks or self._write_back is None or not self._write_back.schedule():
                self._flush(key=(sample_id, aff))
        return edit

    def _check_write(self, sample_id: str, aff: str) -> None:
        self._backend.check_writable(sample_id, aff)
        for path in self._backend.target_files(sample_id, aff):
            self._store.check_target(path)

    def _check_values(self, sample: Sample, aff: str, values) -> np.ndarray:
        why = label_problem(values, sample.num_points)   # the rule the readers apply too
        if why is not None:
            raise LabelError(f"the label values {why}", file=self.root, entry=f"sample {sample.id!r}, affordance "
                             f"{aff!r}", fix=f"pass {sample.num_points} values in [0, 1], one per point")
        return np.asarray(values, dtype=np.float32).reshape(-1)

    @property
    def unsaved(self) -> list[tuple[str, str]]:
        """(sample_id, affordance) pairs journaled but not yet written into the dataset files (by any process)."""
        journal = self._store.journal
        return [k for k in journal.pending() if k[0] in self._index] if journal is not None else []

    def flush(self) -> None:
        """Write every journaled edit not yet in the dataset files (one rewrite per file), now, in this thread —
        after the deferred rewrite in flight, if any; a deferred one not begun yet is done by this one."""
        if self._write_back is not None:
            self._write_back.now()
        else:
            self._flush(key=None)

    # --- deferred, coalesced write-back ----------------------------------------------------------------------
    def coalesce_writes(self, delay: float | None = WRITE_BACK_DELAY_S, *,
                        on_error: Callable[[BaseException], None] | None = None) -> None:
        """From now on ``save_labels(write=True)`` (and revert / restore) returns once the edit is journaled —
        durable — and the files are rewritten later, coalesced: within ``delay`` seconds of the first unwritten
        save, or at ``write_back_soon()``, ``flush()``, ``close()`` or interpreter exit, one rewrite per file for
        any number of saves, never two at once. ``on_error`` gets what a deferred rewrite raised (default: a
        warning on stderr; the edits stay pending). Edits left pending by an earlier process are written within
        ``delay`` too. ``delay`` None: back to rewriting at every save (what is deferred is written first)."""
        old = self._write_back
        if old is not None:
            self._write_back = None
            old.close()
        if delay is None:
            return
        self._write_back = WriteBack(lambda: self._flush(key=None), delay=delay, on_error=on_error,
                                     name=f"affviz-write-back {self.root.name}")
        if self.unsaved:
            self._write_back.schedule()

    @property
    def write_delay(self) -> float | None:
        """The bound on deferred rewrites (``coalesce_writes``), in seconds; None: every save rewrites at once."""
        return self._write_back.delay if self._write_back is not None else None

    @property
    def write_back(self) -> WriteBack | None:
        """The deferred write-back (``coalesce_writes``; None: every save rewrites at once)."""
        return self._write_back

    @property
    def file_writes(self) -> dict[Path, int]:
        """How many times this object has replaced each dataset file (a rewrite of a file is one replacement)."""
        return dict(self._store.replaced)

    def write_back_soon(self) -> None:
        """Start the deferred rewrite now, in the background (no-op when nothing waits or writes are not deferred):
        the viewer calls it when the user moves to another sample."""
        if self._write_back is not None:
            self._write_back.soon()

    def wait_written(self, timeout: float | None = None) -> bool:
        """Wait until no deferred rewrite is waiting or in flight; False if ``timeout`` passed first."""
        return self._write_back.wait(timeout) if self._write_back is not None else True

    def _flush(self, *, key: tuple[str, str] | None) -> None:
        """Under the write lock: re-read the files if another process wrote them since, then write each pending
        channel's newest values. Raises the failure of ``key`` (or, with None, the first failure); the pending
        edits of other channels that cannot be written now stay pending and do not block this one."""
        with self._lock:
            journal = self._store.journal
            if journal is None:
                return
            try:
                with self._store.write_lock():
                    # Another program rewrote a file since it was read: read it again first (its other entries
                    # are kept), with its changes journaled; then the edits written are on top of them.
                    waiting = {sid for sid, _ in journal.pending() if sid in self._index}
                    self._follow_files(waiting, locked=True)
                    upto = journal.max_id()
                    if self._reopen is not None and journal.written_since(self._files_at):
                        self._reload_backend()
                    pending = {k: v for k, v in journal.pending(upto=upto).items() if k[0] in self._index}
                    errors = self._write(pending, journal)
                    self._remark({sid for sid, _ in pending})
                    self._files_at, self._seen = upto, -1
            except WriteError as exc:
                raise _kept(exc) from exc
            failed = {k: e for k, e in errors.items() if key is None or k == key}
            if failed:
                raise _kept(next(iter(failed.values())))

    def _write(self, pending, journal) -> dict[tuple[str, str], AffvizError]:
        """Write ``pending`` channels (all at once; on failure sample by sample); mark what was written. Returns the
        errors of the channels that could not be written."""
        changes: dict[str, dict[str, np.ndarray]] = {}
        for (sid, aff), (_, values) in pending.items():
            changes.setdefault(sid, {})[aff] = values
        errors: dict[tuple[str, str], AffvizError] = {}
        try:
            self._backend.write_labels(changes, self._store)
        except AffvizError as exc:
            if len(changes) == 1:
                errors = dict.fromkeys(pending, exc)
            else:   # one sample whose file cannot be written must not hold the others back
                for sid, affs in changes.items():
                    try:
                        self._backend.write_labels({sid: affs}, self._store)
                    except AffvizError as one:
                        errors.update({(sid, aff): one for aff in affs})
        finally:
            self._cache.clear()
        journal.mark_written([i for k, (ids, _) in pending.items() if k not in errors for i in ids])
        return errors

    def _reload_backend(self) -> None:
        """Another process rewrote files since this one read them: read them again (under the write lock)."""
        marks = {p: _stat(p) for p in self._marks}   # before reading: a change while it reads is seen next time
        assert self._reopen is not None  # callers check first
        backend = self._reopen()
        ids = list(backend.sample_ids())
        if ids != self._ids:
            raise WriteError(f"the dataset's files changed on disk since it was opened ({len(ids)} samples now, "
                             f"{len(self._ids)} then)", file=self.root, fix="open the dataset again")
        self._backend = backend
        self._cache.clear()
        self._files.clear()
        self._marks = {p: marks[p] if p in marks else _stat(p) for sid in self._ids for p in self._files_of(sid)}

    def drop_pending(self, edit_ids: list[int] | None = None) -> list[int]:
        """Set pending edits aside (all, or these ids): they will not be written, and stay in the journal
        (``revert(id, to="after")`` brings one back). Returns the ids dropped."""
        journal = self._store.ensure_journal()
        with self._lock, self._store.write_lock():
            ids = [i for ids, _ in journal.pending().values() for i in ids]
            chosen = ids if edit_ids is None else sorted(set(ids) & set(edit_ids))
            journal.mark_dropped(chosen)
            self._seen = -1
            self._cache.clear()
        return chosen

    def move_journal_aside(self) -> Path | None:
        """Rename a damaged journal to ``journal.damaged-<time>.sqlite`` (nothing is deleted); saves start a new one."""
        with self._lock:
            moved = self._store.move_journal_aside()
            self._files_at, self._seen = 0, -1
            self._cache.clear()
            self._backend.problems[:] = [p for p in self._backend.problems
                                         if not (p.file and p.file.endswith("journal.sqlite"))]
        return moved

    def journal_version(self) -> int:
        """The journal's newest edit id (0 without a journal): it moves whenever anyone, in any process, edits."""
        journal = self._store.journal
        return journal.max_id() if journal is not None else 0

    def edits_since(self, edit_id: int, *, others_only: bool = False) -> list[Edit]:
        """Journaled edits newer than ``edit_id``, oldest first; ``others_only``: those another ``Dataset`` (another
        process, or another opening) made."""
        journal = self._store.journal
        if journal is None:
            return []
        return [e for e in journal.edits(since=edit_id) if not (others_only and e.id in self._mine)]

    def history(self, sample_id: str | None = None) -> list[Edit]:
        """Every journaled edit (of one sample, or all), oldest first, with time, author, note, tool, status."""
        journal = self._store.journal
        return journal.edits(sample_id) if journal is not None else []

    def edit_values(self, edit_id: int) -> tuple[np.ndarray | None, np.ndarray]:
        """(before, after) values of a journaled edit."""
        journal = self._store.journal
        if journal is None or journal.get(edit_id) is None:
            raise AffvizError(f"no edit #{edit_id} in the journal", file=self.root)
        return journal.values(edit_id)

    def revert(self, edit_id: int, *, to: str = "before", author: str | None = None, note: str | None = None,
               write: bool = True, expected_version: int | None = None) -> Edit:
        """**Undo edit #N**, as a new edit: the channel gets the values it had just before edit ``edit_id`` (with
        ``to="after"``: the values just after it — the same as ``restore``). ``author`` and ``note`` are journaled
        with it (the note says what was done). A channel that did not exist before the edit becomes all zeros.
        ``expected_version``: as in ``save_labels``.
        """
        if to not in ("before", "after"):
            raise AffvizError(f"revert(to={to!r}): use to='before' (undo the edit) or to='after' (restore it)")
        journal = self._store.journal
        edit = journal.get(edit_id) if journal is not None else None
        if journal is None or edit is None:
            raise AffvizError(f"no edit #{edit_id} in the journal", file=self.root)
        before, after = journal.values(edit_id)
        version = journal.version_of(edit_id)
        if to == "after":
            values, what = after, f"restore the state after edit #{edit_id} (version {version})"
        else:
            values = before if before is not None else np.zeros_like(after)
            what = f"undo edit #{edit_id} (back to version {version - 1})"
        return self._save(edit.sample_id, edit.affordance, values, author=author, write=write, reverts=edit_id,
                          note=f"{what}; {note}" if note else what, tool="restore" if to == "after" else "undo",
                          expected_version=expected_version)

    def restore(self, edit_id: int, *, author: str | None = None, note: str | None = None, write: bool = True,
                expected_version: int | None = None) -> Edit:
        """**Restore the state after edit #N**, as a new edit (what the viewer's *Restore this version* does)."""
        return self.revert(edit_id, to="after", author=author, note=note, write=write,
                           expected_version=expected_version)

    def restore_original(self, sample_id: str, affordance: str, *, author: str | None = None,
                         note: str | None = None, write: bool = True, expected_version: int | None = None) -> Edit:
        """**Restore the original** (as first opened, before the channel's first journaled edit), as a new edit."""
        edits = self.channel_history(sample_id, affordance)
        if not edits:
            raise AffvizError(f"the {affordance!r} labels of {sample_id!r} have no journaled edit: they are the "
                              "original", file=self.root)
        journal = self._store.journal
        assert journal is not None  # the channel has journaled edits
        before, after = journal.values(edits[0].id)
        what = "restore the original (as first opened)"
        return self._save(sample_id, edits[0].affordance, before if before is not None else np.zeros_like(after),
                          author=author, write=write, reverts=edits[0].id, tool="restore",
                          note=f"{what}; {note}" if note else what, expected_version=expected_version)

    # --- vocabulary ------------------------------------------------------------------------------------------
    def add_affordance(self, name: str) -> str:
        """Add an affordance name to the dataset's vocabulary, so its samples can be labelled for it. Only the
        native format stores one (the ``affordances`` list of ``affviz.json``); the official formats have a fixed
        list and refuse with ReadOnlyError saying so. Returns the name as stored (canonical spelling)."""
        add = getattr(self._backend, "add_affordance", None)
        if add is None:
            names = ", ".join(self._backend.affordances)
            raise ReadOnlyError(f"the {self.format} format has a fixed list of affordances ({names}); its files "
                                "cannot hold another one", file=self.root,
                                fix="label new affordances in a native affviz dataset (a folder with affviz.json)")
        with self._lock:
            self._follow_files(self._ids[:1])
            with self._store.write_lock():
                stored = add(name, self._store)
                self._remark(self._ids)
        return stored

    def check_writable(self, sample_id: str, affordance: str) -> None:
        """Raise ReadOnlyError (what and why) if ``save_labels`` of this channel would be refused; writes nothing."""
        self.sample(sample_id)
        self._check_write(sample_id, self.resolve_affordance(affordance))
        if self._store.journal_error is not None:
            self._store.ensure_journal()   # raises, with the fix
        journal = self._store.journal
        if (journal is not None and journal.read_only) or (journal is None and not os.access(self.root, os.W_OK)):
            raise ReadOnlyError("the dataset folder is read-only", file=self.root,
                                fix="make it writable, or copy the dataset to a writable place")

    # --- drafts: a viewer's unsaved edits, kept durably in the journal until saved or discarded ---------------
    def put_draft(self, session: str, sample_id: str, affordance: str, values, *, base_version: int,
                  operations: int, author: str | None = None, tool: str | None = None) -> Draft:
        """Durably keep the unsaved ``values`` (N,) of one channel for one viewer ``session`` (replacing the last).

        Nothing of the dataset's own files changes; ``save_labels`` does that. Raises ReadOnlyError where the
        folder cannot be written and LabelError for unusable values."""
        sample = self.sample(sample_id)
        aff = self.resolve_affordance(affordance)
        arr = self._check_values(sample, aff, values)
        return self._store.ensure_journal().put_draft(session, sample_id, aff, arr, base_version=base_version,
                                                      operations=operations, author=author, tool=tool)

    def drafts(self, sample_id: str | None = None, affordance: str | None = None, *,
               session: str | None = None) -> list[Draft]:
        """Unsaved drafts kept in the journal (of one sample / channel / session), newest first."""
        journal = self._store.journal
        if journal is None:
            return []
        aff = self.resolve_affordance(affordance) if affordance is not None else None
        return journal.drafts(sample_id, aff, session=session)

    def draft_values(self, draft: Draft) -> np.ndarray | None:
        """The values (N,) of a draft (None when it has been discarded since)."""
        journal = self._store.journal
        return journal.draft_values(draft.session, draft.sample_id, draft.affordance) if journal else None

    def discard_draft(self, session: str, sample_id: str, affordance: str) -> bool:
        """Delete one draft; True when there was one."""
        journal = self._store.journal
        if journal is None:
            return False
        return journal.discard_draft(session, sample_id, self.resolve_affordance(affordance))

    def close(self) -> None:
        """Write what is deferred (``coalesce_writes``; a failure is reported, the edits stay in the journal) and
        close the journal."""
        wb, self._write_back = self._write_back, None
        if wb is not None:
            try:
                wb.close()
            except Exception as exc:  # noqa: BLE001 — closing must not lose the close: the edits are journaled
                wb.on_error(exc)
        self._store.close()

    def __enter__(self) -> Dataset:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
