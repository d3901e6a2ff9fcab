"""Dataset-wide metric tables, computed: scores per model and task (a slice at a time, cached per task), the groups
a table row or a histogram range stands for, the sort of a tab's list by the metric of the affordance on screen, and
the histogram image. Each tab draws them (:class:`~affviz.app.metrics_panel.MetricsPanel`)."""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image, ImageDraw

from affviz.core.errors import AffvizError
from affviz.core.metrics import format_metric, sample_metrics
from affviz.evaluation import query_of
from affviz.metrics_cache import MetricsCache

if TYPE_CHECKING:
    from affviz.app.server import App
    from affviz.core.sample import Task

ALL = "(all)"
METRIC_NAMES = {"auc": "AUC", "aiou": "aIoU", "sim": "SIM", "mae": "MAE"}
WORST_FIRST = {"auc": False, "aiou": False, "sim": False, "mae": True}  # True: larger is worse
DATASET_ORDER = "dataset order"
RANGES = ((0.0, 0.2), (0.2, 0.4), (0.4, 0.6), (0.6, 0.8), (0.8, 1.0))   # the histogram's clickable AUC ranges

Pair = tuple[str, str]   # (sample id, affordance)
DERIVED_SIZE = 64   # figures kept computed from the rows (pair scores, groups, ranges): (model, metric, split) keys


def histogram(values: list[float], *, width: int = 300, height: int = 120, bins: int = 20,
              title: str = "") -> np.ndarray:
    """A bar chart of per-sample values in [0, 1] as an RGB image, each bar's count written above it, with the
    clickable ranges (:data:`RANGES`) marked under the axis."""
    v = np.asarray([x for x in values if np.isfinite(x)])
    counts, _ = np.histogram(v, bins=bins, range=(0, 1))
    im = Image.new("RGB", (width, height), (255, 255, 255))
    d = ImageDraw.Draw(im)
    top = max(int(counts.max()) if counts.size else 1, 1)
    x0, x1, base = 10, width - 10, height - 18
    bw = (x1 - x0) / bins
    for i, c in enumerate(counts):
        h = (base - 30) * c / top
        d.rectangle([x0 + i * bw, base - h, x0 + (i + 1) * bw - 2, base], fill=(214, 60, 60))
        if c:
            d.text((x0 + i * bw + 1, base - h - 11), str(int(c)), fill=(0, 0, 0))
    d.line([x0, base, x1, base], fill=(0, 0, 0))
    for lo, _ in RANGES[1:]:
        x = x0 + lo * (x1 - x0)
        d.line([x, base, x, base + 4], fill=(0, 0, 0))
    for lo, _ in RANGES:
        d.text((x0 + lo * (x1 - x0) + 2, base + 4), f"{lo:.1f}", fill=(0, 0, 0))
    d.text((x1 - 8, base + 4), "1", fill=(0, 0, 0))
    d.text((x0, 2), f"{title}  n = {len(v)}".strip(), fill=(0, 0, 0))
    return np.asarray(im)


@dataclass(frozen=True)
class Group:
    """What a table row or a histogram range stands for: (sample, affordance) pairs of the evaluated split."""
    label: str
    pairs: tuple[Pair, ...]


def _finite_mean(values: list[float]) -> float:
    """The mean of the finite values; NaN when there is none (as ``np.nanmean``, without its per-call cost)."""
    finite = [v for v in values if math.isfinite(v)]
    return sum(finite) / len(finite) if finite else float("nan")


def _pct(v: float) -> str:
    return format_metric("auc", v, short=True)   # AUC and aIoU alike: x 100, one decimal


class Scoring:
    """Scoring some models on a split, a slice at a time (:meth:`step`), so that the tab running it (on its
    executor) answers its other jobs in between; ``done``, ``total`` and ``eta_s`` are its progress. Each slice's
    rows are written to the on-disk cache at its end (an interrupted scoring resumes from them); ``reused`` counts
    the tasks whose stored row was still valid."""

    def __init__(self, tables: DatasetTables, models: list[str], split: str, todo: list[tuple[str, Task]],
                 reused: int = 0):
        self.models, self.split = models, split
        self._tables, self._todo = tables, todo
        self.done, self.total, self.reused = 0, len(todo), reused
        self._t0 = time.perf_counter()

    @property
    def finished(self) -> bool:
        return self.done >= self.total

    @property
    def eta_s(self) -> float:
        return (time.perf_counter() - self._t0) / max(self.done, 1) * (self.total - self.done)

    def step(self, budget_s: float = 0.25) -> None:
        """Score tasks until ``budget_s`` seconds have passed (at least one) or none is left."""
        until = time.perf_counter() + budget_s
        try:
            while not self.finished:
                name, task = self._todo[self.done]
                self._tables._score_once(name, task)
                self.done += 1
                if time.perf_counter() >= until:
                    return
        finally:
            self._tables.store_pending()


