"""Where and how a hand acts: a point of the contact region, the bar a hand closes around, and hand placements
scored against the viewpoint's depth map (fingers and palm seen, forearm clear of the object and not pointing at
the camera, reaching toward the nearest image border, not covering the object)."""
from __future__ import annotations

import math

import numpy as np

from .geometry import UP, perpendicular_pair, principal_axes, unit
from .hand import PALM, PALM_RADIUS, HandPose, capsule_keypoints, hand_capsules, index_tip, wrap_frame


def action_point(scene, w_out=1.0, w_up=0.0, w_cen=0.6, w_front=0.3, w_protr=0.0, points=None):
    """A contact point to act on: visible, on the region's outer side, (optionally) high / protruding / central.

    Terms are in units of the region's size: ``w_out`` favours the side of the region away from the object centre
    (the outer bar of a handle), ``w_cen`` the middle of the region, ``w_up`` height, ``w_front`` the camera side,
    ``w_protr`` points standing out of the region's plane (a handle on a door)."""
    mesh = scene.mesh
    candidates = scene.visible_contact if points is None else points
    centre = candidates.mean(0)
    rs = max(float(np.sqrt(((candidates - centre) ** 2).sum(1).mean())), 1e-3)
    sc = -w_cen * np.linalg.norm(candidates - centre, axis=1) / rs
    off = centre - mesh.centre
    if np.linalg.norm(off) > 0.3 * rs:
        sc += w_out * ((candidates - centre) @ unit(off)) / rs
    sc += w_up * (candidates[:, 2] - centre[2]) / rs
    sc += w_front * 0.3 * ((candidates - centre) @ scene.view_dir) / rs
    if w_protr:
        _, _, E = principal_axes(candidates)
        n = E[2] if E[2] @ scene.view_dir >= 0 else -E[2]
        pr = (candidates - centre) @ n
        sc += w_protr * pr / max(np.ptp(pr), 1e-6)
    return candidates[int(np.argmax(sc))]


def bar_near(scene, p, radius=0.022):
    """Bar through the contact points near ``p``: centre, axis, radius.

    The axis is the direction the surface normals around ``p`` are perpendicular to (a cylinder's axis); on flat
    patches (normals all alike) it falls back to the patch's longest direction."""
    contact = scene.contact
    rho = radius
    near = contact[np.linalg.norm(contact - p, axis=1) < 0.06]
    if len(near) >= 4:      # small parts (an espresso cup's handle): a smaller neighbourhood
        rho = float(np.clip(0.3 * np.ptp(near, axis=0).max(), 0.007, rho))
    rho0 = rho
    while True:
        nearby = contact[np.linalg.norm(contact - p, axis=1) < rho]
        if len(nearby) >= 8 or rho > 0.1:
            break
        rho *= 1.4
    if len(nearby) < 3:
        nearby = contact[np.argsort(np.linalg.norm(contact - p, axis=1))[:8]]
    centre, w, E = principal_axes(nearby)
    around = contact[np.linalg.norm(contact - p, axis=1) < float(np.clip(1.6 * max(rho, rho0), 0.01, 0.035))]
    _, j = scene.mesh.sample_tree.query(around, k=3)
    nn = scene.mesh.sample_normals[j.ravel()]
    lam, ev = np.linalg.eigh(nn.T @ nn / len(nn))
    axis = ev[:, 0] if lam[1] > 0.12 * lam[2] else E[0]
    bar_radius = float(np.median(np.linalg.norm(np.cross(nearby - centre, axis), axis=1)))
    # a bar seen from one side only: push the centre inside the surface by the radius
    if np.linalg.norm(np.cross(nearby - centre, axis), axis=1).max() < 0.004 or w[1] < 1e-6:
        centre = centre - scene.normal_at(centre) * 0.006
    return centre, unit(axis), float(np.clip(bar_radius, 0.006, 0.05))


def body_bar(scene, z):
    """Vertical bar around the object's body at height ``z``: centre, axis, radius."""
    m = scene.mesh
    sl = np.abs(m.samples[:, 2] - z) < max(0.01, 0.04 * m.height)
    Q = m.samples[sl] if sl.sum() >= 10 else m.samples
    cxy = np.median(Q[:, :2], 0)
    d = np.linalg.norm(Q[:, :2] - cxy, axis=1)
    d = d[d < 1.5 * np.median(d) + 1e-4]
    r = float(np.percentile(d, 75)) if len(d) else m.diagonal / 4
    return np.array([cxy[0], cxy[1], z]), UP.copy(), float(np.clip(r, 0.006, 0.2))


