"""MAAL (affviz.models.maal) on synthetic articulated data whose success is known: an interaction succeeds iff its
point is on the "handle" (a bar on a box's +x face) and its direction is within 45 degrees of +x.

Checks shapes and ranges, determinism for a seed, the global generators and the inputs left alone, that training
lowers the loss, that the trained model ranks successes, the handle and good directions above the rest better than
random actions, the KNN scorer, and the checkpoint round trip (bitwise). The generator is shared with
tests/test_where2act.py.
"""
from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from affviz.core.errors import AffvizError
from affviz.models.actionability import (
    KNNScorer,
    as_sample,
    create_actionability_model,
    list_actionability_models,
    motion_of,
    save_actionability,
    split_validation,
    train_actionability,
)
from affviz.models.registry import ModelError, list_models

TINY = {"context_points": 128, "centres": [32, 12, 4], "width": 0.25, "nsample": 0.5, "feat": 32,
        "map_points": 0}
MAAL_TINY = {**TINY, "dim": 32, "memory": 50, "candidates": 64}
COS45 = float(np.cos(np.pi / 4))


# ------------------------------------------------------------------------------------------- synthetic data
def make_object(rng: np.random.Generator, n: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 3) of a box with a bar (the handle) on its +x face, and which points are on the bar."""
    h = rng.uniform(0.3, 0.5, 3)
    cy, cz = rng.uniform(-0.1, 0.1, 2)

    def box_surface(lo: np.ndarray, hi: np.ndarray, m: int) -> np.ndarray:
        ext = hi - lo
        areas = np.repeat([ext[1] * ext[2], ext[0] * ext[2], ext[0] * ext[1]], 2)
        face = rng.choice(6, m, p=areas / areas.sum())
        p = lo + rng.uniform(size=(m, 3)) * ext
        axis = face // 2
        p[np.arange(m), axis] = np.where(face % 2 == 0, lo[axis], hi[axis])
        return p

    nh = n // 4
    bar_lo, bar_hi = np.array([h[0], cy - 0.15, cz - 0.04]), np.array([h[0] + 0.1, cy + 0.15, cz + 0.04])
    pts = np.concatenate([box_surface(-h, h, n - nh), box_surface(bar_lo, bar_hi, nh)])
    handle = np.arange(n) >= n - nh
    perm = rng.permutation(n)
    return pts[perm].astype(np.float32), handle[perm]


def _cone(rng: np.random.Generator) -> np.ndarray:
    cos = rng.uniform(COS45, 1.0)
    phi = rng.uniform(0, 2 * np.pi)
    sin = np.sqrt(1 - cos ** 2)
    return np.array([cos, sin * np.cos(phi), sin * np.sin(phi)])


def _sphere(rng: np.random.Generator) -> np.ndarray:
    d = rng.normal(size=3)
    return d / np.linalg.norm(d)


def make_samples(seed: int, *, n_objects: int = 6, n_samples: int = 300) -> list[tuple]:
    """(points, index, direction, up, success, motion) samples: half of the points on handles, half of the
    directions in the good cone, so about a quarter succeed; the motion of a success is a 5 cm pull along +x."""
    rng = np.random.default_rng(seed)
    objects = [make_object(rng) for _ in range(n_objects)]
    out = []
    for _ in range(n_samples):
        pts, handle = objects[rng.integers(n_objects)]
        pool = np.flatnonzero(handle) if rng.random() < 0.5 else np.flatnonzero(~handle)
        idx = int(rng.choice(pool))
        d = _cone(rng) if rng.random() < 0.5 else _sphere(rng)
        u = rng.normal(size=3)
        u -= (u @ d) * d
        u /= np.linalg.norm(u)
        ok = bool(handle[idx] and d[0] > COS45)
        motion = np.array([0.05, 0, 0, 0.05], np.float32) if ok else np.zeros(4, np.float32)
        out.append((pts, idx, d.astype(np.float32), u.astype(np.float32), ok, motion))
    return out


def auc(score, label) -> float:
    """Probability that a random positive scores above a random negative (ties count half)."""
    s = np.asarray(score, np.float64)
    y = np.asarray(label, bool)
    pos, neg = s[y], s[~y]
    return float(((pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()) / (len(pos) * len(neg)))


def ranking_report(model, seed: int = 1) -> dict:
    """AUC of success on held-out samples, AUC of actionability for the handle on new objects, and the fraction
    of top-5 proposals at handle points whose direction is within 45 degrees of +x."""
    test = make_samples(seed, n_objects=4, n_samples=160)
    s = model.success_batch(test[0][0], [test[0][1]], test[0][2][None], test[0][3][None])
    assert s.shape == (1,)
    succ = [model.success(p, i, d, u) for p, i, d, u, _, _ in test]
    rng = np.random.default_rng(seed + 100)
    act, good = [], []
    for _ in range(3):
        pts, handle = make_object(rng)
        act.append(auc(model.actionability(pts), handle))
        for i in np.flatnonzero(handle)[:4]:
            d, _, _ = model.proposals(pts, int(i), 5)
            good.append(np.mean(d[:, 0] > COS45))
    return {"success": auc(succ, [t[4] for t in test]), "actionability": float(np.mean(act)),
            "proposals": float(np.mean(good))}


@pytest.fixture(scope="module")
def one_thread():
    # The CI machine has 2 cores shared by several jobs: one torch thread is several times faster there.
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def trained(one_thread):
    samples = make_samples(0)
    states = (np.random.get_state()[1].copy(), torch.get_rng_state().clone(), random.getstate())
    copies = [tuple(np.array(x, copy=True) for x in s[:4]) for s in samples[:20]]
    result = train_actionability("maal", samples, epochs=30, seed=0, progress=False, config=MAAL_TINY, batch=16)
    after = (np.random.get_state()[1], torch.get_rng_state(), random.getstate())
    return {"result": result, "samples": samples, "states": states, "after": after, "copies": copies}


# ------------------------------------------------------------------------------------------------- tests
def test_registered_apart_from_heatmap_models():
    assert {"maal", "where2act-critic", "random-actions"} <= set(list_actionability_models())
    assert "maal" not in list_models()   # not a GroundingModel: the viewer's heatmap lists must not offer it
    with pytest.raises(ModelError, match="unknown actionability model"):
        create_actionability_model("maal-typo")


def test_outputs_shapes_ranges_and_inputs_untouched(trained):
    model = trained["result"]["model"]
    pts, handle = make_object(np.random.default_rng(9))
    before = pts.copy()
    a = model.actionability(pts)
    assert a.shape == (len(pts),) and a.dtype == np.float32 and np.isfinite(a).all()
    assert a.min() >= 0 and a.max() <= 1
    d, u, s = model.proposals(pts, 3, 7)
    assert d.shape == (7, 3) and u.shape == (7, 3) and s.shape == (7,)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1, atol=1e-5)
    np.testing.assert_allclose((d * u).sum(1), 0, atol=1e-5)
    assert (s >= 0).all() and (s <= 1).all() and (np.diff(s) <= 0).all()
    p = model.success(pts, pts[3], d[0], u[0])   # a point (3,) is accepted as well as an index
    assert isinstance(p, float) and 0 <= p <= 1
    assert p == model.success(pts, 3, d[0], u[0])
    np.testing.assert_array_equal(pts, before)
    for s_, c in zip(trained["samples"][:20], trained["copies"]):
        for x, y in zip(s_[:4], c):
            np.testing.assert_array_equal(x, y)
    with pytest.raises(AffvizError, match="parallel"):
        model.success(pts, 3, [1, 0, 0], [2, 0, 0])
    with pytest.raises(AffvizError, match="out of range"):
        model.proposals(pts, len(pts), 3)


def test_deterministic_and_global_generators_untouched(trained, one_thread):
    states, after = trained["states"], trained["after"]
    np.testing.assert_array_equal(states[0], after[0])
    assert torch.equal(states[1], after[1]) and states[2] == after[2]
    model = trained["result"]["model"]
    pts, _ = make_object(np.random.default_rng(4))
    np_state, t_state, r_state = np.random.get_state()[1].copy(), torch.get_rng_state().clone(), random.getstate()
    a1, p1 = model.actionability(pts, seed=3), model.proposals(pts, 5, 4, seed=3)
    model._cache.clear()
    a2, p2 = model.actionability(pts, seed=3), model.proposals(pts, 5, 4, seed=3)
    np.testing.assert_array_equal(a1, a2)
    for x, y in zip(p1, p2):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(np_state, np.random.get_state()[1])
    assert torch.equal(t_state, torch.get_rng_state()) and r_state == random.getstate()
    # Training twice with one seed gives the same weights.
    small = make_samples(3, n_objects=2, n_samples=60)
    nets = [train_actionability("maal", small, epochs=2, seed=5, progress=False, config=MAAL_TINY)["model"].net
            for _ in range(2)]
    for (k1, v1), (k2, v2) in zip(nets[0].state_dict().items(), nets[1].state_dict().items()):
        assert k1 == k2 and torch.equal(v1, v2), k1


def test_training_lowers_the_loss(trained):
    losses = trained["result"]["epoch_losses"]
    assert len(losses) == 30
    assert np.mean(losses[-3:]) < 0.95 * np.mean(losses[:3])
    # Trained on the successes of the training part only; validation: a fifth of all samples.
    train, val = split_validation(trained["samples"], 0.2, 0)
    assert trained["result"]["train"] == sum(s[4] for s in train) < len(train)
    assert trained["result"]["validation"] == len(val) == 60


def test_trained_maal_ranks_better_than_random_actions(trained):
    model = trained["result"]["model"]
    ours = ranking_report(model)
    rand = ranking_report(create_actionability_model("random-actions"))
    print("maal", ours, "random", rand)
    assert ours["success"] > rand["success"]
    assert ours["actionability"] > rand["actionability"]
    assert ours["proposals"] > rand["proposals"]


def test_checkpoint_round_trip_is_bitwise(trained, tmp_path):
    model = trained["result"]["model"]
    path = save_actionability(model, tmp_path / "maal.pt")
    back = create_actionability_model("maal", checkpoint=path)
    s1, s2 = model.net.state_dict(), back.net.state_dict()
    assert list(s1) == list(s2) and all(torch.equal(s1[k], s2[k]) for k in s1)
    assert back.knn is not None and back.phi_knn is not None and model.knn is not None
    np.testing.assert_array_equal(back.knn.errors, model.knn.errors)
    pts, _ = make_object(np.random.default_rng(2))
    np.testing.assert_array_equal(model.actionability(pts), back.actionability(pts))
    for x, y in zip(model.proposals(pts, 1, 3), back.proposals(pts, 1, 3)):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ModelError, match="not 'where2act-critic'"):
        create_actionability_model("where2act-critic", checkpoint=path)


def test_knn_scorer():
    errors = np.arange(100, dtype=float)
    labels = errors < 30
    knn = KNNScorer(errors, labels)
    assert knn.k == 10   # min(500, n // 10)
    p = knn([0.0, 29.0, 55.0, 1000.0])
    np.testing.assert_allclose(p, [1.0, 0.6, 0.0, 0.0])   # 29: the window 24..33 (a tie goes low) holds 24..29
    assert KNNScorer(np.arange(10000.0), np.ones(10000)).k == 500
    with pytest.raises(AffvizError):
        KNNScorer([np.nan], [True])


def test_balanced_knn_vote_is_half_at_the_base_rate():
    # 40 successes in 200 errors (20 %); the k = 20 windows below hold 50 %, 20 % (the base rate), 40 % and 0 %
    labels = np.zeros(200, bool)
    labels[0:10] = True                           # window 0..19: 10 of 20
    labels[[20, 25, 30, 35]] = True               # window 20..39: 4 of 20
    labels[60:76:2] = True                        # window 60..79: 8 of 20
    labels[180:198] = True                        # the rest, outside every window (140..159: none)
    assert labels.sum() == 40
    errors = np.arange(200.0)
    plain = KNNScorer(errors, labels, k=20)
    fair = KNNScorer(errors, labels, k=20, balanced=True)
    assert not plain.balanced and fair.balanced and fair.k == 20
    x = [4.5, 29.5, 69.5, 150.0]                  # windows: 0..19 (10 of 20), 20..39 (4), 60..79 (8), none
    p, b = plain(x), fair(x)
    np.testing.assert_allclose(p, [0.5, 0.2, 0.4, 0.0])
    # s / P against f / N with P = 40, N = 160: the base rate (4 of 20) gives exactly 0.5
    np.testing.assert_allclose(b, [(10 / 40) / (10 / 40 + 10 / 160), 0.5, (8 / 40) / (8 / 40 + 12 / 160), 0.0],
                               rtol=1e-6)
    assert b[2] > 0.5 > p[2]                      # successes over-represented: >= 0.5 only when balanced
    assert (np.diff(fair(np.linspace(0, 199, 400))) != 0).any()
    back = KNNScorer.from_state(fair.state())
    assert back.balanced and back.k == 20
    np.testing.assert_array_equal(back(x), b)
    old_state = {k: v for k, v in plain.state().items() if k != "balanced"}   # a checkpoint from before
    assert not KNNScorer.from_state(old_state).balanced
    assert not KNNScorer(errors, np.ones(200), balanced=True).balanced     # one class: the plain vote


def test_trained_maal_sigma_knn_is_balanced_and_holds_the_training_failures(trained):
    model, samples = trained["result"]["model"], trained["samples"]
    train, val = split_validation(samples, 0.2, 0)
    failures = sum(not s[4] for s in train)
    assert failures > 0
    assert model.knn.balanced and len(model.knn.errors) == len(val) + failures
    assert trained["result"]["knn_samples"] == len(val) + failures
    assert not model.phi_knn.balanced and len(model.phi_knn.errors) == len(val)   # φ: validation, plain vote
    # a quarter of the samples succeed: the balanced σ predicts some successes at 0.5, more often right than 1 in 4
    test = make_samples(3, n_objects=2, n_samples=80)
    s = np.array([model.success(p, i, d, u) for p, i, d, u, _, _ in test])
    y = np.array([t[4] for t in test])
    predicted = s >= 0.5
    print("predicted", predicted.sum(), "of", len(s), "precision", y[predicted].mean(), "base rate", y.mean())
    assert predicted.any() and y[predicted].mean() > y.mean()


def test_maal_needs_successes(one_thread):
    samples = [s[:4] + (False,) + s[5:] for s in make_samples(2, n_objects=2, n_samples=40)]
    with pytest.raises(AffvizError, match="successful interactions"):
        train_actionability("maal", samples, epochs=1, seed=0, progress=False, config=MAAL_TINY)


def test_motion_of_a_recorded_interaction():
    record = {"touch_before": [0.1, 0.2, 0.3], "touch_after": [0.05, 0.2, 0.3], "part_motion": 0.05}
    np.testing.assert_allclose(motion_of(record), [-0.05, 0, 0, 0.05], atol=1e-7)
    # A (points, point (3,), direction, up, success) sample, as affviz.articulated.dataset yields: no motion.
    pts, _ = make_object(np.random.default_rng(0))
    s = as_sample((pts, pts[7] + 1e-4, [1, 0, 0], [0, 0, 1], True))
    assert s.index == 7 and s.motion is None
