"""Evaluate instruction-following affordance grounding on 2D images (IAG-Net 2D: UMD VL, IIT-AFF VL).

``evaluate_2d(dataset, predict)`` runs ``predict(sample, task) -> (H*W,)`` probabilities over a split's tasks (one
per instruction) and builds the paper's tables: mIoU and F^w_beta per affordance with their mean (Tables 3-4, the
"Average" row), the same per object class, and the overall figures of its Table 6 (overall / mean / frequency
accuracy, mIoU, F^w_beta). The recipe is ``affviz.core.metrics`` (:func:`~affviz.core.metrics.segmentation_scores`,
:func:`~affviz.core.metrics.weighted_f_measure`) and docs/formats.md §6:

- mIoU of a group (an affordance, an object class, the split) pools the pixels of all its tasks — the two-class
  (background, affordance) confusion matrix of ``pred >= threshold`` against ``gt >= 0.5`` summed over the tasks —
  then averages the two IoUs; each row keeps its counts so any grouping can be recomputed.
- F^w_beta of a group is the mean over its tasks (``nanmean``: a task whose ground truth is empty is skipped, as the
  affordance evaluations skip such images).
- The mean row is the plain mean over the groups (NaN groups left out), as the paper's "Average" row is the mean of
  its per-affordance rows (Table 3, IAG-Net: mIoU 82.61 = the mean of its seven rows).
"""
from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from affviz.core.errors import AffvizError
from affviz.core.metrics import (MASK_THRESHOLD, SEGMENTATION, WFB_BETA2, pixel_counts, segmentation_scores,
                                 weighted_f_measure)
from affviz.core.sample import Sample, Task
from affviz.formats.dataset import Dataset
from affviz.models.base import check_scores

Predict = Callable[[Sample, Task], np.ndarray]
COUNTS = ("tp", "fp", "fn", "tn")
FIGURES = (*SEGMENTATION, "fwb")
#: (printed name, figure) of the per-group tables — the paper's two columns — and of the overall table (Table 6).
GROUP_COLUMNS = (("mIoU", "miou"), ("F^w_b", "fwb"))
OVERALL_COLUMNS = (("mIoU", "miou"), ("F^w_b", "fwb"), ("IoU", "iou"), ("Overall Acc", "overall_acc"),
                   ("Mean Acc", "mean_acc"), ("Freq Acc", "freq_acc"))
#: table key in ``Evaluation2D.tables`` -> the row key it groups by; ``format_2d_tables(by=...)`` names.
GROUPS_2D = {"affordance": "affordance", "class": "object_class"}


@dataclass
class Evaluation2D:
    """Per-task rows of one model on a split's 2D tasks, the tables built from them, and the tasks it could not
    score. Figures are fractions (tables print them x 100, as the paper)."""

    model: str
    split: str | None
    rows: list[dict]
    tables: dict
    skipped: list[dict] = field(default_factory=list)
    threshold: float = MASK_THRESHOLD
    beta2: float = WFB_BETA2
    fw_on: str = "probability"          # what F^w_beta was computed on: "probability" or "mask"
    seconds: float = 0.0

    def as_dict(self) -> dict:
        """Plain JSON (``json.dumps(..., allow_nan=False)`` works): NaN figures become None."""
        return _plain({"task": "2d", "model": self.model, "split": self.split, "threshold": self.threshold,
                       "beta2": self.beta2, "fw_on": self.fw_on, "seconds": self.seconds, "tables": self.tables,
                       "rows": self.rows, "skipped": self.skipped})


def _plain(x):
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def summarize_2d(rows: Iterable[dict]) -> dict:
    """One group's figures: the segmentation scores of its pooled pixel counts, F^w_beta averaged over its tasks
    (nanmean), the pooled counts, ``n`` (tasks) and ``n_scored`` (tasks with a foreground pixel: in F^w_beta)."""
    rows = list(rows)
    counts = [sum(int(r[c]) for r in rows) for c in COUNTS]
    fw = np.array([r["fwb"] for r in rows], dtype=np.float64)
    scored = np.isfinite(fw)
    return {**segmentation_scores(counts), "fwb": float(fw[scored].mean()) if scored.any() else math.nan,
            **dict(zip(COUNTS, counts)), "n": len(rows), "n_scored": int(scored.sum())}


