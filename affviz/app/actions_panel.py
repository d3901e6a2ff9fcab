"""The Actions folder of one tab (issue 13, Deliver 6): where and how to act on an articulated object.

- A pane per ticked actionability model (``maal``, ``where2act-critic``, ``random-actions``, opened with their
  bundled weights by :func:`~affviz.articulated.evaluation.open_actionability_model`): its map φ for the chosen
  primitive, computed on the object as the Parts sliders pose it (the stored points are metres in the object's
  frame, as the models were trained on), scored against the ground truth when that shows the same primitive.
- Clicking a point (the tab's readout click) asks the "Proposals from" model for its top-k gripper poses there; each
  is drawn as a gripper glyph (two fingers, palm, approach stem) in the ground-truth pane, coloured by its success
  likelihood with the tab's colour map, and listed in a table. "Chosen proposal" picks one (the best first).
- **Try it** runs the chosen proposal in SAPIEN (:meth:`ArticulationSim.interact_traced`) from the sliders' joint
  state, plays the part's motion and the gripper in the page (~20 frames a second), leaves the object (and the
  sliders) at the end state and says whether it succeeded by Where2Act's rule.

The panel knows its tab only through :class:`ActionsHost`; everything slow runs on the tab's executor.
"""
from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import viser

from affviz.app.panel_host import PanelHost
from affviz.app.panes import View
from affviz.app.text import md_escape
from affviz.core import colormaps as cm
from affviz.core.errors import AffvizError
from affviz.core.metrics import metrics_caption, sample_metrics
from affviz.formats.partnet import PRIMITIVES   # (sim's, without loading SAPIEN)

if TYPE_CHECKING:
    from affviz.app.posing import Articulation

MODELS = {"maal": "MAAL", "where2act-critic": "Where2Act critic", "random-actions": "random actions"}
K_DEFAULT, K_MAX = 8, 20
FPS = 20.0
SIMS_KEPT = 4             # objects whose physics (ArticulationSim) a tab keeps loaded: back and forth stays instant
TRACE_EVERY = 10          # physics steps per frame (1/500 s each): half real speed, a push of 400 steps in 2 s
GLYPH = 0.36              # a gripper glyph's length in the panes' units (the object's radius is 1)
GLYPH_WIDTH = 4.0         # its lines, in screen pixels (the chosen one twice as wide)


def gripper_segments(tip: np.ndarray, direction: np.ndarray, up: np.ndarray, size: float = GLYPH) -> np.ndarray:
    """A gripper glyph as line segments (4, 2, 3): two fingers along ``direction`` ending at ``tip``, spread along
    ``up`` (the axis the fingers close along), the palm joining them, and the approach stem behind it."""
    d = np.asarray(direction, np.float64)
    d = d / (np.linalg.norm(d) or 1.0)
    u = np.asarray(up, np.float64)
    u = u - (u @ d) * d
    u = u / (np.linalg.norm(u) or 1.0)
    t = np.asarray(tip, np.float64)
    half, finger = 0.22 * size, 0.4 * size
    a, b = t + half * u, t - half * u              # the finger tips
    pa, pb = a - finger * d, b - finger * d         # where the fingers meet the palm
    palm = t - finger * d
    stem = palm - (size - finger) * d
    return np.array([[pa, a], [pb, b], [pa, pb], [palm, stem]], np.float32)


def _rgb(c: np.ndarray) -> tuple[int, int, int]:
    return int(c[0]), int(c[1]), int(c[2])


