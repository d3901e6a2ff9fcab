"""The viser app: one server, a shared dataset and models, and one ``Tab`` per browser tab."""
from __future__ import annotations

import os
import re
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import viser

from affviz.app import access, viser_patches
from affviz.app.tab import Tab
from affviz.app.text import scrub_paths
from affviz.app.tables import DatasetTables
from affviz.core.errors import AffvizError
from affviz.core.sample import InteractionImage, Sample, Task
from affviz.formats import Dataset, open_dataset
from affviz.formats.dataset import OUTSIDE
from affviz.models.base import GroundingModel
from affviz.models.registry import ModelSpec
from affviz.paths import DEMO_DATASET
from affviz.store import WRITE_BACK_DELAY_S

viser_patches.install()   # before any viser server: messages are queued from threads

DEFAULT_MODELS = ("default-text", "default-image")   # the 3D grounding models answering when no --model is given
DEFAULT_ACTIONABILITY = ("maal",)   # the Actions panes on at the start for articulated data (bundled weights)
DEFAULT_2D_MODELS = ("default-2d",)   # the grounding model answering on images (2D formats) when no --model is given
IMAGE_FORMATS = ("umd", "iitaff")    # formats whose samples are images (affviz.formats.umd / iitaff NAME)


@dataclass(frozen=True)
class StartingPanes:
    """What a tab shows when it opens: the grounding models answering (Ask) and the actionability panes on
    (Actions)."""

    models: tuple[str, ...]
    actionability: tuple[str, ...] = ()


def starting_panes(dataset: Dataset, models: list[str] | None) -> StartingPanes:
    """The one place the default panes are chosen. ``--model`` given: those models answer, as always. Without it,
    the grounding models (trained on mugs and chairs, asked by question or image) answer — except on a dataset of
    images (UMD, IIT-AFF: the 2D model answers) and on a dataset of articulated objects only (the ``partnet``
    format: each sample an object with joints), where the question is where and how to act: there the GT
    actionability map shows beside MAAL's."""
    if models:
        return StartingPanes(tuple(models))
    if dataset.format == "partnet":   # (affviz.formats.partnet.NAME; not imported for the other formats)
        return StartingPanes((), DEFAULT_ACTIONABILITY)
    if dataset.format in IMAGE_FORMATS:   # images: a 3D model cannot answer on them
        return StartingPanes(DEFAULT_2D_MODELS)
    return StartingPanes(DEFAULT_MODELS)


