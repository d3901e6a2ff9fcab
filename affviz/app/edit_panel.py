"""Editing mode: hand-correct the ground truth of the current (sample, affordance) in the browser.

:class:`EditPanel` is the "Edit labels" folder of one browser tab (a :class:`~affviz.app.tab.Tab`): the widgets,
the pointer gestures, the modals, and the drawing of the edited ground-truth pane. What it does to the labels goes
through an :class:`~affviz.app.edit_controller.EditController`.

Gestures while editing (all on the ground-truth pane, the left one):

- click: one brush dab at the clicked point (or, after "Fill region (next click)", a region grown from it that stops
  at creases or the label edge; during "Polygon select", a corner of the polygon);
- ctrl/cmd-drag: a brush stroke (an invisible hit mesh over the pane receives the drag; one ray per update);
- shift-drag: box select; then Set / Add / Subtract / Clear, Grow / Shrink.

The brush ring under the pointer is drawn by the page (:mod:`affviz.app.brush_cursor`); hotkeys go through viser's
command palette (B / X / M brush modes, L polygon, F fill, 9 / 0 brush size, ctrl+Z / ctrl+Y, Enter).

Points are edited in the frame the panes draw them in (the stored points centred and scaled to the unit sphere by
:func:`affviz.app.panes.normalise`); the values are per point, so nothing needs converting back.
"""
from __future__ import annotations

import getpass
import os
import queue
import threading
import time
from collections.abc import Callable
from datetime import datetime
from typing import TYPE_CHECKING

import numpy as np

from affviz.app.text import clean_name, md_code, md_escape
from affviz.core.editing import (
    BRUSH_MODES, FALLOFFS, REGION_BOUNDS, Camera, apply_to_selection, box_select,
    depth_visible, grow_region, pick_ray, polygon_select, project, ray_to_frame, smooth,
)
from affviz.app.brush_cursor import cursor_html
from affviz.app.edit_controller import EditController, history_label, plural
from affviz.core.errors import AffvizError, ConflictError, ReadOnlyError

if TYPE_CHECKING:
    from affviz.app.panes import View
    from affviz.app.tab import Tab

__all__ = ["EditPanel", "default_author"]

SELECTION_TINT = np.array([0, 190, 255], dtype=np.float64)   # selected points are drawn blended with this cyan
CURSOR_COLOR = (0, 190, 255)


ORIGINAL = "original (as first opened)"
AUTHOR_KEY = "affviz-author"   # this browser's author name, in its local storage


def default_author() -> str:
    try:
        return os.environ.get("AFFVIZ_AUTHOR") or getpass.getuser()
    except Exception:  # noqa: BLE001 — no user name (containers): the field stays empty
        return ""


def _is_loopback(address: str) -> bool:
    from affviz.app.access import is_loopback

    return is_loopback(address)


# ------------------------------------------------------------------------------------------------------------
# The panel: one browser tab's Editing mode


class _Serial:
    """One thread that runs the panel's operations in order (pointer events, buttons); ``on_idle`` after a batch."""

    def __init__(self, name: str, on_error: Callable[[BaseException], None], on_idle: Callable[[], None]):
        self._q: queue.Queue = queue.Queue()
        self._on_error, self._on_idle = on_error, on_idle
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[[], object]) -> None:
        self._q.put(fn)

    def stop(self) -> None:
        self._q.put(None)

    def _run(self) -> None:
        while True:
            fn = self._q.get()
            if fn is None:
                return
            try:
                fn()
            except BaseException as exc:  # noqa: BLE001 — shown in the page; the editor keeps working
                self._on_error(exc)
            if self._q.empty():
                try:
                    self._on_idle()
                except BaseException as exc:  # noqa: BLE001
                    self._on_error(exc)


