"""The Point Cloud Affordance Highlighter on CPU: time per optimisation step, and the projected time to a result.

``highlighter-step-<N>``: one step of :func:`affviz.models.highlighter.highlight` (the field on all points, the
render of every view, the augmentations, CLIP on every augmented view, the backward pass, one Adam step) on an
``N``-point mug (``benchmarks.pointnet2.mug_cloud``, 2048 and 10,000 points), with the paper's best configuration
(2 views x 3 augmentations = 6 CLIP images a step, 224 px, "default" augmentation, depth 4, width 256, lr 1e-3) and
a CLIP of ViT-B/32's size (12-layer 768-wide vision transformer with 32 px patches, 12-layer 512-wide text
transformer, 512-d embedding; ``benchmarks.fixtures.write_clip_folder(size="vit-b-32")``) built from its config with
random weights — what runs is exactly what a downloaded ``openai/clip-vit-base-patch32`` runs. The steps are timed
inside a real ``highlight()`` run (the callback's ``elapsed`` between steps), the first two left out as warm-up.
``highlighter-500-steps-<N>`` (and ``extra.projected_500_steps_s``) is the step x 500 (the paper's run length), in
seconds; the text prompt is encoded once per run, before the steps, and is not in it (``highlighter-text-encode``).

``highlighter-<part>-<N>``: the same step taken apart (same cameras, augmentations and modules, outside the loop):
``field`` (the field's forward on the points, the colour blend, their backward and the Adam step), ``render`` (the
render of the views and the augmentations, forward and backward to the colours) and ``clip`` (CLIP's preprocessing
and image encoder on the 6 images, forward and backward to the pixels). The parts add up to about one step.

Threads: torch's default unless ``AFFVIZ_BENCH_THREADS`` is set; ``extra.load`` is the machine's load average when
the benchmark started (a busy 2-core machine inflates everything). The CLIP folder (config and tokenizer only, no
weights) is written once into ``$AFFVIZ_BENCH_CACHE`` (default: ``affviz-bench-cache`` in the temporary folder) and
reused.
"""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from affviz.benchmarks import Result, benchmark

SIZES = (2048, 10_000)
PROMPT = "A 3D render of a gray mug with highlighted grasp regions."


def clip_folder() -> Path:
    """The ViT-B/32-sized random-weight CLIP folder (config + tokenizer), written on first use."""
    from affviz.benchmarks.fixtures import write_clip_folder

    root = Path(os.environ.get("AFFVIZ_BENCH_CACHE") or Path(tempfile.gettempdir()) / "affviz-bench-cache")
    folder = root / "clip-vit-b-32"
    if not (folder / "config.json").is_file() or not (folder / "merges.txt").is_file():
        write_clip_folder(folder, weights=False, size="vit-b-32")
    return folder


def _step_times(points: np.ndarray, scorer, cfg, steps: int) -> list[float]:
    """Wall times (ms) of steps 3 … steps + 2 of a real ``highlight()`` run (steps 1 and 2 are the warm-up)."""
    from dataclasses import replace

    from affviz.models.highlighter import highlight

    marks: list[float] = []
    highlight(points, scorer, replace(cfg, steps=steps + 2), seed=0,
              callback=lambda p: marks.append(p.elapsed))
    return [(b - a) * 1e3 for a, b in zip(marks[1:], marks[2:])]