class ModelSlot:
    """One model shared by every tab: loaded once, in the background (:meth:`start`); one prediction at a time.

    Until it has loaded, ``name`` is the spec's name and ``inputs`` is empty; then they are the model's own label
    (see ``open_model``) and inputs, or ``error`` says why it could not load."""

    def __init__(self, spec: str, *, options: Mapping[str, object] | None = None):
        self.spec = spec
        self.options = dict(options or {})   # the model options (--text-encoder, --clip, --prompts): open_model's
        # The name before "=" (ModelSpec.split: pure; ModelSpec.parse would import every built-in model here, seconds
        # that would hold up App.__init__); the model's own label (ModelSpec.label) comes once it has loaded.
        self.name = ModelSpec.split(spec)[0]
        self._model: GroundingModel | None = None
        self._error: Exception | None = None
        self._loaded = threading.Event()
        self.settled = threading.Event()   # (started ones) loaded and handed over: ``on_done`` has returned
        self._lock = threading.Lock()
        self.inputs: frozenset[str] = frozenset()

    def start(self, on_done: Callable[[ModelSlot], None]) -> None:
        """Build the model on a thread of its own (weights load there), then call ``on_done(self)`` on it."""
        def load() -> None:
            try:
                self.load()
                on_done(self)
            finally:
                self.settled.set()

        threading.Thread(target=load, name=f"affviz-load-{self.name}", daemon=True).start()

    def load(self) -> None:
        """Build the model here and now (the registry knows a model's inputs only once it is built)."""
        from affviz.models.registry import open_model

        try:
            self._model = open_model(self.spec, options=self.options)
            self.inputs = frozenset(self._model.inputs)
            self.name = self._model.name
        except Exception as exc:  # noqa: BLE001 — shown in the page, the server keeps serving
            self._error = exc
        finally:
            self._loaded.set()

    def fingerprint(self) -> str:
        """What identifies this model's weights for the dataset metrics kept on disk (waits for it to load):
        :func:`affviz.metrics_cache.fingerprint` of its checkpoint or prediction folder."""
        from affviz.metrics_cache import fingerprint

        self._loaded.wait()
        return fingerprint(self._model, self.spec)

    @property
    def loaded(self) -> bool:
        """Whether loading has ended (with the model, or with ``error``)."""
        return self._loaded.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until loading has ended; False if ``timeout`` passed first."""
        return self._loaded.wait(timeout)

    @property
    def error(self) -> Exception | None:
        return self._error

    @property
    def grounds_pictures(self) -> bool:
        """Whether the model grounds instructions on 2D images (``is_2d``: it reads the sample's picture,
        ``predict(sample, question) -> (H*W,)``); the 3D models read points and cannot answer on one. False until
        it has loaded."""
        return bool(getattr(self._model, "is_2d", False))

    @property
    def progressive(self) -> bool:
        """Whether the model optimises on each object at test time (``progressive``: the highlighter, minutes per
        answer): the page runs it on request, in the background with progress and Stop — never on a sample switch
        or in the dataset's tables. False until it has loaded."""
        return bool(getattr(self._model, "progressive", False))

    def progressive_config(self) -> dict:
        """A progressive model's parameters as loaded (its ``HighlightConfig`` as a dict, and its prompt
        ``strategy``): the Highlighter folder's defaults."""
        model = self._progressive_model()
        return {**asdict(model.config), "strategy": getattr(model, "strategy", None)}

    def progressive_prompt(self, strategy: str, *, text: str | None, target: dict | None) -> str:
        """The prompt a progressive model optimises for with ``strategy`` (AffvizError when there is none: an
        empty question for "question", no affordance for the others)."""
        return self._variant(strategy, {}).prompt_for(text=text, target=target)

    def run_progressive(self, points: np.ndarray, *, strategy: str, changes: Mapping[str, object],
                        text: str | None, target: dict | None, seed: int, callback: Callable[[Any], object],
                        stop: threading.Event, waiting: Callable[[], None]) -> tuple[Any, dict] | None:
        """One optimisation of a progressive model with ``strategy`` and parameters ``changes`` (``with_config``'s)
        on ``points``: ``(its HighlightResult, the parameters it ran with)``. Runs on the caller's thread (a tab's
        run thread) and holds the slot's lock the whole run: one run of a model at a time over all tabs, since each
        would take every core. ``waiting()`` is called once when another run holds it; ``stop`` set while waiting:
        None (nothing ran). ``callback(progress)`` as :func:`affviz.models.highlighter.highlight` (truthy: stop)."""
        variant = self._variant(strategy, changes)   # bad parameters: AffvizError before any wait
        told = False
        while not self._lock.acquire(timeout=0.1):
            if stop.is_set():
                return None
            if not told:
                told = True
                waiting()
        try:
            if stop.is_set():
                return None
            try:
                result = variant.run(points, text=text, target=target, seed=seed, callback=callback)
            except AffvizError:
                raise
            except Exception as exc:
                raise AffvizError(f"model {self.name!r} failed: {type(exc).__name__}: {exc}") from exc
        finally:
            self._lock.release()
        return result, asdict(variant.config)

    def _progressive_model(self) -> Any:
        self._loaded.wait()
        if self._model is None:
            raise AffvizError(f"model {self.name!r} is not available: {self._error}")
        if not self.progressive:
            raise AffvizError(f"{self.name} answers at once: it is not optimised on each object")
        return self._model

    def _variant(self, strategy: str, changes: Mapping[str, object]) -> Any:
        """The progressive model with another prompt strategy and parameters (its ``with_config``)."""
        model = self._progressive_model()
        try:
            return model.with_config(strategy=strategy, **changes)
        except AffvizError:
            raise
        except (TypeError, ValueError) as exc:
            raise AffvizError(f"bad {self.name} parameters: {exc}") from exc

    @property
    def offers_interaction(self) -> bool:
        """Whether the model shows the 3D interaction it reads: ``interaction(*, image, image_path, seed) -> (cloud
        (N', 6) xyz + rgb, anchor indices (M,) or None)`` (QueryMe: the lifted image and the anchors its Adaptive
        Spatial Attention selects). False until it has loaded."""
        return callable(getattr(self._model, "interaction", None))

    def interaction(self, image: np.ndarray, *, image_path: Path | None, seed: int = 0) -> tuple[Any, Any]:
        """The model's lifted interaction cloud and selected anchors for ``image`` (``offers_interaction``), as it
        returns them (the caller checks them); one call of the model at a time, as :meth:`predict`."""
        self._loaded.wait()
        if self._model is None:
            raise AffvizError(f"model {self.name!r} is not available: {self._error}")
        if not self.offers_interaction:
            raise AffvizError(f"{self.name} does not show the 3D interaction it reads")
        with self._lock:
            try:
                return self._model.interaction(image=image, image_path=image_path, seed=seed)  # type: ignore[attr-defined]
            except AffvizError:
                raise
            except Exception as exc:
                raise AffvizError(f"model {self.name!r} failed: {type(exc).__name__}: {exc}") from exc

    def predict_picture(self, sample: Sample, question: str) -> np.ndarray:
        """A 2D model's per-pixel scores (H*W,) for ``question`` on the picture ``sample`` (``grounds_pictures``)."""
        self._loaded.wait()
        if self._model is None:
            raise AffvizError(f"model {self.name!r} is not available: {self._error}")
        if not self.grounds_pictures:
            raise AffvizError(f"{self.name} grounds on 3D points, not on images")
        with self._lock:
            try:
                out = self._model.predict(sample, question)  # type: ignore[arg-type]  # the 2D protocol
            except AffvizError:
                raise
            except Exception as exc:
                raise AffvizError(f"model {self.name!r} failed: {type(exc).__name__}: {exc}") from exc
        from affviz.evaluation import checked_scores

        return checked_scores(self.name, out, sample.num_points)

    def predict(self, points: np.ndarray, **query) -> np.ndarray:
        self._loaded.wait()
        if self._model is None:
            raise AffvizError(f"model {self.name!r} is not available: {self._error}")
        with self._lock:
            try:
                out = self._model.predict(points, **query)
            except AffvizError:
                raise
            except Exception as exc:
                raise AffvizError(f"model {self.name!r} failed: {type(exc).__name__}: {exc}") from exc
        from affviz.evaluation import checked_scores

        return checked_scores(self.name, out, points.shape[0])   # as eval: never clipped silently


