"""2D samples (pictures, their points their pixels) on the server: switching image, recolouring, a brush dab and the
magic wand, on a 640 x 480 image of a UMD-layout dataset written to a temporary folder (JPEG + ``_label.mat``).

``image2d-switch-640x480``: what "Next sample" costs the server for a picture before anything is sent: read the
sample (``Dataset.sample``, its cache emptied first, as for an image not among the last 64 shown: the ``.mat`` and
the soft channels), decode its RGB (``core.images.read_image``, as the tab's ``_photo_of``), normalise its pixel
grid for display (``app.panes.normalise(picture=True)``) and compute the ground-truth pane's colours (the viewer's
``Panes.colors_of``: the colour map blended over the photo). Target (the issue): <= 30 ms.

``image2d-recolour-640x480``: a new value array (a model's answer, an edit) -> that pane's colours. Target <= 30 ms.

``image2d-dab-r20-640x480``: one dab of the core brush (``core.editing.brush``, mode "set", smooth falloff) of radius
20 pixels (~1,250 pixels touched) on the 307,200-point grid, the KD-tree ball lookup included, plus recording it on
the channel's undo stack. Target <= 10 ms. The KD-tree (``PointIndex``) is built once per opened channel and reported
apart (``image2d-index-build``), as is the dab followed by recolouring the pane (no target: what a dab waits for).
``image2d-dab-smooth-r20``: a smooth dab (the mean of each pixel's 8 neighbours: ``PointIndex(k=8)``, whose kNN
build, ``image2d-index+knn-build-k8``, is one time per opened channel).

``image2d-fill-*``: the magic wand (``core.editing.select_similar_color``) from a pixel of the object, tolerance 30:
RGB distance contiguous (4-connected) and anywhere, CIELAB ΔE with the image's Lab computed once
(``image2d-lab-convert``, one time per image). No target in the issue.

Times are server-side wall times in ms, median of the repeats after a warm-up; ``extra.load`` is the machine's load
average when the benchmark ran (a busy 2-core machine inflates everything).
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from affviz.benchmarks import Result, benchmark, timed

H, W = 480, 640


def make_umd(root: Path, *, images: int = 4, seed: int = 0) -> list[Path]:
    """A UMD-layout folder (``tools/knife_01/knife_01_<frame>_rgb.jpg`` + ``_label.mat`` with ``gt_label``) of
    ``images`` 640 x 480 pictures: a knife-like object (blade: cut, handle: grasp) on a shaded, noisy background."""
    import scipy.io
    from PIL import Image

    folder = root / "tools" / "knife_01"
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0:H, 0:W]
    out = []
    for k in range(images):
        rgb = np.empty((H, W, 3), np.float32)
        rgb[..., 0] = 120 + 60 * cols / W
        rgb[..., 1] = 110 + 40 * rows / H
        rgb[..., 2] = 100.0
        gt = np.zeros((H, W), np.uint8)
        top = 180 + 10 * k
        blade = (rows >= top) & (rows < top + 60) & (cols >= 100) & (cols < 380)
        handle = (rows >= top + 5) & (rows < top + 55) & (cols >= 380) & (cols < 540)
        gt[blade], gt[handle] = 2, 1
        rgb[blade] = (190, 195, 200)
        rgb[handle] = (60, 35, 20)
        rgb += rng.normal(0.0, 4.0, rgb.shape)
        stem = folder / f"knife_01_{k + 1:08d}"
        Image.fromarray(np.clip(rgb, 0, 255).astype(np.uint8)).save(f"{stem}_rgb.jpg", quality=90)
        scipy.io.savemat(f"{stem}_label.mat", {"gt_label": gt})
        out.append(Path(f"{stem}_rgb.jpg"))
    return out


def pane_colors(photo: np.ndarray | None, values: np.ndarray) -> np.ndarray:
    """The viewer's colours of a "scores" pane showing ``values`` over ``photo`` ((N, 3) uint8): its own
    ``Panes.colors_of`` (overlay by the colour map, blended over the photo by the value), called without a browser."""
    from affviz.app.panes import Panes, Style, View

    host = SimpleNamespace(_photo=photo, _overlay_of=Panes._overlay_of)
    return Panes.colors_of(host, View("gt", "Ground truth", values), Style())  # type: ignore[arg-type]


@benchmark("2d")
def image2d(*, quick: bool = False) -> list[Result]:
    """Switch image, recolour, brush dab and fill on a 640 x 480 picture (targets <= 30 / <= 30 / <= 10 ms)."""
    from affviz.app.panes import normalise
    from affviz.core.editing import PointIndex, UndoStack, brush, rgb_to_lab, select_similar_color
    from affviz.core.images import read_image
    from affviz.formats import open_dataset

    repeat = 10 if quick else 40
    load = [round(x, 2) for x in os.getloadavg()]
    tmp = Path(tempfile.mkdtemp(prefix="affviz-bench-2d-"))
    try:
        make_umd(tmp / "umd", images=4)
        ds = open_dataset(tmp / "umd")
        ids = list(ds.ids)
        turn = iter(range(10**9))

        def switch():
            sid = ids[next(turn) % len(ids)]
            cache = getattr(ds, "_cache", None)
            if cache is not None:
                cache.clear()   # a cold read, as for an image not shown lately (clearing a dict: ~1 us)
            s = ds.sample(sid)
            photo = read_image(s.grid.path).reshape(-1, 3)
            normalise(s.points, picture=True)
            gt = s.labels.get("cut", np.zeros(s.num_points, np.float32))
            return pane_colors(photo, gt)

        switch_ms = timed(switch, repeat=repeat, warmup=2)
        s = ds.sample(ids[0])
        assert s.grid is not None and s.num_points == H * W   # the picture the rest works on
        rgb = read_image(s.grid.path)
        photo = rgb.reshape(-1, 3)
        read_ms = timed(lambda: ds.sample(ids[0]), repeat=repeat, warmup=1)            # cached: for comparison
        decode_ms = timed(lambda: read_image(s.grid.path), repeat=repeat, warmup=1)

        rng = np.random.default_rng(0)
        answers = [rng.random(H * W, dtype=np.float32) for _ in range(4)]
        it = iter(answers * (repeat + 2))
        recolour_ms = timed(lambda: pane_colors(photo, next(it)), repeat=repeat, warmup=2)

        builds = timed(lambda: PointIndex(s.points), repeat=2 if quick else 3)
        index = PointIndex(s.points)
        stack = UndoStack(s.labels["cut"])
        centres = rng.integers(0, H * W, repeat + 5)
        ci = iter(centres)

        def dab():
            new, idx = brush(stack.values, index, int(next(ci)), radius=20.0, strength=0.5, mode="set")
            stack.apply(new, tool="brush", indices=idx)
            return idx

        dab_ms = timed(dab, repeat=repeat, warmup=5)
        touched = brush(stack.values, index, H * W // 2 + W // 2, radius=20.0)[1].size
        cj = iter(rng.integers(0, H * W, repeat + 5))

        def dab_and_recolour():
            new, idx = brush(stack.values, index, int(next(cj)), radius=20.0, strength=0.5, mode="set")
            stack.apply(new, tool="brush", indices=idx)
            return pane_colors(photo, stack.values)

        dab_pane_ms = timed(dab_and_recolour, repeat=repeat, warmup=5)
        knn_ms = timed(lambda: PointIndex(s.points, k=8).prepare(), repeat=1)
        index8 = PointIndex(s.points, k=8).prepare()   # the 8-neighbourhood: what a smooth dab averages on a picture
        ck = iter(rng.integers(0, H * W, repeat + 5))
        smooth_ms = timed(lambda: brush(stack.values, index8, int(next(ck)), radius=20.0, strength=0.5,
                                        mode="smooth"), repeat=repeat, warmup=5)

        seed = (200 + 30, 240)   # a blade pixel (row, col)
        lab = rgb_to_lab(rgb)
        region = select_similar_color(rgb, seed, tolerance=30)
        fills = {
            "rgb": timed(lambda: select_similar_color(rgb, seed, tolerance=30), repeat=repeat, warmup=2),
            "rgb-anywhere": timed(lambda: select_similar_color(rgb, seed, tolerance=30, contiguous=False),
                                  repeat=repeat, warmup=2),
            "lab": timed(lambda: select_similar_color(rgb, seed, tolerance=30, distance="lab", lab=lab),
                         repeat=repeat, warmup=2),
        }
        lab_ms = timed(lambda: rgb_to_lab(rgb), repeat=5 if quick else 10, warmup=1)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    size = {"pixels": H * W, "load": load}
    results = [
        Result("image2d-switch-640x480", "ms", switch_ms, target="<= 30 ms", extra=size),
        Result("image2d-read-sample-cached", "ms", read_ms, extra={"note": "Dataset cache hit"}),
        Result("image2d-decode-jpeg", "ms", decode_ms),
        Result("image2d-recolour-640x480", "ms", recolour_ms, target="<= 30 ms", extra=size),
        Result("image2d-dab-r20-640x480", "ms", dab_ms, target="<= 10 ms",
               extra={**size, "radius_px": 20, "touched": int(touched)}),
        Result("image2d-dab+recolour", "ms", dab_pane_ms),
        Result("image2d-dab-smooth-r20", "ms", smooth_ms, extra={"k": 8}),
        Result("image2d-index+knn-build-k8", "ms", knn_ms, extra={"one_time": "per opened channel, before smoothing"}),
        Result("image2d-index-build", "ms", builds, extra={"one_time": "per opened channel"}),
    ]
    for name, samples in fills.items():
        results.append(Result(f"image2d-fill-{name}", "ms", samples,
                              extra={"tolerance": 30, "selected": int(region.sum())}))
    results.append(Result("image2d-lab-convert", "ms", lab_ms, extra={"one_time": "per image"}))
    return results
