"""The doors of the "Edit labels" folder: what it needs from its tab, and what its parts need from it.

:class:`EditHost` is everything :class:`~affviz.app.edit_panel.EditPanel` reads or calls on the browser tab that
owns it (a :class:`~affviz.app.tab.Tab` provides it): read-only properties and callbacks, in the manner of the
nerfstudio viewer's ``ControlPanel``. The panel touches nothing else of the tab, so the tab can change freely behind
it, and a test can drive the panel with a small fake.

:class:`PanelParts` is what the panel offers the modules it is split into (:mod:`affviz.app.edit_tools`,
:mod:`affviz.app.edit_saving`): they know the panel only through it, so knowledge points one way
(``tab → edit_panel → {edit_tools, edit_saving} → edit_controller``).

Threads: the panel runs every operation on the tab's :class:`~affviz.app.executor.TabExecutor` (``host.executor``),
so the host's callbacks are called from that thread unless a docstring says otherwise.
"""
from __future__ import annotations

from collections.abc import Callable, Coroutine, Mapping
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    import viser

    from affviz.app.edit_controller import EditController
    from affviz.app.executor import TabExecutor
    from affviz.app.panes import View
    from affviz.core.sample import Sample
    from affviz.formats import Dataset

__all__ = ["EditHost", "PanelParts", "Prediction", "Button"]

Button = tuple[str, "Callable[[], object] | None"]   # a modal's button: its label and what it does (None: close)


class Prediction(Protocol):
    """A model's answer as the panel uses it ("Start from prediction")."""

    values: np.ndarray   # (N,) in [0, 1]
    query: str           # what it answered (the question, the image's name)


class EditHost(Protocol):
    """What the edit panel may read and call on its tab."""

    # --- read-only state ---------------------------------------------------------------------------------------
    @property
    def client(self) -> viser.ClientHandle:
        """The tab's browser: the panel adds its widgets, scene nodes and pointer callbacks there."""

    @property
    def dataset(self) -> Dataset: ...

    @property
    def executor(self) -> TabExecutor:
        """The tab's one thread: the panel's operations run there, in order with the tab's own jobs."""

    @property
    def read_only(self) -> bool:
        """The server was started with ``--read-only``."""

    @property
    def peer(self) -> str:
        """The address the tab connected from (recorded with every save's author)."""

    @property
    def sample(self) -> Sample | None:
        """The sample the panes show."""

    @property
    def photo(self) -> np.ndarray | None:
        """The shown picture's RGB as the panes draw it, (H, W, 3) uint8 (Fill by colour); None for a 3D sample."""

    @property
    def affordance(self) -> str:
        """The affordance the panes show (Browse → Affordance)."""

    @property
    def answers(self) -> Mapping[str, Prediction]:
        """The models' answers for the shown sample, by model name."""

    @property
    def threshold(self) -> float:
        """View → Threshold (binarising, "Fill stops at: label edge")."""

    @property
    def point_size(self) -> float:
        """View → Point size, in the panes' frame (picking tolerances)."""

    @property
    def gt_node(self) -> str:
        """The scene name of the ground-truth pane's object frame (nodes under it follow the pane)."""

    # --- the panes ---------------------------------------------------------------------------------------------
    def gt_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), wxyz (4,)) of the ground-truth pane's object frame in the world, as drawn now."""

    def colors_of(self, view: View) -> np.ndarray:
        """(N, 3) uint8: the colours the panes draw ``view`` in, in the tab's style."""

    def recolour_gt(self, colors: np.ndarray) -> None:
        """Mid-stroke: give the drawn ground-truth points these colours (nothing else is redrawn)."""

    def redraw(self) -> None:
        """Redraw every pane and the metrics."""

    def hold_rest_pose(self, editing: bool) -> None:
        """Editing started (True) or stopped. Labels are stored, and edited, on the points as stored (the object at
        rest): at the start an articulated object goes back to that pose and its joint sliders stay disabled until
        editing stops."""

    # --- messages and navigation -------------------------------------------------------------------------------
    def notify(self, title: str, body: str, *, error: bool = False) -> None: ...

    def show_sample(self) -> None:
        """Show the entry the list is on (the panel had held it back: see ``EditPanel.intercept_leave``)."""

    def return_to(self, sample_id: str, affordance: str) -> None:
        """Point the list and the Affordance choice back at (``sample_id``, ``affordance``) — the panes still show
        it — without showing anything."""

    def reread_sample(self, sample_id: str) -> None:
        """A channel of ``sample_id`` was written: if the tab shows it, read it again (no redraw)."""

    def refresh_affordances(self) -> None:
        """The vocabulary or the labelled samples changed: the Affordance choices and the list follow."""

    def affordance_added(self, name: str) -> bool:
        """``name`` was added to the dataset's vocabulary: every tab offers it. False when it was known already."""

    def broadcast_saved(self, sample_id: str, affordance: str, what: str) -> None:
        """This tab wrote (``sample_id``, ``affordance``): tell every other tab (``what`` says how, for a message)."""

    def live_draft_keys(self) -> set[str]:
        """The draft keys of the other open tabs' panels (their drafts are theirs: not offered here)."""

    def ground_now(self) -> None:
        """Ask the models now, as the Ask folder's Ground button (errors become messages)."""


class PanelParts(Protocol):
    """What :class:`~affviz.app.edit_panel.EditPanel` offers the parts it is made of."""

    host: EditHost
    ctl: EditController
    enabled: bool

    def run(self, fn: Callable[[], object], *, redraw: bool = True) -> None:
        """Queue ``fn`` on the tab's executor; a failure becomes a message; ``redraw``: redraw once the queue drains."""

    def changed(self, *, fast: bool = False) -> None:
        """On the executor: the values or the selection changed; redraw when the queue drains (``fast``: only the
        ground-truth pane's colours, mid-stroke)."""

    def live(self) -> bool:
        """Editing, and the panes still show the edited channel."""

    def queued(self, fn: Callable[[], object], *, redraw: bool = True) -> Callable[[Any], Coroutine[Any, Any, None]]:
        """A widget callback that queues ``fn`` with :meth:`run` (async: viser's loop runs such callbacks in the
        order the browser sent them; a thread-pool callback could overtake another)."""

    def open_modal(self, title: str, text: str, buttons: list[Button]) -> None: ...

    def update_status(self) -> None: ...

    def refresh_lists(self) -> None:
        """The Copy from / Prediction / History lists follow the shown sample, and the status too."""

    def enable(self) -> bool: ...

    def disable(self) -> None: ...
