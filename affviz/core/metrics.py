"""The field's metrics, exactly as docs/formats.md §6 gives them (numpy; scipy.ndimage for F^w_beta only).

Per sample (prediction p (N,) in [0, 1], soft ground truth g (N,)):
SIM on the soft GT, MAE on the soft GT, and — on t = g >= 0.5, skipped (NaN) when t has no positive point —
ROC-AUC (ties count half, as sklearn's ``roc_auc_score``) and aIoU (mean IoU over 20 thresholds in [0, 1]).
Figures are fractions; papers print AUC and aIoU x 100.

2D images (IAG-Net 2D, UMD / IIT-AFF): :func:`pixel_counts`, :func:`segmentation_scores`, :func:`miou` and
:func:`weighted_f_measure` (the recipe and where each choice comes from: their docstrings and docs/formats.md §6).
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


# ------------------------------------------------------------------------------------------------- 2D images
# IAG-Net 2D (Qu et al. 2024, §4.2.2) scores a grounded mask by mIoU and the weighted F-measure F^w_beta of
# Margolin, Zelnik-Manor and Tal (CVPR 2014, "How to evaluate foreground maps?", the paper's [76]), per affordance
# (Tables 3-4) and overall (Table 6: overall / mean / frequency accuracy, mIoU, F^w_beta). Its code is not public
# (github.com/WenQu-NEU/Affordance-Grounding-Dataset holds a README only), so the recipe follows its text and the
# reference code of the affordance-segmentation work it compares with (see each function).

#: A predicted probability at or above this is the affordance (IAG-Net thresholds its probability map P; 0.5 is
#: the argmax of a two-class output, the DeepLabV3+ baseline it follows). Ground truth is binarised the same way.
MASK_THRESHOLD = 0.5
#: beta^2 of F^w_beta: 1, as the affordance-detection WFb.m hard-codes it (see :func:`weighted_f_measure`).
WFB_BETA2 = 1.0
WFB_SIGMA = 5.0     # Margolin's pixel dependency: fspecial('gaussian', 7, 5)
WFB_WINDOW = 7
SEGMENTATION = ("miou", "iou", "overall_acc", "mean_acc", "freq_acc")


def pixel_counts(pred, gt, *, threshold: float = MASK_THRESHOLD) -> tuple[int, int, int, int]:
    """(tp, fp, fn, tn) pixels of the mask ``pred >= threshold`` against ``gt >= 0.5``: the two-class confusion
    matrix that :func:`segmentation_scores` reads. Counts add up over tasks (the split's pixels)."""
    p, g = _as_pair(pred, gt)
    m, t = p >= threshold, g >= POSITIVE
    tp = int(np.count_nonzero(m & t))
    fp = int(np.count_nonzero(m & ~t))
    fn = int(np.count_nonzero(~m & t))
    return tp, fp, fn, int(m.size - tp - fp - fn)


def _ratio(num: float, den: float) -> float:
    return num / den if den > 0 else float("nan")


def segmentation_scores(counts: Sequence[int]) -> dict[str, float]:
    """The segmentation figures of a two-class (background, affordance) confusion matrix ``(tp, fp, fn, tn)``.

    - ``miou``: the mean over the two classes of IoU = TP / (TP + FP + FN), a class whose union is empty left out
      (nanmean). IAG-Net's mIoU: "the average ratio between the intersection area and the union areas across all
      pixels using both the ground-truth mask M and the predicted probability result P". Background counts as a
      class: its Table 6 reports mIoU next to overall / mean / frequency accuracy, the four figures of the FCN
      confusion-matrix evaluation its DeepLabV3+ baseline ships (``Evaluator``: ``Pixel_Accuracy``,
      ``Pixel_Accuracy_Class``, ``Mean_Intersection_over_Union``, ``Frequency_Weighted_Intersection_over_Union``),
      and its figures (overall 94.0, mean 85.0, frequency 89.0, mIoU 79.3) fit two classes with about 12 % of
      the pixels affordance. Its mIoU of 83.5 against F^w 33.7 for IIT-AFF grasp (Table 4) also points to a
      large background IoU in the mean. Where a table should show the affordance's IoU alone, ``iou`` has it.
    - ``iou``: the affordance class's IoU alone (what a grounding paper without background would call IoU).
    - ``overall_acc``: correct pixels / all pixels; ``mean_acc``: the mean over the classes present of each class's
      recall; ``freq_acc``: the frequency-weighted IoU (Σ_c freq_c · IoU_c, freq_c = the class's share of the
      ground truth) — the paper's "frequency accuracy".
    Fractions; NaN where undefined (no pixel at all).
    """
    tp, fp, fn, tn = (float(c) for c in counts)
    total = tp + fp + fn + tn
    iou_fg, iou_bg = _ratio(tp, tp + fp + fn), _ratio(tn, tn + fn + fp)
    acc_fg, acc_bg = _ratio(tp, tp + fn), _ratio(tn, tn + fp)
    freq_fg, freq_bg = _ratio(tp + fn, total), _ratio(tn + fp, total)

    def nanmean(*v: float) -> float:
        kept = [x for x in v if math.isfinite(x)]
        return sum(kept) / len(kept) if kept else float("nan")

    freq = sum(f * i for f, i in ((freq_fg, iou_fg), (freq_bg, iou_bg)) if f > 0) if total > 0 else float("nan")
    return {"miou": nanmean(iou_fg, iou_bg), "iou": iou_fg, "overall_acc": _ratio(tp + tn, total),
            "mean_acc": nanmean(acc_fg, acc_bg), "freq_acc": freq}


def miou(pred, gt, *, threshold: float = MASK_THRESHOLD) -> float:
    """mIoU of one predicted probability map against its ground truth: ``(pred >= threshold)`` against
    ``gt >= 0.5``, the mean of the background and affordance IoUs (:func:`segmentation_scores`). Tables pool the
    counts (:func:`pixel_counts`) of all tasks of a group before dividing, as the confusion matrix of the reference
    evaluation accumulates over the split; this is the one-image case."""
    return segmentation_scores(pixel_counts(pred, gt, threshold=threshold))["miou"]


def _wfb_kernel(size: int = WFB_WINDOW, sigma: float = WFB_SIGMA) -> np.ndarray:
    # MATLAB's fspecial('gaussian', size, sigma): exp(-(x² + y²) / 2σ²), tiny values cut, normalised to sum 1.
    r = np.arange(size) - (size - 1) / 2.0
    k = np.exp(-(r[:, None] ** 2 + r[None, :] ** 2) / (2.0 * sigma * sigma))
    k[k < np.finfo(np.float64).eps * k.max()] = 0
    return k / k.sum()


def weighted_f_measure(pred, gt, beta2: float = WFB_BETA2, *, shape: tuple[int, int] | None = None) -> float:
    """F^w_beta of Margolin, Zelnik-Manor and Tal (CVPR 2014) for a foreground map ``pred`` in [0, 1] (continuous
    or binary) against ``gt >= 0.5``; (H, W) arrays, or flat ones with ``shape=(H, W)``. NaN when the ground
    truth has no foreground pixel: the affordance evaluations skip those images (``if sum(gt_aff(:)) > 0``) and
    average with ``nanmean``.

    As their WFb.m: E = |pred − G|; pixel dependency — each background pixel takes the error of its nearest
    foreground pixel (Euclidean distance transform; between equidistant ones, whichever scipy's picks), the result
    is filtered with a 7 x 7 Gaussian of sigma 5 (correlation, zero padding: MATLAB's ``imfilter``), and a
    foreground pixel's error becomes the smaller of its own and the filtered one; pixel importance B = 1 on the
    foreground, B = 2 − exp(ln(0.5) · Δ / 5) on the background, Δ its distance to the foreground; Ew = E · B.
    TP^w = |G| − Σ_G Ew, FP^w = Σ_¬G Ew, R^w = 1 − mean_G Ew, P^w = TP^w / (eps + TP^w + FP^w),
    Q = (1 + β²) R^w P^w / (eps + R^w + β² P^w), eps = the float64 machine epsilon, as MATLAB's.

    β² = 1 (``WFB_BETA2``): the WFb.m that the affordance-detection evaluations run (the IIT-AFF / UMD ``evaluate_
    Fwb_non_rank.m`` of AffordanceNet's lineage, e.g. vimyc95/IIT-AFF-Datasets_metric and UW-Advanced-Robotics-Lab/
    pytorch-simple-affnet) hard-codes ``Q = (2)*(R*P)./(eps+R+P); %Beta=1``. IAG-Net uses F^w_beta "based on the
    parameters defined in [76]" for affordance segmentation as "most studies" do, and names no β; salient-object
    code passes 0.3 (e.g. garyzhao/SaliencyBaseline ``WFb(smapImg, gtImg, 0.3)``), which ``beta2=0.3`` gives.
    Those evaluations feed WFb the binary argmax mask; :func:`affviz.evaluation2d.evaluate_2d` feeds the
    probability map P, as IAG-Net describes, unless asked for the mask.
    """
    from scipy import ndimage

    d = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    if shape is not None:
        if d.size != shape[0] * shape[1] or g.size != shape[0] * shape[1]:
            raise ValueError(f"prediction has {d.size} values, ground truth {g.size}: not an image of {shape}")
        d, g = d.reshape(shape), g.reshape(shape)
    if d.shape != g.shape or d.ndim != 2:
        raise ValueError(f"prediction {d.shape} and ground truth {g.shape} must be the same (H, W) image")
    if not np.isfinite(d).all() or d.min() < 0 or d.max() > 1:
        raise ValueError("the foreground map must hold values in [0, 1]")
    fg = g >= POSITIVE
    if not fg.any():
        return float("nan")
    err = np.abs(d - fg)
    dist, (rows, cols) = ndimage.distance_transform_edt(~fg, return_indices=True)
    spread = err[rows, cols]                       # a background pixel carries its nearest foreground's error
    filtered = ndimage.correlate(spread, _wfb_kernel(), mode="constant", cval=0.0)
    dep = np.where(fg & (filtered < err), filtered, err)
    importance = np.where(fg, 1.0, 2.0 - np.exp(math.log(0.5) / 5.0 * dist))
    ew = dep * importance
    eps = np.finfo(np.float64).eps
    tpw = fg.sum() - ew[fg].sum()
    fpw = ew[~fg].sum()
    recall = 1.0 - ew[fg].mean()
    precision = tpw / (eps + tpw + fpw)
    return float((1.0 + beta2) * recall * precision / (eps + recall + beta2 * precision))