class DatasetTables:
    """Metric rows per model and dataset task (shared by every tab), computed once per task and kept on disk
    (:mod:`affviz.metrics_cache`, keyed by model, its checkpoint's fingerprint, the seeds, split and task; a row
    stays valid while its channel's label version does). It returns data (rows, scores, groups, histogram images);
    the tabs draw them (:class:`~affviz.app.metrics_panel.MetricsPanel`).

    Speed over 20k tasks: what the lists and tables ask for on every switch or filter change (the per-pair scores
    of a (model, metric), the groups, the ranges) is computed once per version of the rows and kept until a row
    changes (``_version``)."""

    SEEDS = (0,)   # the page predicts with the models' default seed

    def __init__(self, app: App, cache: MetricsCache | None = None):
        self.app = app
        # (a --read-only server writes nothing in the dataset's folder: its metrics go to the user's cache)
        self.cache = cache if cache is not None else MetricsCache.for_dataset(app.dataset.root,
                                                                              in_dataset=not app.read_only)
        self._rows: dict[str, dict[str, dict]] = {}        # model -> task id -> row
        self._row_versions: dict[str, dict[str, int]] = {}   # model -> task id -> label version it was scored at
        self._loaded: dict[str, str] = {}                 # model -> the fingerprint its stored rows were read for
        self._pending: dict[str, list[tuple[int, dict]]] = {}   # model -> rows not yet written to the cache
        self._model_locks: dict[str, threading.Lock] = {}
        self._lock = threading.RLock()
        self._version = 0                                 # bumped on any change of the rows
        self._derived: dict[tuple, tuple[int, object]] = {}   # what is computed from the rows, by its key
        self.scored = 0                                   # tasks scored by a model in this process (tests count)

    # --- what was computed ---------------------------------------------------------------------------------
    def models(self) -> list[str]:
        return [m for m, rows in self._rows.items() if rows]

    def put_rows(self, model: str, rows: dict[str, dict]) -> None:
        """Rows scored elsewhere (task id -> row, as :meth:`_score` makes them) join ``model``'s."""
        with self._lock:
            self._rows.setdefault(model, {}).update(rows)
            self._version += 1

    def rows(self, model: str, split: str) -> list[dict]:
        rows = list(self._rows.get(model, {}).values())
        return rows if split == ALL else [r for r in rows if r["split"] == split]

    def labels_changed(self, sample_id: str, affordance: str | None) -> None:
        """A channel was saved (``affordance`` None: any of the sample's): its tasks' rows are dropped here; the
        stored ones are stale by their label version."""
        with self._lock:
            for model, rows in self._rows.items():
                gone = [k for k, r in rows.items() if r["sample_id"] == sample_id
                        and (affordance is None or r["affordance"] == affordance)]
                for k in gone:
                    del rows[k]
                    self._row_versions.get(model, {}).pop(k, None)
                if gone:
                    self._version += 1

    def _memo(self, key: tuple, make):
        """``make()`` computed once per version of the rows."""
        with self._lock:
            version = self._version
            kept = self._derived.get(key)
        if kept is not None and kept[0] == version:
            return kept[1]
        value = make()
        with self._lock:
            if len(self._derived) > DERIVED_SIZE:
                self._derived = {k: v for k, v in self._derived.items() if v[0] == self._version}
            self._derived[key] = (version, value)
        return value

    def pair_scores(self, model: str, metric: str) -> dict[Pair, float]:
        """The per-sample figure of each (sample, affordance): the mean over its tasks (several questions or
        images), NaN where no task has a positive point."""
        def make() -> dict[Pair, float]:
            values: dict[Pair, list[float]] = {}
            for r in list(self._rows.get(model, {}).values()):
                values.setdefault((r["sample_id"], r["affordance"]), []).append(float(r[metric]))
            return {k: _finite_mean(v) for k, v in values.items()}
        return self._memo(("pairs", model, metric), make)

    # --- sorting -------------------------------------------------------------------------------------------
    def sort_options(self) -> tuple[str, ...]:
        return (DATASET_ORDER, *(f"{m} · {label} worst first" for m in self.models()
                                 for label in METRIC_NAMES.values()))

    def parse_sort(self, option: str) -> tuple[str, str] | None:
        """(model, metric) of a "worst first" option, or None for the dataset order."""
        if option == DATASET_ORDER:
            return None
        for m in self.models():
            for key, label in METRIC_NAMES.items():
                if option == f"{m} · {label} worst first":
                    return m, key
        return None

    def sorted_pairs(self, pairs: list[Pair], option: str) -> list[Pair]:
        """``pairs`` worst first by the option's metric of each pair's own affordance (stable: ties keep the list's
        order); pairs without a score (not evaluated, or no positive point) last."""
        parsed = self.parse_sort(option)
        if parsed is None:
            return list(pairs)
        model, metric = parsed
        score = self.pair_scores(model, metric)
        sign = -1.0 if WORST_FIRST[metric] else 1.0
        nan = float("nan")

        def key(pair: Pair):
            v = score.get(pair, nan)
            return (0, sign * v) if v == v else (1, 0.0)   # (v == v: not NaN)
        return sorted(pairs, key=key)

    def score_text(self, option: str, pair: Pair) -> str:
        """'height AUC 59.3 on grasp' for the facts of a sorted list ('' for the dataset order)."""
        parsed = self.parse_sort(option)
        if parsed is None:
            return ""
        model, metric = parsed
        v = self.pair_scores(model, metric).get(pair)
        label = METRIC_NAMES[metric]
        if v is None:
            return f"{model} {label}: not evaluated (compute the metrics on this sample's split)"
        shown = format_metric(metric, v, short=True)
        return f"{model} {label} {shown} on {pair[1]}"

    # --- groups (what the tables' rows and the histograms' ranges stand for) --------------------------------
    def groups(self, models: list[str], split: str) -> list[Group]:
        """Overall, per class, per affordance, per class x affordance, each labelled with every model's AUC and
        sorted worst first (by the first model) within its kind."""
        return self._memo(("groups", tuple(models), split), lambda: self._groups(models, split))

    def _groups(self, models: list[str], split: str) -> list[Group]:
        rows = [r for m in models for r in self.rows(m, split)]
        if not rows:
            return []
        auc = {m: self.pair_scores(m, "auc") for m in models}
        order = self._order
        # Each (sample, affordance) once, in the dataset's order, with its class: the groups are made of pairs.
        pair_class: dict[Pair, str] = {}
        task_order = self._task_order()   # rows read back from the disk cache come in any order
        for r in sorted(rows, key=lambda r: (order(r["sample_id"]), task_order.get(r["task"], 0))):
            pair_class.setdefault((r["sample_id"], r["affordance"]), r["object_class"])
        kinds = (lambda p, c: "overall", lambda p, c: f"class {c}", lambda p, c: f"aff {p[1]}",
                 lambda p, c: f"{c} × {p[1]}")
        nan = float("nan")
        out = []
        for name_of in kinds:
            members: dict[str, list[Pair]] = {}
            for p, c in pair_class.items():
                members.setdefault(name_of(p, c), []).append(p)
            made = []
            for name, pairs in members.items():
                figs = [_finite_mean([auc[m].get(p, nan) for p in pairs]) for m in models]
                label = f"{name} · {len(pairs)} · AUC " + " / ".join(_pct(f) for f in figs)
                made.append((figs[0] if math.isfinite(figs[0]) else math.inf, Group(label, tuple(pairs))))
            out += [g for _, g in sorted(made, key=lambda t: t[0])]
        return out

    def range_groups(self, model: str, split: str) -> list[Group]:
        """The histogram's ranges for one model: the pairs whose AUC falls in each (the last range includes 1)."""
        return self._memo(("ranges", model, split), lambda: self._range_groups(model, split))

    def _range_groups(self, model: str, split: str) -> list[Group]:
        pairs = {(r["sample_id"], r["affordance"]) for r in self.rows(model, split)}
        auc = self.pair_scores(model, "auc")
        inside: list[list[Pair]] = [[] for _ in RANGES]
        for p in sorted(pairs, key=lambda p: self._order(p[0])):   # one pass: each pair into its range
            v = auc.get(p, float("nan"))
            if not math.isfinite(v):
                continue
            for k, (lo, hi) in enumerate(RANGES):
                if lo <= v and (v < hi or (k == len(RANGES) - 1 and v <= hi)):
                    inside[k].append(p)
                    break
        return [Group(f"{lo:.1f}–{hi:.1f}: {len(got)}", tuple(got)) for (lo, hi), got in zip(RANGES, inside)]

    def _task_order(self) -> dict[str, int]:
        index = getattr(self, "_tasks_index", None)
        if index is None:
            index = self._tasks_index = {t.id: i for i, t in enumerate(self.app.dataset.tasks())}
        return index

    def _order(self, sample_id: str) -> int:
        index = getattr(self, "_index", None)
        if index is None:
            index = self._index = {sid: i for i, sid in enumerate(self.app.dataset.ids)}
        return index.get(sample_id, len(index))

    # --- computing -----------------------------------------------------------------------------------------
    def scoring(self, models: list[str], split: str) -> Scoring:
        """The work of scoring ``models`` on ``split``'s tasks without a valid row (none here, none stored on disk
        for the model's checkpoint, or one scored before its channel was edited); the caller runs its steps."""
        ds = self.app.dataset
        tasks = ds.tasks(None if split == ALL else split)
        versions: dict[Pair, int] = {}

        def version(task) -> int:
            pair = (task.sample_id, task.affordance)
            if pair not in versions:
                try:
                    versions[pair] = ds.label_version(*pair)
                except AffvizError:
                    versions[pair] = 0
            return versions[pair]

        todo, reused = [], 0
        for m in models:
            self._read_stored(m)
            rows, at = self._rows.get(m, {}), self._row_versions.get(m, {})
            for t in tasks:
                if t.id in rows and at.get(t.id, 0) == version(t):
                    reused += 1
                else:
                    todo.append((m, t))
        return Scoring(self, list(models), split, todo, reused)

    def _read_stored(self, model: str) -> None:
        """The model's rows stored on disk join its rows here (once per fingerprint); stale ones are scored again
        by :meth:`scoring`'s version check."""
        slot = self.app.models.get(model)
        if slot is None:
            return
        fp = slot.fingerprint()
        if self._loaded.get(model) == fp:
            return
        stored = self.cache.load(model, fp, self.SEEDS)
        with self._lock:
            if self._loaded.get(model) not in (None, fp):   # another checkpoint under the same name
                self._rows.pop(model, None)
                self._row_versions.pop(model, None)
            self._loaded[model] = fp
            rows = self._rows.setdefault(model, {})
            at = self._row_versions.setdefault(model, {})
            for task_id, (version, row) in stored.items():
                if task_id not in rows:
                    rows[task_id], at[task_id] = row, version
            self._version += 1

    def store_pending(self) -> None:
        """Write the rows scored since the last call to the on-disk cache (one transaction per model)."""
        with self._lock:
            pending, self._pending = self._pending, {}
        for model, rows in pending.items():
            fp = self._loaded.get(model)
            if fp is not None:
                self.cache.store(model, fp, self.SEEDS, rows)

    def _score_once(self, name: str, task) -> None:
        """Score one task for one model unless done already at its label version (two tabs may be scoring the same
        model)."""
        with self._lock:
            lock = self._model_locks.setdefault(name, threading.Lock())
        with lock:
            try:
                version = self.app.dataset.label_version(task.sample_id, task.affordance)
            except AffvizError:
                version = 0
            rows = self._rows.setdefault(name, {})
            at = self._row_versions.setdefault(name, {})
            if task.id in rows and at.get(task.id, 0) == version:
                return
            row = self._score(self.app.models[name], task)
            self.scored += 1
            with self._lock:
                if row is None:
                    rows.pop(task.id, None)
                    return
                rows[task.id], at[task.id] = row, version
                self._version += 1
                self._pending.setdefault(name, []).append((version, row))

    def _score(self, slot, task) -> dict | None:
        ds = self.app.dataset
        try:
            sample = ds.sample(task.sample_id)
            gt = sample.labels.get(task.affordance)
            if gt is None:
                return None
            if slot.grounds_pictures != sample.is_image:   # a 3D model on an image, or the reverse: not scored
                return None
            if slot.progressive:   # minutes per task (the highlighter): affviz eval scores it, not the page
                return None
            if slot.grounds_pictures:
                if not task.question:
                    return None
                pred = slot.predict_picture(sample, task.question)
            else:
                pred = slot.predict(sample.points, **query_of(task, slot.inputs, sample.object_class))
        except AffvizError:
            return None
        return {"task": task.id, "sample_id": task.sample_id, "object_class": sample.object_class,
                "affordance": task.affordance, "split": task.split or sample.split, **sample_metrics(pred, gt)}

