"""Editing mode: hand-correct the ground truth of the current (sample, affordance) in the browser.

:class:`EditPanel` is the "Edit labels" folder of one browser tab: the Edit labels toggle, the status, the author,
the modals, the drawing of the edited ground-truth pane, and the hooks its tab calls. It knows the tab only through
:class:`~affviz.app.edit_host.EditHost` (read-only properties and callbacks), and is made of two parts that know
it only through :class:`~affviz.app.edit_host.PanelParts`:

- :mod:`affviz.app.edit_tools` — the brush, selection and fill tools and the pointer gestures on the GT pane;
- :mod:`affviz.app.edit_saving` — Save, autosave, the History folder, conflicts and drafts.

What they do to the labels goes through an :class:`~affviz.app.edit_controller.EditController`. Hotkeys go through
viser's command palette (B / X / M brush modes, L polygon, F fill, 9 / 0 brush size, ctrl+Z / ctrl+Y, Enter).

Threads: every widget, pointer and camera callback runs on viser's event loop (they are ``async``, so they run in
the order the browser sent them) and only queues work on the tab's executor (``host.executor``), one thread that
runs it in order; the redraw after a batch of operations runs there when its queue drains. Assignments the panel
makes to its own widgets call their callbacks too, with ``event.client`` None: those callbacks ignore them.
"""
from __future__ import annotations

import getpass
import os
import threading
import traceback
from collections.abc import Callable, Coroutine
from dataclasses import replace
from datetime import datetime
from typing import TYPE_CHECKING, Any

import numpy as np
import viser

from affviz.app.edit_controller import EditController, plural
from affviz.app.edit_host import Button, EditHost
from affviz.app.edit_saving import EditSaving
from affviz.app.edit_tools import EditTools
from affviz.app.text import clean_name, md_code, md_escape
from affviz.core.errors import AffvizError, ReadOnlyError

if TYPE_CHECKING:
    from viser._gui_handles import GuiModalHandle   # (viser 1.1 does not export it)

    from affviz.app.panes import View

__all__ = ["EditHost", "EditPanel", "default_author"]

SELECTION_TINT = np.array([0, 190, 255], dtype=np.float64)   # selected points are drawn blended with this cyan
AUTHOR_KEY = "affviz-author"   # this browser's author name, in its local storage


def default_author() -> str:
    try:
        return os.environ.get("AFFVIZ_AUTHOR") or getpass.getuser()
    except Exception:  # noqa: BLE001 — no user name (containers): the field stays empty
        return ""


def _is_loopback(address: str) -> bool:
    from affviz.app.access import is_loopback

    return is_loopback(address)


