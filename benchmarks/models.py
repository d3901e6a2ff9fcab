"""The default models: load time, question -> heatmap and image -> heatmap latency on one 2048-point object.

Targets (the issues): question -> heatmap p50 <= 60 ms including the text encoder, image -> heatmap p50 <= 100 ms
including the image encoder, model load <= 3 s; ``queryme`` <= 150 ms per 2048-point sample with cached text
features, measured at the paper's size (RoBERTa-base text encoders built from a config, random weights: the time
does not depend on them) and with the shipped demo weights. "new" queries are strings / images never seen before
(the encoders run every time); "cached" ones repeat the query (the encoders' per-query caches answer). Load time is
measured in a fresh process each time (``python -c``: import affviz.models + create_model, torch already imported;
the torch import itself, ~1 s, is shown separately). Threads: torch's default unless ``AFFVIZ_BENCH_THREADS`` is set.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

from affviz.benchmarks import Result, benchmark, timed

_LOAD = r"""
import json, sys, time
t0 = time.perf_counter()
import torch
t1 = time.perf_counter()
from affviz.models.registry import create_model
m = create_model(sys.argv[1])
t2 = time.perf_counter()
print(json.dumps({"torch_import": t1 - t0, "load": t2 - t1}))
"""


def _object() -> np.ndarray:
    """A demo object when the demo is there (2048 points as stored), else a synthetic mug."""
    try:
        from affviz.formats import open_dataset
        from affviz.paths import DEMO_DATASET

        ds = open_dataset(DEMO_DATASET)
        return np.asarray(ds.sample(ds.tasks("test")[0].sample_id).points)
    except Exception:  # noqa: BLE001 - fall back to a synthetic object
        from affviz.benchmarks.pointnet2 import mug_cloud

        return mug_cloud(2048) * 0.06


def _image_query():
    """An interaction image with boxes (the demo's first test task's, else a synthetic one), (H, W, 3) uint8."""
    try:
        from affviz.evaluation import load_image
        from affviz.formats import open_dataset
        from affviz.paths import DEMO_DATASET

        ds = open_dataset(DEMO_DATASET)
        im = next(t.image for t in ds.tasks("test") if t.image is not None)
        return load_image(im), {"subject": im.subject_box, "object": im.object_box}
    except Exception:  # noqa: BLE001
        rng = np.random.default_rng(0)
        return (rng.random((224, 224, 3)) * 255).astype(np.uint8), {"subject": (20, 20, 120, 150),
                                                                     "object": (80, 60, 200, 210)}


def _load_times(name: str, repeat: int) -> tuple[list[float], list[float]]:
    load, imp = [], []
    for _ in range(repeat):
        out = subprocess.run([sys.executable, "-c", _LOAD, name], capture_output=True, text=True, check=True)
        d = json.loads(out.stdout.strip().splitlines()[-1])
        load.append(d["load"] * 1e3)
        imp.append(d["torch_import"] * 1e3)
    return load, imp


@benchmark("models")
def models(*, quick: bool = False) -> list[Result]:
    import torch

    from affviz.models.registry import create_model

    threads = os.environ.get("AFFVIZ_BENCH_THREADS")
    old = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    repeat, warmup = (10, 2) if quick else (40, 3)
    pts = _object()
    results: list[Result] = []
    extra = {"points": int(len(pts)), "threads": torch.get_num_threads()}
    try:
        text = create_model("default-text")
        nouns = ["mug", "cup", "bottle", "knife", "chair", "door", "bag", "kettle"]
        verbs = ["grasp", "hold", "open", "pour from", "lift", "push", "pull", "fill"]
        counter = iter(range(10 ** 6))

        def new_question() -> None:
            i = next(counter)
            text.predict(pts, text=f"Where would you {verbs[i % 8]} this {nouns[(i // 8) % 8]} number {i}?")

        results.append(Result("default-text new question", "ms", timed(new_question, repeat=repeat, warmup=warmup),
                              target="p50 <= 60 ms", extra=dict(extra, what="question -> heatmap, text encoder "
                                                                "included (a question never seen before)")))
        q = "Where would you grasp this mug?"
        results.append(Result("default-text cached question", "ms",
                              timed(lambda: text.predict(pts, text=q), repeat=repeat, warmup=warmup),
                              extra=dict(extra, what="the same question again (token features cached)")))
        image_model = create_model("default-image")
        image, boxes = _image_query()
        rng = np.random.default_rng(0)

        def new_image() -> None:
            noisy = np.clip(image.astype(np.int16) + rng.integers(-2, 3, image.shape), 0, 255).astype(np.uint8)
            image_model.predict(pts, image=noisy, boxes=boxes)

        results.append(Result("default-image new image", "ms", timed(new_image, repeat=repeat, warmup=warmup),
                              target="p50 <= 100 ms", extra=dict(extra, what="image -> heatmap, EfficientNet-Lite0 "
                                                                 "included (an image never seen before)")))
        results.append(Result("default-image cached image", "ms",
                              timed(lambda: image_model.predict(pts, image=image, boxes=boxes),
                                    repeat=repeat, warmup=warmup),
                              extra=dict(extra, what="the same image again (features cached)")))
        results += _queryme(pts, repeat=repeat, warmup=warmup, extra=extra)
    finally:
        torch.set_num_threads(old)
    n_load = 3 if quick else 5
    for name in ("default-text", "default-image"):
        load, imp = _load_times(name, n_load)
        results.append(Result(f"{name} load", "ms", load, target="<= 3000 ms",
                              extra={"what": "create_model in a fresh process, torch already imported",
                                     "torch_import_ms_median": float(np.median(imp))}))
    return results


def _queryme_query():
    """The demo's first test task with an image: (image, its file, its knowledge) — the stored depth lifts it."""
    from affviz.evaluation import load_image
    from affviz.formats import open_dataset
    from affviz.paths import DEMO_DATASET

    ds = open_dataset(DEMO_DATASET)
    t = next(t for t in ds.tasks("test") if t.image is not None and t.knowledge)
    assert t.image is not None
    return load_image(t.image), t.image.path, t.knowledge


