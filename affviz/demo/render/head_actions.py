"""Planners of a head: wearing a hat, headphones on the ears (``listen``), watching a screen (``display``)."""
from __future__ import annotations

import math

import numpy as np

from .geometry import UP, azimuth_of, horizontal, perpendicular_pair, principal_axes, unit
from .person import add_head
from .viewpoint import choose_view

HEAD_RADIUS = 0.082


def _two_clusters(P):
    """The centres of two compact, well separated halves of the region (ear cups), or None."""
    c, w, E = principal_axes(P)
    t = (P - c) @ E[0]
    A, B = P[t < 0], P[t >= 0]
    if len(A) < 4 or len(B) < 4:
        return None
    gap = np.linalg.norm(A.mean(0) - B.mean(0))
    spread = max(np.sqrt(np.linalg.eigvalsh(np.cov(A.T)).max()), np.sqrt(np.linalg.eigvalsh(np.cov(B.T)).max()))
    return (A.mean(0), B.mean(0)) if gap > 0.09 and gap > 3.0 * spread else None


def _plan_on_ears(scene, ends):
    """Re-pose the object so its two ``ends`` sit on the ears of a head (headphones)."""
    mesh = scene.mesh
    a, b = ends
    mid = (a + b) / 2
    e = unit(b - a)
    up = mesh.centre - mid
    up = up - e * (up @ e)
    up = unit(up) if np.linalg.norm(up) > 1e-4 else perpendicular_pair(e, hint=UP)[0]
    # re-pose: ear axis horizontal (x), head up = +z, head centre at the origin's height 1.6 m
    fwd = np.cross(up, e)
    M = np.stack([e, fwd, up])    # rows: new x, y, z expressed in old coordinates
    scene.repose(M, -M @ mid + np.array([0, 0, 1.6]))
    hc = np.array([0, 0, 1.6])
    half = np.linalg.norm(b - a) / 2
    scale = float(np.clip((half - 0.02) / 0.075, 0.8, 1.2))
    facing = np.array([0, 1.0, 0]) if scene.rng.random() < 0.5 else np.array([0, -1.0, 0])
    choose_view(scene, az_center=azimuth_of(facing), az_span=50, els=(0, 12), min_sep=20)
    add_head(scene.capsules, scene.look, hc - UP * 0.01, facing, UP, scene.new_group(), scale)
    scene.frame_points.append(np.array([hc - UP * 0.22, hc + UP * 0.12]))


def plan_wear(scene):
    """A head with face, neck and shoulders under the hat, the crown's lower edge at the forehead, facing the visor
    if there is one; two opposite contact clusters, ``listen``, and objects with no closed crown over the middle
    (headphones lying flat) go on the ears."""
    mesh, contact = scene.mesh, scene.contact
    clusters = _two_clusters(contact)
    if clusters is not None or scene.affordance == "listen":
        if clusters is None:
            c, w, E = principal_axes(contact)
            clusters = (c - E[0] * 0.08, c + E[0] * 0.08)
        return _plan_on_ears(scene, clusters)
    samples = mesh.samples
    top = mesh.hi[2]
    crown = samples[samples[:, 2] > mesh.lo[2] + 0.6 * mesh.height]
    cxy = np.median(crown[:, :2], 0) if len(crown) else mesh.centre[:2]
    width = float(np.ptp(samples[:, :2], axis=0).max())
    column = samples[np.linalg.norm(samples[:, :2] - cxy, axis=1) < 0.12 * width]
    if len(column) == 0 or column[:, 2].max() < mesh.lo[2] + 0.85 * mesh.height:
        # no closed crown over the middle (headphones lying flat): put the two ends of the object on the ears
        c, w, E = principal_axes(samples)
        t = (samples - c) @ E[0]
        ends = (samples[t < 0.7 * t.min()].mean(0), samples[t > 0.7 * t.max()].mean(0))
        return _plan_on_ears(scene, ends)
    # a visor: the direction in which the lower part reaches out furthest, if clearly further than elsewhere
    low = samples[samples[:, 2] < mesh.lo[2] + 0.35 * mesh.height]
    v = low[:, :2] - cxy
    ang = ((np.arctan2(v[:, 1], v[:, 0]) + np.pi) / (2 * np.pi) * 16).astype(int) % 16
    rad = np.linalg.norm(v, axis=1)
    mx = np.array([rad[ang == k].max() if (ang == k).any() else 0 for k in range(16)])
    facing = None
    if mx.max() > 1.35 * np.median(mx) and mx.max() > 0.06:
        k = int(np.argmax(mx))
        t = (k + 0.5) / 16 * 2 * np.pi - np.pi
        facing = np.array([math.cos(t), math.sin(t), 0.0])
    if facing is None:
        facing = unit(np.r_[scene.rng.normal(size=2), 0])
    rh = HEAD_RADIUS
    # the crown's lower edge at the forehead (eyes just below it), but the head reaching into the crown
    hc_z = max(mesh.lo[2] - 0.03, top - 0.012 - 0.018 - rh - 0.06)
    hc = np.array([cxy[0], cxy[1], hc_z])
    # no floor: the shoulders stand on an invisible body
    choose_view(scene, az_center=azimuth_of(facing), az_span=55, els=(4, 14, 24), min_sep=20,
                weight=lambda az, el: 0.5 + 0.5 * math.cos(math.radians(az - azimuth_of(facing))))
    add_head(scene.capsules, scene.look, hc, facing, UP, scene.new_group(), 1.0, hair=True)
    scene.frame_points.append(np.array([hc - UP * 0.24, hc + UP * 0.1]))


def plan_display(scene):
    """A head and shoulders facing the screen at a viewing distance that grows with the screen size, seen from
    behind-and-beside it."""
    mesh, contact = scene.mesh, scene.contact
    c, w, E = principal_axes(contact)
    n = E[2]
    if abs(n[2]) > 0.9:
        n = unit(horizontal(E[1]))
    # the screen's face is the side from which its points are seen
    scores = []
    for sg in (1, -1):
        scene.look_from(unit(n * sg + UP * 0.2))
        scores.append(scene.visible(contact).mean())
    n = n if scores[0] >= scores[1] else -n
    nh = unit(horizontal(n)) if np.linalg.norm(horizontal(n)) > 0.2 else perpendicular_pair(UP)[0]
    width = 2 * math.sqrt(w[0]) * 1.7 + 1e-3
    D = float(np.clip(1.4 * width, 0.45, 1.7))
    side = 1.0 if scene.view % 2 == 0 else -1.0
    lat = np.cross(nh, UP)
    head = c + nh * D + lat * side * (0.12 + 0.15 * width) + UP * 0.06
    floor = mesh.lo[2]
    if head[2] - floor < 0.25:
        head[2] = floor + 0.3
    look_dir = unit(c - head)
    add_head(scene.capsules, scene.look, head, horizontal(look_dir), UP, scene.new_group(), 1.0)
    # seen from behind the viewer's shoulder, 40-60 degrees off the screen axis
    th = math.radians(scene.rng.uniform(24, 40) if width > 0.5 else scene.rng.uniform(42, 58))
    el = math.radians(scene.rng.uniform(10, 20))
    d = unit(nh * math.cos(th) + lat * side * math.sin(th))
    scene.look_from(unit(d * math.cos(el) + UP * math.sin(el)))
    scene.frame_points.append(np.array([head + UP * 0.1, head - UP * 0.2, head - lat * 0.2, head + lat * 0.2]))
    scene.floor = floor if D < 0.9 else None