class EditPanel:
    """The "Edit labels" folder of one tab and everything it does to the scene. Created by the tab (its host)."""

    def __init__(self, host: EditHost):
        self.host = host
        self.client = host.client
        self.ds = host.dataset
        self.peer = host.peer
        # The server's login name is a fair default only for tabs on this machine.
        self._typed_author = default_author() if _is_loopback(self.peer) else ""
        self.ctl = EditController(self.ds, author=self.attributed(self._typed_author))
        self.enabled = False
        self._modal: GuiModalHandle | None = None
        self._pending_full = False
        self._pending_fast = False
        self._closed = False
        self._commands: list = []
        self.tools = EditTools(self)
        self.saving = EditSaving(self)
        self._build_gui()
        host.executor.on_idle(self._flush)
        # Its own thread, once: reading the browser's storage waits for the page's answer.
        threading.Thread(target=self._load_author, name="affviz-author", daemon=True).start()

    @property
    def draft_key(self) -> str:
        """This tab's key in the drafts table."""
        return self.ctl.key

    # --- errors and messages -------------------------------------------------------------------------------
    def attributed(self, typed: str) -> str:
        """The author recorded for what this tab writes: the typed name (one line, no parentheses) and, always,
        the connection it came from — ``"ana (via 127.0.0.1, tab 3)"`` — so a name typed in the Author field
        cannot pass for someone else's edits. ``tab`` is viser's client number, counted from 0 per server run."""
        via = f"via {self.peer}, tab {self.client.client_id}"
        name = clean_name(typed)
        return f"{name} ({via})" if name else f"({via})"

    def _failed(self, exc: BaseException) -> None:
        if isinstance(exc, AffvizError):
            self.host.notify("Cannot do that", str(exc), error=True)
        else:
            traceback.print_exception(exc)
            self.host.notify("Unexpected error", f"{type(exc).__name__}: {exc}", error=True)

    # --- running operations (PanelParts) -------------------------------------------------------------------
    def run(self, fn: Callable[[], object], *, redraw: bool = True) -> None:
        """Any thread: queue ``fn`` on the tab's executor, in order with the pointer events; a failure becomes a
        message; ``redraw``: redraw once the queue drains."""
        if self._closed:
            return

        def job() -> None:
            try:
                fn()
            except Exception as exc:  # noqa: BLE001 — shown in the page; the editor keeps working
                self._failed(exc)
                return
            if redraw:
                self.changed()
        try:
            self.host.executor.submit(job)
        except RuntimeError:   # the tab's executor is shut down: the tab is closing
            pass

    def queued(self, fn: Callable[[], object], *, redraw: bool = True) -> Callable[[Any], Coroutine[Any, Any, None]]:
        async def callback(_event=None) -> None:
            """viser's loop: queues the operation on the tab's executor."""
            self.run(fn, redraw=redraw)
        return callback

    def changed(self, *, fast: bool = False) -> None:
        if fast:
            self._pending_fast = True
        else:
            self._pending_full = True
        self.saving.changed()

    def live(self) -> bool:
        s = self.host.sample
        return self.enabled and s is not None and self.ctl.editing(s.id, self.host.affordance)

    # --- GUI -----------------------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.client.gui
        with gui.add_folder("Edit"):
            self.toggle = gui.add_checkbox("Edit labels", False,
                                           hint="Edit the ground truth of this sample and affordance (left pane)")
            self.status = gui.add_markdown("")
            # Kept in this browser (its local storage) and shown in the status: every save says who made it.
            self.author = gui.add_text("Author", self._typed_author,
                                       hint="kept in this browser; recorded with this tab's address: "
                                            "'NAME (via ADDRESS, tab N)'")
            self.tools_folder = gui.add_folder("Editing tools", visible=False)
        with self.tools_folder:
            self.tools.build(gui)
            self.saving.build(gui)
            with gui.add_folder("Affordances", expand_by_default=False):
                self.new_aff = gui.add_text("New affordance", "", hint="a name to label samples for (native "
                                            "affviz datasets keep it in affviz.json)")
                self.add_aff_btn = gui.add_button("Add affordance", icon=viser.Icon.PLUS)
            self.saving.build_start_over(gui)

        async def on_toggle(event) -> None:
            """viser's loop: a user's tick or untick is queued (the panel's own assignments are ignored)."""
            if event.client is None:
                return
            want = bool(self.toggle.value)
            self.run(lambda: self.enable() if want else self._stop(), redraw=False)

        async def on_author(event) -> None:
            """viser's loop: a typed author name is recorded (the name read from the browser records itself)."""
            if event.client is not None:
                self.run(self._author_typed, redraw=False)

        async def on_camera(_camera) -> None:
            """viser's loop: the brush cursor follows the camera."""
            self.tools.camera_moved()

        async def on_enter(_event) -> None:
            """viser's loop: Enter closes an open polygon (editing), else grounds — as the Ask folder's button."""
            if self.enabled and self.tools.polygon is not None:
                self.run(self.tools.close_polygon)
            else:
                self.run(self.host.ground_now, redraw=False)

        self.toggle.on_update(on_toggle)
        self.author.on_update(on_author)
        # A name typed before that callback was registered (a fast client: the field was sent above) changed the
        # field only, and the edits would be recorded under the default name: adopt it now.
        if self.author.value != self._typed_author:
            self.run(self._author_typed, redraw=False)
        self.add_aff_btn.on_click(self.queued(self._add_affordance, redraw=False))
        # Hotkeys (viser 1.1's command palette; the page ignores them while a text field has the focus).
        try:
            for label, key, mod, fn in self.tools.hotkeys():
                c = gui.add_command(label, hotkey=key, modifier=mod, disabled=True)
                c.on_trigger(self._command(fn))
                self._commands.append(c)
            # Enter is always on: it closes an open polygon, else it grounds (the Ask folder's button).
            gui.add_command("Ground / close the polygon", hotkey="enter").on_trigger(on_enter)
        except Exception:  # noqa: BLE001 — no command palette: the buttons remain
            self._commands = []
        self.client.camera.on_update(on_camera)

    def _command(self, fn: Callable[[], object]) -> Callable[[Any], Coroutine[Any, Any, None]]:
        async def callback(_event=None) -> None:
            """viser's loop: a tool's hotkey, queued while editing."""
            if self.enabled:
                self.run(fn)
        return callback

    # --- turning editing on and off ------------------------------------------------------------------------
    def _set_toggle(self, value: bool) -> None:
        self.toggle.value = value   # (its callback sees client None: not a user's tick)

    def _stop(self) -> None:
        """Unticking "Edit labels": with unsaved edits, ask first (Save / Discard / Keep editing)."""
        ctl = self.ctl
        if not ctl.dirty:
            self.disable()
            return
        self._set_toggle(True)
        n, sid, aff = ctl.unsaved, ctl.sample_id, ctl.affordance

        def discard() -> None:
            ctl.discard()
            self.disable()

        self.open_modal(
            "Unsaved edits",
            f"**{plural(n, 'unsaved change')}** to the **{md_escape(aff)}** labels of {md_code(sid)}. Save them "
            "before you stop editing?",
            [("Save", lambda: self.saving.save(then=self.disable)), ("Discard", discard), ("Keep editing", None)])

    def enable(self) -> bool:
        """Start editing the current (sample, affordance); False (with a message) where that is refused."""
        host = self.host
        if host.read_only:
            self._set_toggle(False)
            host.notify("Read-only", "This server was started with --read-only: labels cannot be edited here.",
                        error=True)
            return False
        if host.sample is None:
            self._set_toggle(False)
            return False
        try:
            self._open_current()
        except AffvizError as exc:
            self._set_toggle(False)
            host.notify("Cannot edit these labels", str(exc), error=True)
            return False
        if not self.enabled:
            host.hold_rest_pose(True)   # the brush works on the stored (rest-pose) points: show the object there
            self.enabled = True
            self.tools.start()
        self._show_tools(True)
        self.refresh_lists()
        self.changed()
        return True

    def disable(self) -> None:
        """Stop editing (without asking: see :meth:`_stop`). Unsaved values stay in the drafts table and are
        offered back the next time this channel is shown."""
        self.ctl.close()
        was = self.enabled
        self.enabled = False
        self.tools.stop()
        self._show_tools(False)
        if was:
            self.host.hold_rest_pose(False)
        self.changed()

    def _show_tools(self, on: bool) -> None:
        """The toggle, the tools folder and the editing hotkeys follow whether editing is on."""
        self._set_toggle(on)
        self.tools_folder.visible = on
        for c in self._commands:
            c.disabled = not on

    def _open_current(self) -> None:
        from affviz.app.panes import normalise

        s, aff = self.host.sample, self.host.affordance
        if s is None:
            raise AffvizError("no sample is shown")
        if self.ctl.editing(s.id, aff):
            return
        if self.ctl.dirty:  # (only reached when leaving without asking: the draft stays in the journal)
            self.ctl.close()
        shown, _ = normalise(s.points, picture=s.is_image)
        self.ctl.open(s, aff, shown)
        self.tools.channel_opened(s, shown)

    # --- modals --------------------------------------------------------------------------------------------
    def open_modal(self, title: str, text: str, buttons: list[Button]) -> None:
        if self._modal is not None:
            try:
                self._modal.close()
            except Exception:  # noqa: BLE001
                pass
        gui = self.client.gui
        modal = gui.add_modal(title)
        self._modal = modal
        with modal:
            gui.add_markdown(text)
            for label, fn in buttons:
                b = gui.add_button(label)

                async def click(_event, fn=fn, modal=modal) -> None:
                    """viser's loop: the button's answer is queued on the tab's executor."""
                    self.run(lambda: self._answered(modal, fn))
                b.on_click(click)

    def _answered(self, modal, fn: Callable[[], object] | None) -> None:
        if self._modal is modal:
            self._modal = None
        try:
            modal.close()
        except Exception:  # noqa: BLE001 — closed already
            pass
        if fn is not None:
            fn()

    # --- the tab's hooks -----------------------------------------------------------------------------------
    def edited_gt(self) -> np.ndarray | None:
        """Any thread (the tab's redraw): the values the ground-truth pane and the metrics use while this channel
        is edited, else None."""
        if not self.live():
            return None
        return np.array(self.ctl.values, copy=True)

    def decorate_gt(self, view: View) -> View:
        """Any thread (the tab's redraw): the GT pane while editing, "· N unsaved changes" in its title and the
        selection tinted."""
        if not self.live():
            return view
        self.tools.predictions_changed()
        n = self.ctl.unsaved
        title = view.title + (f" · {plural(n, 'unsaved change')}" if n else " · editing")
        sel = self.ctl.selection
        if sel is None:
            return replace(view, title=title, caption="")
        colors = self.host.colors_of(view).astype(np.float64)
        colors[sel] = 0.5 * colors[sel] + 0.5 * SELECTION_TINT
        # A picture's colours are already blended with its photo: without values the panes draw them as they are
        # (with them the photo would cover the tint wherever the value is 0).
        values = None if self.host.photo is not None else view.values
        return replace(view, title=title, caption=f"{self.ctl.selected} selected", kind="colors",
                       colors=colors.astype(np.uint8), values=values, scale=view.scale or view.kind)

    def intercept_leave(self, sample_id: str, affordance: str) -> bool:
        """Any thread (called first by the tab's ``show_sample``, with the entry it is about to show): True, and a
        Save / Discard / Stay modal queued, when that would leave a channel with unsaved edits."""
        ctl = self.ctl
        if not self.enabled or not ctl.dirty:
            return False
        if (sample_id, affordance) == (ctl.sample_id, ctl.affordance):
            return False
        n, (sid, aff) = ctl.unsaved, ctl.require_channel()

        def go() -> None:
            self.host.show_sample()

        def discard() -> None:
            ctl.discard()
            ctl.close()
            go()

        self.run(lambda: self.open_modal(
            "Unsaved edits",
            f"**{plural(n, 'unsaved change')}** to the **{md_escape(aff)}** labels of {md_code(sid)}. Save them "
            "before leaving?",
            [("Save", lambda: self.saving.save(then=go)), ("Discard", discard),
             ("Stay", lambda: self.host.return_to(sid, aff))]), redraw=False)
        return True

    def sample_shown(self) -> None:
        """Any thread (called last by the tab's ``show_sample``): the executor follows the new (sample,
        affordance) and offers its drafts back."""
        self.run(self._after_show, redraw=False)

    def _after_show(self) -> None:
        if self.host.sample is None:
            return
        self.saving.sample_shown()      # a sample switch: the deferred file rewrites go now
        if self.enabled:
            try:
                self._open_current()
            except AffvizError as exc:
                self.disable()
                self.host.notify("Editing stopped", str(exc), error=True)
            self.refresh_lists()
            self.changed()              # the pane shows the channel being edited now
        else:
            self.update_status()        # (browsing only: no redraw, the tab has just drawn)
        if not self.host.read_only:
            self.saving.offer_drafts()

    def on_saved_elsewhere(self, sample_id: str, affordance: str | None, what: str) -> None:
        """Any thread (``App.broadcast_saved``): another tab or process wrote that channel (None: the files of
        that sample changed on disk)."""
        self.saving.on_saved_elsewhere(sample_id, affordance, what)

    def predictions_changed(self) -> None:
        """Any thread: a model answered; the "Prediction" dropdown follows the tab's answers."""
        self.tools.predictions_changed()

    def close(self) -> None:
        """Any thread (the tab closing, before it shuts its executor down): no more work is queued; the drafts stay
        in the journal, offered to the next tab."""
        self._closed = True
        self.saving.close()
        with self.ctl.lock:
            if self.ctl.in_stroke:
                self.ctl.end_stroke()

    # --- drawing -------------------------------------------------------------------------------------------
    def _flush(self) -> None:
        """On the executor, after a batch of jobs: redraw everything (or, mid-stroke, only the GT pane's
        colours)."""
        if self._pending_full:
            self._pending_full = self._pending_fast = False
            self.host.redraw()
            self.update_status()
            self.tools.update_cursor()
        elif self._pending_fast:
            self._pending_fast = False
            self._recolour_gt()

    def _recolour_gt(self) -> None:
        from affviz.app.panes import View

        gt = self.edited_gt()
        if gt is None:
            return
        self.host.recolour_gt(self.host.colors_of(self.decorate_gt(View("gt", "", gt))))

    def update_status(self) -> None:
        ctl = self.ctl
        if not self.enabled or not ctl.active:
            drafts = [] if self.host.read_only else self.saving.other_drafts()
            self.status.content = ("Read-only server: editing is off." if self.host.read_only else
                                   (f"Unsaved drafts in this dataset: {', '.join(drafts)}" if drafts else ""))
            return
        n = ctl.unsaved
        version = (f"version {ctl.base_number} (edit #{ctl.base_version})" if ctl.base_version else
                   "version 0 (the original)")
        parts = [f"Editing **{md_escape(ctl.affordance)}** of {md_code(ctl.sample_id)} · "
                 + (f"**{plural(n, 'unsaved change')}**" if n else "all saved")
                 + f" · {version} · as **{md_escape(ctl.author or '?')}**"]
        if self.tools.fill_armed:
            parts.append("Click a point of the left pane to fill its region.")
        if ctl.last_draft is not None:
            parts.append(f"Draft kept safe at {datetime.fromtimestamp(ctl.last_draft.time):%H:%M:%S}.")
        self.status.content = "  \n".join(parts)
        self.tools.update_status()

    def refresh_lists(self) -> None:
        if self.host.sample is None:
            return
        self.tools.refresh_lists()
        self.saving.refresh_history()
        self.update_status()

    # --- author and vocabulary -----------------------------------------------------------------------------
    def _author_typed(self) -> None:
        self.ctl.author = self.attributed(self.author.value)
        try:
            self.client.local_storage.set_item(AUTHOR_KEY, clean_name(self.author.value))
        except Exception:  # noqa: BLE001 — the tab is gone
            pass
        self.update_status()

    def _load_author(self) -> None:
        """Its own thread: this browser's author name from its local storage (set by an earlier tab), into the
        Author field."""
        try:
            name = clean_name(self.client.local_storage.get_item(AUTHOR_KEY, timeout=15.0) or "")
        except Exception:  # noqa: BLE001 — no storage (blocked, or the tab closed): the default stays
            return
        if name:
            self.author.value = name

            def adopt() -> None:
                self.ctl.author = self.attributed(name)
                self.update_status()
            self.run(adopt, redraw=False)

    def _add_affordance(self) -> None:
        if self.host.read_only:
            raise ReadOnlyError("this server was started with --read-only")
        text = self.new_aff.value.strip()
        if not text:
            raise AffvizError("type the new affordance's name first (e.g. 'hang')")
        name = self.ds.add_affordance(text)    # refused, with the reason, for formats with a fixed list
        known = not self.host.affordance_added(name)
        self.new_aff.value = ""
        self.host.notify("Affordance added" if not known else "Affordance known",
                         f"{name!r} is {'now' if not known else 'already'} in the list (Browse → Affordance): "
                         "choose it to label this sample for it.")
