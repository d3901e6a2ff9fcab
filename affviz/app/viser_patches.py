"""Two fixes to viser 1.1, installed when :mod:`affviz.app.server` is imported: a message queued from a thread, and
the icons read once.

Icons: viser's ``svg_from_icon`` opens its 4,000-icon zip file anew for each icon it has not cached (reading the
whole central directory: 0.1-0.3 s each on a busy machine), and a tab's panel has some 18 icons, so the first tab
took seconds longer to show its first sample. :func:`svg_from_icon` keeps the zip open and every icon read (a few
kilobytes each; at most the icons the panel uses).

Threads:

viser's ``AsyncMessageBuffer.push`` calls ``message_event.set()`` on whatever thread queues a message (so that
``is_set()`` is true at once) and then wakes the event loop with ``call_soon_threadsafe(message_event.set)``. The
first call is :class:`asyncio.Event`'s, which is not thread-safe: it walks the waiters the loop is adding and
removing at that moment, and raised ``RuntimeError: deque mutated during iteration`` in our e2e tests (a pane's pose
set from viser's callback thread while the page drew). affviz queues from threads by design (each tab's executor,
viser's callback threads), so each buffer's event is replaced by one whose ``set()`` off the loop only raises the
flag; the waiters are woken by the loop-side call that viser always makes after it.
"""
from __future__ import annotations

import asyncio
import functools
import threading
import zipfile
from typing import Any

from viser.infra._async_message_buffer import AsyncMessageBuffer

__all__ = ["LoopWakeEvent", "install", "svg_from_icon"]


class LoopWakeEvent(asyncio.Event):
    """An :class:`asyncio.Event` that may be set from any thread: off its loop ``set()`` only raises the flag; on
    the loop it also wakes the waiters (even if the flag was already raised from a thread)."""

    def set(self) -> None:
        self._value = True
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            return                          # another thread: the loop's own set() (queued by viser) wakes them
        loop = getattr(self, "_loop", None)
        if loop is not None and running is not loop:
            return
        for waiter in self._waiters:        # asyncio.Event's own list of waiters
            if not waiter.done():
                waiter.set_result(True)


_icons_zip: zipfile.ZipFile | None = None
_icons_lock = threading.Lock()


@functools.cache   # bounded by viser's icon set; a tab uses about 20
def svg_from_icon(icon_name: str) -> str:
    """viser's icon ``icon_name`` as an ``<svg>`` string, from its zip opened once per process."""
    global _icons_zip
    from viser import _icons

    with _icons_lock:
        if _icons_zip is None:
            _icons_zip = zipfile.ZipFile(_icons.ICONS_DIR / "tabler-icons.zip")
        return _icons_zip.read(f"{icon_name}.svg").decode("utf-8")


def _install_icons() -> None:
    import viser._gui_api
    import viser._gui_handles
    import viser._icons

    for module in (viser._icons, viser._gui_api, viser._gui_handles):
        if getattr(module, "svg_from_icon", None) is not svg_from_icon:
            module.svg_from_icon = svg_from_icon  # type: ignore[attr-defined]


def install() -> None:
    """Give every message buffer viser creates from now on a :class:`LoopWakeEvent`, and read its icons once
    (idempotent)."""
    _install_icons()
    init = AsyncMessageBuffer.__init__
    if getattr(init, "_affviz_patched", False):
        return

    def __init__(self: AsyncMessageBuffer, *args: Any, **kwargs: Any) -> None:
        init(self, *args, **kwargs)
        self.message_event = LoopWakeEvent()

    __init__._affviz_patched = True  # type: ignore[attr-defined]
    AsyncMessageBuffer.__init__ = __init__  # type: ignore[method-assign]
