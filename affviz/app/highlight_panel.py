"""The Highlighter folder of one tab: a progressive model (the highlighter) optimised on the shown sample, live.

:class:`HighlightPanel` owns the folder's widgets — the prompt strategy and the prompt it makes, the parameters
(Steps, Views, Augmentations, Augmentation, Learning rate, Threshold, Seed), Highlight and Stop, a progress bar, the
status line (``step 40/500 · loss −0.281 · CLIP 0.281 · 12 s``) and Save as prediction — and the tab's one run. It
knows its tab only through :class:`HighlightHost` (as :class:`~affviz.app.ask_panel.AskHost` is for the Ask folder).
The folder shows only while a progressive model is loaded on the server.

A run's answer is an ordinary :class:`~affviz.app.ask_panel.Answer` of the Ask folder (:meth:`HighlightHost.put_answer`)
while it runs and once it has ended, so the pane, its metrics, the difference pane and Edit → "Start from prediction"
use it as any model's. Stop keeps the current result; a new Highlight, a sample switch or an affordance change stops
the old run (its result is dropped). Save as prediction writes it into the dataset's own prediction folder
(``<dataset>/.affviz/predictions/<model>/<task id>.npy`` and its manifest: :func:`save_highlight`).

Threads: the widgets' callbacks run on viser's callback threads. A run goes on a thread of its own ("the run's
thread"), never on the tab's executor (a save or a point read must not wait minutes behind it), and holds its
model's slot lock (:meth:`~affviz.app.server.ModelSlot.run_progressive`: one run of a model at a time over all tabs).
What it shows is posted to the tab's executor, one post waiting at most (the newest progress wins), and drawn there
with the tab's normal redraw. Saving runs on the tab's executor. Each handler's docstring says which thread runs it.
"""
from __future__ import annotations

import datetime
import json
import re
import sys
import threading
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import viser

from affviz.app.panel_host import PanelHost
from affviz.app.text import md_code, md_escape
from affviz.core.errors import AffvizError

if TYPE_CHECKING:
    from affviz.app.server import App, ModelSlot
    from affviz.core.sample import Sample

__all__ = ["HighlightHost", "HighlightPanel", "Run", "save_highlight", "prediction_folder", "status_line"]

# The fixed labels (the page's e2e test finds the widgets by them); the lists are the model's once it has loaded.
STRATEGIES = ("basic", "action", "affordance_specific", "question")
QUESTION = "question"   # the strategy whose prompt is the Ask folder's Question box
AUGMENTATION_PRESETS = ("none", "default", "balanced", "viewpoint")
PREDICTIONS_DIR = "predictions"   # under the dataset's .affviz/: one prediction folder per progressive model
SOURCE = "affviz serve: the Highlighter folder"
WAITING_OTHERS = "waiting for another tab's run …"
WAITING_OWN = "waiting for the previous run to stop …"

_manifest_lock = threading.Lock()   # the manifest is read, changed and rewritten: one tab at a time


def _signed(x: float, digits: int = 3) -> str:
    """``x`` with a true minus sign (−0.281)."""
    return f"{x:.{digits}f}".replace("-", "−")


def status_line(step: int, steps: int, loss: float, score: float, elapsed: float, *, head: str = "") -> str:
    """The status of a run: ``step 40/500 · loss −0.281 · CLIP 0.281 · 12 s``; with ``head`` ("done", "stopped
    at step 40") that instead of the step."""
    return f"{head or f'step {step}/{steps}'} · loss {_signed(loss)} · CLIP {_signed(score)} · {elapsed:.0f} s"


def prediction_folder(root: Path, model: str) -> Path:
    """``<dataset>/.affviz/predictions/<model>``: where the page saves a progressive model's answers (a prediction
    folder: ``affviz eval DATASET --model`` that folder scores them)."""
    from affviz.store import META_DIR

    return Path(root) / META_DIR / PREDICTIONS_DIR / (re.sub(r"[^\w.-]", "_", model).strip(".") or "model")


