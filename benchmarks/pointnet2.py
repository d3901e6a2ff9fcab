"""PointNet++ core: affviz's vectorised encoder + fp3/fp2/fp1 against the slow loop-based reference, in one run.

One 2048-point sample (the surface of a mug-like shape normalised to the unit sphere, as the datasets' objects), eval
mode, no grad, 2 CPU threads, every FPS starting at index 0; the two are called alternately so that both see the same
machine load. Target (docs/models.md §5): several times faster than the reference (which takes 230-270 ms here).
"""
from __future__ import annotations

import time

import numpy as np

from affviz.benchmarks import Result, benchmark


def mug_cloud(n: int = 2048, *, seed: int = 0) -> np.ndarray:
    """(n, 3) float32 points on a cup (side, bottom) with a handle, centred and scaled into the unit sphere."""
    rng = np.random.default_rng(seed)
    parts = []
    n_side, n_bottom = int(n * 0.6), int(n * 0.15)
    n_handle = n - n_side - n_bottom
    t, h = rng.uniform(0, 2 * np.pi, n_side), rng.uniform(-0.5, 0.5, n_side)
    parts.append(np.stack([0.4 * np.cos(t), 0.4 * np.sin(t), h], 1))
    r, t = 0.4 * np.sqrt(rng.uniform(0, 1, n_bottom)), rng.uniform(0, 2 * np.pi, n_bottom)
    parts.append(np.stack([r * np.cos(t), r * np.sin(t), np.full(n_bottom, -0.5)], 1))
    u, v = rng.uniform(-np.pi / 2, np.pi / 2, n_handle), rng.uniform(0, 2 * np.pi, n_handle)
    ring = 0.25 + 0.05 * np.cos(v)
    parts.append(np.stack([0.4 + ring * np.cos(u), 0.05 * np.sin(v), ring * np.sin(u)], 1))
    pts = np.concatenate(parts)
    pts = pts[rng.permutation(n)]
    pts -= pts.mean(0)
    pts /= np.linalg.norm(pts, axis=1).max()
    return pts.astype(np.float32)


@benchmark("pointnet2")
def pointnet2(*, quick: bool = False) -> list[Result]:
    """Encoder (sa1/sa2/sa3) + fp3/fp2/fp1, one sample, ms per sample, reference and affviz interleaved."""
    from affviz.models._reference_pointnet2 import BenchmarkPair

    pair = BenchmarkPair(mug_cloud(), threads=2)
    try:
        repeat, warmup = (5, 1) if quick else (20, 2)
        ref, fast = [], []
        for i in range(warmup + repeat):
            t0 = time.perf_counter()
            pair.reference()
            t1 = time.perf_counter()
            pair.fast()
            t2 = time.perf_counter()
            if i >= warmup:
                ref.append((t1 - t0) * 1e3)
                fast.append((t2 - t1) * 1e3)
    finally:
        pair.close()
    extra = {"points": 2048, "threads": 2, "max_abs_diff": pair.max_abs_diff}
    return [
        Result("pointnet2-reference", "ms", ref, extra=dict(extra, what="loop-based reference layers")),
        Result("pointnet2", "ms", fast, baseline="pointnet2-reference", target="several times faster (<= 0.33x)",
               extra=dict(extra, what="affviz.models.pointnet2")),
    ]
