"""Dataset-wide metric tables, computed in the background with a progress bar, cached, usable for sorting."""
from __future__ import annotations

import threading
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image, ImageDraw

from affviz.app.text import md_escape
from affviz.core.errors import AffvizError
from affviz.core.metrics import aggregate, sample_metrics
from affviz.evaluation import query_of

if TYPE_CHECKING:
    from affviz.app.server import App
    from affviz.app.session import Session

METRIC_NAMES = {"auc": "AUC", "aiou": "aIoU", "sim": "SIM", "mae": "MAE"}
WORST_FIRST = {"auc": False, "aiou": False, "sim": False, "mae": True}  # True: larger is worse


def histogram(values: list[float], *, width: int = 300, height: int = 110, bins: int = 20) -> np.ndarray:
    """A bar chart of per-sample values in [0, 1] as an RGB image."""
    v = np.asarray([x for x in values if np.isfinite(x)])
    counts, _ = np.histogram(v, bins=bins, range=(0, 1))
    im = Image.new("RGB", (width, height), (255, 255, 255))
    d = ImageDraw.Draw(im)
    top = max(int(counts.max()) if counts.size else 1, 1)
    bw = (width - 20) / bins
    for i, c in enumerate(counts):
        h = (height - 25) * c / top
        d.rectangle([10 + i * bw, height - 15 - h, 10 + (i + 1) * bw - 2, height - 15], fill=(214, 60, 60))
    d.line([10, height - 15, width - 10, height - 15], fill=(0, 0, 0))
    d.text((10, height - 13), "0", fill=(0, 0, 0))
    d.text((width - 18, height - 13), "1", fill=(0, 0, 0))
    d.text((width // 2 - 20, 2), f"n = {len(v)}", fill=(0, 0, 0))
    return np.asarray(im)


class DatasetTables:
    """Per (model, split) metric rows over the dataset's tasks; one computation at a time per key."""

    def __init__(self, app: "App"):
        self.app = app
        self._rows: dict[tuple[str, str], list[dict]] = {}
        self._lock = threading.Lock()
        self._running: set[tuple[str, str]] = set()

    def sort_options(self) -> tuple[str, ...]:
        opts = ["dataset order"]
        for model, split in self._rows:
            opts += [f"{model} · {METRIC_NAMES[m]} worst first ({split})" for m in METRIC_NAMES]
        return tuple(opts)

    def sorted_ids(self, ids: list[str], option: str) -> list[str]:
        for (model, split), rows in self._rows.items():
            for m, label in METRIC_NAMES.items():
                if option == f"{model} · {label} worst first ({split})":
                    per_sample: dict[str, list[float]] = {}
                    for r in rows:
                        per_sample.setdefault(r["sample_id"], []).append(r[m])
                    score = {sid: np.nanmean(v) if np.isfinite(v).any() else np.nan
                             for sid, v in per_sample.items()}
                    sign = -1.0 if WORST_FIRST[m] else 1.0
                    # Unscored samples go last.
                    return sorted(ids, key=lambda s: (not np.isfinite(score.get(s, np.nan)),
                                                      sign * score.get(s, 0.0) if np.isfinite(score.get(s, np.nan))
                                                      else 0.0))
        return ids

    def start(self, session: "Session") -> None:
        split = session.split.value
        split = None if split == "(all)" else split
        models = session.active_models()
        threading.Thread(target=self._compute, args=(session, models, split), daemon=True).start()

    def _compute(self, session: "Session", models: list[str], split: str | None) -> None:
        ds = self.app.dataset
        tasks = ds.tasks(split)
        key_split = split or "all"
        session.progress.visible = True
        session.progress.value = 0.0
        total = max(len(tasks) * max(len(models), 1), 1)
        done = 0
        try:
            for name in models:
                key = (name, key_split)
                with self._lock:
                    if key in self._running:
                        continue
                    self._running.add(key)
                try:
                    if key not in self._rows:
                        slot = self.app.models[name]
                        rows = []
                        for task in tasks:
                            done += 1
                            if done % 5 == 0:
                                session.progress.value = 100.0 * done / total
                            try:
                                sample = ds.sample(task.sample_id)
                                gt = sample.labels.get(task.affordance)
                                if gt is None:
                                    continue
                                pred = slot.predict(sample.points, **query_of(task, slot.inputs))
                            except AffvizError:
                                continue
                            rows.append({"sample_id": task.sample_id, "object_class": sample.object_class,
                                         "affordance": task.affordance, **sample_metrics(pred, gt)})
                        self._rows[key] = rows
                    else:
                        done += len(tasks)
                finally:
                    with self._lock:
                        self._running.discard(key)
        finally:
            session.progress.visible = False
        self.show(session, models, key_split)

    def show(self, session: "Session", models: list[str], split: str) -> None:
        lines = []
        hist_values: list[float] = []
        for name in models:
            rows = self._rows.get((name, split))
            if not rows:
                continue
            t = aggregate(rows)
            f = lambda v, s, d: "–" if np.isnan(v) else f"{v * s:.{d}f}"  # noqa: E731
            lines += [f"**{md_escape(name)}** on {md_escape(split)} ({len(rows)} tasks)", "",
                      "| group | AUC | aIoU | SIM | MAE | n |", "|---|---|---|---|---|---|"]
            groups = [("overall", t["overall"])] + [(f"class {k}", v) for k, v in t["object_class"].items()] + \
                     [(f"aff {k}", v) for k, v in t["affordance"].items()]
            for g, v in groups:
                lines.append(f"| {md_escape(g)} | {f(v['auc'], 100, 1)} | {f(v['aiou'], 100, 1)} | "
                             f"{f(v['sim'], 1, 3)} | {f(v['mae'], 1, 3)} | {v['n']} |")
            lines.append("")
            if not hist_values:
                hist_values = [r["auc"] for r in rows]
        session.table_md.content = "\n".join(lines) or "No model answered any task of this split."
        if hist_values:
            session.hist.image = histogram(hist_values)
            session.hist.visible = True
        session.sort.options = self.sort_options()
