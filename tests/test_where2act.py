"""The Where2Act-style critic and the random-actions baseline (affviz.models.where2act) on the synthetic handle data
of tests/test_maal.py: shapes and ranges, determinism, the global generators and the inputs left alone, training
lowers the loss, the critic ranks better than random actions, the checkpoint round trip is bitwise."""
from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from affviz.core.errors import AffvizError
from affviz.models.actionability import (
    ActionabilityModel,
    create_actionability_model,
    random_frames,
    save_actionability,
    train_actionability,
)
from affviz.models.registry import ModelError
from tests.test_maal import TINY, make_object, make_samples, ranking_report

CRITIC_TINY = {**TINY, "hidden": 32, "directions": 32, "candidates": 64}


@pytest.fixture(scope="module")
def trained():
    old = torch.get_num_threads()
    torch.set_num_threads(1)   # 2 shared cores: one thread is faster
    samples = make_samples(0)
    states = (np.random.get_state()[1].copy(), torch.get_rng_state().clone(), random.getstate())
    copies = [tuple(np.array(x, copy=True) for x in s[:4]) for s in samples[:20]]
    result = train_actionability("where2act-critic", samples, epochs=8, seed=0, progress=False,
                                 config=CRITIC_TINY, batch=16)
    after = (np.random.get_state()[1].copy(), torch.get_rng_state().clone(), random.getstate())
    yield {"result": result, "samples": samples, "states": states, "after": after, "copies": copies}
    torch.set_num_threads(old)


def test_critic_outputs_and_inputs_untouched(trained):
    model = trained["result"]["model"]
    assert isinstance(model, ActionabilityModel)
    pts, _ = make_object(np.random.default_rng(9))
    before = pts.copy()
    a = model.actionability(pts)
    assert a.shape == (len(pts),) and a.dtype == np.float32 and (a >= 0).all() and (a <= 1).all()
    d, u, s = model.proposals(pts, 2, 6)
    assert d.shape == (6, 3) and u.shape == (6, 3) and s.shape == (6,) and (np.diff(s) <= 0).all()
    np.testing.assert_allclose((d * u).sum(1), 0, atol=1e-5)
    p = model.success(pts, 2, d[0], u[0])
    assert isinstance(p, float) and 0 <= p <= 1
    np.testing.assert_allclose(p, s[0], rtol=1e-6)
    np.testing.assert_array_equal(pts, before)
    for s_, c in zip(trained["samples"][:20], trained["copies"]):
        for x, y in zip(s_[:4], c):
            np.testing.assert_array_equal(x, y)
    with pytest.raises(AffvizError, match="zero vector"):
        model.success(pts, 2, [0, 0, 0], [0, 0, 1])


def test_critic_deterministic_and_generators_untouched(trained):
    states, after = trained["states"], trained["after"]
    np.testing.assert_array_equal(states[0], after[0])
    assert torch.equal(states[1], after[1]) and states[2] == after[2]
    model = trained["result"]["model"]
    pts, _ = make_object(np.random.default_rng(4))
    a1, p1 = model.actionability(pts, seed=2), model.proposals(pts, 7, 4, seed=2)
    model._cache.clear()
    a2, p2 = model.actionability(pts, seed=2), model.proposals(pts, 7, 4, seed=2)
    np.testing.assert_array_equal(a1, a2)
    for x, y in zip(p1, p2):
        np.testing.assert_array_equal(x, y)
    small = make_samples(3, n_objects=2, n_samples=60)
    nets = [train_actionability("where2act-critic", small, epochs=2, seed=5, progress=False,
                                config=CRITIC_TINY)["model"].net for _ in range(2)]
    for (k1, v1), (k2, v2) in zip(nets[0].state_dict().items(), nets[1].state_dict().items()):
        assert k1 == k2 and torch.equal(v1, v2), k1


