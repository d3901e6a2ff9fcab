"""One browser tab: what it browses, asks and shows. All state here is per tab; the dataset and models are shared."""
from __future__ import annotations

import io
import threading
import time
import zipfile
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import viser
from PIL import Image, ImageDraw

from affviz.app.access import limit_uploads
from affviz.app.panes import Panes, Style, View, pane_key
from affviz.app.text import md_code, md_escape
from affviz.app.worker import LatestWorker
from affviz.core import colormaps as cm
from affviz.core.errors import AffvizError
from affviz.core.images import read_image
from affviz.core.metrics import sample_metrics
from affviz.core.sample import InteractionImage, Sample

if TYPE_CHECKING:
    from affviz.app.server import App

ALL = "(all)"
MAX_UPLOAD = 20 * 1024 * 1024
UPLOADED = "(uploaded image)"
FROM_TEXT = "(folder or module:factory below)"


@dataclass
class Answer:
    values: np.ndarray
    latency_ms: float
    query: str


def _fmt_metrics(m: dict | None) -> str:
    if not m:
        return ""
    f = lambda v, s, d: "–" if v is None or np.isnan(v) else f"{v * s:.{d}f}"  # noqa: E731
    # Two short lines: a pane label must stay narrower than the pane pitch.
    return (f"AUC {f(m['auc'], 100, 1)} · aIoU {f(m['aiou'], 100, 1)}\n"
            f"SIM {f(m['sim'], 1, 3)} · MAE {f(m['mae'], 1, 3)}")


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


def ply_bytes(points: np.ndarray, colors: np.ndarray, values: np.ndarray | None) -> bytes:
    """A binary little-endian PLY of coloured points (plus the score as a 'quality' property)."""
    n = len(points)
    props = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if values is not None:
        props.append(("quality", "<f4"))
    rec = np.zeros(n, dtype=props)
    rec["x"], rec["y"], rec["z"] = (np.asarray(points, np.float32)[:, i] for i in range(3))
    rec["red"], rec["green"], rec["blue"] = (colors[:, i] for i in range(3))
    if values is not None:
        rec["quality"] = values
    kinds = {"<f4": "float", "u1": "uchar"}
    header = "ply\nformat binary_little_endian 1.0\n" + f"element vertex {n}\n" + "".join(
        f"property {kinds[t]} {name}\n" for name, t in props) + "end_header\n"
    return header.encode() + rec.tobytes()


