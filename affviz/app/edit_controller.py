"""Editing one channel durably, without viser: :class:`EditController`.

The channel being edited is an :class:`~affviz.core.editing.UndoStack` (unlimited undo/redo) with the tools applied
to it and the bookkeeping that makes it durable. Every operation that changes the values is journaled at once as a
*draft* (``Dataset.put_draft``: SQLite WAL, ``synchronous=FULL``; a brush stroke at its end) before the method
returns, so a crash loses no acknowledged operation; **Save** writes the values back through
``Dataset.save_labels(..., expected_version=<version when editing began>)`` and drops the draft. The browser's
"Edit labels" folder (:mod:`affviz.app.edit_panel`) and scripts call the same methods.
"""
from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Set
from datetime import datetime
from typing import TYPE_CHECKING

import numpy as np

from affviz.core.editing import (
    BrushMode, Camera, Falloff, PointIndex, SelectionMode, Step, UndoStack, apply_to_selection, binarize, box_select,
    brush, fill_region, grow, pick_ray, select_similar_color, shrink, smooth,
)
from affviz.core.errors import AffvizError
from affviz.store import Draft, Edit

if TYPE_CHECKING:
    from affviz.core.sample import Sample
    from affviz.formats import Dataset

__all__ = ["EditController", "history_label", "plural"]


def history_label(e: Edit) -> str:
    """One History entry: the channel's version and the journal id first, then when, who, how (and the note)."""
    note = f" · {' '.join(e.note.split())[:48]}" if e.note else ""
    return (f"v{e.version} · #{e.id} · {datetime.fromtimestamp(e.time):%Y-%m-%d %H:%M:%S} · {e.author or '?'} · "
            f"{e.tool or '?'}{note}")


def plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


# ------------------------------------------------------------------------------------------------------------


