"""The reference ports (PointRefer, IAG-Net, GREAT): CPU latency of ``predict`` on one 2048-point object, and the
ports against the authors' layout at equal output.

Random weights (no checkpoint is needed to time them), RoBERTa at roberta-base size built from a config
(:func:`affviz.benchmarks.fixtures.write_roberta_folder`; its tokenizer's vocabulary is tiny, which changes the size of
the embedding table, not the time). "new" queries have never been seen (the text encoders run); "repeated" ones are
the official protocol's later passes over the same query (PointRefer and GREAT keep the text features).

"authors' code": a copy of the port's network (same weights) whose PointNet++ is the classic loop-based one
(:mod:`affviz.models._reference_pointnet2`, a restatement of the ``pointnet2_utils.py`` LASO and IAG-Net vendor) and
whose attention projects keys and values as the reference does; the rest of the port is the reference's modules
(``tests/test_port_*.py`` check them against restatements of the authors' forwards). Both are called alternately
with the same inputs and farthest-point-sampling starts, so they see the same machine load; ``max_abs_diff`` is the
largest difference of their outputs. "batch of 8" is ``predict_batch`` (``affviz eval --batch-size 8``), per pass.
docs/models.md §5 gives the reference code on this kind of machine: PointRefer 400-450 ms, IAG-Net 320-380 ms.
Threads: torch's default unless ``AFFVIZ_BENCH_THREADS`` is set.
"""
from __future__ import annotations

import copy
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from affviz.benchmarks import Result, benchmark, timed
from affviz.benchmarks.models import _image_query, _object


def _classic(net):
    """A copy of a port's network with the classic PointNet++ (same weights) and reference attention."""
    from torch import nn

    from affviz.models._reference_pointnet2 import RefFeaturePropagation, RefPointNet2Encoder
    from affviz.models.checkpoints import load_weights
    from affviz.models.pointnet2 import Level

    class ClassicEncoder(nn.Module):
        def __init__(self, fast):
            super().__init__()
            self.ref = load_weights(RefPointNet2Encoder(), fast.state_dict(), file=None, model="classic PointNet++")

        def forward(self, xyz, *, start_index=None, generator=None):
            return [Level(*lv) for lv in self.ref(xyz, tuple(start_index))]

    def classic_fp(fast):
        ref = RefFeaturePropagation(fast.in_channel, [c.out_channels for c in fast.mlp_convs])
        return load_weights(ref, fast.state_dict(), file=None, model="classic feature propagation")

    out = copy.deepcopy(net)
    out.point_encoder = ClassicEncoder(net.point_encoder)
    holder = out.decoder if hasattr(out.decoder, "fp3") else out   # IAG-Net keeps fp* in its decoder
    for name in ("fp3", "fp2", "fp1"):
        setattr(holder, name, classic_fp(getattr(holder, name)))
    for m in out.modules():
        if hasattr(m, "fold_keys"):
            m.fold_keys = False
    return out


def _pair(fast, classic, *, repeat: int, warmup: int) -> tuple[list[float], list[float]]:
    """Wall times (ms) of two callables called alternately."""
    a, b = [], []
    for i in range(warmup + repeat):
        t0 = time.perf_counter()
        fast()
        t1 = time.perf_counter()
        classic()
        t2 = time.perf_counter()
        if i >= warmup:
            a.append((t1 - t0) * 1e3)
            b.append((t2 - t1) * 1e3)
    return a, b


@benchmark("ports")
def ports(*, quick: bool = False) -> list[Result]:
    import torch

    from affviz.benchmarks.fixtures import write_roberta_folder
    from affviz.models.great import GREATModel
    from affviz.models.iagnet import IAGNetModel
    from affviz.models.pointrefer import PointReferModel
    from affviz.models.reference import N_POINTS, fps_starts, reference_points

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
            # The fusion (text features kept) against the authors' layout, same inputs and starts.
            net = pointrefer.net
            classic = _classic(net)
            t_feat, keep = pointrefer._text_features("Where would you grasp this mug?")
            xyz = reference_points(pts, seed=0, dtype=np.float32)[0]
            starts = fps_starts([0], (N_POINTS, 512, 128))
            with torch.no_grad():
                diff = float((net.forward_fusion(t_feat, keep, xyz, start_index=starts)
                              - classic.forward_fusion(t_feat, keep, xyz, start_index=starts)).abs().max())

            def fusion(n):
                return lambda: torch.no_grad()(n.forward_fusion)(t_feat, keep, xyz, start_index=starts)

            mine, theirs = _pair(fusion(net), fusion(classic), repeat=repeat, warmup=warmup)
            results.append(Result("pointrefer authors' code", "ms", theirs,
                                  extra=dict(extra, what="classic PointNet++ + reference attention, same weights")))
            results.append(Result("pointrefer port", "ms", mine, baseline="pointrefer authors' code",
                                  target=">= 4x faster (<= 0.25x)",
                                  extra=dict(extra, what="fusion of one question, same starts", max_abs_diff=diff)))
            questions = [{"text": "Where would you grasp this mug?"}] * 8
            results.append(Result("pointrefer batch of 8, per pass", "ms",
                                  [t / 8 for t in timed(lambda: pointrefer.predict_batch(
                                      [pts] * 8, questions, list(range(8))), repeat=max(2, repeat // 3),
                                      warmup=1)],
                                  baseline="pointrefer repeated question",
                                  extra=dict(extra, what="predict_batch, text features kept")))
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
        img, xyz, sub, obj, _, _ = iag._inputs(pts, image, boxes, 0)
        iag_classic = _classic(iag.net)
        starts = fps_starts([0], (N_POINTS, 512, 128))

        def forward(n):
            return lambda: torch.no_grad()(n)(img, xyz, sub, obj, start_index=starts)

        with torch.no_grad():
            diff = float((iag.net(img, xyz, sub, obj, start_index=starts)[0]
                          - iag_classic(img, xyz, sub, obj, start_index=starts)[0]).abs().max())
        mine, theirs = _pair(forward(iag.net), forward(iag_classic), repeat=repeat, warmup=warmup)
        results.append(Result("iagnet authors' code", "ms", theirs,
                              extra=dict(extra, what="classic PointNet++, same weights")))
        results.append(Result("iagnet port", "ms", mine, baseline="iagnet authors' code",
                              extra=dict(extra, what="one forward, same starts", max_abs_diff=diff)))
    finally:
        torch.set_num_threads(old)
    return results