def save_highlight(root: Path, model: str, task_id: str, values: np.ndarray, entry: dict, *,
                   dataset_format: str = "") -> Path:
    """Write one task's answer as ``<task id>.npy`` in :func:`prediction_folder` (atomically,
    :func:`~affviz.models.predictions.write_prediction`) and record ``entry`` (prompt, parameters, seed, steps done)
    under the task in the folder's manifest, whose ``seeds`` lists every entry's. Returns the ``.npy``'s path."""
    from affviz.models.predictions import MANIFEST, task_file, write_prediction
    from affviz.store.atomic import write_bytes

    folder = prediction_folder(root, model)
    write_prediction(folder, task_id, values)
    with _manifest_lock:
        mf = folder / MANIFEST
        manifest: dict[str, Any] = {}
        if mf.is_file():
            try:
                old = json.loads(mf.read_text(encoding="utf-8"))
                manifest = old if isinstance(old, dict) else {}
            except (OSError, ValueError, RecursionError):
                manifest = {}   # it only says who made the predictions: rebuilt from this save on
        entries = manifest.get("entries")
        entries = entries if isinstance(entries, dict) else {}
        entries[task_id] = entry
        seeds = sorted({int(e["seed"]) for e in entries.values() if isinstance(e, dict)
                        and isinstance(e.get("seed"), int) and not isinstance(e.get("seed"), bool)})
        manifest.update(model=model, spec=model, dataset=str(Path(root).resolve()), format=dataset_format,
                        source=SOURCE, seeds=seeds, entries=entries)
        write_bytes(mf, json.dumps(manifest, indent=2).encode())
    return task_file(folder, task_id)


class HighlightHost(PanelHost, Protocol):
    """What the Highlighter folder may read and call on its tab, besides :class:`~affviz.app.panel_host.PanelHost`'s
    members."""

    @property
    def app(self) -> App:
        """The server's shared state: the model slots, the dataset and its tasks."""

    @property
    def question(self) -> str:
        """The Ask folder's Question box (the "question" strategy's prompt)."""

    @property
    def read_only(self) -> bool:
        """The server was started with ``--read-only``: nothing is saved."""

    def put_answer(self, name: str, values: np.ndarray | None, *, still: Callable[[], bool], latency_ms: float = 0.0,
                   query: str = "", affordance: str | None = None, reason: str | None = None) -> bool:
        """Model ``name``'s answer in the Ask folder for the shown sample — ``values`` (N,) as an ordinary
        :class:`~affviz.app.ask_panel.Answer` to ``query`` about ``affordance`` — or, with ``values`` None,
        ``reason`` in its pane instead; nothing is redrawn. Put only if ``still()`` holds, checked atomically with
        the tab's switch of samples (which calls :meth:`HighlightPanel.sample_shown` in the same lock): False
        when it did not. Called on the tab's executor."""


@dataclass(eq=False)
class Run:
    """One optimisation of a tab: what it was asked and, as the run's thread reports it, how far it got. The
    mutable fields are read and written under the panel's lock."""

    model: str
    sample: Sample
    affordance: str
    strategy: str
    prompt: str
    changes: dict
    seed: int
    text: str | None
    target: dict
    task_id: str | None          # the dataset task this query is (Save as prediction needs one), else None
    no_task: str = ""            # why it is none
    stop: threading.Event = field(default_factory=threading.Event)
    progress: Any = None         # the newest Progress
    values: np.ndarray | None = None   # the newest answer (thresholded as the final one)
    waiting: str = ""            # the status while the model's lock is held elsewhere
    result: Any = None           # the HighlightResult, once ended
    config: dict = field(default_factory=dict)   # the parameters it ran with
    error: str | None = None
    finished: bool = False
    posted: bool = False         # a _show of this run is queued on the executor
    shown: np.ndarray | None = None   # the values the pane has