_CODE_SPEC = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")   # package.module:factory


class PageModels:
    """What a visitor may load with *Ask → Add a model* — decided by the operator (README, "Security").

    - a registered model by name (built in, a plugin, an entry point: code the operator installed): always;
    - ``NAME=CHECKPOINT`` and prediction folders: only inside ``folders`` (``affviz serve --allow-add-model DIR``);
      a relative path is looked up in each folder in turn; symlinks are followed before the check;
    - ``module:factory`` (imports and runs any code): only with ``code`` (``--allow-model-code``).

    A refused path is refused with the same message whether or not it exists: nothing outside the folders is looked
    at. Inside them, a missing file is said to be missing.
    """

    def __init__(self, folders=(), *, code: bool = False):
        self.folders: list[tuple[Path, str]] = []
        for f in folders:
            root = Path(os.path.realpath(Path(f).expanduser()))
            self.folders.append((root, root.name or str(root)))
        self.code = bool(code)

    @property
    def paths(self) -> bool:
        return bool(self.folders)

    def known(self) -> dict[str, str]:
        """{allowed folder: its name} for :func:`~affviz.app.text.scrub_paths`."""
        return {str(root): name for root, name in self.folders}

    def describe(self) -> str:
        return ", ".join(name for _, name in self.folders)

    def resolve(self, spec: str) -> str:
        """The spec to open for what a visitor typed, or AffvizError saying what this server allows."""
        from affviz.models.registry import list_models

        spec = spec.strip()
        names = set(list_models())
        if spec in names:
            return spec
        name, checkpoint = ModelSpec.split(spec)   # pure: nothing is looked at before _path checks the folder
        if checkpoint is not None and name in names:
            return f"{name}={self._path(checkpoint, 'checkpoint')}"
        if checkpoint is not None and _CODE_SPEC.match(name):
            self._code()
            return f"{name}={self._path(checkpoint, 'checkpoint')}"
        if _CODE_SPEC.match(spec):
            self._code()
            return spec
        return self._path(spec, "prediction folder")

    def _code(self) -> None:
        if not self.code:
            raise AffvizError("loading Python code (module:factory) from the page is off on this server",
                              fix="choose a registered model; the operator can allow code with "
                                  "`affviz serve --allow-model-code`")

    def _path(self, text: str, what: str) -> str:
        if not self.folders:
            raise AffvizError(f"loading a {what} typed in the page is off on this server",
                              fix="choose a registered model; the operator can allow folders with "
                                  "`affviz serve --allow-add-model DIR`")
        text = text.strip()
        if not text or "\x00" in text:
            raise AffvizError(f"give the {what}'s path inside {self.describe()}")
        p = Path(text)
        candidates = [p] if p.is_absolute() else [root / p for root, _ in self.folders]
        missing = None
        for c in candidates:
            real = Path(os.path.realpath(c))
            for root, name in self.folders:
                if real == root or root in real.parents:
                    if real.exists():
                        return str(real)
                    missing = missing or f"{name}/{real.relative_to(root)}"
        if missing is not None:
            raise AffvizError(f"{missing} was not found", fix=f"give a {what} inside {self.describe()}")
        raise AffvizError(f"that {what} is not inside a folder this server allows models from "
                          f"({self.describe()})", fix=f"give a path inside {self.describe()}")


