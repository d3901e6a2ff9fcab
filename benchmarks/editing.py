"""Editing mode: the engine (one brush dab on a LASO-sized object, 2,048 points, and on a 100k-point scan), the
durable draft written after every operation, and a click in the browser to the recoloured ground-truth pane.

The object is a mug-like surface (open cylinder, bottom and a torus handle) and the brush radius is 5% of its size
(the bounding-box diagonal). One-time costs — KD-tree build, kNN graph, hidden-point removal — are reported apart.

``editing-draft-append-*``: ``Journal.put_draft`` of one channel (SQLite WAL, ``synchronous=FULL``: the commit is on
disk when it returns — one fsync), what every editing operation waits for, in a journal in the system's temporary
folder (``extra.folder``; a dataset on another disk gets that disk's fsync time). Target p95 <= 5 ms.

``editing-click-to-pane-2048``: ``affviz serve`` on a 2,048-point LASO folder in headless Chromium, Editing mode on:
from a click on the ground-truth pane (the page's ``pointerup``) to the browser's swap time of the first frame whose
ground-truth pane shows the dab (DevTools screencast, as ``viewer/question-roundtrip``). No target. Needs Chromium
and playwright, like the viewer benchmark; skipped (and said so) without them.
"""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from affviz.benchmarks import Result, benchmark, timed
from affviz.core.editing import Camera, PointIndex, UndoStack, box_select, brush, pick_ray, smooth, visible_mask


