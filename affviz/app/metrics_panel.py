"""The Metrics folder's dataset metrics of one tab: the split, the Compute button, progress with a count and an ETA,
the tables, a histogram per model, and the controls that turn a table row or a histogram range into the tab's sample
list.

:class:`MetricsPanel` draws what :class:`~affviz.app.tables.DatasetTables` computes (shared by every tab); it knows
its tab only through :class:`MetricsHost` (read-only properties and callbacks, as
:class:`~affviz.app.edit_host.EditHost` is for the edit panel).

Threads: the button and the pickers run on viser's callback threads; the scoring, its progress and the results run
on the tab's executor, a slice per job.
"""
from __future__ import annotations

import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

import numpy as np
import viser

from affviz.app.tables import ALL, Group, Pair, Scoring, histogram
from affviz.app.text import md_escape
from affviz.core.metrics import METRICS, aggregate, format_metric

if TYPE_CHECKING:
    from affviz.app.executor import TabExecutor
    from affviz.app.server import App
    from affviz.formats import Dataset

__all__ = ["MetricsHost", "MetricsPanel"]

NO_PICK = "(pick a row of the tables)"


class MetricsHost(Protocol):
    """What the dataset metrics may read and call on their tab."""

    @property
    def client(self) -> viser.ClientHandle:
        """The tab's browser: the widgets are added there."""

    @property
    def app(self) -> App:
        """The server's shared state: ``app.tables`` computes and keeps the metrics."""

    @property
    def dataset(self) -> Dataset: ...

    @property
    def executor(self) -> TabExecutor:
        """The tab's one thread: the scoring runs there, a slice per job."""

    def guarded(self, fn: Callable) -> Callable:
        """``fn`` as a widget callback: only the visitor's events reach it, an error becomes a message."""

    def active_models(self) -> list[str]:
        """The ticked models (Ask → Models answering): the ones scored."""

    def show_group(self, what: str, pairs: tuple[Pair, ...]) -> None:
        """Make these (sample, affordance) pairs the sample list (``what`` names them)."""

    def sort_options_changed(self, options: tuple[str, ...]) -> None:
        """The metrics were computed: Browse → Sort by offers these."""


