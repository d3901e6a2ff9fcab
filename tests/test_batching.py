"""Batched inference: every model's ``predict_batch`` equals ``predict`` item by item, bit for bit, and
``run_tasks`` / ``affviz eval --batch-size`` give the same stream and tables as batch-of-one.

The batches mix questions, images, seeds and point counts (2048, fewer, above the default models' maximum, below
the ports' 2048), so that stacking, per-item seeding and the per-size fallback are all exercised. The models are the
shipped defaults and the ports with random weights (RoBERTa built small from a config).
"""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from affviz.core.errors import AffvizError
from affviz.evaluation import evaluate, format_tables, query_of, run_tasks
from affviz.formats import open_dataset
from affviz.models.base import predict_many
from affviz.paths import DEMO_DATASET as DEMO
from tests.fixtures import laso as fx_laso
from tests.hang import HANG_S

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SEEDS = [0, 1, 2, 42, 3, 0, 7, 1]


@pytest.fixture(scope="module")
def demo():
    return open_dataset(DEMO)


def mixed_clouds(demo) -> list[np.ndarray]:
    """Eight clouds: the demo's own (2048 points), cut to 1365 (two of them: stacked together), to 300 (tiled) and
    grown to 5000 (subsampled by the default models, seeded)."""
    tasks = demo.tasks("test")
    pts = [demo.sample(t.sample_id).points for t in tasks[:8]]
    pts[1], pts[4] = pts[1][:1365], pts[4][:1365]
    pts[6] = pts[6][:300]
    rng = np.random.default_rng(3)
    pts[7] = np.concatenate([pts[7], pts[7][rng.integers(0, 2048, 2952)] + rng.normal(0, 1e-3, (2952, 3))])
    return [np.asarray(p, dtype=np.float32) for p in pts]


def assert_batch_is_one_by_one(model, points, queries, seeds=SEEDS):
    before = [p.copy() for p in points]
    alone = [model.predict(p, seed=s, **q) for p, q, s in zip(points, queries, seeds)]
    together = predict_many(model, points, queries, seeds)
    assert len(together) == len(alone)
    for i, (a, b) in enumerate(zip(alone, together)):
        assert b.shape == (len(points[i]),) and b.dtype == np.float32, i
        assert np.array_equal(a, b), f"item {i}: max difference {np.abs(a - b).max()}"
    for p, q in zip(points, before):
        assert np.array_equal(p, q)   # the callers' arrays are untouched
    # Seeds matter (otherwise the test could not see a batch mixing them up).
    assert not np.array_equal(model.predict(points[0], seed=1, **queries[0]), alone[0])


def demo_queries(demo, model) -> list[dict]:
    tasks = demo.tasks("test")[:8]
    return [query_of(t, model.inputs, demo.sample(t.sample_id).object_class) for t in tasks]


@pytest.fixture(scope="module")
def text_model():
    from affviz.models.registry import open_model

    return open_model("default-text")


def test_default_text_batch_equals_one_by_one(demo, text_model):
    model = text_model
    queries = demo_queries(demo, model)
    assert len({q["text"] for q in queries}) > 3
    assert_batch_is_one_by_one(model, mixed_clouds(demo), queries)


def test_default_image_batch_equals_one_by_one(demo):
    from affviz.models.registry import open_model

    model = open_model("default-image")
    queries = demo_queries(demo, model)
    assert len({q["image"].tobytes() for q in queries}) > 3
    assert_batch_is_one_by_one(model, mixed_clouds(demo), queries)


@pytest.fixture(scope="module")
def roberta(tmp_path_factory):
    from affviz.benchmarks.fixtures import write_roberta_folder

    return write_roberta_folder(tmp_path_factory.mktemp("roberta"), num_hidden_layers=1, hidden_size=32,
                                num_attention_heads=2, intermediate_size=64)