class HighlightPanel:
    """The Highlighter folder of one tab and its one run. Created by the tab (its host) where the folder goes."""

    def __init__(self, host: HighlightHost):
        self.host = host
        self.run: Run | None = None
        self._lock = threading.Lock()
        self._defaults_set = False   # the parameters start as the loaded model's, once
        self._build_gui()

    def _build_gui(self) -> None:
        gui, g = self.host.client.gui, self.host.guarded
        self.folder = gui.add_folder("Highlighter", visible=False)
        with self.folder:
            self.strategy = gui.add_dropdown("Prompt", STRATEGIES, initial_value="basic",
                                             hint="the paper's prompt strategies (made from the affordance and the "
                                                  "object class), or 'question': the Question box's text")
            self.prompt_md = gui.add_markdown("")
            self.steps = gui.add_number("Steps", 500, min=1, step=1)
            self.views = gui.add_number("Views", 2, min=1, max=16, step=1)
            self.augs = gui.add_number("Augmentations", 3, min=0, max=16, step=1,
                                       hint="augmented copies of each view per step (0: the renders themselves)")
            self.augmentation = gui.add_dropdown("Augmentation", AUGMENTATION_PRESETS, initial_value="default")
            self.lr = gui.add_number("Learning rate", 1e-3, min=1e-6, max=1.0, step=1e-5)
            self.threshold = gui.add_slider("Threshold", 0.0, 0.99, 0.01, 0.0,
                                            hint="0: the soft probabilities; else the highlight mask p ≥ threshold")
            self.seed = gui.add_number("Seed", 0, min=0, step=1)
            self.start_btn = gui.add_button("Highlight", icon=viser.Icon.WAND,
                                            hint="optimise on the shown sample and affordance, in the background")
            self.stop_btn = gui.add_button("Stop", icon=viser.Icon.PLAYER_STOP, disabled=True,
                                           hint="stop the run and keep its current result")
            self.bar = gui.add_progress_bar(0.0)
            self.status = gui.add_markdown("")
            self.save_btn = gui.add_button("Save as prediction", icon=viser.Icon.DEVICE_FLOPPY, disabled=True,
                                           hint="the result as this task's entry in the dataset's prediction folder "
                                                "(.affviz/predictions/)")
        self.strategy.on_update(g(lambda _: self.refresh_prompt()))
        self.start_btn.on_click(g(lambda _: self.start()))
        self.stop_btn.on_click(g(lambda _: self.stop()))
        self.save_btn.on_click(g(lambda _: self.host.executor.submit(self.save)))

    # --- the model -----------------------------------------------------------------------------------------
    def slot(self) -> ModelSlot | None:
        """The first loaded progressive model (the highlighter), or None."""
        for slot in list(self.host.app.models.values()):
            if slot.loaded and slot.error is None and slot.progressive:
                return slot
        return None

    def models_changed(self) -> None:
        """Runs on the tab's executor (a model loaded): the folder shows while a progressive model is loaded; its
        parameters start as that model's (the first time one is there)."""
        slot = self.slot()
        if self.folder.visible != (slot is not None):
            self.folder.visible = slot is not None
        if slot is None:
            return
        if not self._defaults_set:
            self._defaults_set = True
            self._take_defaults(slot)
        self.refresh_prompt()

    def _take_defaults(self, slot: ModelSlot) -> None:
        from affviz.models.highlighter import AUGMENTATIONS, PROMPT_STRATEGIES

        cfg = slot.progressive_config()
        # Programmatic assignments: the widgets' callbacks ignore them (Tab.guarded).
        self.strategy.options = tuple(PROMPT_STRATEGIES)
        self.augmentation.options = tuple(AUGMENTATIONS)
        if cfg.get("strategy") in PROMPT_STRATEGIES:
            self.strategy.value = cfg["strategy"]
        self.steps.value = int(cfg["steps"])
        self.views.value = int(cfg["views"])
        self.augs.value = int(cfg["augs"])
        if cfg["augmentation"] in AUGMENTATIONS:
            self.augmentation.value = cfg["augmentation"]
        self.lr.value = float(cfg["lr"])
        self.threshold.value = float(cfg["threshold"] or 0.0)

    def _target(self) -> dict | None:
        s = self.host.sample
        return None if s is None else {"affordance": self.host.affordance, "shape": s.object_class}

    def refresh_prompt(self) -> None:
        """The prompt line follows the strategy, the sample, the affordance and the Question box. Runs on viser's
        callback threads (Prompt, the Question box) or where the tab shows a sample."""
        slot, s = self.slot(), self.host.sample
        if slot is None or s is None:
            self.prompt_md.content = ""
            return
        try:
            prompt = slot.progressive_prompt(str(self.strategy.value), text=self.host.question, target=self._target())
        except AffvizError as exc:
            self.prompt_md.content = f"Prompt: ⚠ {md_escape(exc.problem)}"
            return
        self.prompt_md.content = f"Prompt: {md_code(prompt)}"

    def _changes(self) -> dict:
        """The parameters in the folder, as ``with_config`` changes (Threshold 0: the soft probabilities)."""
        threshold = round(float(self.threshold.value), 4)
        return {"steps": int(self.steps.value), "views": int(self.views.value), "augs": int(self.augs.value),
                "augmentation": str(self.augmentation.value), "lr": float(self.lr.value),
                "threshold": threshold if threshold > 0 else None, "up": _up_vector(self.host.app.up)}

    # --- a run ---------------------------------------------------------------------------------------------
    def start(self) -> None:
        """Runs on viser's callback threads (Highlight): stop this tab's run, if any, and start one on the shown
        sample and affordance on a thread of its own."""
        host = self.host
        slot, s = self.slot(), host.sample
        if slot is None:
            raise AffvizError("no progressive model (the highlighter) is loaded on this server",
                              fix="serve with --model highlighter (and --clip PATH)")
        if s is None:
            return
        if s.is_image:
            raise AffvizError(f"{slot.name} grounds on 3D points, not on images")
        strategy, aff = str(self.strategy.value), host.affordance
        text = host.question.strip() if strategy == QUESTION else None
        target = {"affordance": aff, "shape": s.object_class}
        prompt = slot.progressive_prompt(strategy, text=text, target=target)   # an empty question: AffvizError
        task = host.app.task_for(s.id, aff, question=text)
        task_id, no_task = (task.id if task is not None else None), ""
        if task is None:
            no_task = f"sample {s.id} has no dataset task for {aff!r}"
        elif strategy == QUESTION and task.question and " ".join(task.question.split()) != prompt:
            task_id, no_task = None, f"the typed question is not a dataset question of task {task.id}"
        run = Run(slot.name, s, aff, strategy, prompt, self._changes(), int(self.seed.value), text, target,
                  task_id, no_task)
        with self._lock:
            old, self.run = self.run, run
        if old is not None:
            old.stop.set()
            if not old.finished:
                run.waiting = WAITING_OWN
        self.stop_btn.disabled = False
        self.save_btn.disabled = True
        self.bar.value = 0.0
        self.status.content = run.waiting or "starting …"
        host.executor.submit(self._started, run)
        threading.Thread(target=self._work, args=(run, slot), daemon=True,
                         name=f"affviz-highlight-{host.client.client_id}").start()

    def _started(self, run: Run) -> None:
        """Runs on the tab's executor: the pane says it is running until the first result comes."""
        if run.shown is None and self.host.put_answer(run.model, None, reason="highlighting …",
                                                      still=lambda: self._is_shown(run)):
            self.host.redraw()

    def stop(self) -> None:
        """Runs on viser's callback threads (Stop): the run stops after its current step and keeps its result."""
        with self._lock:
            run = self.run
        if run is not None:
            run.stop.set()
        self.stop_btn.disabled = True

    def _work(self, run: Run, slot: ModelSlot) -> None:
        """Runs on the run's thread: the optimisation, each step's progress posted to the tab's executor."""
        threshold = run.changes.get("threshold")

        def progress(p) -> bool:
            values = None
            if p.probabilities is not None:
                values = np.asarray(p.probabilities, np.float32)
                if threshold is not None:
                    values = (values >= threshold).astype(np.float32)
            with self._lock:
                run.progress, run.waiting = p, ""
                if values is not None:
                    run.values = values
            self._post(run)
            return run.stop.is_set()

        def waiting() -> None:
            with self._lock:
                run.waiting = run.waiting or WAITING_OTHERS
            self._post(run)

        try:
            out = slot.run_progressive(run.sample.points, strategy=run.strategy, changes=run.changes,
                                       text=run.text, target=run.target, seed=run.seed, callback=progress,
                                       stop=run.stop, waiting=waiting)
            if out is not None:
                result, config = out
                with self._lock:
                    run.result, run.config = result, config
                    run.values = np.asarray(result.probabilities, np.float32)
        except AffvizError as exc:
            with self._lock:
                run.error = self.host.app.public(exc)
            print(f"affviz: {run.model} cannot highlight: {run.error}", file=sys.stderr)
        except Exception as exc:  # noqa: BLE001 — the tab keeps working; the page says what failed
            traceback.print_exc()
            with self._lock:
                run.error = self.host.app.public(f"{type(exc).__name__}: {exc}")
        finally:
            with self._lock:
                run.finished = True
            self._post(run)

    def _post(self, run: Run) -> None:
        """Any thread: draw ``run``'s newest state on the tab's executor (at most one such job waits)."""
        with self._lock:
            if run.posted or self.run is not run:
                return
            run.posted = True
        if not self.host.executor.stopping:
            self.host.executor.submit(self._show, run)

    def _is_shown(self, run: Run) -> bool:
        """Whether ``run`` is this tab's run and about what the panes show."""
        host = self.host
        with self._lock:
            mine = self.run is run
        return mine and host.sample is run.sample and host.affordance == run.affordance

    def _show(self, run: Run) -> None:
        """Runs on the tab's executor: ``run``'s newest answer in its pane (the tab's redraw), the bar, the status."""
        with self._lock:
            run.posted = False
            p, values, finished, result, error, waiting = (run.progress, run.values, run.finished, run.result,
                                                            run.error, run.waiting)
        if not self._is_shown(run):
            return   # replaced by a newer run, or the sample or affordance changed (the answers were cleared)
        host = self.host
        still = lambda: self._is_shown(run)  # noqa: E731 — checked again where the answer is put
        if error is not None:
            if not host.put_answer(run.model, None, reason=f"⚠ {error}", still=still):
                return
            host.redraw()
        elif values is not None and values is not run.shown:
            ms = 1e3 * (p.elapsed if p is not None else 0.0)
            if not host.put_answer(run.model, values, latency_ms=ms, query=run.prompt, affordance=run.affordance,
                                   still=still):
                return
            run.shown = values
            host.redraw()
        if p is not None:
            self.bar.value = 100.0 * p.step / max(p.steps, 1)
        if not finished:
            self.status.content = waiting or (status_line(p.step, p.steps, p.loss, p.score, p.elapsed)
                                              if p is not None else "starting …")
            return
        self.stop_btn.disabled = True
        self.save_btn.disabled = result is None
        if error is not None:
            self.status.content = f"⚠ {md_escape(error)}"
            host.notify(f"{run.model} could not highlight", error, error=True)
        elif result is None:
            self.status.content = "stopped before it started"
        else:   # (the status last: once it says so, everything else shows the end)
            if not result.stopped:
                self.bar.value = 100.0
            head = f"stopped at step {result.steps_done}" if result.stopped else f"done · {result.steps_done} steps"
            self.status.content = (status_line(p.step, p.steps, p.loss, p.score, p.elapsed, head=head)
                                   if p is not None else head)

    def sample_shown(self) -> None:
        """Where the tab shows a sample or another affordance (viser's callback threads, the tab's executor; in the
        lock of :meth:`HighlightHost.put_answer`, as the tab clears the answers): the run stops and its result is
        dropped. (The tab calls :meth:`refresh_prompt` once the Question box is filled.)"""
        with self._lock:
            run, self.run = self.run, None
        if run is not None:
            run.stop.set()
        self.stop_btn.disabled = True
        self.save_btn.disabled = True
        self.bar.value = 0.0
        self.status.content = ""

    def close(self) -> None:
        """Runs on viser's callback threads (the tab closing): the run stops."""
        with self._lock:
            run, self.run = self.run, None
        if run is not None:
            run.stop.set()

    # --- saving --------------------------------------------------------------------------------------------
    def save(self) -> Path:
        """Runs on the tab's executor (Save as prediction): the ended run's answer as its task's entry in the
        dataset's prediction folder of the model (:func:`save_highlight`). Refused on a read-only server, before a
        result, and when the query is not a dataset task."""
        host = self.host
        if host.read_only:
            raise AffvizError("this server is read-only: the result was not saved",
                              fix="serve without --read-only to save predictions")
        with self._lock:
            run = self.run
            ended = run is not None and run.finished and run.result is not None and run.values is not None
        if run is None or not self._is_shown(run) or (run.finished and not ended):
            raise AffvizError("there is no result to save: press Highlight first")
        if not ended:
            raise AffvizError("the run is still going: press Stop (it keeps the result) or wait for it to end")
        if run.task_id is None:
            raise AffvizError(f"the shown query is not a dataset task ({run.no_task}): only a dataset task's "
                              "prediction can be saved", fix="pick a sample labelled for this affordance, or a "
                                                            "paper strategy / one of the Dataset questions")
        result = run.result
        entry = {"sample": run.sample.id, "affordance": run.affordance, "prompt": run.prompt,
                 "strategy": run.strategy, "seed": run.seed, "steps_done": int(result.steps_done),
                 "stopped": bool(result.stopped), "config": _jsonable(run.config),
                 "saved": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
        ds = host.app.dataset
        assert run.values is not None   # (ended)
        try:
            path = save_highlight(Path(ds.root), run.model, run.task_id, run.values, entry,
                                  dataset_format=ds.format)
        except OSError as exc:
            raise AffvizError(f"cannot write the prediction: {exc}", fix="check that the dataset folder is "
                              "writable") from None
        folder = prediction_folder(Path(ds.root), run.model)
        host.notify("Saved as prediction", f"{run.model}'s answer for task {run.task_id} is in "
                    f"{ds.root.name}/{folder.relative_to(ds.root).as_posix()} (evaluate it with affviz eval "
                    "--model that folder).")
        return path


def _up_vector(up: str) -> tuple[float, float, float]:
    """'+y' → (0, 1, 0), '-z' → (0, 0, -1): the dataset's up axis, the cameras' (default y-up)."""
    axis = "xyz".find(up.strip()[-1:].lower()) if up else -1
    if axis < 0:
        return (0.0, 1.0, 0.0)
    v = [0.0, 0.0, 0.0]
    v[axis] = -1.0 if up.strip().startswith("-") else 1.0
    return (v[0], v[1], v[2])


def _jsonable(value: Any) -> Any:
    """The parameters as JSON (tuples as lists)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value
