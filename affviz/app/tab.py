"""One browser tab: what it browses and shows. All state here is per tab; the dataset and models are shared.

The tab is the host of its parts, each of which knows it only through a narrow door (read-only properties and
callbacks, in the manner of the nerfstudio viewer's ``ControlPanel``):

- :class:`~affviz.app.ask_panel.AskPanel` (the Ask folder: questions, images, models, their answers; ``AskHost``);
- :class:`~affviz.app.hoi_view.HoiView` (Ask → "Show the 3D interaction": the lifted interaction image in a pane
  beside the object's, with a model's anchors; ``HoiHost``);
- :class:`~affviz.app.highlight_panel.HighlightPanel` (the Highlighter folder: a progressive model's live run, Stop,
  Save as prediction; ``HighlightHost``);
- :class:`~affviz.app.metrics_panel.MetricsPanel` (the dataset metrics in the Metrics folder; ``MetricsHost``);
- :class:`~affviz.app.export.ExportPanel` (the Export folder's downloads; ``ExportHost``);
- :class:`~affviz.app.edit_panel.EditPanel` (the Edit labels folder; :class:`~affviz.app.edit_host.EditHost`).

The tab keeps the Browse and View folders, the sample list, the page's address, drawing the panes and the point
readout. The blocks at the end of :class:`Tab` are those doors.
"""
from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
import viser

from affviz.app.actions_panel import ActionsPanel
from affviz.app.ask_panel import NO_METRICS, Answer, AskPanel
from affviz.app.executor import TabExecutor
from affviz.app.export import ExportPanel
from affviz.app.highlight_panel import HighlightPanel
from affviz.app.hoi_view import HoiView
from affviz.app.metrics_panel import MetricsPanel
from affviz.app.panes import Panes, Style, View
from affviz.app.parts_panel import PartsPanel
from affviz.app.text import md_code, md_escape
from affviz.core import colormaps as cm
from affviz.core.errors import AffvizError
from affviz.core.sample import Sample

if TYPE_CHECKING:
    from affviz.app.server import App

ALL = "(all)"


