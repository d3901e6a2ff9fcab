"""The field's metrics, exactly as docs/formats.md §6 gives them (numpy only).

Per sample (prediction p (N,) in [0, 1], soft ground truth g (N,)):
SIM on the soft GT, MAE on the soft GT, and — on t = g >= 0.5, skipped (NaN) when t has no positive point —
ROC-AUC (ties count half, as sklearn's ``roc_auc_score``) and aIoU (mean IoU over 20 thresholds in [0, 1]).
Figures are fractions; papers print AUC and aIoU x 100.
"""
from __future__ import annotations

import math
import warnings

from collections.abc import Iterable, Mapping, Sequence

import numpy as np

POSITIVE = 0.5
AIOU_THRESHOLDS = np.linspace(0, 1, 20)
METRICS = ("auc", "aiou", "sim", "mae")
# Averaged with nanmean over samples (skipped samples are NaN); the others with a plain mean.
NAN_SKIPPED = ("auc", "aiou")
#: How the field prints a metric: its name, the scale (AUC and aIoU x 100, as the papers) and decimals.
PRINTED = {"auc": ("AUC", 100, 2), "aiou": ("aIoU", 100, 2), "sim": ("SIM", 1, 3), "mae": ("MAE", 1, 3)}


def format_metric(metric: str, value: float | None, *, short: bool = False, missing: str = "–") -> str:
    """One figure as tables print it: AUC and aIoU x 100 with 2 decimals, SIM and MAE as fractions with 3.

    ``short``: one decimal fewer for the x 100 figures (the viewer's narrow labels); ``missing``: what a None or
    NaN (a task without a positive point) prints as."""
    _, scale, digits = PRINTED[metric]
    if value is None or not math.isfinite(value):
        return missing
    if short and scale != 1:
        digits -= 1
    return f"{value * scale:.{digits}f}"


def _as_pair(pred, gt) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(pred, dtype=np.float64).reshape(-1)
    g = np.asarray(gt, dtype=np.float64).reshape(-1)
    if p.shape != g.shape:
        raise ValueError(f"prediction has {p.size} values, ground truth {g.size}")
    return p, g