class EditController:
    """The state and operations of editing one label channel, with every change journaled as a draft.

    ``dataset``: the shared :class:`~affviz.formats.Dataset`; ``key``: this editor's session key in the drafts table
    (one per browser tab); ``author``: written with drafts and saves. Thread-safe (one re-entrant lock); every method
    that changes the values returns once the draft is on disk — except inside a stroke, which is journaled by
    :meth:`end_stroke`.
    """

    def __init__(self, dataset: Dataset, *, key: str | None = None, author: str = ""):
        self.ds = dataset
        self.key = key or uuid.uuid4().hex
        self.author = author
        self.lock = threading.RLock()
        self.sample_id: str | None = None
        self.affordance: str | None = None
        self.stack: UndoStack | None = None
        self.index: PointIndex | None = None
        self.base_version = 0              # journal id of the channel's newest edit when editing began (conflicts)
        self.base_number = 0               # ... and the channel's own version number (1, 2, 3 ...) it is
        self.selection: np.ndarray | None = None
        self._stroke: str | None = None
        self._saved_depth = 0              # undo depth at the last save ...
        self._off_path = 0                 # ... plus steps that branched away from it (for the "unsaved" count)
        self.last_draft: Draft | None = None
        self.journal_ms: list[float] = []  # how long each draft write took (bench)

    # --- state ---------------------------------------------------------------------------------------------
    @property
    def active(self) -> bool:
        return self.stack is not None

    def editing(self, sample_id: str | None, affordance: str | None) -> bool:
        return self.stack is not None and (sample_id, affordance) == (self.sample_id, self.affordance)

    @property
    def values(self) -> np.ndarray:
        """(N,) the current (unsaved) values: a read-only live view."""
        return self.require_stack().values

    @property
    def dirty(self) -> bool:
        return self.stack is not None and self.stack.dirty

    @property
    def unsaved(self) -> int:
        """How many operations are not saved (0 when the values equal the saved ones)."""
        with self.lock:
            if self.stack is None or not self.stack.dirty:
                return 0
            return max(1, abs(len(self.stack.history) - self._saved_depth) + self._off_path)

    @property
    def can_undo(self) -> bool:
        return self.stack is not None and self.stack.can_undo

    @property
    def can_redo(self) -> bool:
        return self.stack is not None and self.stack.can_redo

    def open(self, sample: Sample, affordance: str, points: np.ndarray) -> None:
        """Start editing ``affordance`` of ``sample``; ``points`` (N, 3) in the frame picking rays will be given in
        (the displayed points). Raises ReadOnlyError when the dataset cannot store this channel."""
        aff = self.ds.resolve_affordance(affordance)
        self.ds.check_writable(sample.id, aff)
        version, values = self._saved(sample.id, aff)
        index = PointIndex(points)
        with self.lock:
            self.sample_id, self.affordance = sample.id, aff
            self.stack = UndoStack(values)
            self.index = index
            self.base_version = version
            self.base_number = self._number(version)
            self.selection = None
            self._stroke = None
            self._saved_depth, self._off_path = 0, 0

    def _saved(self, sample_id: str, aff: str) -> tuple[int, np.ndarray]:
        """(version, values) of a channel as saved — by any tab or process, or by a program that rewrote the files
        (``Dataset.refresh`` journals that), not as some tab last drew it. The version is read after the files are
        checked and before the values: a save landing in between makes ours conflict; it is never overwritten."""
        self.ds.refresh([sample_id])
        version = self.ds.label_version(sample_id, aff)
        sample = self.ds.sample(sample_id)
        labels = sample.labels.get(aff)
        values = np.zeros(sample.num_points, np.float32) if labels is None else np.asarray(labels, np.float32)
        return version, values

    def _number(self, edit_id: int) -> int:
        """The channel's own version number that journal id ``edit_id`` made (0: the original)."""
        if not edit_id:
            return 0
        sid, aff = self.require_channel()
        return next((e.version or 0 for e in self.ds.channel_history(sid, aff) if e.id == edit_id), 0)

    @property
    def tools(self) -> list[str]:
        """The tools of the unsaved steps that are still in effect (an undone step is not listed; "undo" when the
        values went back behind the last save)."""
        with self.lock:
            if self.stack is None:
                return []
            kept = list(dict.fromkeys(self.stack.history[self._saved_depth:]))
            if self._off_path or len(self.stack.history) < self._saved_depth:
                kept.append("undo")
            return kept

    def close(self) -> None:
        """Stop editing (unsaved values stay in the drafts table: they are offered back the next time)."""
        with self.lock:
            if self._stroke is not None:
                self.end_stroke()
            self.stack = self.index = self.selection = None
            self.sample_id = self.affordance = None

    # --- journaling ----------------------------------------------------------------------------------------
    def _changed(self, step: Step | None, tool: str, *, depth_before: int) -> bool:
        """Bookkeeping after one undoable step; journals the draft. True when the values changed."""
        if step is None:
            return False
        if depth_before < self._saved_depth:       # a new branch behind the save point: the saved state is off it
            self._off_path += self._saved_depth - depth_before
            self._saved_depth = depth_before
        self._journal(tool)
        return True

    def _journal(self, tool: str) -> None:
        """Make the drafts table hold exactly the unsaved state: the values when dirty, nothing when not."""
        t = time.perf_counter()
        stack, (sid, aff) = self.require_stack(), self.require_channel()
        if stack.dirty:
            self.last_draft = self.ds.put_draft(self.key, sid, aff, stack.values, base_version=self.base_version,
                                                operations=self.unsaved, author=self.author or None, tool=tool)
        else:
            self.ds.discard_draft(self.key, sid, aff)
            self.last_draft = None
        self.journal_ms.append((time.perf_counter() - t) * 1e3)

    def require_stack(self) -> UndoStack:
        """The open channel's undo stack; AffvizError (a message for the page) when nothing is being edited."""
        if self.stack is None:
            raise AffvizError("not editing: tick 'Edit labels' first")
        return self.stack

    def require_index(self) -> PointIndex:
        """The edited points' index (open channels only)."""
        if self.index is None:
            raise AffvizError("not editing: tick 'Edit labels' first")
        return self.index

    def require_channel(self) -> tuple[str, str]:
        """(sample id, affordance) of the open channel."""
        if self.sample_id is None or self.affordance is None:
            raise AffvizError("not editing: tick 'Edit labels' first")
        return self.sample_id, self.affordance

    def _step(self, new_values: np.ndarray, tool: str, indices: np.ndarray | None = None, note: str = "") -> bool:
        with self.lock:
            s = self.require_stack()
            depth = len(s.history)
            return self._changed(s.apply(new_values, tool=tool, indices=indices, note=note), tool, depth_before=depth)

    # --- picking -------------------------------------------------------------------------------------------
    def pick(self, origin, direction, *, tolerance: float | None = None) -> int | None:
        """The point a ray (in the edited points' frame) hits, or None."""
        return pick_ray(self.require_index(), origin, direction, tolerance=tolerance)

    def visible(self, camera: Camera | None) -> np.ndarray | None:
        return self.require_index().visible(camera) if camera is not None else None

    # --- brush ---------------------------------------------------------------------------------------------
    def begin_stroke(self, tool: str = "brush") -> None:
        with self.lock:
            s = self.require_stack()
            if self._stroke is not None:
                self.end_stroke()
            self._stroke_depth = len(s.history)
            s.begin_group(tool)
            self._stroke = tool

    def dab(self, center, *, radius: float, strength: float = 1.0, value: float = 1.0, falloff: Falloff = "smooth",
            mode: BrushMode = "set", mask: np.ndarray | None = None) -> np.ndarray:
        """One dab at ``center`` (a point index or a (3,) position); ``radius`` is a fraction of the object's size
        (bounding-box diagonal). Inside a stroke it joins the stroke; alone it is one journaled step. Returns the
        touched indices."""
        with self.lock:
            s = self.require_stack()
            index = self.require_index()
            new, idx = brush(s.values, index, center, radius=radius * index.size, strength=strength, value=value,
                             falloff=falloff, mode=mode, mask=mask)
            if self._stroke is not None:
                s.apply(new, tool=self._stroke, indices=idx)
            else:
                self._step(new, f"brush-{mode}", idx)
            return idx

    def end_stroke(self) -> bool:
        """Close the stroke: one undo step, journaled. True when it changed anything."""
        with self.lock:
            if self._stroke is None or self.stack is None:
                return False
            tool, self._stroke = self._stroke, None
            return self._changed(self.stack.end_group(), tool, depth_before=self._stroke_depth)

    @property
    def in_stroke(self) -> bool:
        return self._stroke is not None

    # --- selection -----------------------------------------------------------------------------------------
    def select_box(self, screen_min, screen_max, *, camera: Camera, visible_only: bool = True) -> int:
        """Replace the selection by the points in a screen rectangle (``camera`` in the points' frame)."""
        with self.lock:
            self.require_stack()
            sel = box_select(self.require_index(), screen_min, screen_max, camera=camera, visible_only=visible_only)
            self.selection = sel if sel.any() else None
            return int(sel.sum())

    def select_color(self, image: np.ndarray, seed: int, *, tolerance: float, contiguous: bool = True,
                     within_selection: bool = False) -> int:
        """Replace the selection by the pixels coloured like ``seed`` in ``image`` (the picture's (H, W, 3) RGB,
        0-255, one pixel per point): the magic wand. ``tolerance``: Euclidean RGB distance (0-255 per channel);
        ``contiguous``: only the region connected to the seed (4-neighbours); ``within_selection``: only inside the
        current selection. Returns how many pixels are selected."""
        with self.lock:
            self.require_stack()
            rgb = np.asarray(image)
            if rgb.ndim < 2 or rgb.shape[0] * rgb.shape[1] != self.require_index().n:
                raise AffvizError(f"fill by colour: the image has {rgb.shape[:2]} pixels but the channel "
                                  f"{self.require_index().n} points (only pictures have colours to fill by)")
            mask = None
            if within_selection:
                if self.selection is None:
                    raise AffvizError("'Within selection' is on but nothing is selected: select a box or "
                                      "polygon first")
                mask = self.selection
            sel = select_similar_color(rgb, int(seed), tolerance=tolerance, distance="rgb", contiguous=contiguous,
                                       mask=mask)
            self.selection = sel if sel.any() else None
            return int(sel.sum())

    def deselect(self) -> None:
        with self.lock:
            self.selection = None

    def grow_selection(self, steps: int = 1) -> int:
        with self.lock:
            if self.selection is not None:
                self.selection = grow(self.selection, self.require_index(), steps=steps)
            return self.selected

    def shrink_selection(self, steps: int = 1) -> int:
        with self.lock:
            if self.selection is not None:
                sel = shrink(self.selection, self.require_index(), steps=steps)
                self.selection = sel if sel.any() else None
            return self.selected

    @property
    def selected(self) -> int:
        return int(self.selection.sum()) if self.selection is not None else 0

    def apply_selection(self, mode: SelectionMode, value: float = 1.0) -> bool:
        """Set / add / subtract ``value`` on the selected points, or clear them (mode "clear")."""
        with self.lock:
            s = self.require_stack()
            if self.selection is None:
                raise AffvizError("nothing is selected: shift-drag a box over the ground-truth pane first")
            new, idx = apply_to_selection(s.values, self.selection, mode=mode, value=value)
            return self._step(new, f"selection-{mode}", idx)

    # --- whole channel -------------------------------------------------------------------------------------
    def smooth(self, *, iterations: int = 1, alpha: float = 0.5) -> bool:
        """Laplacian smoothing of the channel (of the selection only, when there is one)."""
        with self.lock:
            s = self.require_stack()
            return self._step(smooth(s.values, self.require_index(), iterations=iterations, alpha=alpha,
                                     mask=self.selection), "smooth")

    def binarize(self, threshold: float) -> bool:
        with self.lock:
            s = self.require_stack()
            return self._step(binarize(s.values, threshold=threshold), "binarize", note=f"at {threshold:g}")

    def fill(self, seed: int, *, threshold: float, value: float) -> bool:
        """Bucket fill: the connected region of ``seed`` on its side of ``threshold`` becomes ``value``."""
        with self.lock:
            s = self.require_stack()
            new, idx = fill_region(s.values, self.require_index(), seed, threshold=threshold, value=value)
            return self._step(new, "fill", idx)

    def set_values(self, values: np.ndarray, tool: str, note: str = "") -> bool:
        """Replace the whole channel (copy from another affordance, a model's prediction, reset) as one step."""
        with self.lock:
            s = self.require_stack()
            v = np.clip(np.asarray(values, dtype=np.float64).reshape(-1), 0.0, 1.0)
            if v.shape != (s.n,):
                raise AffvizError(f"{tool}: got {v.shape[0]} values for an object with {s.n} points")
            return self._step(v.astype(s.values.dtype), tool, note=note)

    def reset_to_saved(self) -> bool:
        with self.lock:
            s = self.require_stack()
            return self._step(s.saved, "reset")

    # --- undo / redo ---------------------------------------------------------------------------------------
    def undo(self) -> bool:
        with self.lock:
            s = self.require_stack()
            if self._stroke is not None:
                self.end_stroke()
            e = s.undo()
            if e is not None:
                self._journal("undo")
            return e is not None

    def redo(self) -> bool:
        with self.lock:
            s = self.require_stack()
            e = s.redo()
            if e is not None:
                self._journal("redo")
            return e is not None

    # --- saving --------------------------------------------------------------------------------------------
    def save(self, *, note: str | None = None, overwrite: bool = False) -> Edit | None:
        """Write the values into the dataset (journal first, then the format's own file). Raises ConflictError when
        someone saved the channel since editing began (unless ``overwrite``); None when there was nothing to save."""
        with self.lock:
            s = self.require_stack()
            if self._stroke is not None:
                self.end_stroke()
            if not s.dirty and not overwrite:
                return None
            values = s.values.copy()
            sid, aff = self.require_channel()
            edit = self.ds.save_labels(sid, aff, values, author=self.author or None, note=note or None,
                                       tool=", ".join(self.tools) or "edit",
                                       expected_version=None if overwrite else self.base_version)
            s.mark_saved()
            self.base_version, self.base_number = edit.id, edit.version or self._number(edit.id)
            self._saved_depth, self._off_path = len(s.history), 0
            self.ds.discard_draft(self.key, sid, aff)
            self.last_draft = None
            return edit

    def reload(self, sample: Sample | None = None) -> None:
        """Take the saved values (someone else's save) as the new start: the unsaved edits and their history go.
        They are read from the dataset again (``sample``, the caller's copy, is not needed)."""
        with self.lock:
            if self.stack is None:
                return
            sid, aff = self.require_channel()
            self.base_version, values = self._saved(sid, aff)
            self.base_number = self._number(self.base_version)
            self.stack = UndoStack(values)
            self._stroke = None
            self._saved_depth, self._off_path = 0, 0
            self.ds.discard_draft(self.key, sid, aff)
            self.last_draft = None

    def discard(self) -> None:
        """Drop the unsaved edits: back to the saved values (one undoable step), and no draft."""
        with self.lock:
            if self.stack is None:
                return
            if self._stroke is not None:
                self.end_stroke()
            self.reset_to_saved()
            self.ds.discard_draft(self.key, *self.require_channel())
            self.last_draft = None

    # --- recovery ------------------------------------------------------------------------------------------
    def recoverable(self, sample: Sample, affordance: str, *, exclude: Set[str] = frozenset()
                    ) -> tuple[Draft, np.ndarray] | None:
        """The newest draft of this channel that is not being edited — left by a session not in ``exclude`` (the
        other live tabs), or by this one before it stopped editing — and that differs from the saved values; drafts
        that equal them (a crash between save and discard) are deleted."""
        try:
            aff = self.ds.resolve_affordance(affordance)
        except AffvizError:
            return None
        saved = sample.labels.get(aff)
        for d in self.ds.drafts(sample.id, aff):
            if d.session in exclude or (d.session == self.key and self.editing(sample.id, aff)):
                continue
            values = self.ds.draft_values(d)
            if values is None:
                continue
            if values.shape[0] != sample.num_points or (saved is not None and np.array_equal(values, saved)):
                try:
                    self.ds.discard_draft(d.session, d.sample_id, d.affordance)
                except AffvizError:
                    pass
                continue
            return d, values
        return None

    def recover(self, draft: Draft, values: np.ndarray) -> None:
        """Adopt another session's draft: its values become one undoable step here, with its version as the base
        (so a save conflicts if someone saved since); it is re-journaled under this key before the old one goes."""
        with self.lock:
            s = self.require_stack()
            if (draft.sample_id, draft.affordance) != (self.sample_id, self.affordance):
                raise AffvizError("that draft belongs to another sample or affordance")
            depth = len(s.history)
            edit = s.apply(np.asarray(values, s.values.dtype), tool="recover")
            self.base_version = draft.base_version
            self.base_number = self._number(draft.base_version)
            if edit is not None:
                self._off_path += max(0, draft.operations - 1)
                self._changed(edit, "recover", depth_before=depth)
            if draft.session != self.key:  # (this key's row now holds the recovered values)
                self.ds.discard_draft(draft.session, draft.sample_id, draft.affordance)
            elif edit is None:
                self._journal("recover")