class Tab:
    """One browser tab: its Browse and View folders, its parts (Ask, Metrics, Export, Edit labels), what it shows.

    Threads. viser runs a widget's (synchronous) callbacks on its callback threads ("viser's callback threads"),
    async ones and scene clicks on its event loop ("viser's loop"); everything slower or ordered — the models'
    answers, a point's values, restoring an address, the metrics, the edit panel's work — runs on the tab's
    :class:`~affviz.app.executor.TabExecutor` ("the tab's executor"). Drawing takes ``_draw_lock``, since both
    callback threads and the executor redraw. Each handler's docstring says which of these runs it.
    """

    def __init__(self, app: App, client: viser.ClientHandle):
        self.app = app
        self.ds = app.dataset
        self.client = client
        self.panes = Panes(client, up=app.up, front=app.front, view_turn=app.view_turn)
        self.style = Style()
        self.sample: Sample | None = None
        self.ids: list[str] = []
        self.index = 0
        self.entry_affs: list[str | None] = []   # per list entry: the affordance it is about (a table's rows)
        self.group: tuple[str, list[tuple[str, str]]] | None = None   # (what, pairs) picked in the metrics
        self._shown: tuple[str, str] | None = None   # (sample, affordance) drawn last
        self.url = None
        # Everything this tab runs off viser's threads (answers, point reads, the editor's work, the metrics).
        self.executor = TabExecutor(f"affviz-tab-{client.client_id}", self._job_failed)
        self._draw_lock = threading.RLock()
        self._build_gui()
        from affviz.app.edit_panel import EditPanel  # editing mode (its door to the tab: the EditHost block below)

        self.editor = EditPanel(self)
        # The page reports its address (?sample=…) once it has drawn the panel: a reload reopens that view.
        from affviz.app.urlstate import PageUrl

        self.url = PageUrl(client.gui, app, self.guarded(self.restore_view), self.executor)
        self.refilter()

    # --- messages ----------------------------------------------------------------------------------------
    def notify(self, title: str, body: str, *, error: bool = False) -> None:
        """A message in the page (viser shows it as plain text: no escaping); an error's server paths are left
        out (:meth:`App.public`)."""
        if error:
            body = self.app.public(body)
        self.client.add_notification(title, body, color="red" if error else None, auto_close_seconds=8.0,
                                     with_close_button=True)

    def _job_failed(self, exc: BaseException) -> None:
        """Runs on the tab's executor: a job of this tab failed."""
        if isinstance(exc, AffvizError):
            self.notify("Cannot do that", str(exc), error=True)
        else:
            self.notify("Something failed", f"{type(exc).__name__}: {exc}", error=True)

    def guarded(self, fn):
        """Wrap a GUI callback: an error becomes a message in the page and the server keeps serving.

        Only what the visitor did reaches ``fn``: viser calls a widget's callbacks for assignments made in Python too,
        with ``event.client`` None (viser 1.1, ``_GuiInputHandle.value``'s setter), and the tab's own assignments
        (restoring an address, filling the lists) must not run the handlers again. Called without an event, ``fn``
        runs."""
        def run(*args):
            if args and getattr(args[0], "client", True) is None:
                return None
            try:
                return fn(*args)
            except AffvizError as exc:
                self.notify("Cannot do that", str(exc), error=True)
            except Exception as exc:  # noqa: BLE001
                import traceback

                traceback.print_exc()
                self.notify("Unexpected error", f"{type(exc).__name__}: {exc}", error=True)
        return run

    # --- GUI ---------------------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui, ds, g = self.client.gui, self.ds, self.guarded
        gui.add_markdown(f"**affviz** · {md_code(ds.root.name)} · {md_escape(ds.format)} · {len(ds)} samples")

        with gui.add_folder("Browse"):
            self.split = gui.add_dropdown("Split", (ALL, *ds.splits))
            self.cls = gui.add_dropdown("Class", (ALL, *ds.classes))
            affs = tuple(self.app.affordances) or ("",)
            self.aff = gui.add_dropdown("Affordance", affs, initial_value=affs[0])
            self.only_labelled = gui.add_checkbox("Only samples labelled for it", self.app.labelled_for(affs[0]))
            self.find = gui.add_text("Find sample id", "", hint="part of a sample id, any case: the list narrows "
                                     "to every match")
            self.find_note = gui.add_markdown("", visible=False)
            self.sort = gui.add_dropdown("Sort by", ("dataset order",),
                                         hint="worst first by the metric of the affordance on screen (after "
                                              "Metrics → Compute dataset metrics)")
            self.group_md = gui.add_markdown("", visible=False)
            self.ungroup_btn = gui.add_button("Show all samples", icon=viser.Icon.X, visible=False)
            self.prev_btn = gui.add_button("Previous sample", icon=viser.Icon.CHEVRON_LEFT)
            self.next_btn = gui.add_button("Next sample", icon=viser.Icon.CHEVRON_RIGHT)
            self.facts = gui.add_markdown("")
        for h in (self.split, self.cls, self.only_labelled):
            h.on_update(g(lambda _: self.refilter(ungroup=True)))
        self.sort.on_update(g(lambda _: self.refilter(jump=True)))
        self.aff.on_update(g(lambda _: self.on_affordance()))
        self.find.on_update(g(lambda _: self.on_find()))
        self.ungroup_btn.on_click(g(lambda _: self.refilter(ungroup=True)))
        self.prev_btn.on_click(g(lambda _: self.step(-1)))
        self.next_btn.on_click(g(lambda _: self.step(+1)))
        # Keyboard (viser's command palette; ignored while typing in a field). W A S D Q E and the arrows move the
        # camera, so these keys avoid them.
        commands: tuple[tuple[str, Literal["N", "P", "T"], Literal["shift"] | None, Callable[[], object]], ...] = (
            ("Next sample", "N", None, lambda: self.step(+1)),
            ("Previous sample", "P", None, lambda: self.step(-1)),
            ("Next affordance", "T", None, lambda: self.step_affordance(+1)),
            ("Previous affordance", "T", "shift", lambda: self.step_affordance(-1)))
        for label, key, mod, fn in commands:
            gui.add_command(label, hotkey=key, modifier=mod).on_trigger(g(lambda _, fn=fn: fn()))

        self.ask = AskPanel(self)   # the Ask folder (its door to the tab: the AskHost block below)
        # Ask → "Show the 3D interaction", under the interaction image (its door: the HoiHost block below)
        self.hoi = HoiView(self, folder=self.ask.folder,
                           order=(self.ask.upload.order + self.ask.models_folder.order) / 2)
        # the Highlighter folder (shown while a progressive model is loaded; its door: the HighlightHost block)
        self.highlighter = HighlightPanel(self)
        self.ask.question.on_update(g(lambda _: self.highlighter.refresh_prompt()))   # the "question" prompt

        with gui.add_folder("View"):
            self.cmap = gui.add_dropdown("Colour map", cm.COLORMAPS, initial_value="grey-red")
            self.bar = gui.add_image(cm.colorbar("grey-red"), label="0 → 1")
            self.binarize = gui.add_checkbox("Binarise at threshold", False)
            self.threshold_slider = gui.add_slider("Threshold", 0.0, 1.0, 0.05, 0.5)
            self.diff = gui.add_checkbox("Difference (prediction − GT)", True)
            self.argmax = gui.add_checkbox("Argmax of all GT affordances", False)
            self.legend = gui.add_markdown("", visible=False)
            self.point_size_slider = gui.add_slider("Point size", 0.005, 0.08, 0.005, self.style.point_size)
            self.mesh_on = gui.add_checkbox("Show mesh", True)
            self.far_side = gui.add_checkbox("Hide far side (thin walls)", False,
                                             hint="an opaque surface just inside the points: labels inside an "
                                                  "object no longer show through its wall")
            self.presets = gui.add_button_group("View from", ("Front", "Side", "Top", "Fit"))
            self.readout = gui.add_markdown("Click a point (when not editing) to read its values.")
        for control in (self.cmap, self.binarize, self.threshold_slider, self.diff, self.argmax,
                        self.point_size_slider, self.mesh_on, self.far_side):
            control.on_update(g(lambda _: self.redraw()))
        self.presets.on_click(g(lambda e: self.panes.view(e.target.value.lower())))
        # the readout (editing has its own click handler); viser awaits an async callback (typed as a plain one)
        self.client.scene.on_click()(self._on_scene_click)  # type: ignore[arg-type]
        self._readout_at: int | None = None
        self.parts = PartsPanel(self)   # the Parts folder of articulated samples (its door: the PartsHost block)
        # the Actions folder of articulated samples (its door: ActionsHost), its panes as the server chose
        self.actions = ActionsPanel(self, panes_on=self.app.actionability)

        with gui.add_folder("Metrics"):
            self.metrics_md = gui.add_markdown("")
            self.metrics = MetricsPanel(self)   # dataset metrics: tables, histograms, "show these samples"
        self.export = ExportPanel(self)   # the Export folder

    # --- browsing ----------------------------------------------------------------------------------------
    def refilter(self, *, ungroup: bool = False, jump: bool = False, keep_view: bool = False,
                 prefer: str | None = None) -> None:
        """Recompute the sample list — a metrics group (see :meth:`show_group`), else the filters narrowed by Find —
        and its order. The current sample (or ``prefer``) stays shown if it survives, else (and with ``jump``) the
        first entry: the worst when sorted by a metric. ``keep_view``: do not redraw a sample that stays."""
        if ungroup:
            self.group = None
        aff = self.aff.value
        if self.group is not None:
            pairs = list(self.group[1])
        else:
            ids = self.app.filter_ids(split=self.split.value, cls=self.cls.value,
                                      affordance=aff if self.only_labelled.value else None)
            pairs = [(i, aff) for i in self._found(ids)]
        pairs = self.app.tables.sorted_pairs(pairs, self.sort.value)   # each by its own affordance's metric
        self.ids = [sid for sid, _ in pairs]
        self.entry_affs = [a for _, a in pairs] if self.group is not None else [None] * len(pairs)
        current = prefer or (self.sample.id if self.sample else None)
        here = [i for i, (sid, a) in enumerate(pairs) if sid == current and (self.group is None or a == aff)]
        self.index = here[0] if here and not jump else 0
        self.group_md.content = (f"**{len(pairs)} samples** from the metrics: {md_escape(self.group[0])}"
                                 if self.group is not None else "")
        self.group_md.visible = self.ungroup_btn.visible = self.group is not None
        self._go(keep_view=keep_view)

    def _found(self, ids: list[str]) -> list[str]:
        """``ids`` narrowed to those containing the Find text (any case); all of them when none does."""
        text = self.find.value.strip()
        self.find_note.visible = bool(text)
        if not text:
            return ids
        hits = [i for i in ids if text.lower() in i.lower()]
        elsewhere = sum(1 for i in self.ds.ids if text.lower() in i.lower()) - len(hits)
        outside = f" ({elsewhere} more outside these filters)" if elsewhere else ""
        if not hits:
            self.find_note.content = f"No sample id in this list contains {md_code(text)}{outside}."
            return ids
        self.find_note.content = f"**{len(hits)}** sample ids contain {md_code(text)}{outside}."
        return hits

    def show_group(self, what: str, pairs) -> None:
        """Make a table row's or histogram range's (sample, affordance) pairs the list, and show its first. Runs on
        viser's callback threads (the metrics' pick and range buttons)."""
        self.group = (what, list(pairs))
        self.refilter(jump=True)

    def sort_options_changed(self, options: tuple[str, ...]) -> None:
        """Runs on the tab's executor (the metrics were computed)."""
        self.sort.options = options   # (programmatic: the Sort callback ignores it)

    def _go(self, *, keep_view: bool = False) -> None:
        """Show entry ``self.index`` (with its own affordance in a metrics group)."""
        own_aff = self.entry_affs[self.index] if self.ids else None
        if own_aff is not None and own_aff != self.aff.value and own_aff in self.aff.options:
            self.aff.value = own_aff
        if keep_view and self.ids and self.sample is not None and \
                self._shown == (self.ids[self.index], self.aff.value):
            self._show_facts()
            self.write_url()
            return
        self.show_sample()

    def on_find(self) -> None:
        """Runs on viser's callback threads (Find sample id typed)."""
        self.refilter(ungroup=True, keep_view=True)

    def step(self, delta: int) -> None:
        """Runs on viser's callback threads (Next / Previous, N / P)."""
        if self.ids:
            self.index = (self.index + delta) % len(self.ids)
            self._go()

    def step_affordance(self, delta: int) -> None:
        """The next (previous) affordance labelled on this sample (any affordance when none is). Runs on viser's
        callback threads (T / shift+T)."""
        options = list(self.aff.options)
        mine = [a for a in options if self.sample is not None and a in self.sample.labels] or options
        cur = self.aff.value
        i = mine.index(cur) if cur in mine else (-1 if delta > 0 else 0)
        new = mine[(i + delta) % len(mine)]
        if new != cur:
            self.aff.value = new   # programmatic: the widget's callback ignores it, so
            self.on_affordance()

    def on_affordance(self) -> None:
        """Runs on viser's callback threads (the Affordance list; T)."""
        if self._only_labelled_if_any():   # nothing labelled for it: every sample, from the one shown
            self.refilter(keep_view=True)
            return
        if self.group is None and (self.only_labelled.value or self.app.tables.parse_sort(self.sort.value)):
            self.refilter(keep_view=True)   # the list (labelled for it) and the order (its metric) follow
        else:
            self.show_sample()

    # --- vocabulary and labelled samples (editing's hook) ---------------------------------------------------
    def refresh_affordances(self) -> None:
        """The vocabulary or the labelled samples changed (an affordance added, a save): the Affordance choices
        follow, and the sample list is recomputed, keeping the shown sample (the list and the panes stay on the
        same one). Runs on the tab's executor (its editor's save; App.affordance_added)."""
        affs = tuple(self.app.affordances) or ("",)
        if tuple(self.aff.options) != affs:
            self.aff.options = affs
        self._only_labelled_if_any()
        if self.sample is not None:   # the entry the list is on (a Next may be waiting for a save) stays
            self.refilter(keep_view=True, prefer=self.ids[self.index] if self.ids else None)

    def _only_labelled_if_any(self) -> bool:
        """"Only samples labelled for it" is off while nothing is labelled for the shown affordance (an empty list
        would leave the panes on a sample the list does not have). True when it was just turned off."""
        if not (self.only_labelled.value and not self.app.labelled_for(self.aff.value)):
            return False
        self.only_labelled.value = False
        return True

    # --- the view in the page's address ------------------------------------------------------------------
    def view_pairs(self) -> list[tuple[str, str]]:
        """What the address says about this tab's view (see :mod:`affviz.app.urlstate`)."""
        pairs = [("sample", self.sample.id)] if self.sample is not None else []
        pairs += [("aff", self.aff.value), ("split", self.split.value)]
        if self.cls.value != ALL:
            pairs.append(("class", self.cls.value))
        pairs += [("model", m) for m in self.active_models()] or [("model", "")]
        pairs += [("diff", "1" if self.diff.value else "0"), ("argmax", "1" if self.argmax.value else "0")]
        return pairs

    def write_url(self) -> None:
        if self.url is not None:
            self.url.write(self.view_pairs())

    def restore_view(self, view: dict[str, list[str]]) -> None:
        """Show the view an address names (a reload, a shared link); what this dataset lacks is said, not shown.
        Runs on the tab's executor (PageUrl)."""
        if not view:   # a plain address: it gets the view on screen
            self.write_url()
            return
        missing = []
        # Programmatic assignments: the widgets' callbacks ignore them (see guarded); one refilter at the end.
        for key, widget, what in (("split", self.split, "split"), ("class", self.cls, "class"),
                                  ("aff", self.aff, "affordance")):
            if key in view:
                if view[key][-1] in widget.options:
                    widget.value = view[key][-1]
                else:
                    missing.append(f"{what} {view[key][-1]!r}"[:120])
        if "model" in view:
            missing += [f"model {m!r}"[:120] for m in self.ask.tick_models({m for m in view["model"] if m})]
        for key, box in (("diff", self.diff), ("argmax", self.argmax)):
            if key in view:
                box.value = view[key][-1] == "1"
        sid = view.get("sample", [None])[-1]
        if sid is not None and sid not in self.ds.ids:
            missing.append(f"sample {sid!r}"[:120])
            sid = None
        if sid is not None and "aff" not in view:   # a typed address without one: an affordance it is labelled for
            try:
                own = [a for a in self.ds.sample(sid).labelled_affordances() if a in self.aff.options]
            except AffvizError:
                own = []
            if own and self.aff.value not in own:
                self.aff.value = own[0]
        if sid is not None:   # a typed address may name a sample its filters leave out: show the sample
            for control, off in ((self.only_labelled, False), (self.cls, ALL), (self.split, ALL)):
                if sid in self.app.filter_ids(split=self.split.value, cls=self.cls.value,
                                              affordance=self.aff.value if self.only_labelled.value else None):
                    break
                control.value = off
        if missing:
            self.notify("Not in this dataset", "The address names " + ", ".join(missing) + "; showing what there "
                        "is instead.")
        self.refilter(prefer=sid)

    def show_sample(self) -> None:
        # Unsaved edits: a Save / Discard / Stay modal decides (it is told the entry the list is on now).
        if self.ids and self.editor.intercept_leave(self.ids[self.index], self.aff.value):
            return
        if not self.ids:
            self._shown = None
            self.facts.content = "No sample matches these filters."
            self.panes.show([], self.style)
            return
        sid = self.ids[self.index]
        try:
            s = self.ds.sample(sid)
        except AffvizError as exc:
            self.facts.content = f"**Cannot read sample {md_code(sid)}:** {md_escape(self.app.public(exc))}"
            return
        try:
            photo = self._photo_of(s)
        except AffvizError as exc:
            self.facts.content = f"**Cannot read the image of {md_code(sid)}:** {md_escape(self.app.public(exc))}"
            return
        with self._draw_lock:   # atomic with put_answer: a run's late answer is never put on the new sample
            self.sample = s
            self.ask.answers.clear()
            self.highlighter.sample_shown()   # its run (on the sample or affordance shown before) stops
        self.panes.set_object(s.points, s.mesh, photo=photo)
        self._show_controls_for(s)
        self._shown = (s.id, self.aff.value)
        self._show_facts()
        self.ask.fill_queries()
        self.highlighter.refresh_prompt()
        self.redraw()
        self.panes.frame_camera()
        self.parts.sample_shown()
        self.actions.sample_shown()
        self.ask.ground()
        self.editor.sample_shown()

    @staticmethod
    def _photo_of(s: Sample) -> np.ndarray | None:
        """A 2D sample's RGB image, (H, W, 3) uint8, checked against its pixel grid; None for a 3D sample."""
        return s.grid.read_rgb() if s.grid is not None else None

    def _show_controls_for(self, s: Sample) -> None:
        """The View controls that mean nothing for a picture (its points tile its pixels, face-on) are hidden."""
        three_d = not s.is_image
        for control in (self.point_size_slider, self.mesh_on, self.far_side, self.presets):
            if control.visible != three_d:
                control.visible = three_d

    def _show_facts(self) -> None:
        s = self.sample
        if s is None:
            return
        labelled = ", ".join(md_escape(a) for a in s.labelled_affordances()) or "none"
        found = self.find.value.strip() if self.group is None else ""
        where = (" · from the metrics" if self.group is not None else
                 f" · ids containing {md_code(found)}" if found and all(found.lower() in i.lower() for i in self.ids)
                 else "")
        score = self.app.tables.score_text(self.sort.value, (s.id, self.aff.value))
        size = (f"{s.grid.width} x {s.grid.height} pixels" if s.grid is not None else f"{s.num_points} points")
        self.facts.content = (f"Sample **{self.index + 1} of {len(self.ids)}**{where}  \n{md_code(s.id)}  \nclass "
                              f"**{md_escape(s.object_class)}** · split **{md_escape(s.split)}** · {size}  \n"
                              f"labelled: {labelled}"
                              + (f"  \nsorted by {md_escape(score)}" if score else ""))

    # --- drawing -----------------------------------------------------------------------------------------
    def gt(self) -> np.ndarray | None:
        edited = self.editor.edited_gt() if getattr(self, "editor", None) is not None else None
        if edited is not None:  # editing: the pane and every metric use the unsaved values
            return edited
        return self.sample.labels.get(self.aff.value) if self.sample else None

    def views(self) -> list[View]:
        s, aff, gt = self.sample, self.aff.value, self.gt()
        if s is None:   # (callers draw a shown sample only)
            return []
        zeros = np.zeros(s.num_points, np.float32)
        views = [View("gt", f"Ground truth · {aff}", gt if gt is not None else zeros,
                      caption="" if gt is not None else "(not labelled)")]
        views[0] = self.editor.decorate_gt(views[0])  # "· N unsaved changes", the selection
        views += self.ask.model_views(gt, s.num_points)
        views += self.actions.views(gt, s.num_points)   # an actionability pane per ticked model
        diff = self.ask.diff_view(gt) if self.diff.value and gt is not None else None
        if diff is not None:
            views.append(diff)
        if self.argmax.value and s.labels:
            names = sorted(s.labels)
            colors, idx = cm.argmax_colors(np.stack([s.labels[a] for a in names]))
            rgb = [tuple(int(c) for c in cm.CATEGORICAL[i % len(cm.CATEGORICAL)]) for i in range(len(names))]
            # A picture shows its photo where no affordance reaches the floor (the blend's weight).
            labelled = (idx >= 0).astype(np.float32) if s.is_image else None
            views.append(View("argmax", "GT argmax", labelled, kind="colors", colors=colors,
                              legend=tuple(zip(names, rgb))))
            self.legend.content = "  \n".join(f"<span style='color:rgb{c}'>■</span> {md_escape(a)}"
                                              for a, c in zip(names, rgb))
        self.legend.visible = bool(self.argmax.value and s.labels)
        parts = self.parts.view()
        if parts is not None:
            views.append(parts)
        return views

    def redraw(self) -> None:
        # GUI callbacks and the answer worker both redraw; one at a time, so the last answer is never overdrawn by
        # an older redraw that computed its views before the answer arrived.
        with self._draw_lock:
            self._redraw()
        self.write_url()   # the panes (models, difference, argmax) and the sample are in the address

    def _redraw(self) -> None:
        if self.sample is None:
            return
        self.style = Style(colormap=self.cmap.value, binarize=self.binarize.value,
                           threshold=self.threshold, point_size=self.point_size,
                           show_mesh=self.mesh_on.value, hide_far_side=self.far_side.value)
        self.bar.image = cm.colorbar(self.style.colormap)
        views = self.views()
        views[1:1] = self.hoi.views()   # the lifted interaction beside the ground truth (drawn only, not exported)
        self.panes.show(views, self.style)
        self.hoi.draw()
        if self._readout_at is not None:
            self._show_readout(self._readout_at)
        gt = self.gt()
        actions = self.actions.metrics_md(gt)
        asked = self.ask.metrics_md(gt)
        if asked == NO_METRICS and actions.count("\n") >= 2:   # the actionability table has rows: no placeholder
            asked = ""
        self.metrics_md.content = "\n\n".join(md for md in (asked, actions) if md)

    # --- reading a point's values --------------------------------------------------------------------------
    async def _on_scene_click(self, event) -> None:
        """Runs on viser's event loop: the pick goes to the tab's executor (the editor handles clicks while editing)."""
        if self.editor.enabled:
            return
        self.executor.submit(self._read_point, event.ray_origin, event.ray_direction)

    def _read_point(self, origin, direction) -> None:
        """Runs on the tab's executor: find the clicked point, mark it in every pane and show its values (a failure
        becomes a message through the executor's error handler)."""
        tol = 0.75 * self.point_size if self.panes.picture else max(0.75 * self.point_size, 0.02)   # a pixel
        hit = self.panes.pick(origin, direction, tolerance=tol)
        self._readout_at = None if hit is None else hit[1]
        self.panes.mark(self._readout_at)
        if hit is None:
            self.readout.content = "No point under the click (click a point of any pane)."
        else:
            self._show_readout(hit[1])
        self.actions.point_picked(self._readout_at)   # its top-k gripper poses (articulated samples)

    def _show_readout(self, i: int) -> None:
        """The values of point ``i`` in every pane: GT, each model, their difference."""
        if self.sample is None or i >= self.sample.num_points:
            self.readout.content = ""
            return
        gt = self.gt()
        g = self.sample.grid
        what = f"Pixel (row {i // g.width}, column {i % g.width})" if g is not None else f"Point {i}"
        rows = [f"**{what}** of {md_code(self.sample.id)}", "| pane | value |", "|---|---|",
                f"| GT · {md_escape(self.aff.value)} | {'–' if gt is None else f'{float(gt[i]):.3f}'} |",
                *self.ask.point_rows(i, gt), *self.actions.point_rows(i, gt)]
        self.readout.content = "\n".join(rows)

    def close(self) -> None:
        """Runs on viser's callback threads: the browser tab went away. The editor's queued work (a save) still
        runs on the executor; an answer nobody will see is dropped."""
        if self.url is not None:
            self.url.close()
        self.highlighter.close()
        self.editor.close()
        self.executor.latest(lambda _ticket: None)   # replaces a queued ask; a running one sees it is not current
        self.executor.shutdown()

    # --- EditHost: the edit panel's door to its tab (affviz.app.edit_panel.EditHost) --------------------------
    # Read-only views of the tab and the callbacks the panel may make; nothing else of the tab is the panel's.
    @property
    def dataset(self):
        return self.ds

    @property
    def read_only(self) -> bool:
        return self.app.read_only

    @property
    def peer(self) -> str:
        """The address this tab connected from (the journal's author)."""
        return self.app.peer_of(self.client.client_id)

    @property
    def affordance(self) -> str:
        return self.aff.value

    @property
    def photo(self) -> np.ndarray | None:
        """The shown picture's RGB as drawn, (H, W, 3) uint8; None for a 3D sample."""
        s, rgb = self.sample, self.panes.photo
        if s is None or s.grid is None or rgb is None or len(rgb) != s.grid.height * s.grid.width:
            return None
        return rgb.reshape(s.grid.height, s.grid.width, 3)

    @property
    def threshold(self) -> float:
        """View → Threshold."""
        return float(self.threshold_slider.value)

    @property
    def point_size(self) -> float:
        """View → Point size; a picture's pixel pitch (its points tile it)."""
        return self.panes.tile if self.panes.picture else float(self.point_size_slider.value)

    @property
    def gt_node(self) -> str:
        """The scene name of the ground-truth pane's object frame."""
        return self.panes.object_node("gt")

    def gt_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(position, wxyz) of the ground-truth pane's object frame."""
        return self.panes.object_pose("gt")

    def colors_of(self, view: View) -> np.ndarray:
        """The (N, 3) uint8 colours ``view`` is drawn with in the current style."""
        return self.panes.colors_of(view, self.style)

    def recolour_gt(self, colors: np.ndarray) -> None:
        """Mid-stroke fast path: new colours for the ground-truth pane's points, nothing else redrawn."""
        h = self.panes.pane_handles("gt").get("points")
        if h is not None:
            h.colors = colors

    def return_to(self, sample_id: str, affordance: str) -> None:
        """Put the Affordance list and the list position back on (sample, affordance) without showing anything
        (the "Stay" of the unsaved-edits question). Programmatic: the Affordance callback ignores it."""
        if self.aff.value != affordance and affordance in self.aff.options:
            self.aff.value = affordance
        if sample_id in self.ids:
            self.index = self.ids.index(sample_id)

    def reread_sample(self, sample_id: str) -> None:
        """A channel of ``sample_id`` was written: the shown sample is read again (nothing redrawn)."""
        if self.sample is not None and self.sample.id == sample_id:
            self.sample = self.ds.sample(sample_id)

    def affordance_added(self, name: str) -> bool:
        """A new affordance is in the dataset: every tab's list follows (App). False when it was known."""
        return self.app.affordance_added(name)

    def broadcast_saved(self, sample_id: str, affordance: str | None, what: str) -> None:
        """Tell the other tabs that (sample, affordance) was saved (App.broadcast_saved)."""
        self.app.broadcast_saved(sample_id, affordance, what, source=self)

    def live_draft_keys(self) -> set[str]:
        """The draft keys of the other open tabs' editors (their drafts are not abandoned)."""
        return {t.editor.draft_key for t in list(self.app.tabs.values())
                if t is not self and getattr(t, "editor", None) is not None and hasattr(t.editor, "draft_key")}

    def hold_rest_pose(self, editing: bool) -> None:
        """Editing started or stopped: the Parts folder holds the object at rest (the labels' pose) meanwhile, and
        no proposal is left to try (the clicks are the editor's until it stops)."""
        self.parts.hold_rest(editing)
        if editing:
            self.actions.clear_proposals()

    def ground_now(self) -> None:
        """Enter with no polygon open: ask, as the Ground button does."""
        self.guarded(lambda: self.ask.ground(explicit=True))()

    @property
    def answers(self):
        """The models' answers for the shown sample, by model name (the Ask folder's)."""
        return self.ask.answers

    # --- PartsHost: the Parts folder's door (affviz.app.parts_panel); client, executor, sample, gt_node, guarded,
    # notify and redraw are above or below.
    def move_object(self, points: np.ndarray, mesh_vertices: np.ndarray | None) -> None:
        """The shown object posed anew (a joint slider): points and mesh move in every pane."""
        with self._draw_lock:
            self.panes.move_object(points, mesh_vertices)
            if self.style.hide_far_side:   # its surface was dropped: rebuilt at the new pose
                self._redraw()

    def to_shown(self, points: np.ndarray) -> np.ndarray:
        """Object coordinates (as stored) → the panes' drawing frame."""
        return self.panes.shown(points)

    def object_posed(self) -> None:
        """The Parts sliders posed the object: the actionability maps follow."""
        self.actions.pose_changed()

    # --- ActionsHost: the Actions folder's door (affviz.app.actions_panel); client, executor, sample, affordance,
    # move_object, to_shown, guarded, notify and redraw are above.
    @property
    def colormap(self) -> str:
        """View → Colour map."""
        return str(self.cmap.value)

    @property
    def articulation(self):
        """The shown sample's kinematics (the Parts folder's Articulation), None without joints."""
        return self.parts.art

    def joint_values(self) -> dict[str, float]:
        return self.parts.joint_values()

    def set_joint_values(self, values: dict[str, float]) -> None:
        self.parts.set_values(values)

    def pane_node(self, key: str) -> str:
        return self.panes.object_node(key)

    # --- HighlightHost: the Highlighter folder's door (affviz.app.highlight_panel); client, app, executor, sample,
    # affordance, read_only, guarded, notify and redraw are above.
    @property
    def question(self) -> str:
        """Ask → Question (the "question" prompt strategy's text)."""
        return str(self.ask.question.value)

    def put_answer(self, name: str, values: np.ndarray | None, *, still: Callable[[], bool], latency_ms: float = 0.0,
                   query: str = "", affordance: str | None = None, reason: str | None = None) -> bool:
        """Model ``name``'s answer in the Ask folder (``values`` as an ``Answer``, or None with ``reason``) if
        ``still()`` holds — checked in the draw lock, which :meth:`show_sample` holds while it switches the sample
        and clears the answers; Edit → Prediction follows. Runs on the tab's executor."""
        with self._draw_lock:
            if not still():
                return False
            answer = None if values is None else Answer(values, latency_ms, query, affordance)
            self.ask.put_answer(name, answer, reason)
        self.editor.predictions_changed()
        return True

    def models_changed(self) -> None:
        """Any thread (a model's loading thread, a new tab): a model finished loading; the Ask folder offers it and
        the Highlighter folder shows for a progressive one (both on the tab's executor)."""
        self.ask.models_changed()
        if not self.executor.stopping:
            self.executor.submit(self.highlighter.models_changed)

    # --- HoiHost: the 3D interaction's door (affviz.app.hoi_view); client, app, executor, sample, active_models,
    # pane_node, guarded, notify and redraw are above or below.
    def interaction_image(self) -> tuple[np.ndarray | None, Path | None]:
        """Ask → the interaction image (H, W, 3) and its file in the dataset (None for an upload)."""
        image, info = self.ask.image, self.ask.image_info
        if image is None or info is None:
            return None, None
        return image, self.ask.image_file

    def pane_frame(self, key: str) -> viser.FrameHandle | None:
        return self.panes.pane_handles(key).get("object")

    def world_axes(self) -> tuple[np.ndarray, np.ndarray]:
        return self.panes.world_axes()

    def image_shown(self) -> None:
        """AskHost: the interaction image changed; the 3D interaction follows."""
        hoi = getattr(self, "hoi", None)   # (built after the Ask folder)
        if hoi is not None:
            hoi.image_shown()

    # --- AskHost, MetricsHost, ExportHost: the other parts' doors (ask_panel, metrics_panel, export) ----------
    # client, app, executor, sample, affordance, dataset, guarded, notify, redraw, views, colors_of and show_group
    # are above.
    def active_models(self) -> list[str]:
        """The ticked models (Ask → Models answering), in the app's order."""
        return self.ask.active_models()

    def pane_boxes(self) -> dict[str, tuple[float, float, float, float]]:
        """Each pane's cell on the canvas now, in pixels."""
        return self.panes.screen_boxes()
