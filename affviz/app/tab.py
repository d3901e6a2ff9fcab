"""One browser tab: what it browses, asks and shows. All state here is per tab; the dataset and models are shared."""
from __future__ import annotations

import io
import sys
import textwrap
import threading
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
import viser
from PIL import Image, ImageDraw

from affviz.app.access import limit_uploads
from affviz.app.panes import Panes, Style, View, pane_key
from affviz.app.text import md_code, md_escape
from affviz.app.executor import TabExecutor, Ticket
from affviz.core import colormaps as cm
from affviz.core.errors import AffvizError
from affviz.core.images import read_image
from affviz.core.metrics import format_metric, sample_metrics
from affviz.core.sample import InteractionImage, Sample
from affviz.formats.ply import ply_bytes
from affviz.models.base import MissingInput, build_query

if TYPE_CHECKING:
    from affviz.app.server import App

ALL = "(all)"
MAX_UPLOAD = 20 * 1024 * 1024
UPLOADED = "(uploaded image)"
FROM_TEXT = "(folder or module:factory below)"
# Enter in the Question box presses Ground. viser's hotkeys skip text fields, and a form's submit could overtake the
# field's last keystroke (the panel keeps only the newest pending message), so a page script clicks the button once
# the field's value has gone out. The Html widget sets innerHTML, which runs no <script>: an image's onerror does.
ENTER_GROUNDS = (
    '<img src="data:," alt="" style="display:none" onerror="if(!window.__affvizEnter){window.__affvizEnter=1;'
    "document.addEventListener('keydown',function(e){if(e.key!=='Enter'||e.isComposing||!e.target||"
    "e.target.tagName!=='INPUT')return;var n=e.target,l=null;for(var k=0;k<6&&n&&!l;k++){n=n.parentElement;"
    "l=n&&n.querySelector('label');}if(!l||l.textContent.trim()!=='Question')return;e.preventDefault();"
    "setTimeout(function(){var b=[].find.call(document.querySelectorAll('button'),function(x){"
    "return x.textContent.trim()==='Ground';});if(b)b.click();},150);},true);}\">")


@dataclass
class Answer:
    values: np.ndarray
    latency_ms: float
    query: str
    affordance: str | None = None   # what the query was about (an interaction image may show another affordance)


# What the page adds to build_query's reason: where the missing input comes from.
_MISSING_HINT = {"text": ": the Question box is empty", "image": ": pick an interaction image or upload one"}


def _fmt_metrics(m: dict | None) -> str:
    if not m:
        return ""
    f = lambda k: format_metric(k, m[k], short=True)  # noqa: E731
    # Two short lines: a pane label must stay narrower than the pane pitch.
    return f"AUC {f('auc')} · aIoU {f('aiou')}\nSIM {f('sim')} · MAE {f('mae')}"


def _wrap(text: str, width: int = 34, lines: int = 3) -> str:
    """A pane caption in a few short lines (a pane label must stay narrower than the pane)."""
    out = textwrap.wrap(text, width) or [""]
    return "\n".join(out[:lines]) + (" …" if len(out) > lines else "")


def draw_boxes(image: np.ndarray, subject, obj, *, max_side: int = 320) -> np.ndarray:
    """The image with its subject (blue) and object (orange) boxes drawn, scaled to fit the panel."""
    im = Image.fromarray(image)
    scale = min(1.0, max_side / max(im.size))
    if scale < 1.0:
        im = im.resize((max(1, int(im.width * scale)), max(1, int(im.height * scale))))
    d = ImageDraw.Draw(im)
    for box, color in ((subject, (40, 120, 255)), (obj, (255, 140, 0))):
        if box is not None:
            d.rectangle([c * scale for c in box], outline=color, width=3)
    return np.asarray(im)


