"""The Ask folder of one tab: the question, the interaction image, the models answering, and their answers.

:class:`AskPanel` owns the folder's widgets (Question and Ground, the dataset's questions and interaction images, the
upload, a box per model, Add a model, the status line) and the answers for the shown sample. It knows its tab only
through :class:`AskHost` (read-only properties and callbacks, as :class:`~affviz.app.edit_host.EditHost` is for the
edit panel); the tab draws the answers with :meth:`AskPanel.model_views`, :meth:`AskPanel.diff_view` and the
metrics with :meth:`AskPanel.metrics_md`.

Threads: the widgets' callbacks run on viser's callback threads; the models answer on the tab's executor
(:meth:`AskPanel.ground` queues one latest-wins job there). Each handler's docstring says which thread runs it.
"""
from __future__ import annotations

import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np
import viser
from PIL import Image, ImageDraw

from affviz.app.access import limit_uploads
from affviz.app.executor import Ticket
from affviz.app.panel_host import PanelHost
from affviz.app.panes import View, pane_key
from affviz.app.text import md_code, md_escape
from affviz.core.errors import AffvizError
from affviz.core.images import read_image
from affviz.core.metrics import metrics_caption, sample_metrics
from affviz.core.sample import InteractionImage
from affviz.models.base import MissingInput, build_query

if TYPE_CHECKING:
    from affviz.app.server import App

__all__ = ["AskHost", "AskPanel", "Answer", "MAX_UPLOAD", "draw_boxes"]

MAX_UPLOAD = 20 * 1024 * 1024
UPLOADED = "(uploaded image)"
FROM_TEXT = "(folder or module:factory below)"
NO_METRICS = "Metrics appear once a model has answered."   # the Metrics folder before any answer
PRESS_HIGHLIGHT = "press Highlight (Highlighter folder) to run it"   # a progressive model's pane before a run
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

# What the page adds to build_query's reason: where the missing input comes from.
_MISSING_HINT = {"text": ": the Question box is empty", "image": ": pick an interaction image or upload one"}


@dataclass
class Answer:
    values: np.ndarray
    latency_ms: float
    query: str
    affordance: str | None = None   # what the query was about (an interaction image may show another affordance)


# The action primitives' gerunds (Where2Act's names: "pulling", "pushing-left"), said as a verb in a question.
GERUND_VERBS = {"pushing": "push", "pulling": "pull"}


def took(ms: float) -> str:
    """An answer's time as a pane says it: "84 ms", or "47 s" from 10 s on (a highlighter run takes minutes)."""
    return f"{ms:.0f} ms" if ms < 10_000 else f"{ms / 1e3:.0f} s"


def default_question(affordance: str, object_class: str) -> str:
    """The question offered when the dataset has none for the pair: "Where would you grasp this Mug?"; a primitive
    gerund as its verb ("pulling-up" → "Where would you pull up this StorageFurniture?")."""
    first, _, rest = affordance.partition("-")
    if first in GERUND_VERBS:
        verb = " ".join([GERUND_VERBS[first], *rest.split("-")]).strip()
    else:   # as before: the other affordances' names ("wrap_grasp" → "wrap grasp")
        verb = affordance.replace("_", " ")
    return f"Where would you {verb} this {object_class}?"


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


class AskHost(PanelHost, Protocol):
    """What the Ask folder may read and call on its tab, besides :class:`~affviz.app.panel_host.PanelHost`'s."""

    @property
    def app(self) -> App:
        """The server's shared state: the models, the dataset's tasks and images, what the page may load."""

    def image_shown(self) -> None:
        """The interaction image changed (a pick, an upload, a new sample's first): what shows it follows."""


