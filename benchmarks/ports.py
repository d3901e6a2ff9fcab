"""The reference ports (PointRefer, IAG-Net, GREAT): CPU latency of ``predict`` on one 2048-point object.

Random weights (no checkpoint is needed to time them), RoBERTa at roberta-base size built from a config
(:func:`affviz.benchmarks.fixtures.write_roberta_folder`; its tokenizer's vocabulary is tiny, which changes the size of
the embedding table, not the time). "new" queries have never been seen (the text encoders run); "repeated" ones are
the official protocol's later passes over the same query (PointRefer and GREAT keep the text features).
docs/models.md §5 gives the reference code on this kind of machine: PointRefer 400-450 ms, IAG-Net 320-380 ms.
Threads: torch's default unless ``AFFVIZ_BENCH_THREADS`` is set.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from affviz.benchmarks import Result, benchmark, timed
from affviz.benchmarks.models import _image_query, _object


@benchmark("ports")
def ports(*, quick: bool = False) -> list[Result]:
    import torch

    from affviz.benchmarks.fixtures import write_roberta_folder
    from affviz.models.great import GREATModel
    from affviz.models.iagnet import IAGNetModel
    from affviz.models.pointrefer import PointReferModel

    threads = os.environ.get("AFFVIZ_BENCH_THREADS")
    old = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    repeat, warmup = (5, 1) if quick else (15, 2)
    pts = _object()
    image, boxes = _image_query()
    extra = {"points": int(len(pts)), "threads": torch.get_num_threads(), "weights": "random"}
    counter = iter(range(10 ** 6))
    results: list[Result] = []
    try:
        with tempfile.TemporaryDirectory(prefix="affviz-bench-roberta-") as tmp:
            folder = write_roberta_folder(Path(tmp) / "roberta-base")
            pointrefer = PointReferModel.random(folder)

            def new_question() -> None:
                pointrefer.predict(pts, text=f"Where would you grasp this mug, take {next(counter)}?")

            results.append(Result("pointrefer new question", "ms", timed(new_question, repeat=repeat, warmup=warmup),
                                  extra=dict(extra, what="RoBERTa-base (12 layers) + fusion")))
            results.append(Result("pointrefer repeated question", "ms",
                                  timed(lambda: pointrefer.predict(pts, text="Where would you grasp this mug?",
                                                                   seed=next(counter)), repeat=repeat, warmup=warmup),
                                  extra=dict(extra, what="a later seeded pass: text features kept")))
            great = GREATModel.random(folder)

            def knowledge(i: int) -> dict:
                return {"human": [f"hand grips handle {i}", "fingers wrap around", "lifts it up"],
                        "object": f"A mug has a curved handle on its side, number {i}."}

            results.append(Result("great new knowledge", "ms",
                                  timed(lambda: great.predict(pts, image=image, knowledge=knowledge(next(counter))),
                                        repeat=repeat, warmup=warmup),
                                  extra=dict(extra, what="two RoBERTa-base encoders + ResNet-18 + fusion")))
            results.append(Result("great repeated knowledge", "ms",
                                  timed(lambda: great.predict(pts, image=image, knowledge=knowledge(0),
                                                              seed=next(counter)), repeat=repeat, warmup=warmup),
                                  extra=dict(extra, what="text features kept; ResNet-18 + fusion")))
        iag = IAGNetModel.random()
        rng = np.random.default_rng(0)

        def new_image() -> None:
            noisy = np.clip(image.astype(np.int16) + rng.integers(-2, 3, image.shape), 0, 255).astype(np.uint8)
            iag.predict(pts, image=noisy, boxes=boxes, seed=next(counter))

        results.append(Result("iagnet image", "ms", timed(new_image, repeat=repeat, warmup=warmup),
                              extra=dict(extra, what="ResNet-18 + ROI align + JRA/ARM + decoder")))
    finally:
        torch.set_num_threads(old)
    return results
