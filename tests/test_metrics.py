"""sample_metrics against a straightforward implementation of docs/formats.md §6 using sklearn's roc_auc_score."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays
from sklearn.metrics import average_precision_score, roc_auc_score

from affviz.core.metrics import aggregate, affordancenet_metrics, sample_metrics, summarize


def reference(p, g):
    p = np.asarray(p, dtype=np.float64)
    g = np.asarray(g, dtype=np.float64)
    sim = np.sum(np.minimum(p / (np.sum(p) + 1e-12), g / (np.sum(g) + 1e-12)))
    mae = np.mean(np.abs(p - g))
    t = (g >= 0.5).astype(int)
    if t.sum() == 0:
        return {"auc": math.nan, "aiou": math.nan, "sim": sim, "mae": mae}
    auc = roc_auc_score(t, p) if t.sum() < len(t) else math.nan
    ious = []
    for thr in np.linspace(0, 1, 20):
        m = (p >= thr).astype(int)
        ious.append(np.sum(m & t) / np.sum(m | t))
    return {"auc": auc, "aiou": float(np.mean(ious)), "sim": sim, "mae": mae}


def assert_close(got, want):
    for k in ("auc", "aiou", "sim", "mae"):
        if math.isnan(want[k]):
            assert math.isnan(got[k]), k
        else:
            assert abs(got[k] - want[k]) <= 1e-9, (k, got[k], want[k])


unit = st.floats(0, 1, allow_nan=False, width=32)
# Coarse values make ties common: the case where ROC-AUC implementations disagree.
coarse = st.sampled_from([0.0, 0.25, 0.5, 0.75, 1.0])


@settings(max_examples=300, deadline=None)
@given(st.integers(2, 300).flatmap(lambda n: st.tuples(
    arrays(np.float32, n, elements=st.one_of(unit, coarse)), arrays(np.float32, n, elements=st.one_of(unit, coarse)))))
def test_matches_reference_on_random_inputs(pg):
    p, g = pg
    assert_close(sample_metrics(p, g), reference(p, g))


@pytest.mark.parametrize("case", ["all_zero_gt", "all_one_pred", "ties", "all_positive_gt", "constant_pred",
                                  "perfect", "inverted", "below_half"])
def test_edge_cases(case):
    rng = np.random.default_rng(0)
    n = 2048
    g = rng.random(n).astype(np.float32)
    p = rng.random(n).astype(np.float32)
    if case == "all_zero_gt":
        g[:] = 0
    elif case == "all_one_pred":
        p[:] = 1
    elif case == "ties":
        p = np.round(p * 4) / 4
        g = np.round(g * 2) / 2
    elif case == "all_positive_gt":
        g[:] = 0.9
    elif case == "constant_pred":
        p[:] = 0.3
    elif case == "perfect":
        p = (g >= 0.5).astype(np.float32)
    elif case == "inverted":
        p = (g < 0.5).astype(np.float32)
    elif case == "below_half":
        g = g * 0.49  # soft labels but no positive point: AUC/aIoU skipped, SIM still computed
    got = sample_metrics(p, g)
    assert_close(got, reference(p, g))
    if case in ("all_zero_gt", "below_half"):
        assert math.isnan(got["auc"]) and math.isnan(got["aiou"]) and not math.isnan(got["sim"])
    if case == "perfect":
        assert got["auc"] == 1.0
    if case == "inverted":
        assert got["auc"] == 0.0
    if case == "constant_pred":
        assert got["auc"] == 0.5


def test_aggregation_nanmean_for_auc_and_plain_mean_for_sim():
    rows = [
        {"auc": 0.8, "aiou": 0.2, "sim": 0.5, "mae": 0.1, "object_class": "mug", "affordance": "grasp"},
        {"auc": math.nan, "aiou": math.nan, "sim": 0.1, "mae": 0.3, "object_class": "mug", "affordance": "pour"},
        {"auc": 0.6, "aiou": 0.4, "sim": 0.3, "mae": 0.2, "object_class": "knife", "affordance": "grasp"},
    ]
    t = aggregate(rows)
    assert t["overall"]["auc"] == pytest.approx(0.7)
    assert t["overall"]["sim"] == pytest.approx(0.3)
    assert t["overall"]["n"] == 3 and t["overall"]["n_scored"] == 2
    assert t["object_class"]["mug"]["auc"] == pytest.approx(0.8)
    assert t["object_class"]["mug"]["mae"] == pytest.approx(0.2)
    assert math.isnan(t["affordance"]["pour"]["auc"])
    assert t["affordance"]["grasp"]["aiou"] == pytest.approx(0.3)
    assert math.isnan(summarize([])["auc"])


def test_affordancenet_variant_matches_its_reference_loop():
    rng = np.random.default_rng(3)
    S, N, A = 5, 256, 3
    p = rng.random((S, N, A))
    g = rng.random((S, N, A)) ** 3
    g[1, :, 2] = 0  # a shape without positives for one affordance: NaN, skipped by nanmean
    got = affordancenet_metrics(p, g, ["grasp", "cut", "pour"])
    t = (g >= 0.5).astype(int)
    for j, a in enumerate(["grasp", "cut", "pour"]):
        aps, aucs, ious = [], [], []
        for i in range(S):
            if t[i, :, j].sum() == 0:
                continue
            aps.append(average_precision_score(t[i, :, j], p[i, :, j]))
            aucs.append(roc_auc_score(t[i, :, j], p[i, :, j]))
            ious.append(np.mean([np.sum((p[i, :, j] >= thr) & t[i, :, j]) / np.sum((p[i, :, j] >= thr) | t[i, :, j])
                                 for thr in np.linspace(0, 1, 20)]))
        col = got["per_affordance"][a]
        assert col["ap"] == pytest.approx(np.mean(aps), abs=1e-9)
        assert col["auc"] == pytest.approx(np.mean(aucs), abs=1e-9)
        assert col["aiou"] == pytest.approx(np.mean(ious), abs=1e-9)
        assert col["mse"] == pytest.approx(np.sum((g[:, :, j] - p[:, :, j]) ** 2) / (S * N))
    assert got["MSE"] == pytest.approx(sum(c["mse"] for c in got["per_affordance"].values()))


@settings(max_examples=100, deadline=None)
@given(st.integers(2, 200).flatmap(lambda n: st.tuples(
    arrays(np.float64, n, elements=st.one_of(unit, coarse)), arrays(np.bool_, n))))
def test_average_precision_matches_sklearn(sp):
    from affviz.core.metrics import average_precision

    s, pos = sp
    if not pos.any():
        assert math.isnan(average_precision(s, pos))
        return
    assert average_precision(s, pos) == pytest.approx(average_precision_score(pos, s), abs=1e-9)