class App:
    def __init__(self, dataset: Dataset, models: list[str], *, read_only: bool = False,
                 page_models: PageModels | None = None, model_options: Mapping[str, object] | None = None,
                 actionability: tuple[str, ...] = ()):
        self.dataset = dataset
        self.actionability = tuple(actionability)   # the Actions panes each tab opens with (starting_panes)
        self.model_options = dict(model_options or {})   # what every model slot's open_model gets
        self.read_only = read_only
        self.page_models = page_models or PageModels()
        self.server: viser.ViserServer | None = None   # set by start_server (for who-is-connected look-ups)
        self.token: str | None = None
        self.up = dataset.up   # the format says (the native manifest's "up"; the official datasets are y-up)
        self.front = dataset.front   # which way the objects face (partnet: +x); "": usual
        self.view_turn = dataset.view_turn   # the default view's turn about up (partnet)
        self.models: dict[str, ModelSlot] = {}   # loaded (or failed to load), by their unique label
        self._loading: list[ModelSlot] = []      # the command line's models still loading (the page opens meanwhile)
        self._models_lock = threading.Lock()
        self.affordances = self._affordances_with_tasks()
        self.tables = DatasetTables(self)
        self._task_index: dict[str, set[str]] | None = None
        self._tasks_by_pair: dict[tuple[str, str], list[Task]] | None = None
        self._adding: set[str] = set()
        self.tabs: dict[int, Tab] = {}  # the open tabs (start_server fills it): a save refreshes the others
        self._page_reports: dict[str, Callable[[str], None]] = {}   # tab secret -> what reads its page's address
        self._from_command_line = [ModelSlot(spec, options=self.model_options) for spec in models]
        self._loading.extend(self._from_command_line)
        for slot in self._from_command_line:
            slot.start(self._model_loaded)

    def loading_models(self) -> list[ModelSlot]:
        """The command line's models still loading, in their order."""
        with self._models_lock:
            return list(self._loading)

    def wait_for_models(self, timeout: float | None = None) -> bool:
        """Wait until every command-line model has loaded (or failed); False if ``timeout`` passed first."""
        deadline = None if timeout is None else time.monotonic() + timeout
        for slot in self.loading_models():   # (settled: the app keeps it, not just loaded)
            if not slot.settled.wait(None if deadline is None else max(0.0, deadline - time.monotonic())):
                return False
        return True

    def _model_loaded(self, slot: ModelSlot) -> None:
        """Runs on the model's loading thread: keep it (a failed one too: its panes say why) and tell every tab."""
        if slot.error is not None:
            print(f"affviz: warning: model {slot.name!r} is not available: {slot.error}", file=sys.stderr)
        with self._models_lock:
            self._keep(slot)
            self._loading.remove(slot)
        self._tell_tabs_models_changed()

    def _tell_tabs_models_changed(self) -> None:
        for tab in list(self.tabs.values()):
            tab.models_changed()

    def expect_page_report(self, on_report: Callable[[str], None]) -> str:
        """A secret for one tab's page to report its address with (see :mod:`affviz.app.urlstate`); ``on_report``
        gets the page's query string, once, on viser's event loop."""
        tab = access.make_token()
        self._page_reports[tab] = on_report
        return tab

    def forget_page_report(self, tab: str) -> None:
        self._page_reports.pop(tab, None)

    def page_report(self, tab: str, query: str) -> None:
        on_report = self._page_reports.pop(tab, None)   # once: a replayed report is ignored
        if on_report is not None:
            on_report(query)

    def _keep(self, slot: ModelSlot) -> None:
        """Add a model under its label, made unique (a second "pointrefer" becomes "pointrefer#2")."""
        from affviz.models.registry import unique_label

        slot.name = unique_label(slot.name, self.models)
        self.models[slot.name] = slot
        # Panes follow the command line's order, whichever model finished loading first; added ones come after.
        rank = {id(s): i for i, s in enumerate(self._from_command_line)}
        self.models = dict(sorted(self.models.items(), key=lambda kv: rank.get(id(kv[1]), len(rank))))

    def _affordances_with_tasks(self) -> list[str]:
        present = {t.affordance for t in self.dataset.tasks()}
        return [a for a in self.dataset.affordances if a in present] or list(self.dataset.affordances)

    def _samples_by_affordance(self) -> dict[str, set[str]]:
        if self._task_index is None:
            index: dict[str, set[str]] = {}
            for t in self.dataset.tasks():
                index.setdefault(t.affordance, set()).add(t.sample_id)
            self._task_index = index
        return self._task_index

    def labels_changed(self) -> None:
        """A save changed which samples are labelled for what: the task index is rebuilt when next asked."""
        self._task_index = None
        self._tasks_by_pair = None

    def broadcast_saved(self, sample_id: str, affordance: str | None, what: str, *, source: object = None) -> None:
        """Any thread: a channel of ``sample_id`` was written — by the tab ``source``, by another process, or (with
        ``affordance`` None) by a program that rewrote the sample's files. The task index is rebuilt, and every tab
        but ``source`` is told (its editor queues the redraw on its own executor); ``what`` says how, for a
        message."""
        self.labels_changed()
        self.tables.labels_changed(sample_id, affordance)   # the dataset metrics of that channel are scored again
        for tab in list(self.tabs.values()):
            editor = getattr(tab, "editor", None)
            if tab is source or editor is None:
                continue
            try:
                editor.on_saved_elsewhere(sample_id, affordance, what)
            except Exception as exc:  # noqa: BLE001 — one broken tab must not stop the others
                print(f"affviz: could not tell a tab of a save: {exc}", file=sys.stderr)

    def affordance_added(self, name: str) -> bool:
        """An affordance was added to the dataset (by a tab's editor): it joins the vocabulary and every tab's
        Affordance list follows. False when it was known already."""
        known = name in self.affordances
        if not known:
            self.affordances.append(name)
        for tab in list(self.tabs.values()):
            if tab.executor.on_thread:   # the tab that added it: at once, before its editor says so
                tab.refresh_affordances()
            elif not tab.executor.stopping:   # every other tab on its own thread (its failure is its message)
                tab.executor.submit(tab.refresh_affordances)
        return not known

    def labelled_for(self, affordance: str) -> bool:
        """Whether any sample is labelled for ``affordance`` (so "Only samples labelled for it" lists some)."""
        return bool(self._samples_by_affordance().get(affordance))

    def task_for(self, sample_id: str, affordance: str, *, question: str | None = None,
                 image: InteractionImage | None = None) -> Task | None:
        """The dataset task the tab is showing: same sample and affordance, and the same question or image when one
        matches (saved predictions and PIADv2 knowledge are per task); else the pair's first task."""
        if self._tasks_by_pair is None:
            index: dict[tuple[str, str], list[Task]] = {}
            for t in self.dataset.tasks():
                index.setdefault((t.sample_id, t.affordance), []).append(t)
            self._tasks_by_pair = index
        tasks = self._tasks_by_pair.get((sample_id, affordance), [])
        path = str(image.path) if image is not None else None
        for t in tasks:
            if (question and t.question == question) or (path and t.image is not None and str(t.image.path) == path):
                return t
        return tasks[0] if tasks else None

    def public(self, text: object) -> str:
        """A message for the page: the dataset's and the allowed folders' paths by name, no other server path."""
        known = {str(Path(os.path.realpath(self.dataset.root))): self.dataset.root.name,
                 str(self.dataset.root): self.dataset.root.name, **self.page_models.known()}
        return scrub_paths(text, known)

    def peer_of(self, client_id: int) -> str:
        """The address a tab connected from (for the journal's author)."""
        return access.peer_of(self.server, client_id) if self.server is not None else "unknown address"

    def add_model(self, spec: str, *, on_done) -> None:
        """Load one more model for every tab, in the background, if the operator allows it (:class:`PageModels`);
        ``on_done(slot_or_None, error_or_None)``. Errors for the page go through :meth:`public`."""
        spec = spec.strip()
        if not spec:
            raise AffvizError("give a model name, NAME=CHECKPOINT, module:factory or a prediction folder")
        spec = self.page_models.resolve(spec)
        if spec in self._adding or any(s.spec == spec for s in [*self.models.values(), *self.loading_models()]):
            raise AffvizError("that model is already loaded or loading")
        self._adding.add(spec)

        def loaded(slot: ModelSlot) -> None:
            """Runs on the model's loading thread."""
            try:
                if slot.error is not None:
                    print(f"affviz: a tab could not add model {spec!r}: {slot.error}", file=sys.stderr)
                    on_done(None, AffvizError(self.public(slot.error)))
                    return
                with self._models_lock:
                    self._keep(slot)
                self._tell_tabs_models_changed()
                on_done(slot, None)
            finally:
                self._adding.discard(spec)

        ModelSlot(spec, options=self.model_options).start(loaded)

    def follow_journal(self, *, every: float = 1.0) -> None:
        """Show saves made by other processes sharing the dataset (another ``affviz serve``, a script) and changes
        another program made to the files of the samples on screen: a daemon thread checks those files (their size
        and time, ``Dataset.refresh``, which journals what changed) and polls the journal (one indexed query a
        second), and tells the tabs showing a changed channel, as a save in this process does. Their saves then
        conflict with edits begun before, instead of overwriting them."""
        def run() -> None:
            seen = self.dataset.journal_version()
            while True:
                time.sleep(every)
                try:
                    samples = [getattr(s, "sample", None) for s in list(self.tabs.values())]
                    shown = {sample.id for sample in samples if sample is not None}
                    rewritten = self.dataset.refresh(sorted(shown)) if shown else []
                    now = self.dataset.journal_version()
                    if now == seen:
                        # Files changed where no journal records it (nothing was ever edited here): redraw.
                        for sid in rewritten:
                            self.broadcast_saved(sid, None, "the files were changed on disk by another program")
                        continue
                    edits = self.dataset.edits_since(seen, others_only=True)
                    seen = now
                    changed = {(e.sample_id, e.affordance): e for e in edits}
                    for (sid, aff), e in changed.items():
                        n = self.dataset.channel_version(sid, aff)
                        what = (f"the files were changed on disk by another program: version {n} (journal version "
                                f"{e.id})" if e.tool == OUTSIDE else
                                f"{e.author or 'someone'} saved version {n} (journal version {e.id}) from another "
                                "process")
                        self.broadcast_saved(sid, aff, what)
                except Exception as exc:  # noqa: BLE001 — the server keeps serving
                    print(f"affviz: warning: cannot follow the edit journal: {exc}", file=sys.stderr)

        threading.Thread(target=run, name="affviz-journal", daemon=True).start()

    def filter_ids(self, *, split: str, cls: str, affordance: str | None) -> list[str]:
        ds = self.dataset
        ids = ds.ids
        if split != "(all)":
            ids = [i for i in ids if ds.split_of(i) == split]
        if cls != "(all)":
            ids = [i for i in ids if ds.class_of(i) == cls]
        if affordance:
            keep = self._samples_by_affordance().get(affordance, set())
            ids = [i for i in ids if i in keep]
        return ids

    def images_for(self, sample: Sample, affordance: str) -> list[InteractionImage]:
        """The class's interaction images: those of this affordance on other instances first (the PIAD setting)."""
        imgs = list(sample.images)
        other = lambda im: im.meta.get("instance") not in (None, sample.id)  # noqa: E731
        return sorted(imgs, key=lambda im: (im.affordance != affordance, not other(im)))


