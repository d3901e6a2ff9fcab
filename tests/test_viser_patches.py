"""viser's message event may be set from any thread (affviz queues messages from each tab's executor)."""
from __future__ import annotations

import asyncio
import threading
import time
from collections import deque

import affviz.app.server  # noqa: F401 — installs the patch, as serving does
from affviz.app.viser_patches import LoopWakeEvent
from tests.hang import HANG_S


class _LoopOnlyWaiters(deque):
    """The waiters of an event; walking them from a thread other than the loop's is the race this guards."""

    def __init__(self, loop_thread: threading.Thread):
        super().__init__()
        self.loop_thread = loop_thread
        self.walked_off_loop = False

    def __iter__(self):
        if threading.current_thread() is not self.loop_thread:
            self.walked_off_loop = True
        return super().__iter__()


def _wait_on_a_loop(event: asyncio.Event):
    """A loop on its own thread with a task waiting on ``event``; returns (loop, thread, done flag, waiters)."""
    loop = asyncio.new_event_loop()
    woke = threading.Event()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    waiters = _LoopOnlyWaiters(thread)

    async def wait() -> None:
        event._waiters = waiters   # type: ignore[attr-defined]
        await event.wait()
        woke.set()

    asyncio.run_coroutine_threadsafe(wait(), loop)
    return loop, thread, woke, waiters


def _queued_like_viser(event: asyncio.Event):
    """What AsyncMessageBuffer.push does from a thread: set() there, then set() again on the loop."""
    loop, thread, woke, waiters = _wait_on_a_loop(event)
    try:
        deadline = time.monotonic() + HANG_S
        while not waiters and time.monotonic() < deadline:   # until the task is waiting
            time.sleep(0.01)
        event.set()
        assert event.is_set()                            # viser reads the flag at once
        loop.call_soon_threadsafe(event.set)
        assert woke.wait(HANG_S), "the waiting task was never woken"
        return waiters.walked_off_loop
    finally:
        loop.call_soon_threadsafe(loop.stop)
        thread.join(HANG_S)


def test_a_set_from_another_thread_never_walks_the_loops_waiters_and_still_wakes_them():
    assert _queued_like_viser(LoopWakeEvent()) is False
    assert _queued_like_viser(asyncio.Event()) is True   # the stock event does: the race seen in e2e tests


def test_every_message_buffer_of_a_viser_server_uses_it():
    import viser

    server = viser.ViserServer(port=0, verbose=False)
    try:
        assert isinstance(server._websock_server.get_message_buffer().message_event, LoopWakeEvent)
    finally:
        server.stop()