def surrounds_vertical_axis(scene):
    """Does the region go all round the vertical axis as a tube (bottle body, mug body, neck)?"""
    P, m = scene.contact, scene.mesh
    cxy = np.median(P[:, :2], 0)
    v = P[:, :2] - cxy
    rad = np.linalg.norm(v, axis=1)
    ang = np.arctan2(v[:, 1], v[:, 0])
    cover = np.unique(((ang + np.pi) / (2 * np.pi) * 12).astype(int) % 12).size / 12
    mr = np.median(rad)
    ring = np.std(rad) < 0.35 * mr
    w = np.linalg.eigvalsh(np.cov(v.T)) if len(v) > 2 else np.array([0.0, 1.0])
    iso = w[0] > 0.4 * w[1]
    tube = np.ptp(P[:, 2]) > 0.6 * mr and ring and iso
    central = np.linalg.norm(cxy - m.centre[:2]) < 0.35 * max(mr, 1e-3) + 0.01
    return cover >= 0.9 and tube and central and mr < 0.25


def best_hand(scene, candidates, prefs, bonus=None):
    """Score candidate hand placements at once; the best one (visible, clear of the object, arm toward a border).

    ``prefs`` weighs: ``outward`` (arm away from the object in the picture), ``noup`` (against arms rising in the
    picture), ``up`` (forearm pointing up), ``toward`` (a direction for the forearm), ``cover`` (against hiding the
    object), ``hand`` (the look's handedness)."""
    local_keys, part = capsule_keypoints(candidates[0].capsules)
    origins = np.stack([h.origin for h in candidates])
    across = np.stack([h.across * h.mirror for h in candidates])
    fingers = np.stack([h.fingers for h in candidates])
    back = np.stack([h.back for h in candidates])
    forearms_local = np.stack([h.forearm_local for h in candidates])
    n, k = len(candidates), len(local_keys)
    world_keys = (origins[:, None] + local_keys[None, :, 0:1] * across[:, None]
                  + local_keys[None, :, 1:2] * fingers[:, None] + local_keys[None, :, 2:3] * back[:, None])
    wrist = origins + 0.004 * fingers
    forearm = unit(forearms_local[:, 0:1] * across + forearms_local[:, 1:2] * fingers + forearms_local[:, 2:3] * back)
    mesh = scene.mesh
    vis = scene.visible(world_keys.reshape(-1, 3), tol=0.004 + 0.004 * mesh.diagonal).reshape(n, k)
    fing = part != PALM
    score = 1.3 * vis[:, fing].mean(1) + 0.9 * vis[:, ~fing].mean(1)
    arm = wrist[:, None] + forearm[:, None] * np.linspace(0.04, 0.4, 9)[None, :, None]
    da, _ = mesh.sample_tree.query(arm.reshape(-1, 3))
    score -= 3.0 * (da.reshape(n, -1) < 0.034).mean(1)
    dp, _ = mesh.sample_tree.query(world_keys[:, ~fing].reshape(-1, 3))
    score -= 1.5 * (dp.reshape(n, -1) < 0.004).mean(1)
    t = forearm @ scene.view_camera.forward
    score -= 2.2 * np.clip(-t - 0.35, 0, None) + 1.2 * np.clip(t - 0.6, 0, None)
    p0 = scene.view_camera.pixels(wrist)
    g = scene.view_camera.pixels(wrist + 0.15 * forearm) - p0
    g = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-9)
    o = p0 - scene.view_camera.pixels(mesh.centre)
    o = o / np.maximum(np.linalg.norm(o, axis=1, keepdims=True), 1e-9)
    score += prefs.get("outward", 0.6) * (g * o).sum(1)
    score -= prefs.get("noup", 0.5) * np.clip(-g[:, 1] - 0.3, 0, None)
    score += prefs.get("up", 0.0) * forearm[:, 2]
    if "toward" in prefs:
        score += 2.0 * (forearm @ prefs["toward"])
    # do not hide the object: share of its visible surface the hand covers in the picture
    if prefs.get("cover", 1.5):
        S = mesh.samples[::max(1, len(mesh.samples) // 300)]
        S = S[scene.visible(S)][:160]
        if len(S):
            cam = scene.view_camera
            o2, oz = cam.pixels(S).astype(np.float32), cam.to_camera(S)[:, 2]
            kk = world_keys[:, ::2]
            k2 = cam.pixels(kk).astype(np.float32)
            kz = cam.to_camera(kk.reshape(-1, 3))[:, 2].reshape(kk.shape[:2])
            rad = (cam.focal * 0.012 / np.maximum(kz, 1e-3)).astype(np.float32)
            d2 = ((k2[:, :, None, :] - o2[None, None]) ** 2).sum(-1)
            cov = ((d2 < (rad ** 2)[..., None]) & (kz[..., None] < oz[None, None])).any(1)
            score -= prefs.get("cover", 1.5) * cov.mean(1)
    mir = np.array([h.mirror for h in candidates])
    score += prefs.get("hand", 0.15) * ((mir > 0) == scene.look.right_handed)
    score += 0.15 * scene.rng.random(n)
    if bonus is not None:
        score += bonus
    return candidates[int(np.argmax(score))]


def wrap_hand(scene, centre, axis, radius, prefs=None, palm_dirs=None, n_u=12):
    """The best 'wrap' hand closed around the bar (``centre``, ``axis``, ``radius``).

    Candidates: palm directions ``palm_dirs`` (default: ``n_u`` around the axis), both knuckle directions, the
    ``prefs["mirror"]`` hands, a few forearm directions; ``prefs["out"]`` favours the back of the hand facing away
    from the object's centre."""
    prefs = prefs or {}
    capsules, bar = hand_capsules("wrap", radius)
    if palm_dirs is None:
        e1, e2 = perpendicular_pair(axis)
        palm_dirs = [math.cos(t) * e1 + math.sin(t) * e2 for t in np.linspace(0, 2 * np.pi, n_u, endpoint=False)]
    off = np.cross(centre - scene.mesh.centre, axis)
    out_dir = unit(np.cross(axis, off)) if np.linalg.norm(off) > 1e-6 else None
    cands, bonus = [], []
    for u in palm_dirs:
        for flip in (1.0, -1.0):
            across, fingers, back = wrap_frame(axis, u, flip)
            origin = centre - (bar[1] * fingers + bar[2] * back)
            for mirror in prefs.get("mirror", (1.0, -1.0)):
                for bx in (-0.7, 0.0, 0.7):
                    for bz in (0.15, 0.55):
                        forearm = np.array([bx, -1.0, bz])
                        cands.append(HandPose(capsules, origin, across, fingers, back, mirror, forearm))
                        bonus.append(prefs.get("out", 0.6) * (back @ out_dir) if out_dir is not None else 0.0)
    return best_hand(scene, cands, prefs, np.array(bonus))


def pointing_hand(scene, p, normal, prefs=None):
    """The best hand touching ``p`` with the tip of a pointing index finger."""
    prefs = prefs or {}
    capsules, _ = hand_capsules("point")
    tip = index_tip()
    e1, e2 = perpendicular_pair(normal)
    cands = []
    for t in np.linspace(0, 2 * np.pi, 12, endpoint=False):
        w = math.cos(t) * e1 + math.sin(t) * e2
        for al in (math.radians(30), math.radians(55)):
            fingers = unit(-normal * math.cos(al) + w * math.sin(al))
            back = unit(normal * math.sin(al) + w * math.cos(al))
            across = np.cross(fingers, back)
            for mirror in prefs.get("mirror", (1.0, -1.0)):
                origin = p + normal * 0.002 - (mirror * tip[0] * across + tip[1] * fingers + tip[2] * back)
                cands.append(HandPose(capsules, origin, across, fingers, back, mirror, np.array([0.0, -1.0, 0.3])))
    return best_hand(scene, cands, prefs)


def flat_hand(scene, p, normal, prefs=None, pose="flat"):
    """The best flat (or cupped) hand with its palm on ``p`` facing along ``-normal``; ``prefs["fingers_up"]``
    favours fingers pointing up."""
    prefs = prefs or {}
    capsules, _ = hand_capsules(pose)
    e1, e2 = perpendicular_pair(normal, hint=UP)
    cands, bonus = [], []
    for t in np.linspace(0, 2 * np.pi, 12, endpoint=False):
        fingers = math.cos(t) * e1 + math.sin(t) * e2
        across = np.cross(fingers, normal)
        for mirror in prefs.get("mirror", (1.0, -1.0)):
            origin = p + normal * (PALM_RADIUS + 0.002) - 0.05 * fingers
            cands.append(HandPose(capsules, origin, across, fingers, normal, mirror, np.array([0.0, -1.0, 0.75])))
            bonus.append(prefs.get("fingers_up", 0.4) * (fingers @ UP))
    return best_hand(scene, cands, prefs, np.array(bonus))
