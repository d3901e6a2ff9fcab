"""The tools of the "Edit labels" folder and the pointer gestures on the ground-truth pane that drive them.

:class:`EditTools` owns the Brush, Selection, Fill region and Whole channel folders and Undo / Redo, and what the
pointer does on the ground-truth (left) pane while editing:

- click: one brush dab at the clicked point (or, after "Fill region (next click)", a region grown from it that stops
  at creases or the label edge; during "Polygon select", a corner of the polygon);
- ctrl/cmd-drag: a brush stroke (an invisible hit mesh over the pane receives the drag; one ray per update);
- shift-drag: box select; then Set / Add / Subtract / Clear, Grow / Shrink.

The brush ring under the pointer is drawn by the page (:mod:`affviz.app.brush_cursor`); this module tells it where
the pane is and how large the brush is. Points are edited in the frame the panes draw them in (the stored points
centred and scaled to the unit sphere by :func:`affviz.app.panes.normalise`); the values are per point, so nothing
needs converting back.

Threads: the widget and pointer callbacks run on viser's event loop and only queue work; everything else runs on
the tab's executor (``host.executor``).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from affviz.app.brush_cursor import cursor_html, cursor_spec
from affviz.app.edit_geometry import hit_geometry, polygon_segments
from affviz.core.editing import (
    BRUSH_MODES, FALLOFFS, REGION_BOUNDS, Camera, apply_to_selection, box_select, depth_visible, grow_region,
    pick_ray, polygon_select, project, ray_to_frame, smooth,
)
from affviz.core.errors import AffvizError

if TYPE_CHECKING:
    from collections.abc import Callable

    import viser
    from viser._messages import HotkeyKey, KeyModifier   # (the key names viser's command palette accepts)

    from affviz.app.edit_host import PanelParts
    from affviz.core.sample import Sample

__all__ = ["EditTools"]

CURSOR_COLOR = (0, 190, 255)
FILL_IDLE = "Fill region (next click)"
COLOR_IDLE = "Fill by colour (next click)"
RADIUS_OBJECT, RADIUS_PIXELS = "Radius (× object size)", "Radius (pixels)"


class EditTools:
    """The brush, selection and fill tools of one tab's panel, and the pointer gestures on the GT pane."""

    def __init__(self, panel: PanelParts):
        self.panel = panel
        self.host = panel.host
        self.client = panel.host.client
        self.ctl = panel.ctl
        self.fill_armed = False
        self.color_armed = False                        # Fill by colour: the next click on the picture selects
        self._pixel = 0.0                               # an image's pixel as a fraction of its size; 0 in 3D
        self.polygon: list[np.ndarray] | None = None   # polygon select: its corners so far, in the GT pane's frame
        self._polygon_node: viser.LineSegmentsHandle | None = None
        self._hit: viser.MeshHandle | None = None       # the invisible mesh that receives ctrl-drags
        self._pointer: list[tuple[str, Callable]] = []
        self._cursor_due = False                        # a cursor update is queued (camera messages come in bursts)
        self._cursor_sent = ""
        self._drag_camera: Camera | None = None
        self._drag_mask: np.ndarray | None = None
        self._drag_last: np.ndarray | None = None

    # --- widgets -----------------------------------------------------------------------------------------------
    def build(self, gui) -> None:
        """The help line, the cursor, the tool folders and Undo / Redo (inside the panel's "Editing tools")."""
        q = self.panel.queued
        gui.add_markdown("Click: dab · ctrl/cmd-drag: stroke · shift-drag: box select  \n"
                         "Keys: **B** brush · **X** erase · **M** smooth · **L** polygon · **F** fill · "
                         "**9** / **0** smaller / larger brush · **ctrl+Z** / **ctrl+Y** undo / redo · "
                         "**Enter** Ground, or close the polygon")
        # The brush cursor is drawn by the page itself: viser sends no pointer-move events to the server.
        self.cursor = gui.add_html(cursor_html(None))
        with gui.add_folder("Brush"):
            self.mode = gui.add_dropdown("Brush mode", BRUSH_MODES, initial_value="set")
            # On an image the slider counts pixels (_set_radius_units); else a fraction of the object's size.
            self.radius = gui.add_slider(RADIUS_OBJECT, 0.01, 0.5, 0.01, 0.08)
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
            self.fill_btn = gui.add_button(FILL_IDLE)
        # Pictures only: the magic wand on the photo's colours; its region becomes the selection.
        self.color_folder = gui.add_folder("Fill by colour", visible=False)
        with self.color_folder:
            self.color_tol = gui.add_slider("Tolerance (RGB 0-255)", 0.0, 200.0, 1.0, 30.0,
                                            hint="how far a pixel's colour may be from the clicked one: Euclidean "
                                                 "distance of R, G, B (each 0-255); 0 = exactly that colour")
            self.color_contiguous = gui.add_checkbox("Contiguous", True,
                                                     hint="only the pixels connected to the clicked one; off: "
                                                          "every similar pixel of the image")
            self.color_within = gui.add_checkbox("Within selection", False,
                                                 hint="only inside the current selection")
            self.color_btn = gui.add_button(COLOR_IDLE, hint="click a pixel of the left pane: its similar-coloured "
                                                             "region becomes the selection (then Set / Add / ...)")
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

        async def on_selection_op(event) -> None:
            """viser's loop: Set / Add / Subtract / Clear, queued."""
            which = event.target.value
            self.panel.run(lambda: self.ctl.apply_selection(which.lower(), float(self.value.value)))

        async def on_selection_change(event) -> None:
            """viser's loop: Grow / Shrink / Deselect, queued."""
            which = event.target.value
            self.panel.run(lambda: self._selection_change(which))

        async def on_polygon_op(event) -> None:
            """viser's loop: Close polygon / Cancel, queued."""
            close = event.target.value == "Close polygon"
            self.panel.run(self.close_polygon if close else self.cancel_polygon)

        async def on_radius(event) -> None:
            """viser's loop: the brush's size on screen follows the Radius slider (a user's change only: a Python
            assignment updates the cursor itself)."""
            if event.client is not None:
                self.panel.run(self.update_cursor, redraw=False)

        self.sel_ops.on_click(on_selection_op)
        self.sel_grow.on_click(on_selection_change)
        self.poly_ops.on_click(on_polygon_op)
        self.radius.on_update(on_radius)
        self.smooth_btn.on_click(q(self._smooth))
        self.poly_btn.on_click(q(self.start_polygon, redraw=False))
        self.binarize_btn.on_click(q(lambda: self.ctl.binarize(self.host.threshold)))
        self.fill_btn.on_click(q(self.arm_fill, redraw=False))
        self.color_btn.on_click(q(self.arm_color, redraw=False))
        self.copy_btn.on_click(q(self._copy_from))
        self.pred_btn.on_click(q(self._from_prediction))
        self.undo_btn.on_click(q(self.ctl.undo))
        self.redo_btn.on_click(q(self.ctl.redo))

    def hotkeys(self) -> list[tuple[str, HotkeyKey, KeyModifier | None, Callable[[], object]]]:
        """(label, key, modifier, what it does) of the tools' commands. viser has no "[" / "]" keys: 9 / 0, the
        digit keys above them, resize the brush. E and S would also move viser's camera (W A S D Q E fly it), so
        erase is X and smooth is M (mean)."""
        return [("Brush (set)", "B", None, lambda: self.set_mode("set")),
                ("Erase brush", "X", None, lambda: self.set_mode("erase")),
                ("Smooth brush", "M", None, lambda: self.set_mode("smooth")),
                ("Polygon select", "L", None, self.start_polygon),
                (FILL_IDLE, "F", None, self.arm_fill),
                ("Smaller brush", "9", None, lambda: self.resize(1 / 1.25)),
                ("Larger brush", "0", None, lambda: self.resize(1.25)),
                ("Undo edit", "Z", "cmd/ctrl", self.ctl.undo),
                ("Redo edit", "Y", "cmd/ctrl", self.ctl.redo),
                ("Redo edit (shift)", "Z", "cmd/ctrl+shift", self.ctl.redo)]

    def refresh_lists(self) -> None:
        """The Copy from and Prediction choices follow the shown sample and the models' answers."""
        s = self.host.sample
        if s is None:
            return
        others = tuple(a for a in sorted(s.labels) if a != self.host.affordance) or ("(none)",)
        if tuple(self.copy_from.options) != others:
            self.copy_from.options = others
        self.predictions_changed()

    def predictions_changed(self) -> None:
        preds = tuple(self.host.answers) or ("(no answer yet)",)
        if tuple(self.pred_from.options) != preds:
            self.pred_from.options = preds

    def update_status(self) -> None:
        ctl = self.ctl
        self.sel_md.content = (f"{ctl.selected} points selected." if ctl.selected else
                               "Nothing selected: shift-drag a box over the left pane.")
        self.undo_btn.disabled = not ctl.can_undo
        self.redo_btn.disabled = not ctl.can_redo

    # --- a channel opened, editing stopped ---------------------------------------------------------------------
    def channel_opened(self, sample: Sample, shown: np.ndarray) -> None:
        """The controller has just opened a channel of ``sample``; ``shown``: its points as the panes draw them."""
        self.fill_armed = False
        self._disarm_color()
        self.color_folder.visible = sample.is_image
        self.cancel_polygon()
        self._add_hit_mesh(sample, shown)
        self._set_radius_units(sample)

    def brush_radius(self) -> float:
        """The brush radius as a fraction of the object's size (the controller's unit), whatever the slider counts."""
        v = float(self.radius.value)
        return v * self._pixel if self._pixel else v

    def _set_radius_units(self, sample: Sample) -> None:
        """An image's Radius slider counts pixels, a 3D object's a fraction of its size; the brush keeps its size
        across a change of units (as near as the slider's step allows)."""
        index = self.ctl.index
        grid = sample.grid
        frac = self.brush_radius()
        pixel = 0.0
        if grid is not None and index is not None and index.size > 0:
            pixel = 2.0 / max(grid.width, grid.height) / index.size   # the panes draw its longer side 2 wide
        if pixel == self._pixel:
            return
        self._pixel = pixel
        r = self.radius
        if pixel:
            top = max(1.0, round(0.5 / pixel))                       # as the 3D slider: up to half the size
            r.label, r.min, r.max, r.step = RADIUS_PIXELS, 0.5, top, 0.5
            r.value = float(np.clip(round(frac / pixel * 2) / 2, 0.5, top))
        else:
            r.label, r.min, r.max, r.step = RADIUS_OBJECT, 0.01, 0.5, 0.01
            r.value = float(np.clip(round(frac, 2), 0.01, 0.5))

    def start(self) -> None:
        """Editing began: the pointer's clicks and box selections come here."""
        scene = self.client.scene

        async def on_click(event) -> None:
            """viser's loop: the click is queued on the tab's executor."""
            self.panel.run(lambda: self._click(event), redraw=False)

        async def on_rect(event) -> None:
            """viser's loop: the box is queued on the tab's executor."""
            self.panel.run(lambda: self._rect(event), redraw=False)

        # viser awaits an async callback on its loop (its annotation says a plain function)
        scene.on_click()(on_click)  # type: ignore[arg-type]
        scene.on_rect_select(modifier="shift")(on_rect)  # type: ignore[arg-type]
        self._pointer = [("click", on_click), ("rect", on_rect)]

    def stop(self) -> None:
        """Editing stopped: the pointer goes back to the tab; the hit mesh and polygon go."""
        self.fill_armed = False
        self._disarm_color()
        self.cancel_polygon()
        self.update_cursor()
        scene = self.client.scene
        for kind, cb in self._pointer:
            try:
                if kind == "click":
                    scene.remove_click_callback(cb)
                else:
                    scene.remove_rect_select_callback(cb)
            except Exception:  # noqa: BLE001 — gone with the client
                pass
        self._pointer = []
        if self._hit is not None:
            try:
                self._hit.remove()
            except Exception:  # noqa: BLE001 — already gone with the client
                pass
            self._hit = None

    # --- the scene ---------------------------------------------------------------------------------------------
    def _node(self, leaf: str) -> str:
        """A scene name under the ground-truth pane's object frame: the node follows the pane as it moves with the
        camera, in the object's shown coordinates (no pose of its own)."""
        return f"{self.host.gt_node}/{leaf}"

    def _add_hit_mesh(self, sample: Sample, shown: np.ndarray) -> None:
        if self._hit is not None:
            self._hit.remove()
            self._hit = None
        verts, faces = hit_geometry(sample, shown)
        hit = self._hit = self.client.scene.add_mesh_simple(
            self._node("edit_hit"), verts, faces, color=(255, 255, 255), opacity=0.0, side="double",
            cast_shadow=False, receive_shadow=False)

        async def on_drag(event) -> None:
            """viser's loop (async: strictly ordered): each drag update is queued on the tab's executor."""
            self.panel.run(lambda: self._drag(event), redraw=False)

        hit.on_drag("left", modifier="cmd/ctrl")(on_drag)

    def camera(self) -> Camera | None:
        """The tab's camera in the ground-truth pane's frame."""
        try:
            return Camera.from_viser(self.client.camera).relative_to(*self.host.gt_pose())
        except Exception:  # noqa: BLE001 — no camera message yet
            return None

    def _gt_ray(self, origin, direction) -> tuple[np.ndarray, np.ndarray]:
        """A world ray (a click's) in the ground-truth pane's frame (the frame the edited points are in)."""
        position, wxyz = self.host.gt_pose()
        return ray_to_frame(origin, direction, position=position, wxyz=wxyz)

    def _pick(self, origin, direction, mask: np.ndarray | None = None) -> int | None:
        """The point a click ray hits. Among the points drawn in front when a ``mask`` of them is given: through a
        gap between a sparse scan's front points the ray would otherwise reach the back, and paint there."""
        o, d = self._gt_ray(origin, direction)
        tol = max(0.75 * self.host.point_size, 1.5 * self.ctl.require_index().spacing)
        if mask is None:
            return self.ctl.pick(o, d, tolerance=tol)
        return pick_ray(self.ctl.require_index(), o, d, tolerance=2 * tol, mask=mask)

    def _brush_kwargs(self) -> dict:
        return dict(radius=self.brush_radius(), strength=float(self.strength.value),
                    value=float(self.value.value), falloff=self.falloff.value, mode=self.mode.value)

    def mask(self) -> np.ndarray | None:
        """With "Visible points only": the points drawn in front (a depth test at the drawn point size), so a dab
        paints the whole patch under the brush; None when off or before the first camera message."""
        cam = self.camera()
        if not self.visible_only.value or cam is None:
            return None
        # The sampled surface counts as closed: a random sampling leaves gaps of a few spacings between its drawn
        # points, and the object's back must not show through them.
        splat = max(self.host.point_size, 4.0 * self.ctl.require_index().spacing)
        return depth_visible(self.ctl.require_index(), cam, splat=splat)

    # --- pointer gestures (on the executor) --------------------------------------------------------------------
    def _click(self, event) -> None:
        if not self.panel.live():
            return
        if self.polygon is not None:          # polygon select: every click (on the object or not) is a corner
            self._add_corner(event.ray_origin, event.ray_direction)
            return
        mask = self.mask()
        i = self._pick(event.ray_origin, event.ray_direction, mask)
        if i is None:
            return
        # (no ring is left at the dab: the page's own cursor follows the pointer instead)
        if self.color_armed:
            self._disarm_color()
            self._select_color(i)
        elif self.fill_armed:
            self.fill_armed = False
            self.fill_btn.label = FILL_IDLE
            self._fill(i)
        else:
            self.ctl.dab(i, mask=mask, **self._brush_kwargs())
        self.panel.changed()

    def _drag(self, event) -> None:
        if not self.panel.live():
            return
        phase = event.phase
        if phase == "start":
            self._drag_camera = Camera.from_viser(event.client.camera)
            self._drag_mask = self.mask()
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
            self.panel.changed()

    def _stroke_to(self, screen_pos) -> None:
        cam = self._drag_camera or Camera.from_viser(self.client.camera)
        o, d = cam.ray(screen_pos)
        i = self._pick(o, d, self._drag_mask)
        if i is None:
            return
        p = self.ctl.require_index().points[i]
        kw = self._brush_kwargs()
        step = 0.5 * kw["radius"] * self.ctl.require_index().size
        last = self._drag_last
        # Fill gaps between two updates far apart with dabs along the segment, so a fast stroke stays a line.
        if last is not None and step > 0:
            gap = float(np.linalg.norm(p - last))
            for t in np.arange(step, gap, step) / max(gap, 1e-12):
                self.ctl.dab(last + t * (p - last), mask=self._drag_mask, **kw)
        self.ctl.dab(i, mask=self._drag_mask, **kw)
        self._drag_last = p.copy()
        self.panel.changed(fast=True)

    def _rect(self, event) -> None:
        if not self.panel.live():
            return
        cam = self.camera()
        if cam is None:
            return
        sel = box_select(self.ctl.require_index(), event.screen_min, event.screen_max, camera=cam, mask=self.mask())
        self._set_selection(sel)
        if not sel.any():
            self.host.notify("Nothing selected", "No point of the ground-truth pane lies in that box.")

    def _set_selection(self, sel: np.ndarray) -> None:
        with self.ctl.lock:
            self.ctl.selection = sel if sel.any() else None
        self.panel.changed()

    # --- buttons -----------------------------------------------------------------------------------------------
    def _selection_change(self, which: str) -> None:
        if which == "Grow":
            self.ctl.grow_selection()
        elif which == "Shrink":
            self.ctl.shrink_selection()
        else:
            self.ctl.deselect()

    def arm_fill(self) -> None:
        self.ctl.require_stack()
        self.cancel_polygon()
        self._disarm_color()
        self.fill_armed = not self.fill_armed
        self.fill_btn.label = "Click a point to fill its region…" if self.fill_armed else FILL_IDLE
        self.panel.update_status()
        self.update_cursor()

    def arm_color(self) -> None:
        """Fill by colour: the next click on the picture selects (again: cancel)."""
        self.ctl.require_stack()
        if self.host.photo is None:
            raise AffvizError("Fill by colour works on images only: this sample has no photo")
        self.cancel_polygon()
        self.fill_armed = False
        self.fill_btn.label = FILL_IDLE
        self.color_armed = not self.color_armed
        self.color_btn.label = "Click a pixel to select its colour…" if self.color_armed else COLOR_IDLE
        self.panel.update_status()
        self.update_cursor()

    def _disarm_color(self) -> None:
        self.color_armed = False
        self.color_btn.label = COLOR_IDLE

    def _select_color(self, seed: int) -> None:
        """The clicked pixel's similar-coloured region of the photo becomes the selection (Set / Add / ... next)."""
        photo = self.host.photo
        if photo is None:
            raise AffvizError("Fill by colour works on images only: this sample has no photo")
        n = self.ctl.select_color(photo, seed, tolerance=float(self.color_tol.value),
                                  contiguous=bool(self.color_contiguous.value),
                                  within_selection=bool(self.color_within.value))
        if not n:
            self.host.notify("Nothing selected", "No pixel of that colour lies inside the selection.")

    def _fill(self, seed: int) -> None:
        """Region growing from the clicked point, stopped where "Fill stops at" says; the region gets the Target
        value as one undoable step."""
        ctl, bound = self.ctl, self.fill_bound.value
        with ctl.lock:
            region = grow_region(ctl.require_index(), seed, bound=bound, max_angle=float(self.fill_angle.value),
                                 values=ctl.values, threshold=self.host.threshold)
            new, _ = apply_to_selection(ctl.values, region, mode="set", value=float(self.value.value))
            ctl.set_values(new, "fill", note=f"stops at {bound}")

    def _smooth(self) -> None:
        ctl = self.ctl
        with ctl.lock:
            ctl.require_stack()
            mask = None
            if self.smooth_sel.value:
                if ctl.selection is None:
                    raise AffvizError("'Smooth selection only' is on but nothing is selected: shift-drag a box or "
                                      "use Polygon select first")
                mask = ctl.selection
            new = smooth(ctl.values, ctl.require_index(), iterations=1, alpha=0.5, mask=mask)
            ctl.set_values(new, "smooth-selection" if mask is not None else "smooth")

    def _copy_from(self) -> None:
        aff = self.copy_from.value
        s = self.host.sample
        labels = s.labels if s is not None else {}
        if aff not in labels:
            raise AffvizError("this sample has no other labelled affordance to copy from")
        self.ctl.set_values(labels[aff], f"copy:{aff}")

    def _from_prediction(self) -> None:
        name = self.pred_from.value
        a = self.host.answers.get(name)
        if a is None:
            raise AffvizError("no model has answered for this sample yet: ask (Ground) first")
        self.ctl.set_values(a.values, f"prediction:{name}", note=a.query)

    # --- polygon select: viser has no lasso, so the corners are clicked one by one ------------------------------
    def start_polygon(self) -> None:
        self.ctl.require_stack()
        self.fill_armed = False
        self.fill_btn.label = FILL_IDLE
        self._disarm_color()
        self.polygon = []
        self.poly_ops.visible = True
        self.poly_btn.label = "Polygon: click the corners…"
        self._draw_polygon()
        self.panel.update_status()
        self.update_cursor()

    def _add_corner(self, origin, direction) -> None:
        """A corner where the click ray passes the GT object's centre depth (so the outline is drawn on it)."""
        if self.polygon is None:
            return
        o, d = self._gt_ray(origin, direction)
        d = d / np.linalg.norm(d)
        t = float((self.ctl.require_index().center - o) @ d)
        self.polygon.append(o + max(t, 1e-3) * d)
        self._draw_polygon()

    def close_polygon(self) -> None:
        corners, cam = self.polygon, self.camera()
        if corners is None:
            return
        self.cancel_polygon()
        if len(corners) < 3:
            raise AffvizError(f"a polygon needs at least 3 corners, got {len(corners)}: click around the region "
                              "on the ground-truth pane")
        if cam is None:
            return
        uv, _ = project(np.array(corners), cam)
        sel = polygon_select(self.ctl.require_index(), uv, camera=cam, mask=self.mask())
        self._set_selection(sel)
        if not sel.any():
            self.host.notify("Nothing selected", "No visible point of the ground-truth pane lies in that polygon.")

    def cancel_polygon(self) -> None:
        self.polygon = None
        self._remove_polygon_node()
        self.poly_ops.visible = False
        self.poly_btn.label = "Polygon select"

    def _remove_polygon_node(self) -> None:
        if self._polygon_node is not None:
            try:
                self._polygon_node.remove()
            except Exception:  # noqa: BLE001 — gone with the client
                pass
            self._polygon_node = None

    def _draw_polygon(self) -> None:
        self._remove_polygon_node()
        if not self.polygon:
            return
        segs = polygon_segments(self.polygon, self.ctl.require_index().size)
        # Under the GT object's frame (corners are in its coordinates): the outline follows the pane on an orbit.
        self._polygon_node = self.client.scene.add_line_segments(
            self._node("edit_polygon"), segs, CURSOR_COLOR, thickness=2.0, thickness_units="screen")

    # --- hotkeys -----------------------------------------------------------------------------------------------
    def set_mode(self, mode: str) -> None:
        self.cancel_polygon()
        self.fill_armed = False
        self.fill_btn.label = FILL_IDLE
        self._disarm_color()
        self.mode.value = mode
        self.update_cursor()

    def resize(self, factor: float) -> None:
        if self._pixel:   # an image: half-pixel steps
            lo, hi = float(self.radius.min), float(self.radius.max)
            v = float(self.radius.value)
            r = float(np.clip(round(v * factor * 2) / 2, lo, hi))
            if r == v:
                r = float(np.clip(r + (0.5 if factor > 1 else -0.5), lo, hi))
            self.radius.value = r
            self.update_cursor()
            return
        r = float(np.clip(round(float(self.radius.value) * factor, 2), 0.01, 0.5))
        if r == float(self.radius.value):
            r = float(np.clip(r + (0.01 if factor > 1 else -0.01), 0.01, 0.5))
        self.radius.value = r
        self.update_cursor()

    # --- the brush cursor --------------------------------------------------------------------------------------
    def camera_moved(self) -> None:
        """viser's loop (the camera callback): one cursor update is queued for a burst of camera messages."""
        if self.panel.enabled and not self._cursor_due:
            self._cursor_due = True
            self.panel.run(self.update_cursor, redraw=False)

    def update_cursor(self) -> None:
        """Tell the page where the GT pane is on screen and how large the brush is there; the page draws the ring
        under the pointer (viser sends the server no pointer-move events)."""
        self._cursor_due = False
        spec = None
        index = self.ctl.index
        cam = self.camera() if self.panel.enabled and index is not None else None
        brushing = self.polygon is None and not self.fill_armed and not self.color_armed
        if cam is not None and index is not None and brushing:
            spec = cursor_spec(index, cam, self.brush_radius())
        html = cursor_html(spec)
        if html != self._cursor_sent:
            self._cursor_sent = html
            self.cursor.content = html
