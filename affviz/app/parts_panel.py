"""The Parts folder of one tab (issue 13): an articulated sample's movable parts — colour by part (a pane with a
legend naming the parts), its joint axes in the ground-truth pane, and one slider per movable joint that poses the
object in every pane (labels stay with their points). Hidden for samples without joints.

The panel knows its tab only through :class:`PartsHost`; the kinematics are :mod:`affviz.app.posing`'s.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np
import viser

from affviz.app.executor import Ticket
from affviz.app.panel_host import PanelHost
from affviz.app.panes import View
from affviz.app.posing import Articulation, is_articulated
from affviz.app.text import md_escape
from affviz.core.errors import AffvizError

AXIS_COLOR = (255, 140, 0)
AXIS_HALF = 1.25         # half the drawn axis' length, in the panes' units (the object's radius is 1): it sticks out


class PartsHost(PanelHost, Protocol):
    """What the Parts folder may read and call on its tab, besides :class:`~affviz.app.panel_host.PanelHost`'s."""

    @property
    def gt_node(self) -> str:
        """The scene name of the ground-truth pane's object frame (the axes are drawn under it)."""

    def move_object(self, points: np.ndarray, mesh_vertices: np.ndarray | None) -> None:
        """The shown object posed anew: its points (as stored, same order) and mesh vertices, in every pane."""

    def to_shown(self, points: np.ndarray) -> np.ndarray:
        """Object coordinates (as stored) → the panes' drawing frame."""

    def object_posed(self) -> None:
        """The sliders posed the object anew (what depends on the pose follows: the actionability maps)."""


