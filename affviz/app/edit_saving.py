"""Saving, history and drafts of the "Edit labels" folder: :class:`EditSaving`.

It owns the Save folder (note, Save, autosave), the History folder (this channel's journaled versions, Restore /
Undo this edit), "Start over" (reset to saved), the conflict modal (someone saved since editing began), the offer to
recover drafts left by a closed tab or a stopped server, and telling the other tabs of a save (through the host:
``App.broadcast_saved``).

Threads: widget callbacks run on viser's event loop and only queue work; everything else runs on the tab's executor
(``host.executor``); :meth:`EditSaving.on_saved_elsewhere` may be called from any thread (another tab's executor,
the journal follower) and queues its work.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from datetime import datetime
from typing import TYPE_CHECKING

from affviz.app.edit_controller import history_label, plural
from affviz.app.text import md_code, md_escape
from affviz.core.errors import AffvizError, ConflictError, ReadOnlyError

if TYPE_CHECKING:
    from affviz.app.edit_host import PanelParts
    from affviz.app.executor import Cancel
    from affviz.store import Edit

__all__ = ["EditSaving", "ORIGINAL"]

ORIGINAL = "original (as first opened)"


class EditSaving:
    """Save, autosave, history, conflicts and drafts of one tab's panel."""

    def __init__(self, panel: PanelParts):
        self.panel = panel
        self.host = panel.host
        self.ds = panel.host.dataset
        self.ctl = panel.ctl
        self._history: dict[str, Edit] = {}
        self._history_of: tuple[str | None, str | None, int] = (None, None, 0)   # (sample, affordance, newest id)
        self._offered: set[tuple] = set()
        self._last_change = time.monotonic()
        self._autosave_timer: Cancel | None = None
        self.closed = False

    # --- widgets -----------------------------------------------------------------------------------------------
    def build(self, gui) -> None:
        """The Save and History folders (inside the panel's "Editing tools")."""
        q = self.panel.queued
        with gui.add_folder("Save"):
            self.note = gui.add_text("Note", "")
            self.save_btn = gui.add_button("Save", icon="device-floppy")
            self.autosave = gui.add_number("Autosave every (s, 0 = off)", 0, min=0, max=3600, step=5)
        with gui.add_folder("History"):
            # This channel's versions, newest first, down to the original; the buttons say what they do.
            self.history = gui.add_dropdown("Journaled edit", (ORIGINAL,))
            self.history_md = gui.add_markdown("")
            self.restore_btn = gui.add_button("Restore this version", icon="history",
                                              hint="the labels as they were after the chosen edit (ds.restore)")
            self.undo_edit_btn = gui.add_button("Undo this edit", icon="arrow-back-up",
                                                hint="the labels as they were just before the chosen edit "
                                                     "(ds.revert)")

        async def on_history_choice(event) -> None:
            """viser's loop: a user's choice is described (the list's own updates describe themselves)."""
            if event.client is not None:
                self.panel.run(self._describe_choice, redraw=False)

        async def on_autosave_every(event) -> None:
            """viser's loop: a new autosave period takes effect now."""
            if event.client is not None:
                self.panel.run(self._rearm_autosave, redraw=False)

        self.history.on_update(on_history_choice)
        self.autosave.on_update(on_autosave_every)
        self.save_btn.on_click(q(self.save))
        self.restore_btn.on_click(q(lambda: self._restore(undo=False)))
        self.undo_edit_btn.on_click(q(lambda: self._restore(undo=True)))

    def build_start_over(self, gui) -> None:
        """Far from Save, and it asks first: it throws away every unsaved edit."""
        with gui.add_folder("Start over"):
            self.reset_btn = gui.add_button("Reset to saved", icon="restore", color="red",
                                            hint="drop every unsaved edit (asks first)")
        self.reset_btn.on_click(self.panel.queued(self._ask_reset, redraw=False))

    # --- saving ------------------------------------------------------------------------------------------------
    def save(self, *, overwrite: bool = False, then: Callable[[], None] | None = None, auto: bool = False) -> bool:
        """Save the edited channel. On a conflict: a modal offering Reload / Overwrite (an autosave only warns)."""
        ctl = self.ctl
        if not ctl.active:
            return False
        try:
            edit = ctl.save(note=self.note.value.strip() or None, overwrite=overwrite)
        except ConflictError:
            if auto:
                self.host.notify("Autosave stopped", "Someone else saved these labels since you began editing: "
                                 "save by hand to choose between their version and yours.", error=True)
                self.autosave.value = 0
                return False
            self._ask_conflict(then)
            return False
        if edit is None:
            if then is not None:
                then()
            return True
        self.note.value = ""
        sid, aff = ctl.require_channel()
        self.after_write(sid, aff, f"saved as version {edit.version} (edit #{edit.id})")
        if not auto:
            self.host.notify("Saved", f"{aff} of {sid}: version {edit.version} (edit #{edit.id})")
        if then is not None:
            then()
        return True

    def sample_shown(self) -> None:
        """On the executor, when the tab moved to another sample: the saves waiting to be coalesced into the
        dataset's files are written now, in the background (``Dataset.write_back_soon``; ``affviz serve``
        defers them, see ``Dataset.coalesce_writes``)."""
        self.ds.write_back_soon()

    def after_write(self, sid: str, aff: str, what: str) -> None:
        """After this tab wrote a channel: refresh this tab's sample and lists, and tell every other tab."""
        self.host.reread_sample(sid)
        self.panel.refresh_lists()
        self.panel.changed()
        who = self.ctl.author or "another tab"
        self.host.broadcast_saved(sid, aff, f"{who} {what}")   # (which samples are labelled for what may change)
        self.host.refresh_affordances()

    def on_saved_elsewhere(self, sid: str, aff: str | None, what: str) -> None:
        """Any thread: another tab or process wrote (``sid``, ``aff``) — ``aff`` None: the files of ``sid`` changed
        on disk — so the tab shows the new ground truth (keeping unsaved edits of that channel)."""
        def job() -> None:
            s = self.host.sample
            if aff is None and (s is None or s.id != sid):
                return
            self.host.refresh_affordances()     # the list of samples labelled for the shown affordance
            s = self.host.sample
            if s is None or s.id != sid:
                return
            self.host.reread_sample(sid)
            edited = aff if aff is not None else self.ctl.affordance
            if self.ctl.editing(sid, edited):
                if self.ctl.dirty:
                    self.host.notify("Saved elsewhere", f"{what}: {edited} of {sid}. Your unsaved edits are kept; "
                                     "saving them will ask whether to overwrite.")
                else:
                    self.ctl.reload()
                    self.host.notify("Saved elsewhere", f"{what}: {edited} of {sid}. The new labels are shown.")
            self.panel.refresh_lists()
            self.panel.changed()   # (only a tab showing that sample redraws)
        self.panel.run(job, redraw=False)

    def _ask_conflict(self, then: Callable[[], None] | None) -> None:
        sid, aff = self.ctl.require_channel()
        edits = self.ds.channel_history(sid, aff)
        latest = edits[-1] if edits else None
        by = latest.author if latest is not None else None
        theirs = f"version {latest.version}, edit #{latest.id}" if latest is not None else "version 0"
        mine = (f"version {self.ctl.base_number}, edit #{self.ctl.base_version}" if self.ctl.base_version else
                "version 0, the original")

        def reload() -> None:
            self.host.reread_sample(sid)
            self.ctl.reload()
            self.panel.changed()
            if then is not None:
                then()

        self.panel.open_modal(
            "Saved by someone else",
            f"The **{md_escape(aff)}** labels of {md_code(sid)} were saved{f' by **{md_escape(by)}**' if by else ''} "
            f"({theirs}) after you began editing ({mine}). Nothing was written.\n\n"
            "**Reload** shows their "
            "version and drops your unsaved edits; **Overwrite** saves yours over it.",
            [("Reload", reload), ("Overwrite", lambda: self.save(overwrite=True, then=then)), ("Cancel", None)])

    def _ask_reset(self) -> None:
        ctl = self.ctl
        ctl.require_stack()
        if not ctl.dirty:
            self.host.notify("Nothing to reset", "These labels have no unsaved edits.")
            return
        self.panel.open_modal(
            "Reset to saved?",
            f"This drops **{plural(ctl.unsaved, 'unsaved change')}** to the **{md_escape(ctl.affordance)}** labels "
            f"of {md_code(ctl.sample_id)} (Undo brings them back while this tab stays open).",
            [("Reset", lambda: ctl.reset_to_saved()), ("Cancel", None)])

    # --- autosave: a timer on the tab's executor, restarted by every change ---------------------------------------
    def _every(self) -> float:
        try:
            return float(self.autosave.value or 0)
        except (TypeError, ValueError):
            return 0.0

    def changed(self) -> None:
        """On the executor: the values changed; an autosave comes once they have rested for the chosen period."""
        self._last_change = time.monotonic()
        if self._autosave_timer is None:
            self._arm(self._every())

    def _arm(self, delay: float) -> None:
        if self.closed or self._every() <= 0:
            return
        try:
            self._autosave_timer = self.host.executor.after(max(0.0, delay), self._autosave_due)
        except RuntimeError:   # the tab's executor is shut down (the tab closed)
            self._autosave_timer = None

    def _rearm_autosave(self) -> None:
        """The period changed: the pending check is replaced by one at the new time."""
        if self._autosave_timer is not None:
            self._autosave_timer.cancel()
            self._autosave_timer = None
        self._arm(self._every() - (time.monotonic() - self._last_change))

    def _autosave_due(self) -> None:
        """On the executor, when the timer fires: save if the values have rested long enough, else wait more."""
        self._autosave_timer = None
        every, ctl = self._every(), self.ctl
        if self.closed or every <= 0 or not (self.panel.enabled and ctl.dirty):
            return
        rest = every - (time.monotonic() - self._last_change)
        if rest > 0 or ctl.in_stroke:
            self._arm(max(rest, 1.0 if ctl.in_stroke else 0.0))
            return
        self._last_change = time.monotonic()
        self.panel.run(lambda: self.save(auto=True))

    def close(self) -> None:
        self.closed = True
        if self._autosave_timer is not None:
            self._autosave_timer.cancel()
            self._autosave_timer = None

    # --- history -----------------------------------------------------------------------------------------------
    def refresh_history(self) -> None:
        """The History list follows the shown channel (newest first, then the original)."""
        s, aff = self.host.sample, self.host.affordance
        if s is None:
            return
        try:
            edits = list(reversed(self.ds.channel_history(s.id, aff)))
        except AffvizError:   # an affordance this dataset cannot store: no history
            edits = []
        self._history = {history_label(e): e for e in edits}
        self._history_of = (s.id, aff, edits[0].id if edits else 0)
        opts = (*self._history, ORIGINAL)
        if tuple(self.history.options) != opts:
            self.history.options = opts
            self.history.value = opts[0]  # the newest
        self._describe_choice()

    def _describe_choice(self) -> None:
        """Say, under the History list, what the chosen entry is and what each button would do with it."""
        e = self._history.get(self.history.value)
        if e is None:
            self.history_md.content = ("**Original**: the labels as first opened, before any journaled edit. "
                                       "*Restore this version* brings them back as a new edit "
                                       "(`ds.restore_original(sample, affordance)`).")
            self.undo_edit_btn.disabled = True
            return
        note = f"  \nNote: {md_escape(e.note)}" if e.note else ""
        self.history_md.content = (
            f"**Version {e.version}** (edit #{e.id}, {md_escape(e.tool or '?')}, {md_escape(e.status)}) by "
            f"**{md_escape(e.author or '?')}**{note}  \n*Restore this version*: restore the state after edit "
            f"#{e.id} (`ds.restore({e.id})`). *Undo this edit*: undo edit #{e.id}, back to the state before it, "
            f"version {(e.version or 0) - 1} (`ds.revert({e.id})`). Either is a new edit; nothing is deleted.")
        self.undo_edit_btn.disabled = False

    def _restore(self, *, undo: bool) -> None:
        """*Restore this version* / *Undo this edit* of the chosen History entry (the same as ``ds.restore`` /
        ``ds.revert``), refused if the channel was saved since the list was drawn."""
        if self.host.read_only:
            raise ReadOnlyError("this server was started with --read-only")
        sid, aff, latest = self._history_of
        if sid is None or aff is None:
            raise AffvizError("choose an entry in the History list first")
        if self.ctl.editing(sid, aff) and self.ctl.dirty:
            raise AffvizError("these labels have unsaved edits: save or discard them first")
        e = self._history.get(self.history.value)
        author = self.ctl.author or None
        try:
            if e is None:
                if undo:
                    raise AffvizError("the original is not an edit: there is nothing to undo")
                new = self.ds.restore_original(sid, aff, author=author, expected_version=latest)
                what = "restored the original (as first opened)"
            elif undo:
                new = self.ds.revert(e.id, author=author, expected_version=latest)
                what = f"undid edit #{e.id} (back to the state before it)"
            else:
                new = self.ds.restore(e.id, author=author, expected_version=latest)
                what = f"restored the state after edit #{e.id}"
        except ConflictError:
            self.panel.refresh_lists()
            raise AffvizError("these labels were saved by someone else since the History list was shown; it is "
                              "up to date now: choose again") from None
        if self.ctl.editing(sid, aff):
            self.ctl.reload()
        self.after_write(sid, aff, f"{what}: version {new.version} (edit #{new.id})")
        self.host.notify("Restored" if not undo else "Undone",
                         f"{aff} of {sid}: {what}, as version {new.version} (edit #{new.id}).")

    # --- drafts ------------------------------------------------------------------------------------------------
    def offer_drafts(self) -> None:
        """A draft of the shown channel left by a closed tab or a stopped server: a modal offers it back (once)."""
        s = self.host.sample
        if s is None:
            return
        found = self.ctl.recoverable(s, self.host.affordance, exclude=self.host.live_draft_keys())
        if found is None:
            return
        draft, values = found
        mark = (draft.session, draft.sample_id, draft.affordance, draft.time)
        if mark in self._offered:
            return
        self._offered.add(mark)
        when = datetime.fromtimestamp(draft.time).strftime("%Y-%m-%d %H:%M:%S")
        n = draft.operations

        def recover() -> None:
            if not self.panel.enabled and not self.panel.enable():
                return
            if not self.ctl.editing(draft.sample_id, draft.affordance):
                raise AffvizError("the sample changed: open it again to recover its draft")
            self.ctl.recover(draft, values)
            self.panel.changed()

        def discard() -> None:
            self.ds.discard_draft(draft.session, draft.sample_id, draft.affordance)
            self.panel.refresh_lists()

        self.panel.open_modal(
            f"Recover {plural(n, 'unsaved edit')}?",
            f"The **{md_escape(draft.affordance)}** labels of {md_code(draft.sample_id)} have "
            f"{plural(n, 'unsaved edit')}{f' by **{md_escape(draft.author)}**' if draft.author else ''} from {when} "
            f"(last tool: {md_escape(draft.tool or '?')}) that "
            "were never saved — the server stopped, or their tab was closed.",
            [("Recover", recover), ("Discard them", discard), ("Not now", None)])

    def other_drafts(self) -> list[str]:
        """Up to five unsaved drafts in this dataset not of an open tab (for the status line)."""
        live = self.host.live_draft_keys()
        try:
            return [f"{md_code(d.sample_id)} · {md_escape(d.affordance)}" for d in self.ds.drafts()
                    if d.session not in live][:5]
        except AffvizError:
            return []