class Tab:
    """One browser tab: its widgets, what it shows, and what it asks the shared models.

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
        self.panes = Panes(client, up=app.up)
        self.style = Style()
        self.sample: Sample | None = None
        self.ids: list[str] = []
        self.index = 0
        self.entry_affs: list[str | None] = []   # per list entry: the affordance it is about (a table's rows)
        self.group: tuple[str, list[tuple[str, str]]] | None = None   # (what, pairs) picked in the metrics
        self._shown: tuple[str, str] | None = None   # (sample, affordance) drawn last
        self.url = None
        self.answers: dict[str, Answer] = {}
        self.reasons: dict[str, str] = {}   # model name → why its pane has no answer (shown as the caption)
        self.image: np.ndarray | None = None
        self.image_info: InteractionImage | None = None
        # Everything this tab runs off viser's threads (answers, point reads, the editor's work, the metrics).
        self.executor = TabExecutor(f"affviz-tab-{client.client_id}", self._job_failed)
        self._draw_lock = threading.RLock()
        self._wanted_models: set[str] | None = None   # an address's models, some still loading
        self._build_gui()
        limit_uploads(client, MAX_UPLOAD, self._upload_refused)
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

    def _upload_refused(self, name: str, size: int) -> None:
        # On viser's event loop: the notification is only queued.
        self.notify("Cannot do that", f"{name}: the upload is {size / 2**20:.1f} MB; the limit is "
                    f"{MAX_UPLOAD // 2**20} MB. Nothing was kept — upload a smaller image.", error=True)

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

        with gui.add_folder("Ask"):
            self.question = gui.add_text("Question", "", hint="Enter grounds it")
            self.ground_btn = gui.add_button("Ground", icon=viser.Icon.SEND)
            gui.add_html(ENTER_GROUNDS)
            self.questions = gui.add_dropdown("Dataset questions", ("",))
            self.images = gui.add_dropdown("Interaction image", ("(none)",))
            self.image_view = gui.add_image(np.full((8, 8, 3), 240, np.uint8), label="image")
            self.upload = gui.add_upload_button("Upload image", icon=viser.Icon.UPLOAD, mime_type="image/*")
            self.models_folder = gui.add_folder("Models answering")
            with self.models_folder:
                self.model_boxes = {name: gui.add_checkbox(name, True) for name in self.app.models}
                # A model still loading: its box, greyed, becomes the model's own once it has loaded.
                self._loading_boxes = {slot: gui.add_checkbox(f"{slot.name} (loading …)", True, disabled=True)
                                       for slot in self.app.loading_models()}
            with gui.add_folder("Add a model", expand_by_default=False):
                from affviz.models.registry import list_models

                allowed = self.app.page_models
                free_text = allowed.paths or allowed.code
                self.add_choice = gui.add_dropdown("Model", (*list_models(), *((FROM_TEXT,) if free_text else ())))
                if allowed.paths:
                    hint = (f"a checkpoint file inside {allowed.describe()} (a path relative to it, or absolute); "
                            f"or, with 'Model: {FROM_TEXT}', a folder of saved predictions there"
                            + (" or module:factory" if allowed.code else ""))
                elif allowed.code:
                    hint = f"with 'Model: {FROM_TEXT}', a module:factory"
                else:
                    hint = ("this server loads registered models only (checkpoints and folders from the page are "
                            "off: see affviz serve --allow-add-model)")
                self.add_text = gui.add_text("Checkpoint / folder", "", hint=hint, disabled=not free_text)
                self.add_btn = gui.add_button("Add model", icon=viser.Icon.PLUS)
            self.status = gui.add_markdown("")
        self.ground_btn.on_click(g(lambda _: self.ground(explicit=True)))
        self.questions.on_update(g(lambda _: self.on_pick_question()))
        self.images.on_update(g(lambda _: self.on_pick_image()))
        self.upload.on_upload(g(lambda _: self.on_upload()))
        for box in self.model_boxes.values():
            box.on_update(g(lambda _: self.redraw()))
        self.add_btn.on_click(g(lambda _: self.on_add_model()))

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
        self._thumbs: dict[int, np.ndarray] = {}

        with gui.add_folder("Metrics"):
            self.metrics_md = gui.add_markdown("")
            from affviz.app.tables import MetricsPanel

            self.metrics = MetricsPanel(self, gui)   # dataset metrics: tables, histograms, "show these samples"

        with gui.add_folder("Export", expand_by_default=False):
            self.ply_btn = gui.add_button("Download panes (PLY)", icon=viser.Icon.DOWNLOAD)
            self.png_width = gui.add_dropdown("PNG width (px)", ("1280", "1920", "2560", "3840"), initial_value="1920")
            self.png_btn = gui.add_button("Download view (PNG)", icon=viser.Icon.PHOTO)
        self.ply_btn.on_click(g(lambda _: self.export_ply()))
        self.png_btn.on_click(g(lambda _: self.export_png()))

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
            wanted = {m for m in view["model"] if m}
            if self.app.loading_models():   # one of them may be loading: ticked when it comes (model_added)
                self._wanted_models = wanted
            else:
                missing += [f"model {m!r}"[:120] for m in sorted(wanted - set(self.model_boxes))]
            for name, box in self.model_boxes.items():
                box.value = name in wanted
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
        self.sample = s
        self.answers.clear()
        self.panes.set_object(s.points, s.mesh)
        self._shown = (s.id, self.aff.value)
        self._show_facts()
        self._fill_queries()
        self.redraw()
        self.panes.frame_camera()
        self.ground()
        self.editor.sample_shown()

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
        self.facts.content = (f"Sample **{self.index + 1} of {len(self.ids)}**{where}  \n{md_code(s.id)}  \nclass "
                              f"**{md_escape(s.object_class)}** · split **{md_escape(s.split)}** · {s.num_points} "
                              f"points  \nlabelled: {labelled}"
                              + (f"  \nsorted by {md_escape(score)}" if score else ""))

    def _fill_queries(self) -> None:
        s, aff = self.sample, self.aff.value
        if s is None:
            return
        qs = s.questions.get(aff) or []
        # Programmatic: the lists' callbacks (which would ask again) ignore these assignments.
        self.questions.options = tuple(qs) or ("(no dataset questions for this pair)",)
        self.question.value = qs[0] if qs else f"Where would you {aff.replace('_', ' ')} this {s.object_class}?"
        images = self.app.images_for(s, aff)
        self._image_list = images
        labels = [f"{i + 1}. {img.affordance} · {img.path.name}" for i, img in enumerate(images)]
        self.images.options = tuple(labels) or ("(none)",)
        self.images.value = self.images.options[0]
        self._load_image(images[0] if images else None)

    # --- asking ------------------------------------------------------------------------------------------
    def on_pick_question(self) -> None:
        """Runs on viser's callback threads (Dataset questions)."""
        if self.questions.value and not self.questions.value.startswith("("):
            self.question.value = self.questions.value
            self.ground(kinds={"text"})

    def on_pick_image(self) -> None:
        """Runs on viser's callback threads (Interaction image)."""
        labels = list(self.images.options)
        if self.images.value in labels and self._image_list:
            self._load_image(self._image_list[labels.index(self.images.value)])
            self.ground(kinds={"image"})

    def _load_image(self, info: InteractionImage | None) -> None:
        self.image_info, self.image = info, None
        if info is None:
            self.image_view.image = np.full((8, 8, 3), 240, np.uint8)
            return
        try:
            self.image = read_image(info.path)   # pixel count checked before decoding
        except AffvizError as exc:
            self.notify("Cannot read the image", str(exc), error=True)
            return
        self.image_view.image = draw_boxes(self.image, info.subject_box, info.object_box)

    def on_upload(self) -> None:
        """Runs on viser's callback threads (Upload image)."""
        f = self.upload.value
        # Bytes bounded (also while it arrives: limit_uploads), pixels checked before decoding, few decodes at once.
        arr = read_image(f.content, name=f.name, max_bytes=MAX_UPLOAD)
        self.image = arr
        self.image_info = InteractionImage(path=Path(f.name), affordance=self.aff.value)
        self.image_view.image = draw_boxes(arr, None, None)
        self.images.options = (UPLOADED, *[o for o in self.images.options if o != UPLOADED])
        self.images.value = UPLOADED   # (programmatic: on_pick_image ignores it)
        self.ground(kinds={"image"})

    def on_add_model(self) -> None:
        """Runs on viser's callback threads (Add model); the model loads on a thread of its own (ModelSlot) and
        ``done`` runs there."""
        choice, text = self.add_choice.value, self.add_text.value.strip()
        spec = text if choice == FROM_TEXT else (f"{choice}={text}" if text else choice)
        self.status.content = f"Loading {md_code(spec)} …"

        def done(slot, error) -> None:
            self.status.content = ""
            if error is not None:
                self.notify("Cannot add the model", str(error), error=True)
            else:
                self.notify("Model added", f"{slot.name} now answers in every tab.")

        try:
            self.app.add_model(spec, on_done=done)   # what the operator allows (PageModels), else AffvizError
        except AffvizError:
            self.status.content = ""
            raise

    def models_changed(self) -> None:
        """Runs on any thread (a model's loading thread): a model finished loading, here or from any tab's Add a
        model; the tab's executor offers it (:meth:`_offer_models`)."""
        self.executor.submit(self._offer_models)

    def _offer_models(self) -> None:
        """Runs on the tab's executor: a box for each model loaded since (a loading box becomes its own), ticked as
        the address asked when it came while they loaded; then everything is asked again."""
        added = False
        for name, slot in list(self.app.models.items()):
            if name in self.model_boxes:
                continue
            box = self._loading_boxes.pop(slot, None)
            if box is not None:
                box.label, box.disabled = name, False
            else:
                with self.models_folder:
                    box = self.client.gui.add_checkbox(name, True)
            if self._wanted_models is not None:
                box.value = name in self._wanted_models
            box.on_update(self.guarded(lambda _: self.redraw()))
            self.model_boxes[name] = box
            added = True
        if not self.app.loading_models():
            self._wanted_models = None
        if added:
            self.redraw()
            self.ground()  # everything again: a partial ask would supersede answers still on their way

    def active_models(self) -> list[str]:
        """The ticked models, in the app's order (the command line's, then added ones)."""
        return [n for n in list(self.app.models) if n in self.model_boxes and self.model_boxes[n].value]

    def loading_models(self) -> list[str]:
        """The models still loading (each has a pane saying so)."""
        return [slot.name for slot in list(self._loading_boxes)]   # (a copy: the executor pops loaded ones)

    def ground(self, kinds: set[str] | None = None, *, explicit: bool = False) -> None:
        """Ask every active model that can answer the current query; a newer query supersedes this one. A model
        that cannot answer gets the reason in its pane instead (no image, no question, no saved prediction, its
        error). ``explicit``: the user asked (Ground, Enter), so an empty question is said in a message too."""
        if self.sample is None:
            return
        sample, aff, text = self.sample, self.aff.value, self.question.value.strip()
        image, info = self.image, self.image_info
        boxes = None
        if info is not None and (info.subject_box or info.object_box):
            boxes = {k: v for k, v in (("subject", info.subject_box), ("object", info.object_box)) if v is not None}
        task = self.app.task_for(sample.id, aff, question=text, image=info)
        todo, unasked, queries = [], [], {}
        for name in self.active_models():
            slot = self.app.models[name]
            reads = slot.inputs
            if kinds is not None and not (reads & (kinds | {"task", "knowledge"})):
                continue
            try:   # eval's policy: a model missing an input is not run, and says why
                queries[name] = build_query(reads, task=task.id if task is not None else None, text=text,
                                            image=image, boxes=boxes,
                                            knowledge=task.knowledge if task is not None else None)
            except MissingInput as exc:
                unasked += [name] if exc.input == "text" else []
                self.answers.pop(name, None)   # an older answer was for another question, image or sample
                self.reasons[name] = f"{exc.problem}{_MISSING_HINT.get(exc.input, '')}"
                continue
            self.reasons[name] = "asking …"
            todo.append(name)
        if explicit and unasked:
            self.notify("Empty question", f"Type a question in the Question box: {', '.join(unasked)} "
                        f"{'was' if len(unasked) == 1 else 'were'} not run.")
        if unasked or not todo:
            self.redraw()
        self.show_answers()
        if not todo:
            return

        def job(ticket: Ticket) -> None:
            """Runs on the tab's executor: each model in turn, until a newer question or sample overtakes it."""
            for name in todo:
                if not ticket.current:
                    return  # superseded: a newer question or sample is on its way
                slot, query = self.app.models[name], queries[name]
                t = time.perf_counter()
                try:
                    values = slot.predict(sample.points, **query)
                except AffvizError as exc:   # this model's failure is its pane's caption; the others still answer
                    if ticket.current and self.sample is sample:
                        self.answers.pop(name, None)
                        self.reasons[name] = f"⚠ {self.app.public(exc.problem)}"   # (the file is in the log)
                        print(f"affviz: {name} cannot answer: {self.app.public(exc)}", file=sys.stderr)
                        self.redraw()
                        self.show_answers()
                    continue
                ms = (time.perf_counter() - t) * 1e3
                if not ticket.current or self.sample is not sample:
                    return
                if "task" in slot.inputs:
                    assert task is not None  # build_query asked for it
                    what, about = f"saved prediction of task {task.id}", task.affordance
                elif "text" in slot.inputs:
                    what, about = text, aff
                else:
                    assert info is not None  # build_query asked for the image
                    what, about = getattr(info.path, "name", str(info.path)), info.affordance
                self.reasons.pop(name, None)
                self.answers[name] = Answer(values, ms, what, about)
                self.redraw()
                self.show_answers()

        self.executor.latest(job)

    def show_answers(self) -> None:
        """The Ask folder's status: per active model its latency, or why it has no answer (as its pane says)."""
        lines = []
        for name in self.active_models():
            a = self.answers.get(name)
            if a is None:
                lines.append(f"**{md_escape(name)}**: {md_escape(self.reasons.get(name, 'asking …'))}")
                continue
            other = self.withheld(name)
            lines.append(f"**{md_escape(name)}**: {a.latency_ms:.0f} ms"
                         + (f" · ⚠ not scored: {md_escape(other)}" if other else ""))
        lines += [f"**{md_escape(name)}**: loading the model …" for name in self.loading_models()]
        self.status.content = "  \n".join(lines)

    def withheld(self, name: str) -> str | None:
        """Why ``name``'s answer is not scored against the shown ground truth (it answered an interaction image of
        another affordance), or None."""
        a = self.answers.get(name)
        if a is None or a.affordance is None or a.affordance == self.aff.value:
            return None
        return f"the image shows {a.affordance!r}, the ground truth is {self.aff.value!r}"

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
        first = None
        for name in self.active_models():
            a = self.answers.get(name)
            if a is None:   # why not: no image, no question, no saved prediction, the model's error; or asking
                views.append(View(pane_key(name), name, zeros, caption=_wrap(self.reasons.get(name, "asking …"))))
                continue
            other = self.withheld(name)
            if other is not None:   # not silently scored against labels of another affordance
                caption = _wrap(f"⚠ not scored: {other}") + f"\n{a.latency_ms:.0f} ms"
            else:
                m = sample_metrics(a.values, gt) if gt is not None else None
                caption = f"{_fmt_metrics(m)}\n{a.latency_ms:.0f} ms"
            views.append(View(pane_key(name), name, a.values, caption=caption))
            first = first or (name, a)
        for name in self.loading_models():
            views.append(View(pane_key(name), name, zeros, caption="loading the model …"))
        if self.diff.value and first is not None and gt is not None:
            other = self.withheld(first[0])
            views.append(View("diff", f"{first[0]} − GT", first[1].values - gt, kind="diff",
                              caption=_wrap(f"⚠ {other}") if other else ""))
        elif self.diff.value and gt is not None and self.active_models():
            # A placeholder until an answer comes, so the row (and the camera framing it) does not change under it.
            name = self.active_models()[0]
            views.append(View("diff", f"{name} − GT", zeros, kind="diff",
                              caption=_wrap(self.reasons.get(name, "asking …"))))
        if self.argmax.value and s.labels:
            names = sorted(s.labels)
            colors, _ = cm.argmax_colors(np.stack([s.labels[a] for a in names]))
            views.append(View("argmax", "GT argmax", kind="colors", colors=colors))
            self.legend.content = "  \n".join(
                f"<span style='color:rgb{tuple(int(c) for c in cm.CATEGORICAL[i % len(cm.CATEGORICAL)])}'>■</span>"
                f" {md_escape(a)}" for i, a in enumerate(names))
        self.legend.visible = bool(self.argmax.value and s.labels)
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
        views = self._in_canvas(self.views())
        self.panes.show(views, self.style)
        if self._readout_at is not None:
            self._show_readout(self._readout_at)
        rows = ["| pane | AUC | aIoU | SIM | MAE | ms |", "|---|---|---|---|---|---|"]
        gt = self.gt()
        for name in self.active_models():
            a = self.answers.get(name)
            if a is None or gt is None:
                continue
            if self.withheld(name):   # (finding 6: an image of another affordance is not scored)
                rows.append(f"| {md_escape(name)} | not scored: {md_escape(self.withheld(name))} | | | | "
                            f"{a.latency_ms:.0f} |")
                continue
            m = sample_metrics(a.values, gt)
            f = lambda v, sc, d: "–" if np.isnan(v) else f"{v * sc:.{d}f}"  # noqa: E731
            rows.append(f"| {md_escape(name)} | {f(m['auc'], 100, 1)} | {f(m['aiou'], 100, 1)} | {f(m['sim'], 1, 3)} | "
                        f"{f(m['mae'], 1, 3)} | {a.latency_ms:.0f} |")
        self.metrics_md.content = "\n".join(rows) if len(rows) > 2 else "Metrics appear once a model has answered."

    # --- export ------------------------------------------------------------------------------------------
    def export_ply(self) -> None:
        """Runs on viser's callback threads (Download panes)."""
        if self.sample is None:
            return
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
            for view in self.views():
                colors = self.panes.colors_of(view, self.style)
                z.writestr(f"{view.key}.ply", ply_bytes(self.sample.points, colors=colors, quality=view.values))
        safe = pane_key(self.sample.id)
        self.client.send_file_download(f"{safe}_{self.aff.value}_panes.zip", buf.getvalue())

    def _in_canvas(self, views: list[View]) -> list[View]:
        """What the panes show besides the points: the question or image each prediction answered (the image
        itself in the pane), and the argmax colours."""
        for v in views:
            name = next((n for n in self.active_models() if pane_key(n) == v.key), None)
            a = self.answers.get(name) if name is not None else None
            if a is not None and name is not None:
                v.query = a.query
                if "image" in self.app.models[name].inputs and self.image is not None:
                    # The picture this answer was asked about: kept with the answer (a newer pick re-asks).
                    if id(a) not in self._thumbs:
                        from affviz.app.legends import thumbnail

                        self._thumbs = {k: t for k, t in self._thumbs.items()
                                        if k in {id(x) for x in self.answers.values()}}
                        self._thumbs[id(a)] = thumbnail(self.image)
                    v.image = self._thumbs[id(a)]
            if v.key == "argmax" and self.sample is not None:
                names = sorted(self.sample.labels)
                v.legend = tuple((n, tuple(int(c) for c in cm.CATEGORICAL[i % len(cm.CATEGORICAL)]))
                                 for i, n in enumerate(names))
        return views

    # --- reading a point's values --------------------------------------------------------------------------
    async def _on_scene_click(self, event) -> None:
        """Runs on viser's event loop: the pick goes to the tab's executor (the editor handles clicks while editing)."""
        if self.editor.enabled:
            return
        self.executor.submit(self._read_point, event.ray_origin, event.ray_direction)

    def _read_point(self, origin, direction) -> None:
        """Runs on the tab's executor: find the clicked point, mark it in every pane and show its values (a failure
        becomes a message through the executor's error handler)."""
        hit = self.panes.pick(origin, direction, tolerance=max(0.75 * self.point_size, 0.02))
        self._readout_at = None if hit is None else hit[1]
        self.panes.mark(self._readout_at)
        if hit is None:
            self.readout.content = "No point under the click (click a point of any pane)."
        else:
            self._show_readout(hit[1])

    def _show_readout(self, i: int) -> None:
        """The values of point ``i`` in every pane: GT, each model, their difference."""
        if self.sample is None or i >= self.sample.num_points:
            self.readout.content = ""
            return
        gt = self.gt()
        rows = [f"**Point {i}** of {md_code(self.sample.id)}", "| pane | value |", "|---|---|",
                f"| GT · {md_escape(self.aff.value)} | {'–' if gt is None else f'{float(gt[i]):.3f}'} |"]
        for name in self.active_models():
            a = self.answers.get(name)
            if a is not None:
                diff = "" if gt is None else f" ({float(a.values[i]) - float(gt[i]):+.3f} vs GT)"
                rows.append(f"| {md_escape(name)} | {float(a.values[i]):.3f}{diff} |")
        self.readout.content = "\n".join(rows)

    def export_png(self) -> None:
        """The view as shown, cropped to the panes, at the chosen width, on white; the affordance in the name.
        Runs on viser's callback threads (Download view): it waits for the page's render there."""
        boxes = self.panes.screen_boxes()
        cam = self.client.camera
        w, h = int(cam.image_width), int(cam.image_height)
        x0, y0, x1, y1 = ((min(b[0] for b in boxes.values()), min(b[1] for b in boxes.values()),
                           max(b[2] for b in boxes.values()), max(b[3] for b in boxes.values()))
                          if boxes else (0, 0, w, h))
        x0, y0, x1, y1 = max(0.0, x0), max(0.0, y0), min(float(w), x1), min(float(h), y1)
        want = int(self.png_width.value)
        scale = min(want / max(x1 - x0, 1.0), 8192 / max(w, h))   # the whole canvas is rendered, then cropped
        rw, rh = max(1, round(w * scale)), max(1, round(h * scale))
        img = self.client.get_render(height=rh, width=rw, transport_format="png", timeout=120)
        crop = img[round(y0 * scale):round(y1 * scale), round(x0 * scale):round(x1 * scale)]
        if crop.shape[-1] == 4 and crop[..., 3].any():   # tighter: to what is drawn (the background is transparent)
            ys, xs = np.nonzero(crop[..., 3])
            m = max(4, round(12 * scale))
            crop = crop[max(0, ys.min() - m):ys.max() + 1 + m, max(0, xs.min() - m):xs.max() + 1 + m]
        rgba = Image.fromarray(crop)
        out = Image.new("RGB", rgba.size, (255, 255, 255))
        out.paste(rgba, mask=rgba.getchannel("A") if rgba.mode == "RGBA" else None)
        if out.width != want:
            out = out.resize((want, max(1, round(out.height * want / out.width))), Image.Resampling.LANCZOS)
        buf = io.BytesIO()
        out.save(buf, format="PNG")
        name = pane_key(self.sample.id if self.sample else "view")
        self.client.send_file_download(f"{name}_{pane_key(self.aff.value)}_view.png", buf.getvalue(),
                                       save_immediately=True)   # asked for by a click: no second click to save

    def close(self) -> None:
        """Runs on viser's callback threads: the browser tab went away. The editor's queued work (a save) still
        runs on the executor; an answer nobody will see is dropped."""
        if self.url is not None:
            self.url.close()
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
    def threshold(self) -> float:
        """View → Threshold."""
        return float(self.threshold_slider.value)

    @property
    def point_size(self) -> float:
        """View → Point size."""
        return float(self.point_size_slider.value)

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

    def ground_now(self) -> None:
        """Enter with no polygon open: ask, as the Ground button does."""
        self.guarded(lambda: self.ground(explicit=True))()