def _parts(points: np.ndarray, scorer, cfg, repeat: int) -> dict[str, list[float]]:
    """The step's three parts timed apart (ms), each ``repeat`` times after one warm-up."""
    import torch

    from affviz.models.highlighter import (AUGMENTATIONS, NeuralHighlighter, ViewBatch, normalize_points,
                                           sample_lighting, sample_warps)
    from affviz.models.point_render import auto_radius, orbit_cameras

    gen = torch.Generator().manual_seed(0)
    pts = normalize_points(points)
    net = NeuralHighlighter(cfg.depth, cfg.width, features=cfg.features, sigma=cfg.sigma, generator=gen)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    gray, hl = torch.tensor(cfg.gray), torch.tensor(cfg.highlight)
    aug = AUGMENTATIONS[cfg.augmentation]
    az = torch.rand(cfg.views, generator=gen) * 360.0
    el = cfg.elevation[0] + (cfg.elevation[1] - cfg.elevation[0]) * torch.rand(cfg.views, generator=gen)
    batch = ViewBatch(pts, orbit_cameras(az, el, cfg.distance, fov=cfg.fov, up=cfg.up), cfg.size,
                      auto_radius(pts, factor=cfg.radius_factor), torch.tensor(cfg.background), cfg.augs)
    batch.warps, batch.bright = sample_warps(cfg.views * cfg.augs, aug, gen)
    if aug.lighting:
        batch.lighting = sample_lighting(cfg.views * cfg.augs, aug, gen)
    with torch.no_grad():
        p0 = net(pts)
        colors0 = (1 - p0)[:, None] * gray + p0[:, None] * hl
        images0 = batch.render(colors0)
    grads: dict[str, torch.Tensor | None] = {}

    def clip_part() -> None:
        images = images0.clone().requires_grad_(True)
        (-scorer(images)).backward()
        grads["images"] = images.grad

    def render_part() -> None:
        colors = colors0.clone().requires_grad_(True)
        batch.render(colors).backward(grads["images"])
        grads["colors"] = colors.grad

    def field_part() -> None:
        p = net(pts)
        colors = (1 - p)[:, None] * gray + p[:, None] * hl
        opt.zero_grad()
        colors.backward(grads["colors"])
        opt.step()

    out: dict[str, list[float]] = {}
    for name, fn in (("clip", clip_part), ("render", render_part), ("field", field_part)):
        fn()
        samples = []
        for _ in range(repeat):
            t = time.perf_counter()
            fn()
            samples.append((time.perf_counter() - t) * 1e3)
        out[name] = samples
    return out


@benchmark("highlighter")
def highlighter(*, quick: bool = False) -> list[Result]:
    """Time per highlighter step on CPU (2048 and 10k points, ViT-B/32-sized CLIP, 2 views x 3 augmentations)."""
    import torch

    from affviz.benchmarks.pointnet2 import mug_cloud
    from affviz.models.clip_loader import clip_scorer, load_clip
    from affviz.models.highlighter import HighlightConfig

    load = [round(x, 2) for x in os.getloadavg()]
    threads = os.environ.get("AFFVIZ_BENCH_THREADS")
    old = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    steps, repeat = (3, 2) if quick else (10, 5)
    results: list[Result] = []
    try:
        t = time.perf_counter()
        clip = load_clip(clip_folder(), random_weights=True)
        load_s = time.perf_counter() - t
        t = time.perf_counter()
        scorer = clip_scorer(clip, PROMPT)
        text_ms = (time.perf_counter() - t) * 1e3
        cfg = HighlightConfig()   # the paper's best: 2 views x 3 augs, 224 px, depth 4, width 256, lr 1e-3
        base = {"views": cfg.views, "augs": cfg.augs, "size": cfg.size, "depth": cfg.depth, "width": cfg.width,
                "augmentation": cfg.augmentation, "clip": "ViT-B/32-sized, random weights",
                "threads": torch.get_num_threads(), "load": load}
        for n in SIZES:
            pts = mug_cloud(n)
            step_ms = _step_times(pts, scorer, cfg, steps)
            med = float(np.median(step_ms))
            results.append(Result(f"highlighter-step-{n}", "ms", step_ms, extra={
                **base, "points": n, "projected_500_steps_s": round(med * 500 / 1e3, 1),
                "projected_500_steps_min": round(med * 500 / 6e4, 2)}))
            results.append(Result(f"highlighter-500-steps-{n}", "s", [ms * 500 / 1e3 for ms in step_ms],
                                  extra={"points": n, "what": "projected: each timed step x 500 (the paper's run)"}))
            for part, samples in _parts(pts, scorer, cfg, repeat).items():
                results.append(Result(f"highlighter-{part}-{n}", "ms", samples, baseline=f"highlighter-step-{n}",
                                      extra={"points": n, "what": {
                                          "clip": "CLIP preprocess + image encoder on 6 images, fwd + bwd",
                                          "render": "render 2 views + 3 augmentations each, fwd + bwd",
                                          "field": "field fwd + colour blend + bwd + Adam step"}[part]}))
        results.append(Result("highlighter-clip-load", "ms", [load_s * 1e3],
                              extra={"one_time": "per model: build the ViT-B/32-sized CLIP from its config"}))
        results.append(Result("highlighter-text-encode", "ms", [text_ms],
                              extra={"one_time": "per run: the prompt through CLIP's text encoder"}))
    finally:
        torch.set_num_threads(old)
    return results
