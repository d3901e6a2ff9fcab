"""What every folder of a tab may read and call on it: the base of the folders' host protocols.

Each folder (Ask, Highlighter, Actions, Parts) knows its tab only through a narrow protocol (``AskHost``,
``HighlightHost`` …) — this one plus what that folder alone needs — so a folder can be read, and tested, without
the tab."""
from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    import viser

    from affviz.app.executor import TabExecutor
    from affviz.core.sample import Sample

__all__ = ["PanelHost"]


class PanelHost(Protocol):
    """The tab as each of its folders sees it."""

    @property
    def client(self) -> viser.ClientHandle:
        """The tab's browser: the folder's widgets (and what it draws) go there."""

    @property
    def executor(self) -> TabExecutor:
        """The tab's one thread: the folder's work runs there (see each folder for which)."""

    @property
    def sample(self) -> Sample | None:
        """The sample the panes show."""

    @property
    def affordance(self) -> str:
        """The affordance the panes show (Browse → Affordance)."""

    def guarded(self, fn: Callable) -> Callable:
        """``fn`` as a widget callback: only the visitor's events reach it, an error becomes a message."""

    def notify(self, title: str, body: str, *, error: bool = False) -> None: ...

    def redraw(self) -> None:
        """Redraw every pane and the metrics."""
