"""One executor per tab: everything a tab runs off viser's event loop, on one thread, in submission order.

A tab's work — grounding a question, a picked point, a save, an autosave after a pause — runs here rather than on
viser's loop (which must stay free to deliver messages) and rather than on a thread per click (which would let two
jobs of one tab overtake each other). The executor is one thread with one queue:

- :meth:`TabExecutor.submit` queues a job and returns its :class:`~concurrent.futures.Future`; jobs run in the order
  they were submitted.
- :meth:`TabExecutor.latest` queues a latest-wins job: a latest job queued but not started yet is dropped when a
  newer one comes (its ticket's future is cancelled); a running one learns it was overtaken from ``ticket.current``,
  so it can drop a stale answer instead of drawing it.
- :meth:`TabExecutor.after` queues a job once a delay has passed (autosave, debounce); it can be cancelled until then.
- :meth:`TabExecutor.on_idle` registers a callback that runs on the thread each time the queue drains after a batch
  of jobs.

Every failure of a job is printed and passed to ``on_error`` (on the executor's thread), so a job nobody waits on
never fails silently; a :meth:`submit` job's future carries the exception as well.

A job must never wait on a future of its own executor: the one thread would wait for itself forever. Submitting from
the executor's thread is fine; calling ``.result()`` or ``.exception()`` there on a future not yet done raises
:class:`RuntimeError` instead of hanging.
"""
from __future__ import annotations

import heapq
import itertools
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any, TypeVar

T = TypeVar("T")


class _OwnFuture(Future[T]):
    """A future that refuses to be waited on from its own executor's thread (that wait could never end)."""

    def __init__(self, owner: TabExecutor):
        super().__init__()
        self._owner = owner

    def _refuse_self_wait(self) -> None:
        if not self.done() and self._owner.on_thread:
            raise RuntimeError(f"a job of executor {self._owner.name!r} waited on a future of the same executor, "
                               "which can never finish while the job runs (submit it and return instead)")

    def result(self, timeout: float | None = None) -> T:
        self._refuse_self_wait()
        return super().result(timeout)

    def exception(self, timeout: float | None = None) -> BaseException | None:
        self._refuse_self_wait()
        return super().exception(timeout)


class Ticket:
    """The handle of one :meth:`TabExecutor.latest` job; the job receives it as its argument.

    ``current`` is True while no newer latest job has been queued on the same executor; ``future`` completes when
    the job has run (or is cancelled when a newer job replaced it before it started).
    """

    def __init__(self, owner: TabExecutor, generation: int, future: Future[None]):
        self._owner = owner
        self.generation = generation
        self.future = future

    @property
    def current(self) -> bool:
        return self._owner._latest_generation == self.generation


class Cancel:
    """The handle of one :meth:`TabExecutor.after` job: ``cancel()`` stops it if it has not started."""

    def __init__(self, future: Future[Any]):
        self.future = future

    def cancel(self) -> bool:
        """True if the job will not run (it had not started); False if it has started or finished."""
        return self.future.cancel()


class _Job:
    __slots__ = ("future", "fn")

    def __init__(self, future: Future[Any], fn: Callable[[], Any]):
        self.future = future
        self.fn = fn