def mug(n: int, *, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) float32 points on a mug: side r=0.4 h=1, bottom disk, handle torus (R=0.25, r=0.05) at x=0.6."""
    side, bottom, handle = 2 * np.pi * 0.4 * 1.0, np.pi * 0.4**2, 4 * np.pi**2 * 0.25 * 0.05
    parts = rng.choice(3, size=n, p=np.array([side, bottom, handle]) / (side + bottom + handle))
    out = np.empty((n, 3))
    k = parts == 0
    a = rng.uniform(0, 2 * np.pi, k.sum())
    out[k] = np.c_[0.4 * np.cos(a), 0.4 * np.sin(a), rng.uniform(0, 1, k.sum())]
    k = parts == 1
    a, r = rng.uniform(0, 2 * np.pi, k.sum()), 0.4 * np.sqrt(rng.uniform(0, 1, k.sum()))
    out[k] = np.c_[r * np.cos(a), r * np.sin(a), np.zeros(k.sum())]
    k = parts == 2
    u, v = rng.uniform(0, 2 * np.pi, k.sum()), rng.uniform(0, 2 * np.pi, k.sum())
    tube = 0.25 + 0.05 * np.cos(v)
    out[k] = np.c_[0.6 + tube * np.cos(u), 0.05 * np.sin(v), 0.5 + tube * np.sin(u)]
    return out.astype(np.float32)


@benchmark("editing")
def editing(*, quick: bool = False) -> list[Result]:
    """Brush dab p50 (targets <= 5 ms at 2,048 points, <= 30 ms at 100k), with pick, box select and setup costs."""
    rng = np.random.default_rng(0)
    dabs = 50 if quick else 200
    results: list[Result] = []
    for n, target in ((2048, "<= 5 ms p50"), (100_000, "<= 30 ms p50")):
        pts = mug(n, rng=rng)
        tag = "2k" if n == 2048 else "100k"
        builds, knns = [], []
        for _ in range(3 if quick else 5):
            t = time.perf_counter()
            index = PointIndex(pts)
            builds.append((time.perf_counter() - t) * 1e3)
            t = time.perf_counter()
            _ = index.neighbors, index.graph  # both properties build on first read
            knns.append((time.perf_counter() - t) * 1e3)
        radius = 0.05 * index.size
        values = rng.random(n).astype(np.float32)
        centers = rng.integers(0, n, dabs)
        touched: list[int] = []

        # The closures below run within this iteration; their loop variables are bound as defaults all the same.
        def dab_loop(mode: str, session: UndoStack | None = None, *, values=values, centers=centers, index=index,
                     radius=radius, touched=touched):
            out = []
            v = values
            for c in centers:
                t = time.perf_counter()
                v, idx = brush(session.values if session else v, index, int(c), radius=radius, strength=0.5,
                               mode=mode)
                if session is not None:
                    session.apply(v, tool="brush", indices=idx)
                out.append((time.perf_counter() - t) * 1e3)
                touched.append(idx.size)
            return out

        dab_loop("set")                                                  # warm-up
        touched.clear()
        results.append(Result(f"editing-dab-set-{tag}", "ms", dab_loop("set"), target=target,
                              extra={"points": n, "radius": radius,
                                     "touched_median": float(np.median(touched))}))
        results.append(Result(f"editing-dab-smooth-{tag}", "ms", dab_loop("smooth"), target=target))
        session = UndoStack(values)
        samples = dab_loop("set", session)
        results.append(Result(f"editing-dab+undo-record-{tag}", "ms", samples, target=target,
                              extra={"history_bytes": session.nbytes}))
        results.append(Result(f"editing-index-build-{tag}", "ms", builds, extra={"one_time": True}))
        results.append(Result(f"editing-knn-graph-{tag}", "ms", knns, extra={"one_time": True, "k": index.k}))
        cam = Camera.look_at((2.0, -2.5, 1.8), index.center, fov=0.9, aspect=16 / 9)
        rays = [cam.ray(uv) for uv in rng.uniform(0.35, 0.65, (30 if quick else 100, 2))]
        it = iter(rays * 2)
        results.append(Result(f"editing-pick-{tag}", "ms", timed(lambda index=index, it=it: pick_ray(index, *next(it)),
                                                                 repeat=len(rays))))
        results.append(Result(f"editing-visible-{tag}", "ms",
                              timed(lambda index=index, cam=cam: visible_mask(index, cam), repeat=3 if quick else 5),
                              extra={"one_time": "per camera pose"}))
        results.append(Result(f"editing-box-select-{tag}", "ms",
                              timed(lambda index=index, cam=cam: box_select(index, (0.3, 0.3), (0.7, 0.7), camera=cam),
                                    repeat=10 if quick else 30)))
        results.append(Result(f"editing-smooth-channel-{tag}", "ms",
                              timed(lambda values=values, index=index: smooth(values, index, iterations=1),
                                    repeat=5 if quick else 20)))
        results.extend(_draft_append(values, tag, repeat=30 if quick else 200))
    results.extend(_click_to_pane(repeat=4 if quick else 10))
    return results


def _draft_append(values: np.ndarray, tag: str, *, repeat: int) -> list[Result]:
    """One durable draft write (what every operation waits for) of a label-like channel, and the disk's fsync floor
    (no durable write can be faster than one fsync)."""
    from affviz.store import Journal

    folder = Path(tempfile.mkdtemp(prefix="affviz-bench-drafts-"))
    try:
        journal = Journal(folder / "journal.sqlite")
        v = values.copy()
        v[v < 0.6] = 0.0    # labels are mostly zero with soft parts (compress like real ones)
        out = []
        for k in range(repeat + 5):
            v[k % v.size] = 1.0 - v[k % v.size]   # a new state each time, as a stroke leaves
            t = time.perf_counter()
            journal.put_draft("bench", "sample", "grasp", v, base_version=0, operations=k + 1, tool="brush")
            if k >= 5:
                out.append((time.perf_counter() - t) * 1e3)
        journal.close()
        floor = []          # the disk's own price of durability: write 4 kB + fsync, in the same folder
        with open(folder / "fsync", "wb") as f:
            for _ in range(repeat):
                t = time.perf_counter()
                f.write(b"\0" * 4096)
                f.flush()
                os.fsync(f.fileno())
                floor.append((time.perf_counter() - t) * 1e3)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return [Result(f"editing-fsync-floor-{tag}", "ms", floor, extra={"folder": tempfile.gettempdir()}),
            Result(f"editing-draft-append-{tag}", "ms", out, target="<= 5 ms p95",
                   baseline=f"editing-fsync-floor-{tag}",
                   extra={"points": int(values.size), "folder": tempfile.gettempdir(), "synchronous": "FULL"})]


def _click_to_pane(*, repeat: int) -> list[Result]:
    from affviz.benchmarks.viewer import (CHROMIUM, CHROMIUM_ARGS, VIEWPORT, _changed, _missing, _open_tab, _pixels,
                                          _Screencast, make_laso, serve_fixture)

    reason = _missing()
    if reason:
        print(f"editing: click-to-pane skipped: {reason}", file=sys.stderr)
        return []
    from playwright.sync_api import sync_playwright

    tmp = Path(tempfile.mkdtemp(prefix="affviz-bench-edit-"))
    proc = None
    try:
        make_laso(tmp / "laso", num_points=2048)
        proc, url = serve_fixture(tmp / "laso")
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            try:
                page = _open_tab(browser, url)
                trips = _clicks(page, repeat, VIEWPORT, _Screencast, _pixels, _changed)
            finally:
                browser.close()
        return [Result("editing-click-to-pane-2048", "ms", trips, extra={"points": 2048, "panes": 3})]
    finally:
        if proc is not None and proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=10)
        shutil.rmtree(tmp, ignore_errors=True)


def _clicks(page, repeat, viewport, Screencast, pixels, changed) -> list[float]:
    def checkbox(label: str, value: bool) -> None:
        box = page.locator(f"xpath=//label[normalize-space()='{label}']/following::input[@type='checkbox'][1]")
        if box.is_checked() != value:
            box.click()

    width = int(page.get_by_role("button", name="Next sample", exact=True).bounding_box()["x"]) - 30
    page.wait_for_timeout(2000)                   # the first answer is drawn
    checkbox("Edit labels", True)
    page.get_by_text("Click: dab").wait_for()
    checkbox("Visible points only", False)
    page.evaluate("document.addEventListener('pointerup', () => { window.__upT = performance.timeOrigin + "
                  "performance.now(); }, true)")
    cast = Screencast(page)
    page.wait_for_timeout(1500)
    # The ground-truth pane: the leftmost run of drawn columns in the middle band of the view.
    img = pixels(cast.frames[-1][1], width)
    drawn = (np.abs(img - img[0, 0]).max(axis=2) > 12)
    h = img.shape[0]
    band = drawn[h // 3: 2 * h // 3]
    cols = np.flatnonzero(band.sum(axis=0) > 0)
    gaps = np.flatnonzero(np.diff(cols) > 8)
    x0, x1 = cols[0], cols[gaps[0]] if gaps.size else cols[-1]
    rows = np.flatnonzero(drawn[:, x0:x1].sum(axis=1) > 2)
    cy = int(np.median(rows))
    rng = np.random.default_rng(0)
    trips = []
    for k in range(repeat + 1):                   # one warm-up
        x = int(x0 + (x1 - x0) * rng.uniform(0.3, 0.7))
        y = int(cy + (x1 - x0) * rng.uniform(-0.15, 0.15))
        page.mouse.move(x, y)
        page.wait_for_timeout(400)
        before = pixels(cast.frames[-1][1], width)[:, x0:x1]
        seen = len(cast.frames)
        page.mouse.click(x, y)
        t_up = page.evaluate("window.__upT") / 1e3
        deadline, hit = time.monotonic() + 30, None
        while hit is None:
            page.wait_for_timeout(30)
            for ts, data in cast.frames[seen:]:
                if ts >= t_up and changed(before, pixels(data, width)[:, x0:x1]) >= 15:
                    hit = ts
                    break
            seen = len(cast.frames)
            if time.monotonic() > deadline:
                raise RuntimeError("the ground-truth pane never changed after a click")
        if k:
            trips.append((hit - t_up) * 1e3)
        page.get_by_role("button", name="Undo", exact=True).click()   # back, so the next dab changes pixels
        page.wait_for_timeout(600)
    cast.stop()
    return trips