def roc_auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Binary ROC-AUC with ties counted half (the Mann–Whitney U statistic); NaN without both classes."""
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    pos = np.asarray(positive, dtype=bool).reshape(-1)
    n_pos = int(pos.sum())
    n_neg = pos.size - n_pos
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    # Average ranks (1-based) handle ties exactly.
    order = np.argsort(s, kind="mergesort")
    sorted_s = s[order]
    ranks = np.empty(s.size, dtype=np.float64)
    starts = np.flatnonzero(np.r_[True, sorted_s[1:] != sorted_s[:-1]])
    ends = np.r_[starts[1:], s.size]
    avg = (starts + ends + 1) / 2.0
    ranks[order] = np.repeat(avg, ends - starts)
    u = ranks[pos].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))


def average_precision(scores: np.ndarray, positive: np.ndarray) -> float:
    """Average precision, Σ (R_n − R_{n−1}) P_n over distinct thresholds (sklearn's, no interpolation)."""
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    pos = np.asarray(positive, dtype=bool).reshape(-1)
    n_pos = int(pos.sum())
    if n_pos == 0:
        return float("nan")
    order = np.argsort(-s, kind="mergesort")
    s, pos = s[order], pos[order]
    last = np.r_[np.flatnonzero(s[1:] != s[:-1]), s.size - 1]  # last index of each distinct score
    tp = np.cumsum(pos)[last]
    fp = (last + 1) - tp
    precision = tp / (tp + fp)
    recall = tp / n_pos
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def aiou(pred: np.ndarray, positive: np.ndarray, thresholds: np.ndarray = AIOU_THRESHOLDS) -> float:
    """Mean over thresholds of IoU((pred >= thr), positive); NaN without a positive point."""
    p = np.asarray(pred, dtype=np.float64).reshape(-1)
    t = np.asarray(positive, dtype=bool).reshape(-1)
    if not t.any():
        return float("nan")
    masks = p[None, :] >= np.asarray(thresholds)[:, None]
    inter = (masks & t).sum(axis=1)
    union = (masks | t).sum(axis=1)
    return float(np.mean(inter / union))


def sim(pred, gt) -> float:
    p, g = _as_pair(pred, gt)
    return float(np.sum(np.minimum(p / (p.sum() + 1e-12), g / (g.sum() + 1e-12))))


def mae(pred, gt) -> float:
    p, g = _as_pair(pred, gt)
    return float(np.mean(np.abs(p - g)))


def sample_metrics(pred, gt) -> dict[str, float]:
    """AUC, aIoU, SIM and MAE of one prediction against one soft ground truth (fractions; NaN where skipped)."""
    p, g = _as_pair(pred, gt)
    t = g >= POSITIVE
    return {"auc": roc_auc(p, t), "aiou": aiou(p, t), "sim": sim(p, g), "mae": mae(p, g)}


def _mean(values: Sequence[float], metric: str) -> float:
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        return float("nan")
    if metric in NAN_SKIPPED:
        return float(np.nanmean(a)) if np.isfinite(a).any() else float("nan")
    return float(np.mean(a))


def summarize(rows: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Dataset figures of per-sample metric rows: nanmean for AUC and aIoU, plain mean for SIM and MAE.

    Also gives ``n`` (rows) and ``n_scored`` (rows with a positive point, i.e. counted in AUC/aIoU)."""
    rows = list(rows)
    out = {m: _mean([r[m] for r in rows], m) for m in METRICS}
    out["n"] = len(rows)
    out["n_scored"] = int(sum(1 for r in rows if np.isfinite(r["auc"])))
    return out


def aggregate(rows: Iterable[Mapping], *, by: Sequence[str] = ("object_class", "affordance")) -> dict:
    """The field's tables from per-sample rows (each with the metric keys and the grouping keys).

    Returns ``{"overall": summary, "<key>": {group: summary, ...}, ...}`` — e.g. per object class and per affordance,
    each group averaged over its samples the same way as the overall figure.
    """
    rows = list(rows)
    tables: dict = {"overall": summarize(rows)}
    for key in by:
        groups: dict[str, list] = {}
        for r in rows:
            groups.setdefault(str(r[key]), []).append(r)
        tables[key] = {g: summarize(rs) for g, rs in sorted(groups.items())}
    return tables


def affordancenet_metrics(pred: np.ndarray, gt: np.ndarray, affordances: Sequence[str]) -> dict:
    """3D AffordanceNet's per-affordance evaluation (its utils/eval.py).

    ``pred``, ``gt``: (S, N, A) scores and soft labels for S shapes, N points, A affordances. Per shape and
    affordance: AP, AUC and aIoU on gt >= 0.5 (NaN without a positive point), nanmean over shapes per affordance;
    MSE per affordance = Σ (gt − pred)² / (S·N). Returns per-affordance columns and mAP, mAUC, maIoU (plain means over
    affordances, as the reference prints them) and MSE (summed over affordances).
    """
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    if p.shape != g.shape or p.ndim != 3 or p.shape[2] != len(affordances):
        raise ValueError(f"pred {p.shape} and gt {g.shape} must both be (shapes, points, {len(affordances)})")
    t = g >= POSITIVE
    S, N, A = p.shape
    ap, auc, iou = (np.full((S, A), np.nan) for _ in range(3))
    for i in range(S):
        for j in range(A):
            if t[i, :, j].any():
                ap[i, j] = average_precision(p[i, :, j], t[i, :, j])
                auc[i, j] = roc_auc(p[i, :, j], t[i, :, j])
                iou[i, j] = aiou(p[i, :, j], t[i, :, j])
    with warnings.catch_warnings():  # all-NaN columns give NaN, as in the reference, without a warning
        warnings.simplefilter("ignore", RuntimeWarning)
        per = {"ap": np.nanmean(ap, axis=0), "auc": np.nanmean(auc, axis=0), "aiou": np.nanmean(iou, axis=0)}
    mse = ((g - p) ** 2).sum(axis=(0, 1)) / (S * N)
    table = {a: {"ap": float(per["ap"][j]), "auc": float(per["auc"][j]), "aiou": float(per["aiou"][j]),
                 "mse": float(mse[j])} for j, a in enumerate(affordances)}
    return {"per_affordance": table, "mAP": float(np.mean(per["ap"])), "mAUC": float(np.mean(per["auc"])),
            "maIoU": float(np.mean(per["aiou"])), "MSE": float(mse.sum())}


def metrics_caption(m: dict | None) -> str:
    """A pane's metrics in its caption (every model pane's, grounding or actionability)."""
    if not m:
        return ""
    f = lambda k: format_metric(k, m[k], short=True)  # noqa: E731
    # Two short lines: a pane label must stay narrower than the pane pitch.
    return f"AUC {f('auc')} · aIoU {f('aiou')}\nSIM {f('sim')} · MAE {f('mae')}"