def port_clouds() -> list[np.ndarray]:
    """2048 points (stacked), fewer (tiled to 2048) and more (a seeded subset of 2048) — all run at 2048. Five:
    the ports run at full size (about a second a pass here)."""
    rng = np.random.default_rng(5)
    sizes = [2048, 2048, 700, 3000, 2048]
    return [(rng.normal(size=(n, 3)) * [0.3, 0.1, 0.2] + [1.0, -2.0, 0.5]).astype(np.float32) for n in sizes]


def test_pointrefer_batch_equals_one_by_one(roberta):
    from affviz.models.pointrefer import PointReferModel

    model = PointReferModel.random(roberta)
    questions = ["Where would you grasp the mug?", "Where can I sit?", "Where would you grasp the mug?",
                 "Which part opens?", "Where can I sit?"]
    assert_batch_is_one_by_one(model, port_clouds(), [{"text": q} for q in questions], SEEDS[:5])


def test_iagnet_batch_equals_one_by_one():
    from affviz.models.iagnet import IAGNetModel

    model = IAGNetModel.random()
    rng = np.random.default_rng(1)
    base = rng.integers(0, 256, (180, 240, 3), dtype=np.uint8)
    queries = [{"image": np.roll(base, 7 * k, axis=k % 2), "boxes": {"object": [10 + k, 20, 200, 170],
                                                                    **({"subject": [40, 30, 120, 150 - k]}
                                                                       if k != 3 else {})}}
               for k in range(5)]
    assert_batch_is_one_by_one(model, port_clouds(), queries, SEEDS[:5])


# ----------------------------------------------------------------------------------------------- run_tasks
class Picky:
    """A batch-capable plugin model: scores = the points' normalised height + seed / 100; it refuses the question
    ``"refuse"`` (an AffvizError, which fails its whole batch) and answers ``"short"`` with one score too few."""

    name = "picky"
    inputs = frozenset({"text"})

    def __init__(self):
        self.batches: list[int] = []

    def predict(self, points, *, text=None, image=None, boxes=None, knowledge=None, seed=0):
        if text == "refuse":
            raise AffvizError("picky refuses this question")
        z = np.asarray(points, dtype=np.float64)[:, 2]
        out = np.clip((z - z.min()) / (np.ptp(z) + 1e-12) * 0.9 + seed / 100, 0, 1).astype(np.float32)
        return out[:-1] if text == "short" else out

    def predict_batch(self, points, queries, seeds):
        self.batches.append(len(points))
        return [self.predict(p, seed=s, **q) for p, q, s in zip(points, queries, seeds)]


@pytest.fixture
def laso(tmp_path):
    fx_laso.make_laso(tmp_path / "laso", shapes_per_split={"test": 4})
    return open_dataset(tmp_path / "laso")


def stream(ds, model, tasks, **kw):
    return [(t.id, None if p is None else p.tobytes(), r) for t, _, p, r in
            run_tasks(ds, model, tasks, seeds=(0, 1, 2), progress=False, **kw)]


def test_a_bad_task_in_a_batch_skips_itself_and_the_others_are_scored(laso):
    tasks = laso.tasks("test")
    assert len(tasks) >= 8
    for k, q in ((2, "refuse"), (5, "short"), (6, "")):
        tasks[k] = dataclasses.replace(tasks[k], question=q)
    model = Picky()
    one = stream(laso, model, tasks, batch_size=1)
    assert model.batches == []   # batch-of-one never calls predict_batch
    many = stream(laso, model, tasks, batch_size=8)
    assert model.batches and max(model.batches) == 8
    assert many == one
    reasons = {tid: r for tid, _, r in many if r is not None}
    assert set(reasons) == {tasks[2].id, tasks[5].id, tasks[6].id}
    assert "picky refuses" in reasons[tasks[2].id]
    assert "wrong length" in reasons[tasks[5].id]
    assert "needs a question" in reasons[tasks[6].id]
    assert sum(r is None for _, _, r in many) == len(tasks) - 3


