"""Deferred, coalesced write-back of journaled edits into a dataset's own files: :class:`WriteBack`.

A save is durable as soon as the journal holds it (``Journal.append``: SQLite WAL, ``synchronous=FULL``); rewriting
the dataset file (LASO's ``anno_train.pkl`` is 133 MB, about a second) can wait. ``schedule()`` asks for a write-back
within ``delay`` seconds of the first save not yet written — later saves do not push it back, so the delay is
bounded and a burst of saves costs one rewrite. One thread per dataset does the writing and ``now()`` waits for it,
so this process never has more than one rewrite in flight (the store's write lock orders it with other processes);
a save that arrives during a rewrite is written by the next one. ``soon()`` starts the write-back now, in the
background (the viewer's sample switch); ``now()`` writes in the caller's thread (``Dataset.flush``, closing, and
every live write-back at interpreter exit). A SIGKILL or a power loss before the write-back leaves the edits
*pending* in the journal: the next opening shows them and its next save or flush writes them.

The class knows nothing of formats: ``write`` is the dataset's "write every pending edit" (``Dataset._flush``).
"""
from __future__ import annotations

import atexit
import sys
import threading
import time
import weakref
from collections.abc import Callable

__all__ = ["WriteBack", "WRITE_BACK_DELAY_S"]

WRITE_BACK_DELAY_S = 2.0   # the default bound between a save and its file write-back (affviz serve --write-delay)

_LIVE: weakref.WeakSet[WriteBack] = weakref.WeakSet()


def _warn(exc: BaseException) -> None:
    print(f"affviz: warning: the write-back failed: {exc} (the edits stay in the journal: `affviz journal` lists "
          "them, and the next save or Dataset.flush() writes them)", file=sys.stderr)


class WriteBack:
    """Calls ``write()`` at most ``delay`` seconds after ``schedule()``, once for every burst of schedules.

    ``writes`` counts the calls of ``write`` made (background and ``now``). ``on_error`` gets what a background
    write raised (default: a warning on stderr); ``now`` raises it to its caller."""

    def __init__(self, write: Callable[[], None], *, delay: float = WRITE_BACK_DELAY_S,
                 on_error: Callable[[BaseException], None] | None = None, name: str = "affviz-write-back"):
        if delay < 0:
            raise ValueError(f"the write-back delay must be >= 0 seconds (got {delay})")
        self._write = write
        self.delay = float(delay)
        self.on_error = on_error or _warn
        self._name = name
        self._cond = threading.Condition()
        self._due: float | None = None   # time.monotonic() when the next write-back is due; None: nothing asked
        self._busy = False               # a write is in flight (background or now())
        self._closed = False
        self._thread: threading.Thread | None = None
        self.writes = 0
        _LIVE.add(self)

    @property
    def scheduled(self) -> bool:
        """A write-back is asked for and has not started yet."""
        with self._cond:
            return self._due is not None

    @property
    def due_in(self) -> float | None:
        """Seconds until the asked-for write-back starts (<= 0: it is starting); None when none is asked for."""
        with self._cond:
            return None if self._due is None else self._due - time.monotonic()

    @property
    def busy(self) -> bool:
        with self._cond:
            return self._busy

    def schedule(self) -> bool:
        """Ask for a write-back within ``delay`` seconds (a no-op when one is already asked for). False once closed:
        the caller's edit stays pending in the journal."""
        with self._cond:
            if self._closed:
                return False
            if self._due is None:
                self._due = time.monotonic() + self.delay
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
                self._thread.start()
            self._cond.notify_all()
            return True

    def soon(self) -> None:
        """Start the asked-for write-back now, in the background (nothing happens when none is asked for)."""
        with self._cond:
            if self._due is not None:
                self._due = time.monotonic()
                self._cond.notify_all()

    def now(self) -> None:
        """Write in this thread, after the rewrite in flight (if any) has finished; what is asked for is taken over.
        Raises what ``write`` raises."""
        with self._cond:
            self._due = None
            while self._busy:
                self._cond.wait()
            self._busy = True
        try:
            self._write()
        finally:
            self._done()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until nothing is asked for or in flight; False if ``timeout`` passed first."""
        end = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._due is not None or self._busy:
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def close(self) -> None:
        """Write what is asked for (in this thread, raising its error) and stop the thread; later schedules are
        refused."""
        with self._cond:
            asked = self._due is not None
            self._closed = True
            self._cond.notify_all()
        _LIVE.discard(self)
        if asked:
            self.now()
        else:
            self.wait()

    def _done(self) -> None:
        with self._cond:
            self._busy = False
            self.writes += 1
            self._cond.notify_all()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._closed and (self._busy or self._due is None or self._due > time.monotonic()):
                    self._cond.wait(None if self._busy or self._due is None else self._due - time.monotonic())
                if self._closed:
                    self._thread = None
                    return
                self._due, self._busy = None, True
            try:
                self._write()
            except Exception as exc:  # noqa: BLE001 — the edits stay pending in the journal; say so and go on
                self.on_error(exc)
            finally:
                self._done()


@atexit.register
def _write_back_all() -> None:
    """At interpreter exit (a script's end, ``sys.exit``, Ctrl+C): every asked-for write-back is done now."""
    for wb in list(_LIVE):
        try:
            wb.close()
        except Exception as exc:  # noqa: BLE001 — at exit: report, and let the others write
            wb.on_error(exc)