class Session:
    def __init__(self, app: "App", client: viser.ClientHandle):
        self.app = app
        self.ds = app.dataset
        self.client = client
        self.panes = Panes(client, up=app.up)
        self.style = Style()
        self.sample: Sample | None = None
        self.ids: list[str] = []
        self.index = 0
        self.answers: dict[str, Answer] = {}
        self.image: np.ndarray | None = None
        self.image_info: InteractionImage | None = None
        self.worker = LatestWorker(f"affviz-session-{client.client_id}", self._job_failed)
        self._draw_lock = threading.RLock()
        self._building = True
        self._build_gui()
        limit_uploads(client, MAX_UPLOAD, self._upload_refused)
        from affviz.app.editing import EditPanel  # editing mode (hooks: gt, views, show_sample, close)

        self.editor = EditPanel(self)
        self._building = False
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
        self.notify("Something failed", str(exc), error=True)

    def guarded(self, fn):
        """Wrap a GUI callback: an error becomes a message in the page and the server keeps serving."""
        def run(*args):
            if self._building:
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
            self.only_labelled = gui.add_checkbox("Only samples labelled for it", True)
            self.find = gui.add_text("Find sample id", "")
            self.sort = gui.add_dropdown("Sort by", ("dataset order",))
            self.prev_btn = gui.add_button("Previous sample", icon="chevron-left")
            self.next_btn = gui.add_button("Next sample", icon="chevron-right")
            self.facts = gui.add_markdown("")
        for h in (self.split, self.cls, self.only_labelled, self.sort):
            h.on_update(g(lambda _: self.refilter()))
        self.aff.on_update(g(lambda _: self.on_affordance()))
        self.find.on_update(g(lambda _: self.on_find()))
        self.prev_btn.on_click(g(lambda _: self.step(-1)))
        self.next_btn.on_click(g(lambda _: self.step(+1)))

        with gui.add_folder("Ask"):
            self.question = gui.add_text("Question", "")
            self.ground_btn = gui.add_button("Ground", icon="send")
            self.questions = gui.add_dropdown("Dataset questions", ("",))
            self.images = gui.add_dropdown("Interaction image", ("(none)",))
            self.image_view = gui.add_image(np.full((8, 8, 3), 240, np.uint8), label="image")
            self.upload = gui.add_upload_button("Upload image", icon="upload", mime_type="image/*")
            self.models_folder = gui.add_folder("Models answering")
            with self.models_folder:
                self.model_boxes = {name: gui.add_checkbox(name, True) for name in self.app.models}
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
                self.add_btn = gui.add_button("Add model", icon="plus")
            self.status = gui.add_markdown("")
        self.ground_btn.on_click(g(lambda _: self.ground()))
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
            self.threshold = gui.add_slider("Threshold", 0.0, 1.0, 0.05, 0.5)
            self.diff = gui.add_checkbox("Difference (prediction − GT)", True)
            self.argmax = gui.add_checkbox("Argmax of all GT affordances", False)
            self.legend = gui.add_markdown("", visible=False)
            self.point_size = gui.add_slider("Point size", 0.005, 0.08, 0.005, self.style.point_size)
            self.mesh_on = gui.add_checkbox("Show mesh", True)
            self.reset_cam = gui.add_button("Reset camera", icon="focus-2")
        for h in (self.cmap, self.binarize, self.threshold, self.diff, self.argmax, self.point_size, self.mesh_on):
            h.on_update(g(lambda _: self.redraw()))
        self.reset_cam.on_click(g(lambda _: self.panes.frame_camera()))

        with gui.add_folder("Metrics"):
            self.metrics_md = gui.add_markdown("")
            self.table_btn = gui.add_button("Compute dataset metrics", icon="table")
            self.progress = gui.add_progress_bar(0.0, visible=False)
            self.table_md = gui.add_markdown("")
            self.hist = gui.add_image(np.full((8, 8, 3), 255, np.uint8), label="per-sample AUC", visible=False)
        self.table_btn.on_click(g(lambda _: self.app.tables.start(self)))

        with gui.add_folder("Export", expand_by_default=False):
            self.ply_btn = gui.add_button("Download panes (PLY)", icon="download")
            self.png_btn = gui.add_button("Download view (PNG)", icon="photo")
        self.ply_btn.on_click(g(lambda _: self.export_ply()))
        self.png_btn.on_click(g(lambda _: self.export_png()))

    # --- browsing ----------------------------------------------------------------------------------------
    def refilter(self) -> None:
        """Recompute the sample list from the filters and the sort, keeping the current sample if it survives."""
        ids = self.app.filter_ids(split=self.split.value, cls=self.cls.value,
                                  affordance=self.aff.value if self.only_labelled.value else None)
        ids = self.app.tables.sorted_ids(ids, self.sort.value)
        current = self.sample.id if self.sample else None
        self.ids = ids
        self.index = ids.index(current) if current in ids else 0
        self.show_sample()

    def on_find(self) -> None:
        text = self.find.value.strip()
        if not text:
            return
        hit = next((i for i, sid in enumerate(self.ids) if text in sid), None)
        if hit is None:
            self.status.content = f"No sample id containing {md_code(text)} in the current list."
            return
        self.index = hit
        self.show_sample()

    def step(self, delta: int) -> None:
        if self.ids:
            self.index = (self.index + delta) % len(self.ids)
            self.show_sample()

    def on_affordance(self) -> None:
        if self.only_labelled.value:
            self.refilter()
        else:
            self.show_sample()

    def show_sample(self) -> None:
        if self.editor.intercept_leave():  # unsaved edits: a Save / Discard / Stay modal decides
            return
        if not self.ids:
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
        labelled = ", ".join(md_escape(a) for a in s.labelled_affordances()) or "none"
        self.facts.content = (f"Sample **{self.index + 1} of {len(self.ids)}**  \n{md_code(s.id)}  \nclass "
                              f"**{md_escape(s.object_class)}** · split **{md_escape(s.split)}** · {s.num_points} "
                              f"points  \nlabelled: {labelled}")
        self._fill_queries()
        self.redraw()
        self.panes.frame_camera()
        self.ground()
        self.editor.sample_shown()

    def _fill_queries(self) -> None:
        s, aff = self.sample, self.aff.value
        qs = s.questions.get(aff) or []
        self._building = True
        try:
            self.questions.options = tuple(qs) or ("(no dataset questions for this pair)",)
            self.question.value = qs[0] if qs else f"Where would you {aff.replace('_', ' ')} this {s.object_class}?"
            images = self.app.images_for(s, aff)
            self._image_list = images
            labels = [f"{i + 1}. {img.affordance} · {img.path.name}" for i, img in enumerate(images)]
            self.images.options = tuple(labels) or ("(none)",)
            self.images.value = self.images.options[0]
        finally:
            self._building = False
        self._load_image(images[0] if images else None)

    # --- asking ------------------------------------------------------------------------------------------
    def on_pick_question(self) -> None:
        if self.questions.value and not self.questions.value.startswith("("):
            self.question.value = self.questions.value
            self.ground(kinds={"text"})

    def on_pick_image(self) -> None:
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
        f = self.upload.value
        # Bytes bounded (also while it arrives: limit_uploads), pixels checked before decoding, few decodes at once.
        arr = read_image(f.content, name=f.name, max_bytes=MAX_UPLOAD)
        self.image = arr
        self.image_info = InteractionImage(path=f.name, affordance=self.aff.value)
        self.image_view.image = draw_boxes(arr, None, None)
        self._building = True
        self.images.options = (UPLOADED, *[o for o in self.images.options if o != UPLOADED])
        self.images.value = UPLOADED
        self._building = False
        self.ground(kinds={"image"})

    def on_add_model(self) -> None:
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

    def model_added(self, name: str) -> None:
        """Another model was loaded (by any tab): offer it here too, and ask it about the current sample."""
        with self.models_folder:
            box = self.client.gui.add_checkbox(name, True)
        box.on_update(self.guarded(lambda _: self.redraw()))
        self.model_boxes[name] = box
        self.redraw()
        self.ground()  # everything again: a partial ask would supersede answers still on their way

    def active_models(self) -> list[str]:
        return [n for n, box in self.model_boxes.items() if box.value]

    def ground(self, kinds: set[str] | None = None) -> None:
        """Ask every active model that can answer the current query; a newer query supersedes this one."""
        if self.sample is None:
            return
        sample, text = self.sample, self.question.value.strip()
        image = self.image
        boxes = None
        if self.image_info is not None and (self.image_info.subject_box or self.image_info.object_box):
            boxes = {k: v for k, v in (("subject", self.image_info.subject_box),
                                       ("object", self.image_info.object_box)) if v is not None}
        task = self.app.task_for(sample.id, self.aff.value, question=text, image=self.image_info)
        todo = []
        for name in self.active_models():
            slot = self.app.models[name]
            reads = slot.inputs
            if kinds is not None and not (reads & (kinds | {"task", "knowledge"})):
                continue
            if "text" in reads and not text:
                continue
            if "image" in reads and image is None:
                continue
            if "task" in reads and task is None:
                self.answers.pop(name, None)   # saved predictions answer dataset tasks only
                continue
            todo.append(name)
        if not todo:
            return
        self.status.content = "Grounding …"

        def job(gen: int) -> None:
            for name in todo:
                if not self.worker.is_current(gen):
                    return  # superseded: a newer question or sample is on its way
                slot = self.app.models[name]
                query = {}
                if "task" in slot.inputs:
                    query["task"] = task.id
                if "knowledge" in slot.inputs and task is not None and task.knowledge is not None:
                    query["knowledge"] = task.knowledge
                if "text" in slot.inputs:
                    query["text"] = text
                if "image" in slot.inputs:
                    query["image"] = image
                    if "boxes" in slot.inputs:
                        query["boxes"] = boxes
                t = time.perf_counter()
                values = slot.predict(sample.points, **query)
                ms = (time.perf_counter() - t) * 1e3
                if not self.worker.is_current(gen) or self.sample is not sample:
                    return
                if "task" in slot.inputs:
                    what = f"saved prediction of task {task.id}"
                elif "text" in slot.inputs:
                    what = text
                else:
                    what = getattr(self.image_info.path, "name", str(self.image_info.path))
                self.answers[name] = Answer(values, ms, what)
                self.redraw()
            self.status.content = "  \n".join(f"**{md_escape(n)}**: {a.latency_ms:.0f} ms"
                                              for n, a in self.answers.items())

        self.worker.submit(job)

    # --- drawing -----------------------------------------------------------------------------------------
    def gt(self) -> np.ndarray | None:
        edited = self.editor.edited_gt() if getattr(self, "editor", None) is not None else None
        if edited is not None:  # editing: the pane and every metric use the unsaved values
            return edited
        return self.sample.labels.get(self.aff.value) if self.sample else None

    def views(self) -> list[View]:
        s, aff, gt = self.sample, self.aff.value, self.gt()
        zeros = np.zeros(s.num_points, np.float32)
        views = [View("gt", f"Ground truth · {aff}", gt if gt is not None else zeros,
                      caption="" if gt is not None else "(not labelled)")]
        views[0] = self.editor.decorate_gt(views[0])  # "· N unsaved changes", the selection
        first = None
        for name in self.active_models():
            a = self.answers.get(name)
            if a is None:
                views.append(View(pane_key(name), name, zeros, caption="(no answer yet)"))
                continue
            m = sample_metrics(a.values, gt) if gt is not None else None
            views.append(View(pane_key(name), name, a.values, caption=f"{_fmt_metrics(m)}\n{a.latency_ms:.0f} ms"))
            first = first or (name, a)
        if self.diff.value and first is not None and gt is not None:
            views.append(View("diff", f"{first[0]} − GT", first[1].values - gt, kind="diff"))
        elif self.diff.value and gt is not None and self.active_models():
            # A placeholder until an answer comes, so the row (and the camera framing it) does not change under it.
            views.append(View("diff", f"{self.active_models()[0]} − GT", zeros, kind="diff",
                              caption="(no answer yet)"))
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

    def _redraw(self) -> None:
        if self.sample is None:
            return
        self.style = Style(colormap=self.cmap.value, binarize=self.binarize.value,
                           threshold=float(self.threshold.value), point_size=float(self.point_size.value),
                           show_mesh=self.mesh_on.value)
        self.bar.image = cm.colorbar(self.style.colormap)
        views = self.views()
        self.panes.show(views, self.style)
        rows = ["| pane | AUC | aIoU | SIM | MAE | ms |", "|---|---|---|---|---|---|"]
        gt = self.gt()
        for name in self.active_models():
            a = self.answers.get(name)
            if a is None or gt is None:
                continue
            m = sample_metrics(a.values, gt)
            f = lambda v, sc, d: "–" if np.isnan(v) else f"{v * sc:.{d}f}"  # noqa: E731
            rows.append(f"| {md_escape(name)} | {f(m['auc'], 100, 1)} | {f(m['aiou'], 100, 1)} | {f(m['sim'], 1, 3)} | "
                        f"{f(m['mae'], 1, 3)} | {a.latency_ms:.0f} |")
        self.metrics_md.content = "\n".join(rows) if len(rows) > 2 else "Metrics appear once a model has answered."

    # --- export ------------------------------------------------------------------------------------------
    def export_ply(self) -> None:
        if self.sample is None:
            return
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
            for view in self.views():
                colors = self.panes.colors_of(view, self.style)
                z.writestr(f"{view.key}.ply", ply_bytes(self.sample.points, colors, view.values))
        safe = pane_key(self.sample.id)
        self.client.send_file_download(f"{safe}_{self.aff.value}_panes.zip", buf.getvalue())

    def export_png(self) -> None:
        img = self.client.get_render(height=720, width=1280, transport_format="png")
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="PNG")
        self.client.send_file_download(f"{pane_key(self.sample.id if self.sample else 'view')}.png", buf.getvalue())

    def close(self) -> None:
        self.worker.stop()
        self.editor.close()