def _queryme(pts: np.ndarray, *, repeat: int, warmup: int, extra: dict) -> list[Result]:
    """QueryMe at the paper's size (RoBERTa-base encoders from a config) and the demo weights, text cached."""
    import tempfile

    import torch

    from affviz.benchmarks.fixtures import write_roberta_folder
    from affviz.models.queryme import QueryMe, QueryMeConfig
    from affviz.models.queryme_model import KnowledgeText, QueryMeModel
    from affviz.models.registry import create_model

    image, path, knowledge = _queryme_query()
    results = []
    with tempfile.TemporaryDirectory() as tmp, torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        text = KnowledgeText("roberta", folder=write_roberta_folder(tmp))
        paper = QueryMeModel(QueryMe(QueryMeConfig(text_dim=text.dim)), text, name="queryme[paper size]")
    models: list = [paper]
    try:
        models.append(create_model("queryme"))
    except Exception as exc:  # noqa: BLE001 - the demo weights may not be built yet; say so in the report
        print(f"bench: queryme's demo weights are not there ({exc}); timing the paper-size network only")
    for model in models:
        model.predict(pts, image=image, image_path=path, knowledge=knowledge)   # text features and the lifted cloud
        cfg = model.config
        results.append(Result(f"{model.name} cached text", "ms",
                              timed(lambda m=model: m.predict(pts, image=image, image_path=path, knowledge=knowledge),
                                    repeat=repeat, warmup=warmup),
                              target="p50 <= 150 ms",
                              extra=dict(extra, what="image (lifted cloud cached) + knowledge (text features cached) "
                                         "-> heatmap", d=cfg.d, text_dim=cfg.text_dim, queries=cfg.n_queries,
                                         layers=cfg.n_layers, object_width=cfg.object_width)))
    return results
