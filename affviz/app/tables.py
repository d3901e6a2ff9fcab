"""Dataset-wide metric tables, computed: scores per model and task (a slice at a time, cached per task), the groups
a table row or a histogram range stands for, the sort of a tab's list by the metric of the affordance on screen, and
the histogram image. Each tab draws them (:class:`~affviz.app.metrics_panel.MetricsPanel`)."""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image, ImageDraw

from affviz.core.errors import AffvizError
from affviz.core.metrics import format_metric, sample_metrics
from affviz.evaluation import query_of

if TYPE_CHECKING:
    from affviz.app.server import App
    from affviz.core.sample import Task

ALL = "(all)"
METRIC_NAMES = {"auc": "AUC", "aiou": "aIoU", "sim": "SIM", "mae": "MAE"}
WORST_FIRST = {"auc": False, "aiou": False, "sim": False, "mae": True}  # True: larger is worse
DATASET_ORDER = "dataset order"
RANGES = ((0.0, 0.2), (0.2, 0.4), (0.4, 0.6), (0.6, 0.8), (0.8, 1.0))   # the histogram's clickable AUC ranges

Pair = tuple[str, str]   # (sample id, affordance)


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


def _pct(v: float) -> str:
    return format_metric("auc", v, short=True)   # AUC and aIoU alike: x 100, one decimal


class Scoring:
    """Scoring some models on a split, a slice at a time (:meth:`step`), so that the tab running it (on its
    executor) answers its other jobs in between; ``done``, ``total`` and ``eta_s`` are its progress."""

    def __init__(self, tables: DatasetTables, models: list[str], split: str, todo: list[tuple[str, Task]]):
        self.models, self.split = models, split
        self._tables, self._todo = tables, todo
        self.done, self.total = 0, len(todo)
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
        while not self.finished:
            name, task = self._todo[self.done]
            self._tables._score_once(name, task)
            self.done += 1
            if time.perf_counter() >= until:
                return


class DatasetTables:
    """Metric rows per model and dataset task (shared by every tab), computed once per task. It returns data
    (rows, scores, groups, histogram images); the tabs draw them (:class:`~affviz.app.metrics_panel.MetricsPanel`)."""

    def __init__(self, app: App):
        self.app = app
        self._rows: dict[str, dict[str, dict]] = {}        # model -> task id -> row
        self._model_locks: dict[str, threading.Lock] = {}
        self._lock = threading.Lock()

    # --- what was computed ---------------------------------------------------------------------------------
    def models(self) -> list[str]:
        return [m for m, rows in self._rows.items() if rows]

    def rows(self, model: str, split: str) -> list[dict]:
        rows = list(self._rows.get(model, {}).values())
        return rows if split == ALL else [r for r in rows if r["split"] == split]

    def pair_scores(self, model: str, metric: str) -> dict[Pair, float]:
        """The per-sample figure of each (sample, affordance): the mean over its tasks (several questions or
        images), NaN where no task has a positive point."""
        values: dict[Pair, list[float]] = {}
        for r in list(self._rows.get(model, {}).values()):
            values.setdefault((r["sample_id"], r["affordance"]), []).append(r[metric])
        return {k: (float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")) for k, v in values.items()}

    # --- sorting -------------------------------------------------------------------------------------------
    def sort_options(self) -> tuple[str, ...]:
        return (DATASET_ORDER, *(f"{m} · {label} worst first" for m in self.models()
                                 for label in METRIC_NAMES.values()))

    def parse_sort(self, option: str) -> tuple[str, str] | None:
        """(model, metric) of a "worst first" option, or None for the dataset order."""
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

        def key(pair: Pair):
            v = score.get(pair, float("nan"))
            return (0, sign * v) if np.isfinite(v) else (1, 0.0)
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
        rows = [r for m in models for r in self.rows(m, split)]
        if not rows:
            return []
        auc = {m: self.pair_scores(m, "auc") for m in models}
        kinds = (("overall", lambda r: "overall"), ("class", lambda r: f"class {r['object_class']}"),
                 ("aff", lambda r: f"aff {r['affordance']}"),
                 ("cell", lambda r: f"{r['object_class']} × {r['affordance']}"))
        out = []
        for _kind, name_of in kinds:
            members: dict[str, dict[Pair, None]] = {}
            for r in sorted(rows, key=lambda r: self._order(r["sample_id"])):
                members.setdefault(name_of(r), {})[(r["sample_id"], r["affordance"])] = None
            made = []
            for name, pairs in members.items():
                figs = [float(np.nanmean([auc[m].get(p, np.nan) for p in pairs]))
                        if np.isfinite([auc[m].get(p, np.nan) for p in pairs]).any() else float("nan")
                        for m in models]
                label = f"{name} · {len(pairs)} · AUC " + " / ".join(_pct(f) for f in figs)
                made.append((figs[0] if np.isfinite(figs[0]) else np.inf, Group(label, tuple(pairs))))
            out += [g for _, g in sorted(made, key=lambda t: t[0])]
        return out

    def range_groups(self, model: str, split: str) -> list[Group]:
        """The histogram's ranges for one model: the pairs whose AUC falls in each (the last range includes 1)."""
        pairs = {(r["sample_id"], r["affordance"]) for r in self.rows(model, split)}
        auc = self.pair_scores(model, "auc")
        ordered = sorted(pairs, key=lambda p: self._order(p[0]))
        out = []
        for k, (lo, hi) in enumerate(RANGES):
            last = k == len(RANGES) - 1
            inside = tuple(p for p in ordered if np.isfinite(auc.get(p, np.nan))
                           and lo <= auc[p] and (auc[p] < hi or (last and auc[p] <= hi)))
            out.append(Group(f"{lo:.1f}–{hi:.1f}: {len(inside)}", inside))
        return out

    def _order(self, sample_id: str) -> int:
        index = getattr(self, "_index", None)
        if index is None:
            index = self._index = {sid: i for i, sid in enumerate(self.app.dataset.ids)}
        return index.get(sample_id, len(index))

    # --- computing -----------------------------------------------------------------------------------------
    def scoring(self, models: list[str], split: str) -> Scoring:
        """The work of scoring ``models`` on ``split``'s tasks not scored yet; the caller runs its steps."""
        tasks = self.app.dataset.tasks(None if split == ALL else split)
        todo = [(m, t) for m in models for t in tasks if t.id not in self._rows.get(m, {})]
        return Scoring(self, list(models), split, todo)

    def _score_once(self, name: str, task) -> None:
        """Score one task for one model unless done already (two tabs may be scoring the same model)."""
        with self._lock:
            lock = self._model_locks.setdefault(name, threading.Lock())
        with lock:
            rows = self._rows.setdefault(name, {})
            if task.id not in rows:
                row = self._score(self.app.models[name], task)
                if row is not None:
                    rows[task.id] = row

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