def start_server(app: App, *, host: str = "127.0.0.1", port: int = 8080,
                 token: str | None = None) -> tuple[viser.ViserServer, dict[int, Tab]]:
    """A running viser server for ``app``: one ``Tab`` per connected tab (the dict, by client id, is live).

    Every request passes :mod:`affviz.app.access` first (Origin / Host checks; the token). ``token``: the secret
    the page and websocket must carry; None makes one when ``host`` is not loopback (``app.token`` has it).
    """
    if token is None and not access.is_loopback(host):
        token = access.make_token()
    app.token = token
    guard = access.AccessGuard(host, token)
    guard.on_page_report = app.page_report   # each tab's page tells its address (the websocket does not carry it)
    server = access.start_guarded(guard, host=host, port=port, label="affviz", verbose=False)
    app.server = server
    server.gui.configure_theme(show_share_button=False, control_width="large")
    server.scene.configure_environment_map(None)
    server.scene.set_up_direction(app.up)
    if not access.is_loopback(host):
        print(f"affviz: serving on {host}: only visitors with the token in their address can use it",
              file=sys.stderr)
    tabs: dict[int, Tab] = app.tabs

    @server.on_client_connect
    def _(client: viser.ClientHandle) -> None:
        """Runs on viser's callback threads: a new browser tab."""
        tab = tabs[client.client_id] = Tab(app, client)
        tab.models_changed()   # a model that finished loading while the tab was built, before it was listed

    @server.on_client_disconnect
    def _(client: viser.ClientHandle) -> None:
        s = tabs.pop(client.client_id, None)
        if s is not None:
            s.close()

    app.follow_journal()
    threading.Thread(target=_warm_up, args=(app,), name="affviz-warm-up", daemon=True).start()

    return server, tabs