def outcome_text(hit: Any, part: str, kind: str) -> str:
    """What a trial did, in words: succeeded / failed / invalid, how far the part moved and why it failed."""
    unit = "m" if kind == "prismatic" else "rad"
    moved = abs(hit.part_motion)
    how = ("outward" if hit.part_motion > 0 else "inward") if kind == "prismatic" else \
        ("open" if hit.part_motion > 0 else "shut")
    motion = f"the {part} moved {moved:.3f} {unit} {how}" if moved >= 5e-4 else f"the {part} did not move"
    if not hit.valid:
        return (f"invalid trial: the gripper touched the object at its start pose, or first touched it with the palm "
                f"or another part (Where2Act's contact rule); {motion}")
    if hit.target_joint is None:
        return f"failed: the {part} is fixed (no joint moves it)"
    if hit.success:
        return f"succeeded: {motion}"
    if moved <= 0.01:
        return f"failed: {motion} (success needs more than 0.01 {unit})"
    return f"failed: {motion}, but not in the {hit.primitive} direction (Where2Act's rule)"


class ActionsHost(PanelHost, Protocol):
    """What the Actions folder may read and call on its tab, besides :class:`~affviz.app.panel_host.PanelHost`'s."""

    @property
    def colormap(self) -> str:
        """View → Colour map."""

    @property
    def articulation(self) -> Articulation | None:
        """The shown sample's kinematics (the Parts folder's), None for a sample without joints."""

    def joint_values(self) -> dict[str, float]:
        """The Parts sliders' joint values (joint → rad or m)."""

    def set_joint_values(self, values: dict[str, float]) -> None:
        """Put the Parts sliders at ``values`` and pose the object there (every pane)."""

    def move_object(self, points: np.ndarray, mesh_vertices: np.ndarray | None) -> None:
        """The shown object posed anew (one animation frame): points (as stored, same order) and mesh vertices."""

    def to_shown(self, points: np.ndarray) -> np.ndarray:
        """Object coordinates (as stored) → the panes' drawing frame."""

    def pane_node(self, key: str) -> str:
        """The scene name of pane ``key``'s object frame (nodes under it follow the pane)."""


