"""Choosing the viewpoint: candidate orbit directions ranked by how much of the contact region they show."""
from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from .camera import Camera, orbit_direction
from .raster import splat_depth


def choose_view(scene, azs=None, els=(12, 28, 45), az_center=None, az_span=None, weight=None, min_sep=35.0,
                profile=0.0):
    """Pick the viewpoint and set it on ``scene``: returns (azimuth, elevation) in degrees.

    Candidates (azimuths ``azs``, or 7 within ``az_span`` of ``az_center``, or every 30 degrees; times the elevations
    ``els``) are ranked by how much of the contact region is seen (visible contact points per coarse image cell,
    dilated, plus the spread of their projection); ``profile`` > 0 favours views where the region sticks out beside
    the object (a mug handle in profile); ``weight(az, el)`` multiplies the score. ``scene.view`` indexes a short
    list of diverse good ones (at least ``min_sep`` degrees apart), then the direction is jittered by the scene's
    generator."""
    m, P = scene.mesh, scene.contact
    if azs is None:
        if az_center is None:
            azs = np.arange(0, 360, 30.0) + 15
        else:
            azs = az_center + np.linspace(-az_span, az_span, 7)
    cands, cells_l, spread_l, off_l = [], [], [], []
    R = m.diagonal / 2
    G = 36   # coarse image size
    pc = P.mean(0)
    for el in els:
        for az in azs:
            d = orbit_direction(az, el)
            cam = Camera(m.centre + d * 3 * R, m.centre, G).fit(m.corners(), 0.04)
            zb = splat_depth(cam, m.dense_samples)
            x, y, z = cam.project(P)
            xi, yi = np.clip(x.astype(int), 0, G - 1), np.clip(y.astype(int), 0, G - 1)
            iz = zb[yi, xi]
            zs = np.where(iz > 0, 1 / np.maximum(iz, 1e-9), np.inf)
            v = z <= zs + 0.02 * m.diagonal
            occ = np.zeros((G, G), bool)
            occ[yi[v], xi[v]] = True
            cells_l.append(ndimage.binary_dilation(occ).sum() if v.any() else 0)
            q = np.stack([x[v], y[v]], 1)
            spread_l.append(math.sqrt(math.sqrt(max(np.linalg.det(np.cov(q.T)), 0))) if v.sum() > 3 else 0.0)
            off_l.append(np.linalg.norm(cam.pixels(pc) - cam.pixels(m.centre)) / G)
            cands.append((az, el, d))

    def normalised(a):
        return np.asarray(a, np.float64) / max(np.max(a), 1e-9)

    score = 0.5 * normalised(cells_l) + 0.5 * normalised(spread_l)
    if profile:
        score = score * (1 - profile + profile * normalised(off_l))
    if weight is not None:
        score = score * np.array([weight(az, el) for az, el, _ in cands])
    order = np.argsort(-score, kind="stable")
    chosen: list[int] = []
    for i in order:
        if score[i] < 0.55 * score[order[0]] and len(chosen) >= 2:
            break
        if all(math.degrees(math.acos(np.clip(cands[i][2] @ cands[j][2], -1, 1))) >= min_sep for j in chosen):
            chosen.append(i)
        if len(chosen) >= 4:
            break
    az, el, _ = cands[chosen[scene.view % len(chosen)]]
    az += scene.rng.normal(0, 5)
    el = float(np.clip(el + scene.rng.normal(0, 3), -5, 85))
    scene.look_from(orbit_direction(az, el))
    return az, el