class EditPanel:
    """The "Edit labels" folder of one tab and everything it does to the scene. Created by the Tab."""

    def __init__(self, tab: "Tab"):
        self.s = tab
        self.app = tab.app
        self.ds = tab.ds
        self.client = tab.client
        self.peer = self.app.peer_of(self.client.client_id) if hasattr(self.app, "peer_of") else "unknown address"
        # The server's login name is a fair default only for tabs on this machine.
        self._typed_author = default_author() if _is_loopback(self.peer) else ""
        self.ctl = EditController(self.ds, author=self.attributed(self._typed_author))
        self.enabled = False
        self._fill_armed = False
        self._poly: list[np.ndarray] | None = None   # polygon select: its corners so far, in the GT pane's frame
        self._poly_node = None
        self._cursor_due = False                     # a cursor update is queued (camera messages come in bursts)
        self._cursor_sent = ""
        self._hit = None
        self._cursor = None
        self._cursor_at: np.ndarray | None = None
        self._modal = None
        self._offered: set[tuple] = set()
        self._pending_full = False
        self._pending_fast = False
        self._last_op = time.monotonic()
        self._closed = threading.Event()
        self._callbacks: list = []
        self._quiet = False
        self.serial = _Serial(f"affviz-edit-{self.client.client_id}", self._failed, self._flush)
        self._build_gui()
        threading.Thread(target=self._load_author, name="affviz-author", daemon=True).start()
        self._autosaver = threading.Thread(target=self._autosave_loop, name="affviz-autosave", daemon=True)
        self._autosaver.start()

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
            self.s.notify("Cannot do that", str(exc), error=True)
        else:
            import traceback

            traceback.print_exception(exc)
            self.s.notify("Unexpected error", f"{type(exc).__name__}: {exc}", error=True)

    def _do(self, fn: Callable[[], object], *, redraw: bool = True) -> Callable:
        """A GUI callback that runs ``fn`` on the editor's thread (in order with the pointer events)."""
        def cb(_event=None):
            if self._quiet:
                return

            def job():
                fn()
                self._last_op = time.monotonic()
                if redraw:
                    self._pending_full = True
            self.serial.submit(job)
        return cb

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
            self.tools = gui.add_folder("Editing tools", visible=False)
        self.toggle.on_update(lambda _: self._on_toggle())
        with self.tools:
            gui.add_markdown("Click: dab · ctrl/cmd-drag: stroke · shift-drag: box select  \n"
                             "Keys: **B** brush · **X** erase · **M** smooth · **L** polygon · **F** fill · "
                             "**9** / **0** smaller / larger brush · **ctrl+Z** / **ctrl+Y** undo / redo · "
                             "**Enter** Ground, or close the polygon")
            # The brush cursor is drawn by the page itself: viser sends no pointer-move events to the server.
            self.cursor = gui.add_html(cursor_html(None))
            with gui.add_folder("Brush"):
                self.mode = gui.add_dropdown("Brush mode", BRUSH_MODES, initial_value="set")
                self.radius = gui.add_slider("Radius (× object size)", 0.01, 0.5, 0.01, 0.08)
                self.strength = gui.add_slider("Strength", 0.0, 1.0, 0.05, 1.0)
                self.value = gui.add_slider("Target value", 0.0, 1.0, 0.05, 1.0)
                # Constant: a single click sets the whole dab (a smooth falloff leaves its outer half faint).
                self.falloff = gui.add_dropdown("Falloff", FALLOFFS, initial_value="constant")
                self.visible_only = gui.add_checkbox("Visible points only", True,
                                                     hint="only the points drawn in front (a depth test)")
            with gui.add_folder("Selection"):
                self.sel_md = gui.add_markdown("Nothing selected.")
                self.poly_btn = gui.add_button("Polygon select", icon="polygon",
                                               hint="click the corners, then 'Close polygon' (or Enter)")
                self.poly_ops = gui.add_button_group("Polygon", ("Close polygon", "Cancel"), visible=False)
                self.sel_ops = gui.add_button_group("On selection", ("Set", "Add", "Subtract", "Clear"))
                self.sel_grow = gui.add_button_group("Selection", ("Grow", "Shrink", "Deselect"))
            with gui.add_folder("Fill region"):
                self.fill_bound = gui.add_dropdown("Fill stops at", REGION_BOUNDS, initial_value="creases",
                                                   hint="creases: where the surface normals turn sharply; label "
                                                        "edge: where the value crosses the View threshold")
                self.fill_angle = gui.add_slider("Crease angle (°)", 5.0, 90.0, 5.0, 30.0)
                self.fill_btn = gui.add_button("Fill region (next click)")
            with gui.add_folder("Whole channel"):
                self.smooth_btn = gui.add_button("Smooth", hint="Laplacian smoothing of the channel")
                self.smooth_sel = gui.add_checkbox("Smooth selection only", False)
                self.binarize_btn = gui.add_button("Binarise at threshold",
                                                   hint="1 where the value >= the View threshold, else 0")
                self.copy_from = gui.add_dropdown("Copy from", ("(none)",))
                self.copy_btn = gui.add_button("Copy from affordance")
                self.pred_from = gui.add_dropdown("Prediction", ("(no answer yet)",))
                self.pred_btn = gui.add_button("Start from prediction")
            self.undo_btn = gui.add_button("Undo", icon="arrow-back-up")
            self.redo_btn = gui.add_button("Redo", icon="arrow-forward-up")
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
            with gui.add_folder("Affordances", expand_by_default=False):
                self.new_aff = gui.add_text("New affordance", "", hint="a name to label samples for (native "
                                            "affviz datasets keep it in affviz.json)")
                self.add_aff_btn = gui.add_button("Add affordance", icon="plus")
        self.author.on_update(lambda _: self._author_typed())
        self.history.on_update(lambda _: self._describe_choice())
        self.restore_btn.on_click(self._do(lambda: self._restore(undo=False)))
        self.undo_edit_btn.on_click(self._do(lambda: self._restore(undo=True)))
        self.add_aff_btn.on_click(self._do(self._add_affordance, redraw=False))
        self.sel_ops.on_click(lambda ev: self._do(lambda: self._selection_op(ev.target.value))())
        self.sel_grow.on_click(lambda ev: self._do(lambda: self._selection_change(ev.target.value))())
        self.smooth_btn.on_click(self._do(self._smooth))
        self.poly_btn.on_click(self._do(self._start_polygon, redraw=False))
        self.poly_ops.on_click(lambda ev: self._do(
            self._close_polygon if ev.target.value == "Close polygon" else self._cancel_polygon)())
        self.binarize_btn.on_click(self._do(lambda: self.ctl.binarize(float(self.s.threshold.value))))
        self.fill_btn.on_click(self._do(self._arm_fill, redraw=False))
        self.copy_btn.on_click(self._do(self._copy_from))
        self.pred_btn.on_click(self._do(self._from_prediction))
        self.undo_btn.on_click(self._do(lambda: self.ctl.undo()))
        self.redo_btn.on_click(self._do(lambda: self.ctl.redo()))
        self.save_btn.on_click(self._do(lambda: self.save()))
        for h in (self.radius, self.s.point_size):
            h.on_update(lambda _: self._do(self._update_cursor, redraw=False)())
        # Far from Save, and it asks first: it throws away every unsaved edit.
        with self.tools, gui.add_folder("Start over"):
            self.reset_btn = gui.add_button("Reset to saved", icon="restore", color="red",
                                            hint="drop every unsaved edit (asks first)")
        self.reset_btn.on_click(self._do(self._ask_reset, redraw=False))
        self._commands = []
        # Hotkeys (viser 1.1's command palette; the page ignores them while a text field has the focus). viser has
        # no "[" / "]" keys: 9 / 0, the digit keys above them, resize the brush. E and S would also move viser's
        # camera (W A S D Q E fly it), so erase is X and smooth is M (mean).
        tools = (("Brush (set)", "B", None, lambda: self._set_mode("set")),
                 ("Erase brush", "X", None, lambda: self._set_mode("erase")),
                 ("Smooth brush", "M", None, lambda: self._set_mode("smooth")),
                 ("Polygon select", "L", None, self._start_polygon),
                 ("Fill region (next click)", "F", None, self._arm_fill),
                 ("Smaller brush", "9", None, lambda: self._resize(1 / 1.25)),
                 ("Larger brush", "0", None, lambda: self._resize(1.25)),
                 ("Undo edit", "Z", "cmd/ctrl", self.ctl.undo),
                 ("Redo edit", "Y", "cmd/ctrl", self.ctl.redo),
                 ("Redo edit (shift)", "Z", "cmd/ctrl+shift", self.ctl.redo))
        try:
            for label, key, mod, fn in tools:
                c = gui.add_command(label, hotkey=key, modifier=mod, disabled=True)
                c.on_trigger(self._command(fn))
                self._commands.append(c)
            # Enter is always on: it closes an open polygon, else it grounds (the Ask folder's button).
            gui.add_command("Ground / close the polygon", hotkey="enter").on_trigger(lambda _e: self._enter())
        except Exception:  # noqa: BLE001 — no command palette: the buttons remain
            self._commands = []
        self.client.camera.on_update(lambda _cam: self._camera_moved())

    def _command(self, fn):
        def cb(_event=None):
            if self.enabled:
                self._do(fn)()
        return cb

    # --- turning editing on and off ------------------------------------------------------------------------
    def _set_toggle(self, value: bool) -> None:
        self._quiet = True
        try:
            self.toggle.value = value
        finally:
            self._quiet = False

    def _on_toggle(self) -> None:
        if self._quiet or self.s._building:
            return
        want = bool(self.toggle.value)
        self.serial.submit(lambda: self.enable() if want else self._stop())

    def _stop(self) -> None:
        """Unticking "Edit labels": with unsaved edits, ask first (Save / Discard / Keep editing)."""
        ctl = self.ctl
        if not ctl.dirty:
            self.disable()
            return
        self._set_toggle(True)
        n, sid, aff = ctl.unsaved, ctl.sample_id, ctl.affordance

        def discard():
            ctl.discard()
            self.disable()

        self._open_modal(
            "Unsaved edits",
            f"**{plural(n, 'unsaved change')}** to the **{md_escape(aff)}** labels of {md_code(sid)}. Save them "
            "before you stop editing?",
            [("Save", lambda: self.save(then=self.disable)), ("Discard", discard), ("Keep editing", None)])

    def enable(self) -> bool:
        """Start editing the current (sample, affordance); False (with a message) where that is refused."""
        s = self.s
        if self.app.read_only:
            self._set_toggle(False)
            s.notify("Read-only", "This server was started with --read-only: labels cannot be edited here.",
                     error=True)
            return False
        if s.sample is None:
            self._set_toggle(False)
            return False
        try:
            self._open_current()
        except AffvizError as exc:
            self._set_toggle(False)
            s.notify("Cannot edit these labels", str(exc), error=True)
            return False
        if not self.enabled:
            self.enabled = True
            self._register_pointer()
        self._set_toggle(True)
        self.tools.visible = True
        for c in self._commands:
            c.disabled = False
        self._refresh_lists()
        self._pending_full = True
        return True

    def disable(self) -> None:
        """Stop editing (without asking: see :meth:`_stop`). Unsaved values stay in the drafts table and are
        offered back the next time this channel is shown."""
        self.ctl.close()
        self.enabled = False
        self._fill_armed = False
        self._cancel_polygon()
        self._update_cursor()
        self._unregister_pointer()
        self._remove_scene_nodes()
        self._set_toggle(False)
        self.tools.visible = False
        for c in self._commands:
            c.disabled = True
        self._pending_full = True

    def _open_current(self) -> None:
        from affviz.app.panes import normalise

        s = self.s
        if self.ctl.editing(s.sample.id, s.aff.value):
            return
        if self.ctl.dirty:  # (only reached when leaving without asking: the draft stays in the journal)
            self.ctl.close()
        shown, _ = normalise(s.sample.points)
        self.ctl.open(s.sample, s.aff.value, shown)
        self._shown = shown
        self._cursor_at = None
        self._fill_armed = False
        self._cancel_polygon()
        self._add_hit_mesh()

    # --- the scene: hit mesh, cursor -----------------------------------------------------------------------
    def _gt_offset(self) -> np.ndarray:
        return self.s.panes.object_pose("gt")[0]

    def _gt_node(self, leaf: str) -> str:
        """A scene name under the ground-truth pane's object frame: the node follows the pane as it moves with the
        camera, in the object's shown coordinates (no pose of its own)."""
        return f"{self.s.panes.object_node('gt')}/{leaf}"

    def _hit_geometry(self) -> tuple[np.ndarray, np.ndarray]:
        """Vertices and faces, in the displayed frame, of what receives ctrl-drags: the sample's mesh if it has one,
        else the convex hull of the displayed points (slightly inflated so the points lie just inside)."""
        from affviz.app.panes import _centre_radius

        s = self.s.sample
        if s.mesh is not None and len(s.mesh.faces):
            centre, radius = _centre_radius(s.points)
            v = ((np.asarray(s.mesh.vertices, np.float64) - centre) / radius).astype(np.float32)
            return v, np.asarray(s.mesh.faces, np.int32)
        from scipy.spatial import ConvexHull, QhullError

        pts = self._shown.astype(np.float64)
        try:
            hull = ConvexHull(pts)
            faces = hull.simplices.astype(np.int32)
            # Orient every face outwards (qhull's simplices are unordered).
            c = pts.mean(axis=0)
            tri = pts[faces]
            normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            flip = np.einsum("ij,ij->i", normal, tri.mean(axis=1) - c) < 0
            faces[flip] = faces[flip][:, ::-1]
            verts = c + (pts - c) * 1.02
            return verts.astype(np.float32), faces
        except (QhullError, ValueError):
            # Degenerate (flat) object: a box around it.
            lo, hi = pts.min(axis=0) - 0.05, pts.max(axis=0) + 0.05
            import itertools

            corners = np.array(list(itertools.product(*zip(lo, hi))), dtype=np.float32)
            faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                              [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], dtype=np.int32)
            return corners, faces

    def _add_hit_mesh(self) -> None:
        if self._hit is not None:
            self._hit.remove()
            self._hit = None
        verts, faces = self._hit_geometry()
        self._hit = self.client.scene.add_mesh_simple(
            self._gt_node("edit_hit"), verts, faces, color=(255, 255, 255), opacity=0.0, side="double",
            cast_shadow=False, receive_shadow=False)

        async def on_drag(event) -> None:  # async: strictly ordered; the work is queued to the editor's thread
            self.serial.submit(lambda: self._drag(event))

        self._hit.on_drag("left", modifier="cmd/ctrl")(on_drag)

    def _remove_scene_nodes(self) -> None:
        for attr in ("_hit", "_cursor"):
            h = getattr(self, attr)
            if h is not None:
                try:
                    h.remove()
                except Exception:  # noqa: BLE001 — already gone with the client
                    pass
                setattr(self, attr, None)
        self._cursor_at = None

    def _move_cursor(self) -> None:
        """The brush preview: a ring of the brush's radius around the last picked point, facing the camera and
        drawn just in front of the surface (a sphere would hide inside the points)."""
        if not self.enabled or self._cursor_at is None or self.ctl.index is None:
            return
        cam = self._camera()
        r = float(self.radius.value) * self.ctl.index.size
        fwd = cam.forward if cam is not None else np.array([0.0, 0.0, -1.0])
        a = np.cross(fwd, [0.0, 0.0, 1.0] if abs(fwd[2]) < 0.9 else [1.0, 0.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(fwd, a)
        t = np.linspace(0.0, 2 * np.pi, 49)
        ring = self._cursor_at - r * fwd + r * (np.cos(t)[:, None] * a + np.sin(t)[:, None] * b)
        segs = np.stack([ring[:-1], ring[1:]], axis=1).astype(np.float32)
        if self._cursor is not None:
            self._cursor.remove()
        self._cursor = self.client.scene.add_line_segments(self._gt_node("edit_cursor"), segs, CURSOR_COLOR,
                                                           thickness=2.5, thickness_units="screen")

    # --- pointer events ------------------------------------------------------------------------------------
    def _register_pointer(self) -> None:
        scene = self.client.scene

        async def on_click(event) -> None:
            self.serial.submit(lambda: self._click(event))

        async def on_rect(event) -> None:
            self.serial.submit(lambda: self._rect(event))

        scene.on_click()(on_click)
        scene.on_rect_select(modifier="shift")(on_rect)
        self._callbacks = [("click", on_click), ("rect", on_rect)]

    def _unregister_pointer(self) -> None:
        scene = self.client.scene
        for kind, cb in self._callbacks:
            try:
                if kind == "click":
                    scene.remove_click_callback(cb)
                else:
                    scene.remove_rect_select_callback(cb)
            except Exception:  # noqa: BLE001
                pass
        self._callbacks = []

    def _gt_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(position, wxyz) of the ground-truth pane's object frame in the world: the panes' own pose when they
        give one (each pane may turn with the camera), else the pane's offset."""
        pose = getattr(self.s.panes, "object_pose", None)
        if pose is not None:
            return pose("gt")
        return np.asarray(self._gt_offset(), dtype=np.float64), np.array([1.0, 0.0, 0.0, 0.0])

    def _camera(self) -> Camera | None:
        """The tab's camera in the ground-truth pane's frame."""
        try:
            return Camera.from_viser(self.client.camera).relative_to(*self._gt_pose())
        except Exception:  # noqa: BLE001 — no camera message yet
            return None

    def _gt_ray(self, origin, direction) -> tuple[np.ndarray, np.ndarray]:
        """A world ray (a click's) in the ground-truth pane's frame (the frame the edited points are in)."""
        position, wxyz = self._gt_pose()
        return ray_to_frame(origin, direction, position=position, wxyz=wxyz)

    def _pick(self, origin, direction, mask: np.ndarray | None = None) -> int | None:
        """The point a click ray hits. Among the points drawn in front when a ``mask`` of them is given: through a
        gap between a sparse scan's front points the ray would otherwise reach the back, and paint there."""
        o, d = self._gt_ray(origin, direction)
        tol = max(0.75 * float(self.s.point_size.value), 1.5 * self.ctl.index.spacing)
        if mask is None:
            return self.ctl.pick(o, d, tolerance=tol)
        return pick_ray(self.ctl.index, o, d, tolerance=2 * tol, mask=mask)

    def _brush_kwargs(self) -> dict:
        return dict(radius=float(self.radius.value), strength=float(self.strength.value),
                    value=float(self.value.value), falloff=self.falloff.value, mode=self.mode.value)

    def _mask(self) -> np.ndarray | None:
        """With "Visible points only": the points drawn in front (a depth test at the drawn point size), so a dab
        paints the whole patch under the brush; None when off or before the first camera message."""
        cam = self._camera()
        if not self.visible_only.value or cam is None:
            return None
        # The sampled surface counts as closed: a random sampling leaves gaps of a few spacings between its drawn
        # points, and the object's back must not show through them.
        splat = max(float(self.s.point_size.value), 4.0 * self.ctl.index.spacing)
        return depth_visible(self.ctl.index, cam, splat=splat)

    def _live(self) -> bool:
        """Editing, and the panes still show the edited channel."""
        s = self.s
        return self.enabled and s.sample is not None and self.ctl.editing(s.sample.id, s.aff.value)

    def _click(self, event) -> None:
        if not self._live():
            return
        if self._poly is not None:          # polygon select: every click (on the object or not) is a corner
            self._add_corner(event.ray_origin, event.ray_direction)
            return
        mask = self._mask()
        i = self._pick(event.ray_origin, event.ray_direction, mask)
        if i is None:
            return
        # (no ring is left at the dab: the page's own cursor follows the pointer instead)
        if self._fill_armed:
            self._fill_armed = False
            self.fill_btn.label = "Fill region (next click)"
            self._fill(i)
        else:
            self.ctl.dab(i, mask=mask, **self._brush_kwargs())
        self._last_op = time.monotonic()
        self._pending_full = True

    def _drag(self, event) -> None:
        if not self._live():
            return
        phase = event.phase
        if phase == "start":
            self._drag_camera = Camera.from_viser(event.client.camera)
            self._drag_mask = self._mask()
            self._drag_last = None
            self.ctl.begin_stroke(f"brush-{self.mode.value}")
            self._stroke_to(event.start_screen_pos)
        elif phase == "update":
            if not self.ctl.in_stroke:
                return
            self._stroke_to(event.end_screen_pos)
        else:  # "end" (also on cancel)
            if self.ctl.in_stroke:
                self._stroke_to(event.end_screen_pos)
                self.ctl.end_stroke()
            self._last_op = time.monotonic()
            self._pending_full = True

    def _stroke_to(self, screen_pos) -> None:
        cam = getattr(self, "_drag_camera", None) or Camera.from_viser(self.client.camera)
        o, d = cam.ray(screen_pos)
        i = self._pick(o, d, self._drag_mask)
        if i is None:
            return
        p = self.ctl.index.points[i]
        kw = self._brush_kwargs()
        step = 0.5 * kw["radius"] * self.ctl.index.size
        last = self._drag_last
        # Fill gaps between two updates far apart with dabs along the segment, so a fast stroke stays a line.
        if last is not None and step > 0:
            gap = float(np.linalg.norm(p - last))
            for t in np.arange(step, gap, step) / max(gap, 1e-12):
                self.ctl.dab(last + t * (p - last), mask=self._drag_mask, **kw)
        self.ctl.dab(i, mask=self._drag_mask, **kw)
        self._drag_last = p.copy()
        self._pending_fast = True

    def _rect(self, event) -> None:
        if not self._live():
            return
        cam = self._camera()
        if cam is None:
            return
        sel = box_select(self.ctl.index, event.screen_min, event.screen_max, camera=cam, mask=self._mask())
        self._set_selection(sel)
        if not sel.any():
            self.s.notify("Nothing selected", "No point of the ground-truth pane lies in that box.")

    def _set_selection(self, sel: np.ndarray) -> None:
        with self.ctl.lock:
            self.ctl.selection = sel if sel.any() else None
        self._pending_full = True

    # --- buttons -------------------------------------------------------------------------------------------
    def _selection_op(self, which: str) -> None:
        self.ctl.apply_selection(which.lower(), float(self.value.value))

    def _selection_change(self, which: str) -> None:
        if which == "Grow":
            self.ctl.grow_selection()
        elif which == "Shrink":
            self.ctl.shrink_selection()
        else:
            self.ctl.deselect()

    def _arm_fill(self) -> None:
        self.ctl._require()
        self._cancel_polygon()
        self._fill_armed = not self._fill_armed
        self.fill_btn.label = "Click a point to fill its region…" if self._fill_armed else "Fill region (next click)"
        self._update_status()
        self._update_cursor()

    def _fill(self, seed: int) -> None:
        """Region growing from the clicked point, stopped where "Fill stops at" says; the region gets the Target
        value as one undoable step."""
        ctl, bound = self.ctl, self.fill_bound.value
        with ctl.lock:
            region = grow_region(ctl.index, seed, bound=bound, max_angle=float(self.fill_angle.value),
                                 values=ctl.values, threshold=float(self.s.threshold.value))
            new, _ = apply_to_selection(ctl.values, region, mode="set", value=float(self.value.value))
            ctl.set_values(new, "fill", note=f"stops at {bound}")

    def _smooth(self) -> None:
        ctl = self.ctl
        with ctl.lock:
            ctl._require()
            mask = None
            if self.smooth_sel.value:
                if ctl.selection is None:
                    raise AffvizError("'Smooth selection only' is on but nothing is selected: shift-drag a box or "
                                      "use Polygon select first")
                mask = ctl.selection
            new = smooth(ctl.values, ctl.index, iterations=1, alpha=0.5, mask=mask)
            ctl.set_values(new, "smooth-selection" if mask is not None else "smooth")

    # --- polygon select: viser has no lasso, so the corners are clicked one by one ----------------------------
    def _start_polygon(self) -> None:
        self.ctl._require()
        self._fill_armed = False
        self.fill_btn.label = "Fill region (next click)"
        self._poly = []
        self.poly_ops.visible = True
        self.poly_btn.label = "Polygon: click the corners…"
        self._draw_polygon()
        self._update_status()
        self._update_cursor()

    def _add_corner(self, origin, direction) -> None:
        """A corner where the click ray passes the GT object's centre depth (so the outline is drawn on it)."""
        o, d = self._gt_ray(origin, direction)
        d = d / np.linalg.norm(d)
        t = float((self.ctl.index.center - o) @ d)
        self._poly.append(o + max(t, 1e-3) * d)
        self._draw_polygon()

    def _close_polygon(self) -> None:
        corners, cam = self._poly, self._camera()
        if corners is None:
            return
        self._cancel_polygon()
        if len(corners) < 3:
            raise AffvizError(f"a polygon needs at least 3 corners, got {len(corners)}: click around the region "
                              "on the ground-truth pane")
        if cam is None:
            return
        uv, _ = project(np.array(corners), cam)
        sel = polygon_select(self.ctl.index, uv, camera=cam, mask=self._mask())
        self._set_selection(sel)
        if not sel.any():
            self.s.notify("Nothing selected", "No visible point of the ground-truth pane lies in that polygon.")

    def _cancel_polygon(self) -> None:
        self._poly = None
        if self._poly_node is not None:
            try:
                self._poly_node.remove()
            except Exception:  # noqa: BLE001 — gone with the client
                pass
            self._poly_node = None
        self.poly_ops.visible = False
        self.poly_btn.label = "Polygon select"

    def _draw_polygon(self) -> None:
        corners = self._poly or []
        if self._poly_node is not None:
            self._poly_node.remove()
            self._poly_node = None
        if not corners:
            return
        pts = np.array(corners, dtype=np.float32)
        ends = np.roll(pts, -1, axis=0) if len(pts) > 2 else pts[[min(1, len(pts) - 1)]]
        segs = np.stack([pts[:len(ends)], ends], axis=1)
        if len(pts) == 1:  # one corner: a small cross
            e = 0.02 * self.ctl.index.size
            segs = np.array([[pts[0] - [e, 0, 0], pts[0] + [e, 0, 0]], [pts[0] - [0, 0, e], pts[0] + [0, 0, e]],
                             [pts[0] - [0, e, 0], pts[0] + [0, e, 0]]], dtype=np.float32)
        # Under the GT object's frame (corners are in its coordinates): the outline follows the pane on an orbit.
        self._poly_node = self.client.scene.add_line_segments(
            self._gt_node("edit_polygon"), segs, CURSOR_COLOR, thickness=2.0, thickness_units="screen")

    # --- hotkeys -------------------------------------------------------------------------------------------
    def _set_mode(self, mode: str) -> None:
        self._cancel_polygon()
        self._fill_armed = False
        self.fill_btn.label = "Fill region (next click)"
        self.mode.value = mode
        self._update_cursor()

    def _resize(self, factor: float) -> None:
        r = float(np.clip(round(float(self.radius.value) * factor, 2), 0.01, 0.5))
        if r == float(self.radius.value):
            r = float(np.clip(r + (0.01 if factor > 1 else -0.01), 0.01, 0.5))
        self.radius.value = r
        self._update_cursor()

    def _enter(self) -> None:
        """Enter: close an open polygon (editing), else ground — as the Ask folder's button."""
        if self.enabled and self._poly is not None:
            self._do(self._close_polygon)()
        else:
            self.s.guarded(lambda: self.s.ground(explicit=True))()

    # --- the brush cursor ----------------------------------------------------------------------------------
    def _camera_moved(self) -> None:
        if self.enabled and not self._cursor_due:
            self._cursor_due = True
            self.serial.submit(self._update_cursor)

    def _update_cursor(self) -> None:
        """Tell the page where the GT pane is on screen and how large the brush is there; the page draws the ring
        under the pointer (viser sends the server no pointer-move events)."""
        self._cursor_due = False
        spec = None
        cam = self._camera() if self.enabled and self.ctl.index is not None else None
        brushing = self._poly is None and not self._fill_armed
        if cam is not None and brushing:
            uv, depth = project(self.ctl.index, cam)
            ok = depth > 0
            if ok.any():
                lo, hi = np.nanmin(uv[ok], axis=0), np.nanmax(uv[ok], axis=0)
                z = float(np.median(depth[ok]))
                r = float(self.radius.value) * self.ctl.index.size
                # The brush's radius as a fraction of the canvas height, at the object's median depth.
                spec = dict(box=(*lo, *hi), radius=r / (2 * z * np.tan(cam.fov / 2)))
        html = cursor_html(spec)
        if html != self._cursor_sent:
            self._cursor_sent = html
            self.cursor.content = html

    def _copy_from(self) -> None:
        aff = self.copy_from.value
        labels = self.s.sample.labels if self.s.sample is not None else {}
        if aff not in labels:
            raise AffvizError("this sample has no other labelled affordance to copy from")
        self.ctl.set_values(labels[aff], f"copy:{aff}")

    def _from_prediction(self) -> None:
        name = self.pred_from.value
        a = self.s.answers.get(name)
        if a is None:
            raise AffvizError("no model has answered for this sample yet: ask (Ground) first")
        self.ctl.set_values(a.values, f"prediction:{name}", note=a.query)

    def _ask_reset(self) -> None:
        ctl = self.ctl
        ctl._require()
        if not ctl.dirty:
            self.s.notify("Nothing to reset", "These labels have no unsaved edits.")
            return
        self._open_modal(
            "Reset to saved?",
            f"This drops **{plural(ctl.unsaved, 'unsaved change')}** to the **{md_escape(ctl.affordance)}** labels "
            f"of {md_code(ctl.sample_id)} (Undo brings them back while this tab stays open).",
            [("Reset", lambda: ctl.reset_to_saved()), ("Cancel", None)])

    # --- saving --------------------------------------------------------------------------------------------
    def save(self, *, overwrite: bool = False, then: Callable[[], None] | None = None, auto: bool = False) -> bool:
        """Save the edited channel. On a conflict: a modal offering Reload / Overwrite (an autosave only warns)."""
        ctl = self.ctl
        if not ctl.active:
            return False
        try:
            edit = ctl.save(note=self.note.value.strip() or None, overwrite=overwrite)
        except ConflictError:
            if auto:
                self.s.notify("Autosave stopped", "Someone else saved these labels since you began editing: save "
                              "by hand to choose between their version and yours.", error=True)
                self.autosave.value = 0
                return False
            self._ask_conflict(then)
            return False
        if edit is None:
            if then is not None:
                then()
            return True
        self.note.value = ""
        sid, aff = ctl.sample_id, ctl.affordance
        self._after_write(sid, aff, f"saved as version {edit.version} (edit #{edit.id})")
        if not auto:
            self.s.notify("Saved", f"{aff} of {sid}: version {edit.version} (edit #{edit.id})"
                                   f"{' (autosave)' if auto else ''}")
        if then is not None:
            then()
        return True

    def _after_write(self, sid: str, aff: str, what: str) -> None:
        """After this tab wrote a channel: refresh this tab's sample and tell every other tab showing it."""
        if self.s.sample is not None and self.s.sample.id == sid:
            self.s.sample = self.ds.sample(sid)
        if hasattr(self.app, "labels_changed"):
            self.app.labels_changed()     # which samples are labelled for what may have changed
        self._refresh_lists()
        self._pending_full = True
        who = self.ctl.author or "another tab"
        for other in list(getattr(self.app, "tabs", {}).values()):
            if getattr(other, "editor", None) is None:
                continue
            try:
                if other is not self.s:
                    other.editor.on_saved_elsewhere(sid, aff, f"{who} {what}")
                else:
                    other.refresh_affordances()
            except Exception as exc:  # noqa: BLE001 — one broken tab must not stop the others
                print(f"affviz: could not refresh a tab after a save: {exc}")

    def on_saved_elsewhere(self, sid: str, aff: str, what: str) -> None:
        """Another tab saved (sid, aff): show the new ground truth here (keeping unsaved edits of that channel)."""
        def job():
            s = self.s
            if hasattr(s, "refresh_affordances"):
                s.refresh_affordances()     # the list of samples labelled for the shown affordance
            if s.sample is None or s.sample.id != sid:
                return
            s.sample = self.ds.sample(sid)
            if self.ctl.editing(sid, aff):
                if self.ctl.dirty:
                    s.notify("Saved elsewhere", f"{what}: {aff} of {sid}. Your unsaved edits are kept; saving them "
                             "will ask whether to overwrite.")
                else:
                    self.ctl.reload(s.sample)
                    s.notify("Saved elsewhere", f"{what}: {aff} of {sid}. The new labels are shown.")
            self._refresh_lists()
            self._pending_full = True
        self.serial.submit(job)

    def _ask_conflict(self, then: Callable[[], None] | None) -> None:
        sid, aff = self.ctl.sample_id, self.ctl.affordance
        edits = self.ds.channel_history(sid, aff)
        latest = edits[-1] if edits else None
        by = latest.author if latest is not None else None
        theirs = f"version {latest.version}, edit #{latest.id}" if latest is not None else "version 0"
        mine = (f"version {self.ctl.base_number}, edit #{self.ctl.base_version}" if self.ctl.base_version else
                "version 0, the original")

        def reload():
            self.s.sample = self.ds.sample(sid)
            self.ctl.reload(self.s.sample)
            self._pending_full = True
            if then is not None:
                then()

        self._open_modal(
            "Saved by someone else",
            f"The **{md_escape(aff)}** labels of {md_code(sid)} were saved{f' by **{md_escape(by)}**' if by else ''} "
            f"({theirs}) after you began editing ({mine}). Nothing was written.\n\n"
            "**Reload** shows their "
            "version and drops your unsaved edits; **Overwrite** saves yours over it.",
            [("Reload", reload), ("Overwrite", lambda: self.save(overwrite=True, then=then)), ("Cancel", None)])

    # --- modals --------------------------------------------------------------------------------------------
    def _open_modal(self, title: str, text: str, buttons: list[tuple[str, Callable[[], object] | None]]) -> None:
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

                def click(_e, fn=fn, modal=modal):
                    def job():
                        if self._modal is modal:
                            self._modal = None
                        try:
                            modal.close()
                        except Exception:  # noqa: BLE001 — closed already
                            pass
                        if fn is not None:
                            fn()
                        self._pending_full = True
                    self.serial.submit(job)
                b.on_click(click)

    # --- the Tab's hooks -------------------------------------------------------------------------------
    def edited_gt(self) -> np.ndarray | None:
        """The values the ground-truth pane and the metrics use while this channel is edited, else None."""
        s = self.s
        if not self.enabled or s.sample is None or not self.ctl.editing(s.sample.id, s.aff.value):
            return None
        return np.array(self.ctl.values, copy=True)

    def decorate_gt(self, view: "View") -> "View":
        """The GT pane while editing: "· N unsaved changes" in its title and the selection tinted."""
        from dataclasses import replace

        s = self.s
        if not self.enabled or s.sample is None or not self.ctl.editing(s.sample.id, s.aff.value):
            return view
        self.predictions_changed()
        n = self.ctl.unsaved
        title = view.title + (f" · {plural(n, 'unsaved change')}" if n else " · editing")
        sel = self.ctl.selection
        if sel is None:
            return replace(view, title=title, caption="")
        colors = self.s.panes.colors_of(view, self.s.style).astype(np.float64)
        colors[sel] = 0.5 * colors[sel] + 0.5 * SELECTION_TINT
        return replace(view, title=title, caption=f"{self.ctl.selected} selected", kind="colors",
                       colors=colors.astype(np.uint8))

    def intercept_leave(self) -> bool:
        """Called first by ``Tab.show_sample``: True (and a Save / Discard / Stay modal) when that would leave a
        channel with unsaved edits."""
        s, ctl = self.s, self.ctl
        if not self.enabled or not ctl.dirty or not s.ids:
            return False
        target = (s.ids[s.index], s.aff.value)
        if target == (ctl.sample_id, ctl.affordance):
            return False
        n = ctl.unsaved
        sid, aff = ctl.sample_id, ctl.affordance

        def go():
            s.show_sample()

        def discard():
            ctl.discard()
            ctl.close()
            go()

        def stay():
            s._building = True
            try:
                if s.aff.value != aff and aff in s.aff.options:
                    s.aff.value = aff
                if sid in s.ids:
                    s.index = s.ids.index(sid)
            finally:
                s._building = False

        self.serial.submit(lambda: self._open_modal(
            "Unsaved edits",
            f"**{plural(n, 'unsaved change')}** to the **{md_escape(aff)}** labels of {md_code(sid)}. Save them "
            "before leaving?",
            [("Save", lambda: self.save(then=go)), ("Discard", discard), ("Stay", stay)]))
        return True

    def sample_shown(self) -> None:
        """Called last by ``Tab.show_sample``: follow the new (sample, affordance) and offer its drafts back."""
        self.serial.submit(self._after_show)

    def _after_show(self) -> None:
        s = self.s
        if s.sample is None:
            return
        if self.enabled:
            try:
                self._open_current()
            except AffvizError as exc:
                self.disable()
                s.notify("Editing stopped", str(exc), error=True)
            self._refresh_lists()
            self._pending_full = True   # the pane shows the channel being edited now
        else:
            self._update_status()       # (browsing only: no redraw, the Tab has just drawn)
        if not self.app.read_only:
            self._offer_drafts()

    def _live_keys(self) -> set[str]:
        """The draft keys of the other tabs open on this server (their drafts are theirs, not offered here)."""
        return {o.editor.ctl.key for o in list(getattr(self.app, "tabs", {}).values())
                if getattr(o, "editor", None) is not None and o.editor is not self}

    def _offer_drafts(self) -> None:
        s = self.s
        found = self.ctl.recoverable(s.sample, s.aff.value, exclude=self._live_keys())
        if found is None:
            return
        draft, values = found
        mark = (draft.session, draft.sample_id, draft.affordance, draft.time)
        if mark in self._offered:
            return
        self._offered.add(mark)
        when = datetime.fromtimestamp(draft.time).strftime("%Y-%m-%d %H:%M:%S")
        n = draft.operations

        def recover():
            if not self.enabled and not self.enable():
                return
            if not self.ctl.editing(draft.sample_id, draft.affordance):
                raise AffvizError("the sample changed: open it again to recover its draft")
            self.ctl.recover(draft, values)
            self._pending_full = True

        def discard():
            self.ds.discard_draft(draft.session, draft.sample_id, draft.affordance)
            self._refresh_lists()

        self._open_modal(
            f"Recover {plural(n, 'unsaved edit')}?",
            f"The **{md_escape(draft.affordance)}** labels of {md_code(draft.sample_id)} have "
            f"{plural(n, 'unsaved edit')}{f' by **{md_escape(draft.author)}**' if draft.author else ''} from {when} "
            f"(last tool: {md_escape(draft.tool or '?')}) that "
            "were never saved — the server stopped, or their tab was closed.",
            [("Recover", recover), ("Discard them", discard), ("Not now", None)])

    # --- drawing -------------------------------------------------------------------------------------------
    def _flush(self) -> None:
        """After a batch of operations: redraw everything (or, mid-stroke, only the GT pane's colours)."""
        if self._pending_full:
            self._pending_full = self._pending_fast = False
            self.s.redraw()
            self._update_status()
            self._move_cursor()
            self._update_cursor()
        elif self._pending_fast:
            self._pending_fast = False
            self._recolour_gt()
            self._move_cursor()

    def _recolour_gt(self) -> None:
        from affviz.app.panes import View

        h = self.s.panes.pane_handles("gt").get("points")
        gt = self.edited_gt()
        if h is None or gt is None:
            return
        view = self.decorate_gt(View("gt", "", gt))
        h.colors = self.s.panes.colors_of(view, self.s.style)

    def _update_status(self) -> None:
        ctl = self.ctl
        if not self.enabled or not ctl.active:
            drafts = [] if self.app.read_only else self._other_drafts()
            self.status.content = ("Read-only server: editing is off." if self.app.read_only else
                                   (f"Unsaved drafts in this dataset: {', '.join(drafts)}" if drafts else ""))
            return
        n = ctl.unsaved
        version = (f"version {ctl.base_number} (edit #{ctl.base_version})" if ctl.base_version else
                   "version 0 (the original)")
        parts = [f"Editing **{md_escape(ctl.affordance)}** of {md_code(ctl.sample_id)} · "
                 + (f"**{plural(n, 'unsaved change')}**" if n else "all saved")
                 + f" · {version} · as **{md_escape(ctl.author or '?')}**"]
        if self._fill_armed:
            parts.append("Click a point of the left pane to fill its region.")
        if ctl.last_draft is not None:
            parts.append(f"Draft kept safe at {datetime.fromtimestamp(ctl.last_draft.time):%H:%M:%S}.")
        self.status.content = "  \n".join(parts)
        self.sel_md.content = (f"{ctl.selected} points selected." if ctl.selected else
                               "Nothing selected: shift-drag a box over the left pane.")
        self.undo_btn.disabled = not ctl.can_undo
        self.redo_btn.disabled = not ctl.can_redo

    def _other_drafts(self) -> list[str]:
        live = self._live_keys()
        try:
            return [f"{md_code(d.sample_id)} · {md_escape(d.affordance)}" for d in self.ds.drafts()
                    if d.session not in live][:5]
        except AffvizError:
            return []

    def _refresh_lists(self) -> None:
        s = self.s
        if s.sample is None:
            return
        others = tuple(a for a in sorted(s.sample.labels) if a != s.aff.value) or ("(none)",)
        if tuple(self.copy_from.options) != others:
            self.copy_from.options = others
        preds = tuple(s.answers) or ("(no answer yet)",)
        if tuple(self.pred_from.options) != preds:
            self.pred_from.options = preds
        try:
            edits = list(reversed(self.ds.channel_history(s.sample.id, s.aff.value)))
        except AffvizError:   # an affordance this dataset cannot store: no history
            edits = []
        self._history = {history_label(e): e for e in edits}
        self._history_of = (s.sample.id, s.aff.value, edits[0].id if edits else 0)
        opts = (*self._history, ORIGINAL)
        if tuple(self.history.options) != opts:
            self.history.options = opts
            self.history.value = opts[0]  # the newest
        self._describe_choice()
        self._update_status()

    def _describe_choice(self) -> None:
        """Say, under the History list, what the chosen entry is and what each button would do with it."""
        e = getattr(self, "_history", {}).get(self.history.value)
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
            f"version {e.version - 1} (`ds.revert({e.id})`). Either is a new edit; nothing is deleted.")
        self.undo_edit_btn.disabled = False

    def _restore(self, *, undo: bool) -> None:
        """*Restore this version* / *Undo this edit* of the chosen History entry (the same as ``ds.restore`` /
        ``ds.revert``), refused if the channel was saved since the list was drawn."""
        if self.app.read_only:
            raise ReadOnlyError("this server was started with --read-only")
        sid, aff, latest = getattr(self, "_history_of", (None, None, 0))
        if sid is None:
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
            self._refresh_lists()
            raise AffvizError("these labels were saved by someone else since the History list was shown; it is "
                              "up to date now: choose again") from None
        if self.ctl.editing(sid, aff):
            self.ctl.reload(self.ds.sample(sid))
        self._after_write(sid, aff, f"{what}: version {new.version} (edit #{new.id})")
        self.s.notify("Restored" if not undo else "Undone",
                      f"{aff} of {sid}: {what}, as version {new.version} (edit #{new.id}).")

    # --- author and vocabulary -------------------------------------------------------------------------------
    def _author_typed(self) -> None:
        self.ctl.author = self.attributed(self.author.value)
        try:
            self.client.local_storage.set_item(AUTHOR_KEY, clean_name(self.author.value))
        except Exception:  # noqa: BLE001 — the tab is gone
            pass
        self.serial.submit(self._update_status)

    def _load_author(self) -> None:
        """This browser's author name from its local storage (set by an earlier tab), into the Author field."""
        try:
            name = clean_name(self.client.local_storage.get_item(AUTHOR_KEY, timeout=15.0) or "")
        except Exception:  # noqa: BLE001 — no storage (blocked, or the tab closed): the default stays
            return
        if name:
            self.author.value = name      # (its update callback records it, as a typed name)
            self.ctl.author = self.attributed(name)
            self.serial.submit(self._update_status)

    def _add_affordance(self) -> None:
        if self.app.read_only:
            raise ReadOnlyError("this server was started with --read-only")
        text = self.new_aff.value.strip()
        if not text:
            raise AffvizError("type the new affordance's name first (e.g. 'hang')")
        name = self.ds.add_affordance(text)    # refused, with the reason, for formats with a fixed list
        known = name in self.app.affordances
        if not known:
            self.app.affordances.append(name)
        for other in list(getattr(self.app, "tabs", {}).values()):
            try:
                other.refresh_affordances()
            except Exception as exc:  # noqa: BLE001 — one broken tab must not stop the others
                print(f"affviz: could not refresh a tab's affordances: {exc}")
        self.new_aff.value = ""
        self.s.notify("Affordance added" if not known else "Affordance known",
                      f"{name!r} is {'now' if not known else 'already'} in the list (Browse → Affordance): choose "
                      "it to label this sample for it.")

    def predictions_changed(self) -> None:
        """A model answered: the "Prediction" dropdown follows the tab's answers."""
        preds = tuple(self.s.answers) or ("(no answer yet)",)
        if tuple(self.pred_from.options) != preds:
            self.pred_from.options = preds

    # --- autosave and shutdown ------------------------------------------------------------------------------
    def _autosave_loop(self) -> None:
        while not self._closed.wait(1.0):
            try:
                every = float(self.autosave.value or 0)
            except Exception:  # noqa: BLE001
                continue
            if every > 0 and self.enabled and self.ctl.dirty and not self.ctl.in_stroke \
                    and time.monotonic() - self._last_op >= every:
                self._last_op = time.monotonic()
                self.serial.submit(lambda: self.save(auto=True))

    def close(self) -> None:
        """The tab closed: stop the threads (the drafts stay in the journal, offered to the next tab)."""
        self._closed.set()
        self.serial.stop()
        with self.ctl.lock:
            if self.ctl.in_stroke:
                self.ctl.end_stroke()