class AskPanel:
    """The Ask folder of one tab and the answers for the shown sample. Created by the tab (its host) where the folder
    goes in the page."""

    def __init__(self, host: AskHost):
        self.host = host
        self.app = host.app
        self.answers: dict[str, Answer] = {}
        self.reasons: dict[str, str] = {}   # model name → why its pane has no answer (shown as the caption)
        self.image: np.ndarray | None = None
        self.image_info: InteractionImage | None = None
        self.uploaded = False   # the shown image came from the visitor's upload (see image_file)
        self._image_list: list[InteractionImage] = []
        self._thumbs: dict[int, np.ndarray] = {}   # id(answer) → the picture it answered, small
        self._picture_captions: dict[tuple[int, int], tuple[np.ndarray, str]] = {}   # an image's 2D metrics line
        self._wanted_models: set[str] | None = None   # an address's models, some still loading
        self._build_gui()
        limit_uploads(host.client, MAX_UPLOAD, self._upload_refused)

    def _build_gui(self) -> None:
        gui, g = self.host.client.gui, self.host.guarded
        self.folder = gui.add_folder("Ask")   # (the tab puts the 3D interaction's toggle in it, under the image)
        with self.folder:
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
            box.on_update(g(lambda _: self.host.redraw()))
        self.add_btn.on_click(g(lambda _: self.on_add_model()))

    def _upload_refused(self, name: str, size: int) -> None:
        # On viser's event loop: the notification is only queued.
        self.host.notify("Cannot do that", f"{name}: the upload is {size / 2**20:.1f} MB; the limit is "
                         f"{MAX_UPLOAD // 2**20} MB. Nothing was kept — upload a smaller image.", error=True)

    # --- what the sample offers ----------------------------------------------------------------------------
    def fill_queries(self) -> None:
        """The dataset's questions and interaction images for the shown (sample, affordance); the first of each is
        picked (not asked: the tab asks once it has drawn the sample)."""
        s, aff = self.host.sample, self.host.affordance
        if s is None:
            return
        qs = s.questions.get(aff) or []
        # Programmatic: the lists' callbacks (which would ask again) ignore these assignments.
        self.questions.options = tuple(qs) or ("(no dataset questions for this pair)",)
        self.question.value = qs[0] if qs else default_question(aff, s.object_class)
        images = self.app.images_for(s, aff)
        self._image_list = images
        labels = [f"{i + 1}. {img.affordance} · {img.path.name}" for i, img in enumerate(images)]
        self.images.options = tuple(labels) or ("(none)",)
        self.images.value = self.images.options[0]
        self._load_image(images[0] if images else None)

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

    @property
    def image_file(self) -> Path | None:
        """The shown image's file in the dataset — what a model may read beside it (QueryMe: its stored depth) —
        or None for an upload, whose name is the visitor's and must never reach the server's disk."""
        info = self.image_info
        return None if info is None or self.uploaded else info.path

    def _load_image(self, info: InteractionImage | None) -> None:
        self.image_info, self.image, self.uploaded = info, None, False
        try:
            if info is None:
                self.image_view.image = np.full((8, 8, 3), 240, np.uint8)
                return
            try:
                self.image = read_image(info.path)   # pixel count checked before decoding
            except AffvizError as exc:
                self.host.notify("Cannot read the image", str(exc), error=True)
                return
            self.image_view.image = draw_boxes(self.image, info.subject_box, info.object_box)
        finally:
            self.host.image_shown()

    def on_upload(self) -> None:
        """Runs on viser's callback threads (Upload image)."""
        f = self.upload.value
        # Bytes bounded (also while it arrives: limit_uploads), pixels checked before decoding, few decodes at once.
        arr = read_image(f.content, name=f.name, max_bytes=MAX_UPLOAD)
        self.image, self.uploaded = arr, True
        self.image_info = InteractionImage(path=Path(f.name), affordance=self.host.affordance)
        self.image_view.image = draw_boxes(arr, None, None)
        self.images.options = (UPLOADED, *[o for o in self.images.options if o != UPLOADED])
        self.images.value = UPLOADED   # (programmatic: on_pick_image ignores it)
        self.host.image_shown()
        self.ground(kinds={"image"})

    # --- the models ----------------------------------------------------------------------------------------
    def on_add_model(self) -> None:
        """Runs on viser's callback threads (Add model); the model loads on a thread of its own (ModelSlot) and
        ``done`` runs there."""
        choice, text = self.add_choice.value, self.add_text.value.strip()
        spec = text if choice == FROM_TEXT else (f"{choice}={text}" if text else choice)
        self.status.content = f"Loading {md_code(spec)} …"

        def done(slot, error) -> None:
            self.status.content = ""
            if error is not None:
                self.host.notify("Cannot add the model", str(error), error=True)
            else:
                self.host.notify("Model added", f"{slot.name} now answers in every tab.")

        try:
            self.app.add_model(spec, on_done=done)   # what the operator allows (PageModels), else AffvizError
        except AffvizError:
            self.status.content = ""
            raise

    def models_changed(self) -> None:
        """Runs on any thread (a model's loading thread): a model finished loading, here or from any tab's Add a
        model; the tab's executor offers it (:meth:`_offer_models`)."""
        self.host.executor.submit(self._offer_models)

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
                    box = self.host.client.gui.add_checkbox(name, True)
            if self._wanted_models is not None:
                box.value = name in self._wanted_models
            box.on_update(self.host.guarded(lambda _: self.host.redraw()))
            self.model_boxes[name] = box
            added = True
        if not self.app.loading_models():
            self._wanted_models = None
        if added:
            self.host.redraw()
            self.ground()  # everything again: a partial ask would supersede answers still on their way

    def tick_models(self, wanted: set[str]) -> list[str]:
        """Tick exactly the models an address names (programmatic: the boxes' callbacks ignore it); those still
        loading are ticked when they come. Returns the names this server has no model of (none while some load).
        Runs on the tab's executor (restoring an address)."""
        missing: list[str] = []
        if self.app.loading_models():   # one of them may be loading: ticked when it comes (_offer_models)
            self._wanted_models = wanted
        else:
            missing = sorted(wanted - set(self.model_boxes))
        for name, box in self.model_boxes.items():
            box.value = name in wanted
        return missing

    def active_models(self) -> list[str]:
        """The ticked models, in the app's order (the command line's, then added ones)."""
        return [n for n in list(self.app.models) if n in self.model_boxes and self.model_boxes[n].value]

    def loading_models(self) -> list[str]:
        """The models still loading (each has a pane saying so)."""
        return [slot.name for slot in list(self._loading_boxes)]   # (a copy: the executor pops loaded ones)

    # --- asking --------------------------------------------------------------------------------------------
    def ground(self, kinds: set[str] | None = None, *, explicit: bool = False) -> None:
        """Ask every active model that can answer the current query; a newer query supersedes this one. A model
        that cannot answer gets the reason in its pane instead (no image, no question, no saved prediction, its
        error). ``explicit``: the user asked (Ground, Enter), so an empty question is said in a message too.
        Runs on viser's callback threads (Ground, a pick, Next) or the tab's executor (an address, a model loaded);
        the models answer on the tab's executor."""
        host = self.host
        if host.sample is None:
            return
        sample, aff, text = host.sample, host.affordance, self.question.value.strip()
        image, info = self.image, self.image_info
        boxes = None
        if info is not None and (info.subject_box or info.object_box):
            boxes = {k: v for k, v in (("subject", info.subject_box), ("object", info.object_box)) if v is not None}
        task = self.app.task_for(sample.id, aff, question=text, image=info)
        todo, unasked = [], []
        queries: dict[str, dict] = {}
        for name in self.active_models():
            slot = self.app.models[name]
            reads = slot.inputs
            if kinds is not None and not (reads & (kinds | {"task", "knowledge"})):
                continue
            if slot.error is None and slot.progressive:   # minutes per answer: the Highlighter folder runs it
                if name not in self.answers:   # (its answer, once there, stays: it is for this sample)
                    self.reasons[name] = PRESS_HIGHLIGHT
                continue
            if slot.error is None and slot.grounds_pictures != sample.is_image:   # points vs pixels: not run
                self.answers.pop(name, None)
                self.reasons[name] = ("⚠ a 3D grounding model: it cannot answer on an image" if sample.is_image
                                      else "⚠ a 2D grounding model: it answers on images, not on 3D points")
                continue
            try:   # eval's policy: a model missing an input is not run, and says why
                if slot.grounds_pictures:   # the picture is the sample itself: the instruction is all it asks
                    if not text:
                        raise MissingInput("needs an instruction", input="text")
                    queries[name] = {}
                    self.reasons[name] = "asking …"
                    todo.append(name)
                    continue
                queries[name] = build_query(reads, task=task.id if task is not None else None, text=text,
                                            image=image, boxes=boxes,
                                            image_path=self.image_file,
                                            knowledge=task.knowledge if task is not None else None)
            except MissingInput as exc:
                unasked += [name] if exc.input == "text" else []
                self.answers.pop(name, None)   # an older answer was for another question, image or sample
                self.reasons[name] = f"{exc.problem}{_MISSING_HINT.get(exc.input, '')}"
                continue
            self.reasons[name] = "asking …"
            todo.append(name)
        if explicit and unasked:
            host.notify("Empty question", f"Type a question in the Question box: {', '.join(unasked)} "
                        f"{'was' if len(unasked) == 1 else 'were'} not run.")
        if unasked or not todo:
            host.redraw()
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
                    values = (slot.predict_picture(sample, text) if slot.grounds_pictures else
                              slot.predict(sample.points, **query))
                except AffvizError as exc:   # this model's failure is its pane's caption; the others still answer
                    if ticket.current and host.sample is sample:
                        self.answers.pop(name, None)
                        where = f"{exc.file}: " if exc.file else ""   # public() shows a dataset path by name
                        self.reasons[name] = f"⚠ {self.app.public(where + exc.problem)}"
                        print(f"affviz: {name} cannot answer: {self.app.public(exc)}", file=sys.stderr)
                        host.redraw()
                        self.show_answers()
                    continue
                ms = (time.perf_counter() - t) * 1e3
                if not ticket.current or host.sample is not sample:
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
                host.redraw()
                self.show_answers()

        host.executor.latest(job)

    def put_answer(self, name: str, answer: Answer | None, reason: str | None = None) -> None:
        """Model ``name``'s answer for the shown sample, from outside the Ask folder (the Highlighter folder's run):
        ``answer``, or None with ``reason`` as its pane's caption. The status follows; nothing is redrawn. Runs on
        the tab's executor."""
        if answer is None:
            self.answers.pop(name, None)
            self.reasons[name] = reason or PRESS_HIGHLIGHT
        else:
            self.reasons.pop(name, None)
            self.answers[name] = answer
        self.show_answers()

    def show_answers(self) -> None:
        """The Ask folder's status: per active model its latency, or why it has no answer (as its pane says)."""
        lines = []
        for name in self.active_models():
            a = self.answers.get(name)
            if a is None:
                lines.append(f"**{md_escape(name)}**: {md_escape(self.reasons.get(name, 'asking …'))}")
                continue
            other = self.withheld(name)
            lines.append(f"**{md_escape(name)}**: {took(a.latency_ms)}"
                         + (f" · ⚠ not scored: {md_escape(other)}" if other else ""))
        lines += [f"**{md_escape(name)}**: loading the model …" for name in self.loading_models()]
        self.status.content = "  \n".join(lines)

    def withheld(self, name: str) -> str | None:
        """Why ``name``'s answer is not scored against the shown ground truth (it answered an interaction image of
        another affordance), or None."""
        a = self.answers.get(name)
        aff = self.host.affordance
        if a is None or a.affordance is None or a.affordance == aff:
            return None
        return f"the image shows {a.affordance!r}, the ground truth is {aff!r}"

    # --- the answers as the tab draws them -----------------------------------------------------------------
    def model_views(self, gt: np.ndarray | None, num_points: int) -> list[View]:
        """A pane per ticked model — its answer with its metrics against ``gt`` and what it answered (the question,
        the image), or why it has none — then one per model still loading."""
        zeros = np.zeros(num_points, np.float32)
        views = []
        for name in self.active_models():
            a = self.answers.get(name)
            if a is None:   # why not: no image, no question, no saved prediction, the model's error; or asking
                views.append(View(pane_key(name), name, zeros, caption=_wrap(self.reasons.get(name, "asking …"))))
                continue
            other = self.withheld(name)
            if other is not None:   # not silently scored against labels of another affordance
                caption = _wrap(f"⚠ not scored: {other}") + f"\n{took(a.latency_ms)}"
            else:
                m = sample_metrics(a.values, gt) if gt is not None else None
                caption = f"{metrics_caption(m)}{self._picture_metrics(a.values, gt)}\n{took(a.latency_ms)}"
            views.append(View(pane_key(name), name, a.values, caption=caption, query=a.query,
                              image=self._thumbnail(name, a)))
        for name in self.loading_models():
            views.append(View(pane_key(name), name, zeros, caption="loading the model …"))
        return views

    def _picture_metrics(self, values: np.ndarray, gt: np.ndarray | None) -> str:
        """On an image, one more caption line: the 2D metrics IAG-Net reports (mIoU, F^w_beta), "" otherwise."""
        sample = self.host.sample
        if gt is None or sample is None or sample.grid is None:
            return ""
        from affviz.core.metrics import miou, weighted_f_measure

        # F^w_beta filters the whole image (~70 ms at 640 x 480): kept while answer and ground truth stay.
        key = (id(values), hash(np.asarray(gt).tobytes()))
        kept = self._picture_captions.get(key)
        if kept is not None and kept[0] is values:   # (the answer itself is kept: its id is not reused)
            return kept[1]
        wfb = weighted_f_measure(values, gt, shape=(sample.grid.height, sample.grid.width))
        text = f"\nmIoU {100 * miou(values, gt):.1f} · F^w_β {'–' if not np.isfinite(wfb) else f'{wfb:.3f}'}"
        if len(self._picture_captions) > 16:
            self._picture_captions.clear()
        self._picture_captions[key] = (values, text)
        return text

    def _thumbnail(self, name: str, a: Answer) -> np.ndarray | None:
        """The picture an image model's answer was asked about, small: kept with the answer (a newer pick re-asks)."""
        if "image" not in self.app.models[name].inputs or self.image is None:
            return None
        if id(a) not in self._thumbs:
            from affviz.app.legends import thumbnail

            self._thumbs = {k: t for k, t in self._thumbs.items() if k in {id(x) for x in self.answers.values()}}
            self._thumbs[id(a)] = thumbnail(self.image)
        return self._thumbs[id(a)]

    def diff_view(self, gt: np.ndarray) -> View | None:
        """The difference pane: the first ticked model's answer minus ``gt``; while none has answered, a placeholder
        (so the row, and the camera framing it, does not change under it); None when no model is ticked."""
        active = self.active_models()
        for name in active:
            a = self.answers.get(name)
            if a is not None:
                other = self.withheld(name)
                return View("diff", f"{name} − GT", a.values - gt, kind="diff",
                            caption=_wrap(f"⚠ {other}") if other else "")
        if not active:
            return None
        name = active[0]
        return View("diff", f"{name} − GT", np.zeros(len(gt), np.float32), kind="diff",
                    caption=_wrap(self.reasons.get(name, "asking …")))

    def metrics_md(self, gt: np.ndarray | None) -> str:
        """The Metrics folder's table: each answer's metrics against ``gt`` and its latency."""
        rows = ["| pane | AUC | aIoU | SIM | MAE | ms |", "|---|---|---|---|---|---|"]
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
        return "\n".join(rows) if len(rows) > 2 else NO_METRICS

    def point_rows(self, i: int, gt: np.ndarray | None) -> list[str]:
        """The point readout's rows of the answers: each one's value at point ``i`` and its difference to ``gt``."""
        rows = []
        for name in self.active_models():
            a = self.answers.get(name)
            if a is not None:
                diff = "" if gt is None else f" ({float(a.values[i]) - float(gt[i]):+.3f} vs GT)"
                rows.append(f"| {md_escape(name)} | {float(a.values[i]):.3f}{diff} |")
        return rows