class MetricsPanel:
    """One tab's dataset metrics (in its Metrics folder): the split to evaluate on (test by default), the button,
    progress with a count and an ETA, the tables, a histogram per model, and the controls that turn a table row or a
    histogram range into the tab's sample list (viser's markdown cannot be clicked)."""

    def __init__(self, host: MetricsHost):
        self.host = host
        gui = host.client.gui
        splits = tuple(host.dataset.splits)
        default = "test" if "test" in splits else (splits[0] if len(splits) == 1 else ALL)
        self.split = gui.add_dropdown("Evaluate on", (*splits, ALL), initial_value=default,
                                      hint="the split the dataset metrics are computed on")
        self.button = gui.add_button("Compute dataset metrics", icon=viser.Icon.TABLE)
        self.progress_bar = gui.add_progress_bar(0.0, visible=False)
        self.progress_md = gui.add_markdown("", visible=False)
        self.pick = gui.add_dropdown("Show the samples of", (NO_PICK,), visible=False,
                                     hint="a row of the tables below: its samples become the list, worst first")
        self.hist_folder = gui.add_folder("Histograms (per-sample AUC)", visible=False)
        self.table_md = gui.add_markdown("")
        self._hists: list = []
        self._groups: dict[str, Group] = {}
        self._lock = threading.Lock()
        g = host.guarded
        self.button.on_click(g(lambda _: self.start()))
        self.pick.on_update(g(lambda _: self._picked()))

    def start(self) -> None:
        """Runs on viser's callback threads (the button): the scoring runs on the tab's executor, a slice per job,
        so the tab's answers and clicks are not held up behind the whole split."""
        work = self.host.app.tables.scoring(self.host.active_models(), self.split.value)
        self.host.executor.submit(self._started, work)

    def _started(self, work: Scoring) -> None:
        """Runs on the tab's executor."""
        self.progress_started(work.total)
        self._step(work)

    def _step(self, work: Scoring) -> None:
        """Runs on the tab's executor: one slice, its progress, then the next slice behind the jobs queued since."""
        try:
            work.step()
        except BaseException:
            self.progress_done()
            raise
        if not work.finished:
            self.progress(work.done, work.total, work.eta_s)
            if not self.host.executor.stopping:   # (the tab was closed: nobody to show it to)
                self.host.executor.submit(self._step, work)
            return
        self.progress_done()
        self.show(work.models, work.split)

    # --- progress (on the tab's executor) ------------------------------------------------------------------
    def progress_started(self, total: int) -> None:
        self.progress_bar.value = 0.0
        self.progress_bar.visible = total > 0
        self.progress_md.content = f"Scoring {total} tasks …" if total else ""
        self.progress_md.visible = total > 0

    def progress(self, done: int, total: int, eta_s: float) -> None:
        self.progress_bar.value = 100.0 * done / max(total, 1)
        self.progress_md.content = f"Scored **{done} of {total}** tasks · about {eta_s:.0f} s left"

    def progress_done(self) -> None:
        self.progress_bar.visible = False
        self.progress_md.visible = False

    # --- results -------------------------------------------------------------------------------------------
    def show(self, models: list[str], split: str) -> None:
        """Runs on the tab's executor (the scoring finished): the tables, the row picker and the histograms."""
        tables = self.host.app.tables
        models = [m for m in models if tables.rows(m, split)]
        with self._lock:
            groups = tables.groups(models, split)
            self._groups = {g.label: g for g in groups}
            # Programmatic: the pick's callback ignores these (see Tab.guarded).
            self.pick.options = (NO_PICK, *self._groups)
            self.pick.value = NO_PICK
            self.pick.visible = bool(groups)
            for handle in self._hists:
                handle.remove()
            self._hists = []
            with self.hist_folder:
                for m in models:
                    self._add_histogram(m, split)
            self.hist_folder.visible = bool(models)
            # The tables last: when they appear, the row picker, the ranges and the sorts are all in place.
            self.host.sort_options_changed(tables.sort_options())
            self.table_md.content = self._tables_md(models, split) or "No model answered any task of this split."

    def _add_histogram(self, model: str, split: str) -> None:
        tables = self.host.app.tables
        auc = tables.pair_scores(model, "auc")   # one value per (sample, affordance), as the ranges count them
        values = [auc[p] for p in {(r["sample_id"], r["affordance"]) for r in tables.rows(model, split)}]
        image = self.host.client.gui.add_image(histogram(values, title=f"{model} · {split}"), label=model)
        ranges = tables.range_groups(model, split)
        buttons = self.host.client.gui.add_button_group(f"{model}: show AUC", [g.label for g in ranges],
                                                        hint="the samples whose AUC is in this range")
        by_label = {g.label: g for g in ranges}
        buttons.on_click(self.host.guarded(
            lambda ev: self.host.show_group(f"{model} AUC {ev.target.value.split(':')[0]} ({split})",
                                            by_label[ev.target.value].pairs)))
        self._hists += [image, buttons]

    def _picked(self) -> None:
        """Runs on viser's callback threads (Show the samples of)."""
        group = self._groups.get(self.pick.value)
        if group is not None:
            self.host.show_group(f"{group.label.split(' · ')[0]} ({self.split.value})", group.pairs)

    def _tables_md(self, models: list[str], split: str) -> str:
        tables = self.host.app.tables
        lines = []
        for name in models:
            rows = tables.rows(name, split)
            t = aggregate(rows)
            lines += [f"**{md_escape(name)}** on **{md_escape(split)}** ({len(rows)} tasks)", "",
                      "| group | AUC | aIoU | SIM | MAE | n |", "|---|---|---|---|---|---|"]
            groups = [("overall", t["overall"])] + [(f"class {k}", v) for k, v in t["object_class"].items()] + \
                     [(f"aff {k}", v) for k, v in t["affordance"].items()]
            for g, v in groups:
                lines.append(f"| {md_escape(g)} | " + " | ".join(format_metric(k, v[k], short=True) for k in METRICS)
                             + f" | {v['n']} |")
            lines += ["", *self._matrix_md(rows), ""]
        return "\n".join(lines)

    @staticmethod
    def _matrix_md(rows: list[dict]) -> list[str]:
        """AUC per class (rows) x affordance (columns), '·' where the class has no task of that affordance."""
        classes = sorted({r["object_class"] for r in rows})
        affs = sorted({r["affordance"] for r in rows})
        cells: dict[tuple[str, str], list[float]] = {}
        for r in rows:
            cells.setdefault((r["object_class"], r["affordance"]), []).append(r["auc"])
        out = ["AUC, class × affordance:", "", "| class | " + " | ".join(md_escape(a) for a in affs) + " |",
               "|---|" + "---|" * len(affs)]
        for c in classes:
            vals = []
            for a in affs:
                v = cells.get((c, a))
                mean = format_metric("auc", float(np.nanmean(v)), short=True) if v and np.isfinite(v).any() else "–"
                vals.append("·" if v is None else mean)
            out.append(f"| {md_escape(c)} | " + " | ".join(vals) + " |")
        return out