def mean_of_groups(groups: dict[str, dict]) -> dict:
    """The mean row of a per-group table: each figure's plain mean over the groups where it is defined."""
    out: dict = {}
    for key in FIGURES:
        v = [g[key] for g in groups.values() if math.isfinite(g[key])]
        out[key] = float(np.mean(v)) if v else math.nan
    out["n"] = sum(g["n"] for g in groups.values())
    out["groups"] = len(groups)
    return out


def tables_2d(rows: Sequence[dict]) -> dict:
    """``{"overall": ..., "affordance": {aff: ...}, "affordance_mean": ..., "object_class": {...},
    "object_class_mean": ...}`` from per-task rows (each with the counts, ``fwb`` and the grouping keys)."""
    tables: dict = {"overall": summarize_2d(rows)}
    for key in GROUPS_2D.values():
        groups: dict[str, list[dict]] = {}
        for r in rows:
            groups.setdefault(str(r[key]), []).append(r)
        tables[key] = {g: summarize_2d(rs) for g, rs in sorted(groups.items())}
        tables[f"{key}_mean"] = mean_of_groups(tables[key])
    return tables


def task_row(task: Task, sample: Sample, pred: np.ndarray, gt: np.ndarray, *, threshold: float = MASK_THRESHOLD,
             beta2: float = WFB_BETA2, fw_on_mask: bool = False) -> dict:
    """One task's row: ids, instruction, the pixel counts, its own mIoU / IoU and F^w_beta."""
    if sample.grid is None:
        raise ValueError(f"{task.sample_id} is not an image")
    counts = pixel_counts(pred, gt, threshold=threshold)
    scores = segmentation_scores(counts)
    fg_map = (pred >= threshold).astype(np.float64) if fw_on_mask else pred
    fw = weighted_f_measure(fg_map, gt, beta2, shape=(sample.grid.height, sample.grid.width))
    return {"task": task.id, "sample_id": task.sample_id, "object_class": sample.object_class,
            "affordance": task.affordance, "instruction": task.question, **dict(zip(COUNTS, counts)),
            "miou": scores["miou"], "iou": scores["iou"], "fwb": fw}


def evaluate_2d(dataset: Dataset, predict: Predict, *, split: str | None = "test", model: str = "model",
                threshold: float = MASK_THRESHOLD, beta2: float = WFB_BETA2, fw_on_mask: bool = False,
                progress: bool = False) -> Evaluation2D:
    """Score ``predict(sample, task) -> (H*W,)`` probabilities in [0, 1] on every task of ``split`` (None: all).

    ``threshold``: the predicted mask is ``pred >= threshold``; ``beta2``: F^w_beta's β² (1, the affordance
    evaluations'; 0.3 the salient-object one); ``fw_on_mask``: F^w_beta on that binary mask, as the affordance
    evaluations' MATLAB feeds WFb, instead of on the probability map. A task whose sample is not an image, has no
    labels for the affordance, or whose prediction raises an AffvizError or is not H*W scores in [0, 1] is listed
    in ``skipped`` with the reason.
    """
    t0 = time.perf_counter()
    tasks: Iterable[Task] = dataset.tasks(split)
    if progress:
        from tqdm import tqdm

        tasks = tqdm(tasks, desc=f"{model} on {split or 'all'}", unit="task", file=sys.stderr)
    rows, skipped = [], []
    for task in tasks:
        try:
            sample = dataset.sample(task.sample_id)
            if sample.grid is None:
                raise AffvizError("is a 3D sample, not an image", entry=task.sample_id,
                                  fix="evaluate 3D datasets with the 3D tables (affviz.evaluation)")
            gt = sample.labels.get(task.affordance)
            if gt is None:
                raise AffvizError(f"the sample has no {task.affordance!r} labels", entry=task.sample_id)
            out = predict(sample, task)
            if np.shape(out) == (sample.grid.height, sample.grid.width):   # the mask as an image: its pixels in order
                out = np.asarray(out).reshape(-1)
            pred = check_scores(out, sample.grid.num_pixels, who=f"{model} returned", entry=task.id)
        except AffvizError as exc:
            skipped.append({"task": task.id, "reason": str(exc)})
            continue
        rows.append(task_row(task, sample, pred, gt, threshold=threshold, beta2=beta2, fw_on_mask=fw_on_mask))
    return Evaluation2D(model, split, rows, tables_2d(rows) if rows else {}, skipped, threshold, beta2,
                        "mask" if fw_on_mask else "probability", time.perf_counter() - t0)