class PartsPanel:
    """The Parts folder of one tab. Created by the tab where the folder goes in the page."""

    def __init__(self, host: PartsHost):
        self.host = host
        gui, g = host.client.gui, host.guarded
        self.art: Articulation | None = None
        self.sliders: dict[str, viser.GuiSliderHandle] = {}
        self._axes: list = []
        self.editing = False   # the tab is editing labels: the object stays at rest (see hold_rest)
        self.folder = gui.add_folder("Parts", visible=False)
        with self.folder:
            self.colour = gui.add_checkbox("Colour by part", False, hint="each part its own colour, in a pane of "
                                           "its own with a legend")
            self.axes_on = gui.add_checkbox("Show joint axes", False, hint="each movable joint's axis through its "
                                            "origin, in the ground-truth pane")
            self.legend = gui.add_markdown("", visible=False)
            self.note = gui.add_markdown("")
        self.colour.on_update(g(lambda _: self.host.redraw()))
        self.axes_on.on_update(g(lambda _: self.host.executor.submit(self._draw_axes)))

    # --- the shown sample ------------------------------------------------------------------------------
    def sample_shown(self) -> None:
        """The tab drew a sample (at the pose its points were taken at): the folder shows its joints, and the same
        object keeps the pose its sliders have. Runs where the tab shows a sample (viser's callback threads or the
        tab's executor)."""
        s = self.host.sample
        same = self.art is not None and s is not None and self.art.sample.id == s.id
        if same and self.art is not None and s is not None:
            self.art.sample = s   # (re-read: same points)
        else:
            self._clear()
            if is_articulated(s):
                assert s is not None  # articulated
                try:
                    self.art = Articulation(s)
                except (AffvizError, OSError, KeyError) as exc:
                    self.host.notify("Cannot pose this object", str(exc), error=True)
                    self.art = None
            self._build_sliders()
        self.folder.visible = self.art is not None
        if self.art is not None and any(abs(v - sl.rest) > 1e-12 for sl, v in self._values_by_slider()):
            self._pose()
        else:
            self._draw_axes()

    def _clear(self) -> None:
        for h in self.sliders.values():
            h.remove()
        self.sliders = {}
        self.art = None
        self._remove_axes()
        self.legend.visible = False
        self.note.content = ""

    def _build_sliders(self) -> None:
        if self.art is None:
            return
        gui, g = self.host.client.gui, self.host.guarded
        with self.folder:
            for sl in self.art.sliders:
                h = gui.add_slider(sl.label, sl.lower, sl.upper, sl.step, sl.rest, disabled=self.editing,
                                   hint=f"joint {sl.joint}: {sl.lower:g} to {sl.upper:g}")
                h.on_update(g(lambda _: self.host.executor.latest(self._pose_latest)))
                self.sliders[sl.joint] = h
        self._write_note()

    def _write_note(self) -> None:
        if self.art is None:
            return
        n = len(self.art.sliders)
        self.note.content = (f"{n} movable joint{'s' if n != 1 else ''}: " + (
            "**at rest while editing labels** (the pose they are stored at, where the brush works); the sliders "
            "come back when editing stops." if self.editing else "a slider poses the object in every pane."))

    def hold_rest(self, editing: bool) -> None:
        """Editing labels started (True) or stopped. Labels are stored on the points at rest, so while editing the
        object is shown there: the sliders go back to rest and stay disabled until editing stops; the note says
        so. Runs on the tab's executor."""
        self.editing = editing
        if self.art is not None and editing:
            rest = {sl.joint: sl.rest for sl in self.art.sliders}
            if any(abs(v - rest[j]) > 1e-12 for j, v in self.joint_values().items()):
                self.set_values(rest)
        for h in self.sliders.values():
            h.disabled = editing
        self._write_note()

    def _values_by_slider(self):
        if self.art is None:
            return []
        return [(sl, float(self.sliders[sl.joint].value)) for sl in self.art.sliders if sl.joint in self.sliders]

    def joint_values(self) -> dict[str, float]:
        """The sliders' values: joint name → rad or m."""
        return {sl.joint: v for sl, v in self._values_by_slider()}

    # --- posing ------------------------------------------------------------------------------------------
    def _pose_latest(self, ticket: Ticket) -> None:
        """Runs on the tab's executor (a slider moved; a newer move drops this one if it has not started)."""
        if ticket.current:
            self._pose()

    def _pose(self) -> None:
        """Move the points and mesh to the sliders' joint state; the axes follow. Runs on the tab's executor or
        where the tab shows a sample."""
        art = self.art
        if art is None:
            return
        values = self.joint_values()
        self.host.move_object(art.points(values), art.mesh_vertices(values))
        self._draw_axes()
        self.host.object_posed()

    def set_values(self, values: dict[str, float]) -> None:
        """Put the sliders at ``values`` (joint → rad or m; others stay) and pose the object there (a trial's end
        state). Programmatic: the sliders' callbacks ignore it. Runs on the tab's executor."""
        for joint, v in values.items():
            if joint in self.sliders:
                self.sliders[joint].value = float(v)
        self._pose()

    # --- the joint axes ----------------------------------------------------------------------------------
    def _remove_axes(self) -> None:
        for h in self._axes:
            try:
                h.remove()
            except Exception:  # noqa: BLE001 — its pane may have gone with the sample
                pass
        self._axes = []

    def _draw_axes(self) -> None:
        """Draw (or remove) the joint axes in the ground-truth pane. Runs on the tab's executor or where the tab
        shows a sample."""
        self._remove_axes()
        if self.art is None or not self.axes_on.value:
            return
        scene, base = self.host.client.scene, f"{self.host.gt_node}/joint_axes"
        for k, (sl, origin, d) in enumerate(self.art.axes(self.joint_values())):
            o = self.host.to_shown(origin[None])[0].astype(np.float64)
            a, b = o - AXIS_HALF * d, o + AXIS_HALF * d
            side = np.cross(d, [0.0, 0.0, 1.0] if abs(d[2]) < 0.9 else [1.0, 0.0, 0.0])
            side = 0.08 * side / np.linalg.norm(side)
            tip = b - 0.16 * d
            segs = np.array([[a, b], [b, tip + side], [b, tip - side]], dtype=np.float32)
            self._axes.append(scene.add_line_segments(f"{base}/{k}", segs, AXIS_COLOR, thickness=0.03))
            self._axes.append(scene.add_label(f"{base}/{k}_label", sl.label.split(" (")[0], position=tuple(b),
                                              anchor="bottom-left", font_size_mode="screen"))

    # --- the Parts pane ----------------------------------------------------------------------------------
    def view(self) -> View | None:
        """The Parts pane (one colour per part, a legend naming them) while Colour by part is on; the folder's
        legend follows. Called by the tab while it draws."""
        if self.art is None or not self.colour.value:
            self.legend.visible = False
            return None
        colors, legend = self.art.part_colors()
        self.legend.content = "  \n".join(f"<span style='color:rgb{c}'>■</span> {md_escape(name)}"
                                          for name, c in legend)
        self.legend.visible = True
        return View("parts", "Parts", kind="colors", colors=colors, legend=legend)