def _warm_up(app: App) -> None:
    """After the URL is out: what the first tab would otherwise wait for — viser's icons
    (:func:`affviz.app.viser_patches.svg_from_icon`), the samples labelled per affordance (every task once), the edit
    panel's imports (scipy: about 2 s on a busy machine)."""
    try:
        viser_patches.svg_from_icon("chevron-left")
        app.labelled_for(app.affordances[0] if app.affordances else "")
        import affviz.app.edit_panel  # noqa: F401
    except Exception as exc:  # noqa: BLE001 — the first tab then does it, and says what fails
        print(f"affviz: warning: warming up: {exc}", file=sys.stderr)


def serve(path: Path | None, *, host: str = "127.0.0.1", port: int = 8080, read_only: bool = False,
          models: list[str] | None = None, token: str | None = None, allow_add_model=(),
          allow_model_code: bool = False, model_options: Mapping[str, object] | None = None,
          write_delay: float | None = None) -> int:
    """``affviz serve``. ``token``: the access token (default ``$AFFVIZ_TOKEN``; made up when bound beyond
    loopback); ``allow_add_model``: folders the page may load checkpoints and prediction folders from;
    ``allow_model_code``: the page may load ``module:factory`` specs; ``write_delay``: seconds a save's file
    rewrite may wait to be coalesced with the next saves (default ``WRITE_BACK_DELAY_S``; the journal has the
    edit at once). The deferred rewrites are done on Ctrl+C, SIGTERM and exit."""
    token = token if token is not None else access.token_from_env()
    if token is not None and len(token) < 8:
        raise AffvizError("the access token is too short (fewer than 8 characters)",
                          fix="leave --token out to get a random one, or give a longer one")
    for folder in allow_add_model:
        if not Path(folder).is_dir():
            raise AffvizError("--allow-add-model needs an existing folder", file=folder)
    if write_delay is not None and not write_delay >= 0:
        raise AffvizError(f"--write-delay must be a number of seconds >= 0 (got {write_delay})",
                          fix=f"leave it out for {WRITE_BACK_DELAY_S:g} s, or give 0 to write at once")
    if path is None and not DEMO_DATASET.exists():
        raise AffvizError("the bundled demo dataset is missing", file=DEMO_DATASET,
                          fix="run `affviz build-demo` or give a dataset folder: affviz serve PATH")
    ds = open_dataset(path or DEMO_DATASET)
    if not read_only:
        ds.coalesce_writes(WRITE_BACK_DELAY_S if write_delay is None else write_delay)
    panes = starting_panes(ds, models)
    app = App(ds, list(panes.models), read_only=read_only, actionability=panes.actionability,
              page_models=PageModels(allow_add_model, code=allow_model_code), model_options=model_options)
    server, _ = start_server(app, host=host, port=port, token=token)
    port = server.get_port()
    wildcard = host in ("0.0.0.0", "::", "")
    shown = "localhost" if access.is_loopback(host) else (socket.gethostname() if wildcard else host)
    shown = f"[{shown}]" if ":" in shown else shown
    query = f"/?token={app.token}" if app.token else ""
    url = f"http://{shown}:{port}{query}"
    print(f"affviz: serving {ds.root} ({ds.format}, {len(ds)} samples) at {url}  (Ctrl+C to stop)", flush=True)
    if app.token and wildcard:
        print(f"affviz: from this machine: http://localhost:{port}{query}", flush=True)
    stop = threading.Event()
    try:   # SIGTERM (a service manager, `kill`) stops like Ctrl+C: the deferred rewrites are done first
        signal.signal(signal.SIGTERM, lambda signum, frame: stop.set())
    except ValueError:   # not the main thread (a test runs serve in a thread): only Ctrl+C / exit then
        pass
    try:
        while not stop.wait(1.0):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
        ds.close()   # writes the deferred rewrites (a failure is reported: the edits stay in the journal)
        print("affviz: stopped", flush=True)
    return 0