class TabExecutor:
    """One thread per tab: runs its jobs in submission order."""

    def __init__(self, name: str, on_error: Callable[[BaseException], None]):
        self.name = name
        self._on_error = on_error
        self._cv = threading.Condition()
        self._queue: deque[_Job] = deque()
        self._timers: list[tuple[float, int, _Job]] = []   # a heap of (due on time.monotonic(), order, job)
        self._order = itertools.count()
        self._latest: _Job | None = None   # the latest-wins job still queued, if any
        self._latest_generation = 0
        self._idle: list[Callable[[], None]] = []
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def stopping(self) -> bool:
        """Whether :meth:`shutdown` was called (new jobs are refused)."""
        return self._stopping

    @property
    def on_thread(self) -> bool:
        """Whether the caller runs on this executor's thread."""
        return threading.current_thread() is self._thread

    # --- queueing ------------------------------------------------------------------------------------------------
    def submit(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> Future[T]:
        """Queue ``fn(*args, **kwargs)`` after every job queued before it; its future holds the result."""
        future: _OwnFuture[T] = _OwnFuture(self)
        job = _Job(future, lambda: fn(*args, **kwargs))
        with self._cv:
            if not self._dropped_when_stopping(future):
                self._queue.append(job)
                self._cv.notify()
        return future

    def latest(self, fn: Callable[[Ticket], None]) -> Ticket:
        """Queue ``fn(ticket)``, dropping the latest job queued before it if that one has not started."""
        future: _OwnFuture[None] = _OwnFuture(self)
        with self._cv:
            self._latest_generation += 1
            ticket = Ticket(self, self._latest_generation, future)
            if self._dropped_when_stopping(future):
                return ticket
            if self._latest is not None:
                # Cancelling is atomic with the thread's start of the job: a job already running stays running.
                self._latest.future.cancel()
            job = _Job(future, lambda: fn(ticket))
            self._latest = job
            self._queue.append(job)
            self._cv.notify()
        return ticket

    def after(self, delay_s: float, fn: Callable[[], Any]) -> Cancel:
        """Queue ``fn()`` once ``delay_s`` seconds have passed (behind the jobs queued by then)."""
        future: _OwnFuture[Any] = _OwnFuture(self)
        with self._cv:
            if not self._dropped_when_stopping(future):
                due = time.monotonic() + max(0.0, delay_s)
                heapq.heappush(self._timers, (due, next(self._order), _Job(future, fn)))
                self._cv.notify()
        return Cancel(future)

    def on_idle(self, fn: Callable[[], None]) -> None:
        """Call ``fn()`` on the executor's thread each time its queue drains after running at least one job."""
        with self._cv:
            self._idle.append(fn)

    def shutdown(self, wait: bool = False) -> None:
        """Accept no new jobs: the jobs already queued still run (a save queued before is not lost), delayed ones
        not yet due are cancelled, and a job queued afterwards is dropped — its future comes back cancelled (a
        closed tab's late work, such as an answer asked for by a job that was still queued, has nobody to show it
        to). ``wait`` blocks until the thread has finished (not allowed from the thread itself)."""
        with self._cv:
            self._stopping = True
            for _, _, job in self._timers:
                job.future.cancel()
            self._timers.clear()
            self._cv.notify()
        if wait:
            if self.on_thread:
                raise RuntimeError(f"executor {self.name!r} cannot wait for itself to shut down")
            self._thread.join()

    def _dropped_when_stopping(self, future: Future[Any]) -> bool:
        """Under ``_cv``: after shutdown a new job is not queued, and its future is cancelled."""
        if self._stopping:
            future.cancel()
        return self._stopping

    # --- the thread ----------------------------------------------------------------------------------------------
    def _next_job(self) -> _Job | None:
        """The next job to run, waiting for one; None once shut down with nothing left to run."""
        with self._cv:
            while True:
                now = time.monotonic()
                while self._timers and self._timers[0][0] <= now:
                    self._queue.append(heapq.heappop(self._timers)[2])
                if self._queue:
                    job = self._queue.popleft()
                    if job is self._latest:
                        self._latest = None
                    return job
                if self._stopping:
                    return None
                self._cv.wait(self._timers[0][0] - now if self._timers else None)

    def _run(self) -> None:
        ran = False
        while (job := self._next_job()) is not None:
            if job.future.set_running_or_notify_cancel():
                ran = True
                try:
                    result = job.fn()
                except BaseException as exc:  # noqa: BLE001 — a failing job must never stop the tab's thread
                    job.future.set_exception(exc)
                    self._report(exc)
                else:
                    job.future.set_result(result)
            with self._cv:
                drained = not self._queue
                idle = list(self._idle) if drained and ran else []
            if drained:
                ran = False
            for fn in idle:
                try:
                    fn()
                except Exception as exc:  # noqa: BLE001 — an idle callback must not stop the thread either
                    self._report(exc)

    def _report(self, exc: BaseException) -> None:
        traceback.print_exception(exc)
        try:
            self._on_error(exc)
        except Exception:  # noqa: BLE001 — the error reporter failing must not stop the thread
            traceback.print_exc()
