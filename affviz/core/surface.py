"""Points sampled on a triangle mesh's surface: the one sampler of the native format's mesh-only samples and the demo.

Written out (instead of ``trimesh.sample``) so the points depend only on numpy's PCG64 ``random()`` stream for a
seed: stored labels index these points, so the same mesh and seed must give the same points on every machine.
"""
from __future__ import annotations

import numpy as np

__all__ = ["sample_surface"]


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int, *, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points uniformly (by area) on the surface, deterministic for a seed.

    Returns the points (count, 3) float64 and the triangle each lies on (count,) int. Raises ``ValueError`` when the
    mesh has no surface area (no triangles, only degenerate ones, or NaN vertices).
    """
    v = np.asarray(vertices, dtype=np.float64)
    tri = v[np.asarray(faces, dtype=np.int64)]
    a, ab, ac = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    area = 0.5 * np.linalg.norm(np.cross(ab, ac), axis=1)
    total = float(area.sum()) if len(area) else 0.0
    if not np.isfinite(total) or total <= 0:
        raise ValueError("the mesh has no surface area (no triangles, or NaN vertices)")
    rng = np.random.default_rng(seed)
    face = np.searchsorted(np.cumsum(area) / total, rng.random(count), side="right").clip(0, len(area) - 1)
    u, w = rng.random(count), rng.random(count)
    fold = u + w > 1  # fold the far half of the parallelogram back into the triangle
    u[fold], w[fold] = 1 - u[fold], 1 - w[fold]
    return a[face] + u[:, None] * ab[face] + w[:, None] * ac[face], face
