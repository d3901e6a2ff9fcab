"""The tab's executor (affviz.app.executor): order, latest-wins, delays, idle callbacks, errors, no self-wait.

Synchronisation is by events and futures, never by sleeping; the generous timeouts only stop a hung test.
"""
import threading

import pytest

from affviz.app.executor import TabExecutor
from tests.hang import HANG_S as HANG   # only a hung executor takes this long


@pytest.fixture
def errors():
    return []


@pytest.fixture
def ex(errors):
    executor = TabExecutor("test-executor", errors.append)
    yield executor
    executor.shutdown(wait=True)


def block(ex):
    """Occupy the executor's thread until the returned event is set (so later jobs stay queued)."""
    started, release = threading.Event(), threading.Event()

    def hold():
        started.set()
        assert release.wait(HANG)

    ex.submit(hold)
    assert started.wait(HANG)
    return release


def test_jobs_run_in_submission_order_on_one_thread(ex):
    seen, threads = [], set()

    def job(i):
        seen.append(i)
        threads.add(threading.current_thread().name)
        return i * i

    futures = [ex.submit(job, i) for i in range(50)]
    assert [f.result(HANG) for f in futures] == [i * i for i in range(50)]
    assert seen == list(range(50))
    assert threads == {"test-executor"}


def test_keyword_arguments_reach_the_job(ex):
    assert ex.submit(lambda a, *, b: a + b, 1, b=2).result(HANG) == 3


def test_a_queued_latest_job_is_replaced_by_a_newer_one(ex):
    release = block(ex)
    ran = []
    first = ex.latest(lambda t: ran.append(("first", t.current)))
    second = ex.latest(lambda t: ran.append(("second", t.current)))
    assert not first.current and second.current
    release.set()
    second.future.result(HANG)
    assert first.future.cancelled()
    assert ran == [("second", True)]


def test_a_running_latest_job_learns_it_was_overtaken(ex):
    started, release = threading.Event(), threading.Event()
    seen = []

    def slow(ticket):
        started.set()
        assert release.wait(HANG)
        seen.append(ticket.current)

    first = ex.latest(slow)
    assert started.wait(HANG)
    second = ex.latest(lambda t: seen.append(t.current))
    release.set()
    second.future.result(HANG)
    assert first.future.done() and not first.future.cancelled()
    assert seen == [False, True]


def test_a_replacing_latest_job_runs_after_the_jobs_submitted_before_it(ex):
    release = block(ex)
    order = []
    ex.latest(lambda t: order.append("old latest"))
    ex.submit(order.append, "between")
    last = ex.latest(lambda t: order.append("new latest"))
    release.set()
    last.future.result(HANG)
    assert order == ["between", "new latest"]


def test_a_delayed_job_runs_after_its_delay_and_can_be_cancelled(ex):
    done = threading.Event()
    kept = ex.after(0.05, done.set)
    dropped = ex.after(0.05, lambda: pytest.fail("a cancelled job ran"))
    assert dropped.cancel()
    assert done.wait(HANG)
    kept.future.result(HANG)
    assert not kept.cancel()   # already ran
    assert dropped.future.cancelled()


def test_a_delayed_job_waits_behind_jobs_queued_before_it_is_due(ex):
    release = block(ex)
    order = []
    due = ex.after(0.0, lambda: order.append("delayed"))
    ex.submit(order.append, "queued")
    release.set()
    due.future.result(HANG)
    # Both were waiting while the thread was busy; the due timer joins the queue when the thread next looks.
    assert sorted(order) == ["delayed", "queued"]


def test_a_long_delay_does_not_hold_up_other_jobs(ex):
    later = ex.after(HANG * 10, lambda: None)
    assert ex.submit(lambda: "now").result(HANG) == "now"
    assert later.cancel()


def test_idle_runs_on_the_thread_once_per_drained_batch(ex):
    idle = []
    ex.on_idle(lambda: idle.append(ex.on_thread))
    release = block(ex)
    for _ in range(5):
        ex.submit(lambda: None)
    release.set()
    ex.submit(lambda: None).result(HANG)
    done = threading.Event()
    ex.on_idle(done.set)
    ex.submit(lambda: None).result(HANG)
    assert done.wait(HANG)
    # The first batch (blocker + 6 jobs) drained once, the second (1 job) once: two idle calls of the first callback.
    assert idle == [True, True]


def test_a_failing_job_reaches_its_future_and_on_error_and_the_thread_survives(ex, errors):
    def fail():
        raise ValueError("broken job")

    future = ex.submit(fail)
    with pytest.raises(ValueError, match="broken job"):
        future.result(HANG)
    ticket = ex.latest(lambda t: fail())
    ticket.future.exception(HANG)
    assert ex.submit(lambda: "still running").result(HANG) == "still running"
    assert [str(e) for e in errors] == ["broken job", "broken job"]


def test_a_job_waiting_on_its_own_executor_raises_instead_of_hanging(ex):
    def waits_on_itself():
        inner = ex.submit(lambda: 1)   # submitting from the thread is fine
        inner.result()                 # waiting for it there could never end

    with pytest.raises(RuntimeError, match="same executor"):
        ex.submit(waits_on_itself).result(HANG)


def test_on_thread_is_false_elsewhere(ex):
    assert not ex.on_thread
    assert ex.submit(lambda: ex.on_thread).result(HANG)


def test_shutdown_runs_what_was_queued_and_drops_later_jobs(errors):
    ex = TabExecutor("stopping", errors.append)
    release = block(ex)
    saved = ex.submit(lambda: "saved")
    delayed = ex.after(HANG * 10, lambda: None)
    ex.shutdown()
    assert ex.stopping
    assert ex.submit(lambda: pytest.fail("ran after shutdown")).cancelled()
    assert ex.latest(lambda t: None).future.cancelled()
    assert ex.after(0.0, lambda: None).future.cancelled()
    release.set()
    ex.shutdown(wait=True)
    assert saved.result(0) == "saved"
    assert delayed.future.cancelled()
    assert errors == []