def test_a_runner_answers_in_its_own_order_and_the_tables_are_the_same(laso):
    model = Picky()
    calls = []

    def runner(tasks, seeds):
        calls.append((len(tasks), seeds))
        out = []
        for t in tasks:
            s = laso.sample(t.sample_id)
            try:
                q = query_of(t, model.inputs, s.object_class)
            except AffvizError as exc:
                out.append((t.id, None, str(exc)))
                continue
            preds = predict_many(model, [s.points] * len(seeds), [q] * len(seeds), seeds)
            out.append((t.id, np.mean(preds, axis=0).astype(np.float32), None))
        return iter(out[::-1])

    tasks = laso.tasks("test")
    local = evaluate(laso, model, split="test", seeds=(0, 1, 2), progress=False, batch_size=4)
    remote = evaluate(laso, model, split="test", seeds=(0, 1, 2), progress=False, runner=runner)
    assert calls == [(len(tasks), (0, 1, 2))]
    assert remote.rows == local.rows and remote.skipped == local.skipped
    assert format_tables(remote) == format_tables(local)
    got = [t.id for t, *_ in run_tasks(laso, model, tasks, seeds=(0, 1, 2), progress=False, runner=runner)]
    assert got == [t.id for t in tasks][::-1]


def test_predict_many_loops_predict_without_a_batch_path_and_checks_the_count():
    from tests.plugin_models import HeightModel

    pts = [np.random.default_rng(i).normal(size=(50 + i, 3)).astype(np.float32) for i in range(3)]
    plain = HeightModel()
    assert [a.tobytes() for a in predict_many(plain, pts, [{}] * 3, [0, 1, 2])] == \
        [plain.predict(p, seed=s).tobytes() for p, s in zip(pts, [0, 1, 2])]

    class Lossy(Picky):
        def predict_batch(self, points, queries, seeds):
            return super().predict_batch(points, queries, seeds)[:-1]

    with pytest.raises(AffvizError, match="returned 2 outputs for 3 items"):
        predict_many(Lossy(), pts, [{"text": "q"}] * 3, [0, 1, 2])
    with pytest.raises(ValueError, match="one of each per item"):
        predict_many(plain, pts, [{}] * 2, [0, 1, 2])


def test_eval_batch_size_8_prints_the_table_of_batch_size_1(tmp_path):
    fx_laso.make_laso(tmp_path / "laso", shapes_per_split={"test": 2}, entries_per_split={"test": 4})
    outs = []
    for n in ("1", "8"):
        r = subprocess.run([sys.executable, "-m", "affviz", "eval", str(tmp_path / "laso"), "--model",
                            "default-text", "--split", "test", "--batch-size", n, "--json", str(tmp_path / f"{n}.json"),
                            "--by", "class,affordance"], capture_output=True, text=True, timeout=HANG_S,
                           env={**os.environ, "OMP_NUM_THREADS": "1"})
        assert r.returncode == 0, r.stderr
        outs.append((r.stdout, json.loads((tmp_path / f"{n}.json").read_text())))
    (t1, j1), (t8, j8) = outs
    assert "mean of 3 passes seeded 0, 1, 2" in t1 and j1[0]["rows"]
    assert t8 == t1
    for a, b in zip(j1, j8):
        a.pop("seconds"), b.pop("seconds")
    assert j8 == j1


def test_batch_size_must_be_positive(laso):
    with pytest.raises(AffvizError, match="at least 1"):
        list(run_tasks(laso, Picky(), laso.tasks("test"), batch_size=0, progress=False))


def test_torch_global_generator_is_left_alone_by_a_batch(demo, text_model):
    model = text_model
    state = torch.random.get_rng_state()
    predict_many(model, mixed_clouds(demo)[:3], demo_queries(demo, model)[:3], [0, 1, 2])
    assert torch.equal(torch.random.get_rng_state(), state)