class ActionsPanel:
    """The Actions folder of one tab. Created by the tab where the folder goes in the page."""

    def __init__(self, host: ActionsHost, *, panes_on: tuple[str, ...] = ()):
        """``panes_on``: the models (keys of :data:`MODELS`) whose panes are ticked when the tab opens."""
        self.host = host
        gui, g = host.client.gui, host.guarded
        self._models: dict[tuple[str, str], Any] = {}     # (name, primitive) → an opened model
        self.maps: dict[str, np.ndarray] = {}             # model → φ on the shown pose, for self.primitive.value
        self.reasons: dict[str, str] = {}                 # model → why its pane has no map (yet)
        self._version = 0                                 # bumped by anything that makes maps and proposals stale
        self.picked: int | None = None                    # the point the proposals are at
        self.proposals: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None   # directions, ups, likelihoods
        self._at: np.ndarray | None = None                # that point, object frame, at the pose they were made at
        self._glyphs: list = []
        self._sims: dict[str, Any] = {}                   # object folder → its ArticulationSim (SIMS_KEPT newest)
        self.last_outcome: str = ""
        self.folder = gui.add_folder("Actions", visible=False)
        with self.folder:
            self.primitive = gui.add_dropdown("Primitive", PRIMITIVES, initial_value="pulling",
                                              hint="the action the maps and proposals are for (follows the "
                                                   "Affordance when that is a primitive)")
            self.boxes = {name: gui.add_checkbox(f"{label} pane", name in panes_on,
                                                 hint=f"the {label} actionability map beside the ground truth")
                          for name, label in MODELS.items()}
            self.source = gui.add_dropdown("Proposals from", tuple(MODELS.values()))
            self.k = gui.add_slider("Top k", 1, K_MAX, 1, K_DEFAULT)
            self.table = gui.add_markdown("Click a point (when not editing) for its proposals.")
            self.chosen = gui.add_slider("Chosen proposal", 1, K_DEFAULT, 1, 1)
            self.try_btn = gui.add_button("Try it", icon=viser.Icon.PLAYER_PLAY, disabled=True,
                                          hint="run the chosen proposal in SAPIEN and play the part's motion")
            self.status = gui.add_markdown("")
        self.primitive.on_update(g(lambda _: self._changed(clear=True)))
        for box in self.boxes.values():
            box.on_update(g(lambda _: self._changed(clear=False)))
        for w in (self.source, self.k):
            w.on_update(g(lambda _: self._repropose()))
        self.chosen.on_update(g(lambda _: self.host.executor.submit(self._draw_glyphs)))
        self.try_btn.on_click(g(lambda _: self.try_it()))

    # --- the shown sample ------------------------------------------------------------------------------
    def sample_shown(self) -> None:
        """The tab drew a sample (or the same one with another affordance): the folder shows for articulated
        samples, the primitive follows a primitive affordance, the maps are computed anew and the glyphs go."""
        art = self.host.articulation
        self.folder.visible = art is not None
        aff = self.host.affordance
        if aff in PRIMITIVES and self.primitive.value != aff:
            self.primitive.value = aff   # programmatic: its callback ignores it
        self._changed(clear=True, redraw=False)

    def pose_changed(self) -> None:
        """The Parts sliders posed the object anew: the maps follow the pose; the proposals (made at the old pose)
        go."""
        self._changed(clear=True, redraw=True)

    def _changed(self, *, clear: bool, redraw: bool = True) -> None:
        self._version += 1
        if clear:
            self.maps.clear()
            self._clear_proposals()
        for name in self.active_models():
            if name not in self.maps:
                self.reasons[name] = "computing …"
        if redraw:
            self.host.redraw()
        if self.host.articulation is not None and any(n not in self.maps for n in self.active_models()):
            self.host.executor.submit(self._compute_maps, self._version)

    def active_models(self) -> list[str]:
        return [name for name, box in self.boxes.items() if box.value]

    # --- the models ------------------------------------------------------------------------------------
    def _model(self, name: str, primitive: str):
        """The model ``name`` for ``primitive``, opened once; AffvizError (ModelError) naming the missing weights."""
        key = (name, primitive)
        if key not in self._models:
            from affviz.articulated.evaluation import open_actionability_model

            self._models[key] = open_actionability_model(name, primitive)
        return self._models[key]

    def posed_points(self) -> np.ndarray:
        """The sample's points at the sliders' joint state: metres, object frame (what the models read)."""
        art, s = self.host.articulation, self.host.sample
        assert s is not None  # a sample is shown
        return s.points if art is None else art.points(self.host.joint_values())

    def _compute_maps(self, version: int) -> None:
        """Runs on the tab's executor: φ of each ticked model without one yet, on the posed object."""
        if version != self._version or self.host.sample is None:
            return
        points, primitive = self.posed_points(), self.primitive.value
        for name in self.active_models():
            if name in self.maps:
                continue
            try:
                model = self._model(name, primitive)
                t = time.perf_counter()   # (the map's time, not the first opening's)
                values = np.asarray(model.actionability(points), np.float32)
            except AffvizError as exc:
                if version == self._version:
                    self.reasons[name] = f"⚠ {exc.problem}"
                    self.host.notify(f"No {MODELS[name]} map", str(exc), error=True)
                    self.host.redraw()
                continue
            if version != self._version:
                return   # a newer pose, primitive or sample: its own job computes it
            self.maps[name] = np.clip(np.nan_to_num(values), 0.0, 1.0)
            self.reasons[name] = f"{(time.perf_counter() - t) * 1e3:.0f} ms"
            self.host.redraw()

    # --- the panes as the tab draws them ---------------------------------------------------------------
    def _scored(self, gt: np.ndarray | None) -> bool:
        return gt is not None and self.host.affordance == self.primitive.value

    def views(self, gt: np.ndarray | None, num_points: int) -> list[View]:
        """A pane per ticked model: "MAAL · pulling", its map with its metrics against ``gt`` (when the ground
        truth shows the same primitive), or why it has none."""
        if self.host.articulation is None:
            return []
        out = []
        prim = self.primitive.value
        for name in self.active_models():
            title = f"{MODELS[name]} · {prim}"
            values = self.maps.get(name)
            if values is None or len(values) != num_points:
                out.append(View(f"act_{name}", title, np.zeros(num_points, np.float32),
                                caption=self.reasons.get(name, "computing …")))
                continue
            caption = self.reasons.get(name, "")
            if self._scored(gt):
                assert gt is not None  # _scored
                caption = f"{metrics_caption(sample_metrics(values, gt))}\n{caption}"
            else:
                caption = f"not scored: the ground truth shows {self.host.affordance}\n{caption}"
            out.append(View(f"act_{name}", title, values, caption=caption))
        return out

    def point_rows(self, i: int, gt: np.ndarray | None) -> list[str]:
        """The point readout's rows: each map's value at point ``i`` (and its difference to ``gt``)."""
        rows = []
        for name in self.active_models():
            v = self.maps.get(name)
            if v is not None and i < len(v):
                diff = f" ({float(v[i]) - float(gt[i]):+.3f} vs GT)" if self._scored(gt) and gt is not None else ""
                rows.append(f"| {md_escape(MODELS[name])} · {md_escape(self.primitive.value)} | "
                            f"{float(v[i]):.3f}{diff} |")
        return rows

    def metrics_md(self, gt: np.ndarray | None) -> str:
        """The Metrics folder's table of the maps against ``gt`` ("" when none is scored)."""
        if not self._scored(gt) or not any(n in self.maps for n in self.active_models()):
            return ""
        assert gt is not None  # _scored
        rows = ["| actionability | AUC | aIoU | SIM | MAE |", "|---|---|---|---|---|"]
        for name in self.active_models():
            v = self.maps.get(name)
            if v is None or len(v) != len(gt):
                continue
            m = sample_metrics(v, gt)
            f = lambda x, sc, d: "–" if np.isnan(x) else f"{x * sc:.{d}f}"  # noqa: E731
            rows.append(f"| {md_escape(MODELS[name])} · {md_escape(self.primitive.value)} | {f(m['auc'], 100, 1)} | "
                        f"{f(m['aiou'], 100, 1)} | {f(m['sim'], 1, 3)} | {f(m['mae'], 1, 3)} |")
        return "\n".join(rows)

    # --- proposals -------------------------------------------------------------------------------------
    def source_model(self) -> str:
        return next(n for n, label in MODELS.items() if label == self.source.value)

    def point_picked(self, index: int | None) -> None:
        """Runs on the tab's executor (the readout's click): the proposals at point ``index`` (None: none)."""
        if self.host.articulation is None:
            return
        self.picked = index
        self._propose()

    def _repropose(self) -> None:
        """Runs on viser's callback threads ("Proposals from", Top k)."""
        if self.picked is not None:
            self.host.executor.submit(self._propose)

    def _propose(self) -> None:
        """Runs on the tab's executor: the chosen model's top-k at the picked point, drawn and listed."""
        self._clear_proposals(keep_point=True)
        if self.picked is None or self.host.sample is None:
            return
        name, prim, k = self.source_model(), self.primitive.value, int(self.k.value)
        points = self.posed_points()
        try:
            model = self._model(name, prim)
            t = time.perf_counter()
            dirs, ups, lik = model.proposals(points, int(self.picked), k=k)
        except AffvizError as exc:
            self.table.content = f"**No proposals:** {md_escape(str(exc))}"
            self.host.notify(f"No {MODELS[name]} proposals", str(exc), error=True)
            return
        ms = (time.perf_counter() - t) * 1e3
        self.proposals = (np.asarray(dirs, np.float64), np.asarray(ups, np.float64), np.asarray(lik, np.float64))
        self._at = points[int(self.picked)].astype(np.float64)
        n = len(lik)
        self.chosen.max = max(n, 2)   # (a slider needs a range; the value is clamped below)
        self.chosen.value = 1
        art = self.host.articulation
        link = str(self.host.sample.meta["point_links"][int(self.picked)])
        part = art.part_names.get(link, link) if art is not None else link
        head = (f"**{n} proposals** of {md_escape(MODELS[name])} for {md_escape(prim)} at point {self.picked} "
                f"(on the {md_escape(part)}; {ms:.0f} ms)")
        rows = [head, "| # | likelihood | direction | up |", "|---|---|---|---|"]
        for r in range(n):
            d, u = self.proposals[0][r], self.proposals[1][r]
            rows.append(f"| {r + 1} | {lik[r]:.3f} | ({d[0]:+.2f}, {d[1]:+.2f}, {d[2]:+.2f}) | "
                        f"({u[0]:+.2f}, {u[1]:+.2f}, {u[2]:+.2f}) |")
        self.table.content = "\n".join(rows)
        self.try_btn.disabled = False
        self._draw_glyphs()

    def clear_proposals(self) -> None:
        """The glyphs, the table and Try it go (the tab started editing labels: its clicks are the editor's)."""
        self._clear_proposals()

    def chosen_index(self) -> int:
        n = 0 if self.proposals is None else len(self.proposals[2])
        return int(min(max(int(self.chosen.value), 1), max(n, 1))) - 1

    def _clear_proposals(self, *, keep_point: bool = False) -> None:
        self._remove_glyphs()
        self.proposals, self._at = None, None
        if not keep_point:
            self.picked = None
        self.table.content = "Click a point (when not editing) for its proposals."
        self.try_btn.disabled = True

    def _remove_glyphs(self) -> None:
        for h in self._glyphs:
            try:
                h.remove()
            except Exception:  # noqa: BLE001 — its pane may have gone with the sample
                pass
        self._glyphs = []

    def _draw_glyphs(self, tip_offset: np.ndarray | None = None, *, only_chosen: bool = False) -> None:
        """The proposals as gripper glyphs in the ground-truth pane, coloured by likelihood; the chosen one wide.
        ``tip_offset`` (object metres): the chosen gripper moved that far (an animation frame). Runs on the tab's
        executor."""
        self._remove_glyphs()
        if self.proposals is None or self._at is None:
            return
        dirs, ups, lik = self.proposals
        colors = cm.colorize(np.clip(lik, 0.0, 1.0).astype(np.float32), self.host.colormap)
        scene, base = self.host.client.scene, f"{self.host.pane_node('gt')}/proposals"
        at = self._at
        best = self.chosen_index()
        for r in range(len(lik)):
            if only_chosen and r != best:
                continue
            tip = at + (tip_offset if (tip_offset is not None and r == best) else 0.0)
            segs = gripper_segments(self.host.to_shown(tip[None])[0], dirs[r], ups[r])
            wide = r == best
            self._glyphs.append(scene.add_line_segments(
                f"{base}/{r}", segs, _rgb(colors[r]), thickness=GLYPH_WIDTH * (2 if wide else 1),
                thickness_units="screen"))
        tip = at + (tip_offset if tip_offset is not None else 0.0)
        self._label(tip, dirs[best], f"#{best + 1}")

    def _label(self, tip: np.ndarray, direction: np.ndarray, text: str) -> None:
        """The chosen glyph's number, at the end of its stem."""
        shown = self.host.to_shown(np.asarray(tip, np.float64)[None])[0] - GLYPH * np.asarray(direction)
        self._glyphs.append(self.host.client.scene.add_label(
            f"{self.host.pane_node('gt')}/proposals/chosen", text, position=shown.astype(np.float64),
            anchor="bottom-center", font_size_mode="screen", font_screen_scale=0.9))

    def _draw_one(self, tip: np.ndarray, direction: np.ndarray, up: np.ndarray, likelihood: float,
                  text: str) -> None:
        """One gripper glyph (the tried one, where the trial left it), wide."""
        self._remove_glyphs()
        color = cm.colorize(np.array([min(max(likelihood, 0.0), 1.0)], np.float32), self.host.colormap)[0]
        segs = gripper_segments(self.host.to_shown(np.asarray(tip, np.float64)[None])[0], direction, up)
        self._glyphs.append(self.host.client.scene.add_line_segments(
            f"{self.host.pane_node('gt')}/proposals/tried", segs, _rgb(color),
            thickness=2 * GLYPH_WIDTH, thickness_units="screen"))
        self._label(tip, direction, text)

    # --- Try it ----------------------------------------------------------------------------------------
    def try_it(self) -> None:
        """Runs on viser's callback threads (Try it): the chosen proposal goes to the tab's executor."""
        if self.proposals is None or self.picked is None:
            raise AffvizError("no proposal to try", fix="click a point of the object first")
        self.status.content = "simulating …"
        self.try_btn.disabled = True
        self.host.executor.submit(self._try, self._version)

    def _sim(self, art: Articulation):
        key = str(art.obj.folder)
        if key not in self._sims:
            from affviz.articulated.sim import ArticulationSim

            self._sims[key] = ArticulationSim(art.obj)
            while len(self._sims) > SIMS_KEPT:   # dicts keep insertion order: the oldest object goes
                self._sims.pop(next(iter(self._sims)))
        return self._sims[key]

    def _try(self, version: int) -> None:
        """Runs on the tab's executor: simulate, animate, leave the object at the end state, say what happened."""
        art, s = self.host.articulation, self.host.sample
        if version != self._version or art is None or s is None or self.proposals is None or self.picked is None:
            self.status.content = "The object changed before the trial ran: click a point again."
            return
        i, r = int(self.picked), self.chosen_index()
        dirs, ups, _ = self.proposals
        assert self._at is not None  # proposals are made at a point
        values = self.host.joint_values()
        link = str(s.meta["point_links"][i])
        t = time.perf_counter()
        try:
            hit, trace = self._sim(art).interact_traced(self._at, dirs[r], ups[r], self.primitive.value,
                                                        qpos=art.qpos(values), target_link=link,
                                                        every=TRACE_EVERY)
        except AffvizError as exc:
            self.status.content = f"**The simulation failed:** {md_escape(str(exc))}"
            self.host.notify("The simulation failed", str(exc), error=True)
            self.try_btn.disabled = False
            return
        sim_ms = (time.perf_counter() - t) * 1e3
        self.status.content = f"playing the trial ({sim_ms:.0f} ms in SAPIEN) …"
        movable = {sl.joint for sl in art.sliders}
        names = trace.joint_names
        at_point = self._at
        for q, tip in zip(trace.qpos, trace.tips):
            if version != self._version or self.host.sample is not s:   # another sample, pose or primitive
                self.status.content = f"stopped: the view changed during the trial ({outcome_text(hit, 'part', '')})"
                return
            t0 = time.perf_counter()
            frame = {n: float(v) for n, v in zip(names, q) if n in movable}
            self.host.move_object(art.points(frame), art.mesh_vertices(frame))
            self._draw_glyphs(np.asarray(tip, np.float64) - at_point, only_chosen=True)
            time.sleep(max(0.0, 1.0 / FPS - (time.perf_counter() - t0)))
        end = {n: float(v) for n, v in zip(hit.joint_names, hit.qpos_after) if n in movable}
        for sl in art.sliders:   # the sliders' ranges hold the end state (the physics may overshoot a hair)
            if sl.joint in end:
                end[sl.joint] = min(max(end[sl.joint], sl.lower), sl.upper)
        part = art.part_names.get(hit.target_link, hit.target_link)
        joint = art.obj.joint(hit.target_joint) if hit.target_joint else None
        if joint is not None and not joint.movable:
            joint = None
        part = (joint.semantic if joint is not None and joint.semantic else part) or "part"
        self.last_outcome = outcome_text(hit, part, joint.kind if joint is not None else "prismatic")
        lik = float(self.proposals[2][r])
        self.host.set_joint_values(end)   # the sliders at the end state (the maps follow; the proposals go)
        self._draw_one(np.asarray(trace.tips[-1], np.float64), dirs[r], ups[r], lik, f"#{r + 1}")
        self.table.content = "Click a point again for proposals at this pose."
        self.status.content = f"**{md_escape(self.last_outcome)}** ({sim_ms:.0f} ms in SAPIEN, {hit.steps} steps)"
        self.host.notify("Try it", self.last_outcome)