def test_critic_training_lowers_the_loss_on_all_samples(trained):
    r = trained["result"]
    assert np.mean(r["epoch_losses"][-3:]) < 0.9 * np.mean(r["epoch_losses"][:3])
    assert r["train"] == 240 and r["validation"] == 60   # successes and failures alike
    assert r["validation_loss"] is not None and np.isfinite(r["validation_loss"])


def test_critic_ranks_better_than_random_actions(trained):
    ours = ranking_report(trained["result"]["model"])
    rand = ranking_report(create_actionability_model("random-actions"))
    print("critic", ours, "random", rand)
    for key in ("success", "actionability", "proposals"):
        assert ours[key] > rand[key], key


def test_random_actions_baseline():
    model = create_actionability_model("random-actions")
    pts, _ = make_object(np.random.default_rng(1))
    np.testing.assert_array_equal(model.actionability(pts), np.full(len(pts), 0.5, np.float32))
    d, u, s = model.proposals(pts, 4, 50, seed=1)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1, atol=1e-5)
    np.testing.assert_allclose((d * u).sum(1), 0, atol=1e-5)
    assert abs(d.mean(0)).max() < 0.35   # spread over the sphere
    assert ((0 <= s) & (s < 1)).all() and s.std() > 0.15 and len(np.unique(s)) == 50   # a coin, not 0.5
    d2, _, s2 = model.proposals(pts, 4, 50, seed=1)
    np.testing.assert_array_equal(d, d2)
    np.testing.assert_array_equal(s, s2)
    assert model.success(pts, 4, d[0], u[0], seed=1) == s[0]


def test_random_actions_likelihood_is_a_seeded_coin_per_point_and_pose():
    model = create_actionability_model("random-actions")
    pts, _ = make_object(np.random.default_rng(1))
    d, u = random_frames(4000, np.random.default_rng(3))
    at = np.arange(4000) % len(pts)
    s = model.success_batch(pts, at, d, u, seed=7)
    assert s.shape == (4000,) and s.dtype == np.float32 and ((0 <= s) & (s < 1)).all()
    assert abs(s.mean() - 0.5) < 0.02 and abs(s.std() - np.sqrt(1 / 12)) < 0.02   # uniform on [0, 1)
    assert 0.45 < (s >= 0.5).mean() < 0.55   # at the 0.5 threshold: a fair coin, not all-positive
    np.testing.assert_array_equal(s, model.success_batch(pts, at, d, u, seed=7))          # deterministic
    np.testing.assert_array_equal(s, model.success_batch(pts, pts[at], d, 2 * u, seed=7))  # a point = its index
    assert (s != model.success_batch(pts, at, d, u, seed=8)).mean() > 0.99                  # another seed
    assert model.success(pts, int(at[5]), d[5], u[5], seed=7) == s[5]
    assert np.corrcoef(s[:-1], s[1:])[0, 1] < 0.05


def test_critic_checkpoint_round_trip_is_bitwise(trained, tmp_path):
    model = trained["result"]["model"]
    path = save_actionability(model, tmp_path / "critic.pt")
    back = create_actionability_model("where2act-critic", checkpoint=path)
    s1, s2 = model.net.state_dict(), back.net.state_dict()
    assert list(s1) == list(s2) and all(torch.equal(s1[k], s2[k]) for k in s1)
    pts, _ = make_object(np.random.default_rng(2))
    np.testing.assert_array_equal(model.actionability(pts), back.actionability(pts))
    with pytest.raises(ModelError, match="not 'maal'"):
        create_actionability_model("maal", checkpoint=path)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match="junk.pt"):
        create_actionability_model("where2act-critic", checkpoint=tmp_path / "junk.pt")


def test_critic_needs_both_outcomes():
    samples = [s[:4] + (True,) + s[5:] for s in make_samples(2, n_objects=2, n_samples=40)]
    with pytest.raises(AffvizError, match="successes and failures"):
        train_actionability("where2act-critic", samples, epochs=1, seed=0, progress=False, config=CRITIC_TINY)