# ------------------------------------------------------------------------------------------------- tables
def _cell(value: float) -> str:
    return "nan" if not math.isfinite(value) else f"{value * 100:.2f}"


def _render(header: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    return ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
            for r in [header, *rows]]


def format_2d_tables(evs: Evaluation2D | Sequence[Evaluation2D], *,
                     by: Sequence[str] = ("affordance", "class")) -> str:
    """The paper's layout, figures x 100 with 2 decimals: the overall table (Table 6's figures, one row per model),
    then per affordance and per object class (Tables 3-4: mIoU and F^w_beta, several models side by side) each
    ending in its mean row ("Average")."""
    evs = [evs] if isinstance(evs, Evaluation2D) else list(evs)
    if not evs:
        raise AffvizError("no evaluation to print")
    e0 = evs[0]
    said = {e.model: "the probability map" if e.fw_on == "probability" else f"the mask p >= {e.threshold:g}"
            for e in evs}
    fw_on = next(iter(said.values())) if len(set(said.values())) == 1 else \
        "; ".join(f"{m}: {s}" for m, s in said.items())
    out = [(f"split {e0.split or 'all'} · mIoU: background and affordance IoU of p >= {e0.threshold:g}, pixels "
            f"pooled per group · F^w_beta: beta^2 = {e0.beta2:g}, on {fw_on}, mean over tasks · x 100")]
    empty = dict.fromkeys(FIGURES, math.nan) | {"n": 0}
    head = ["model", *(name for name, _ in OVERALL_COLUMNS), "n"]
    out += _render(head, [[e.model, *(_cell(e.tables["overall"][k]) if e.rows else "nan" for _, k in OVERALL_COLUMNS),
                           str(len(e.rows))] for e in evs])
    for name in by:
        key = GROUPS_2D[name]
        groups = sorted({g for e in evs if e.rows for g in e.tables[key]})
        one = len(evs) == 1
        header = [name] + ([c for c, _ in GROUP_COLUMNS] + ["n"] if one else
                           [f"{e.model} {c}" for e in evs for c, _ in GROUP_COLUMNS])
        rows = []
        for g in [*groups, None]:
            cells = []
            for e in evs:
                t = (e.tables[key].get(g, empty) if g is not None else e.tables[f"{key}_mean"]) if e.rows else empty
                cells += [_cell(t[k]) for _, k in GROUP_COLUMNS] + ([str(t["n"])] if one else [])
            rows.append([g if g is not None else "Average", *cells])
        out += ["", f"per {name}:", *_render(header, rows)]
    for e in evs:
        if e.skipped:
            out += ["", (f"{e.model}: skipped {len(e.skipped)} tasks, e.g. {e.skipped[0]['task']}: "
                         f"{e.skipped[0]['reason']}")]
    return "\n".join(out)


def table_records_2d(evs: Sequence[Evaluation2D], *, by: Sequence[str] = ("affordance", "class")) -> list[dict]:
    """The printed tables as records (model, split, table, group, the figures x 100, n) for
    ``affviz.evaluation.write_csv``; a group's mean row has group "Average"."""
    recs = []
    for e in evs:
        if not e.rows:
            continue
        parts: list[tuple[str, dict]] = [("overall", {"overall": e.tables["overall"]})]
        parts += [(name, {**e.tables[GROUPS_2D[name]], "Average": e.tables[f"{GROUPS_2D[name]}_mean"]})
                  for name in by]
        for table, groups in parts:
            for g, t in groups.items():
                recs.append({"model": e.model, "split": e.split or "all", "table": table, "group": g,
                             **{name: t[k] * 100 for name, k in OVERALL_COLUMNS}, "n": t["n"]})
    return recs
