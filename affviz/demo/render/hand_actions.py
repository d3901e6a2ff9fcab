"""Planners of a hand on a thing: grips (grasp, wrap_grasp, lift, move, open, pull, hold), twisting a cap, pressing
with a finger, a flat palm, and a whole standing person at tall objects (doors)."""
from __future__ import annotations

import math

import numpy as np

from .geometry import UP, directions_around, horizontal, principal_axes, unit
from .person import add_standing_person
from .placement import action_point, bar_near, body_bar, flat_hand, pointing_hand, surrounds_vertical_axis, wrap_hand
from .viewpoint import choose_view

TALL = 1.3   # metres: above this a whole person stands at the object


def _add_hand(scene, hand):
    hand.add_to(scene.capsules, scene.look, scene.new_group())
    scene.frame_points.append(hand.keypoints()[0])


def plan_grip(scene, kind):
    """grasp / wrap_grasp / lift / move / open / pull / hold (and the fallback for small regions)."""
    mesh = scene.mesh
    if mesh.height > TALL and kind in ("pull", "open", "grasp", "move", "wrap_grasp", "lift", "hold"):
        return plan_standing(scene, "pull")
    if kind == "open" and _cap_like(scene):
        return plan_cap(scene)
    lift = kind == "lift"
    els = (20, 35, 50) if lift else (12, 28, 45)
    choose_view(scene, els=els, profile=0.6 if kind in ("grasp", "hold", "lift") else 0.3)
    scene.stand_on_floor()
    prefs: dict = {}
    if kind in ("wrap_grasp", "grasp", "hold") and surrounds_vertical_axis(scene):
        P = scene.contact
        zg = float(np.percentile(P[:, 2], 45)) if kind != "hold" else mesh.lo[2] + 0.4 * mesh.height
        centre, axis, radius = body_bar(scene, zg)
        if radius > 0.075:   # too wide for one hand: one hand on each side
            side = unit(np.cross(UP, scene.view_dir))
            for sg in (1.0, -1.0):
                palm_dirs = directions_around(axis, side * sg, [-40, -20, 0, 20])
                hand = wrap_hand(scene, centre, axis, radius, {"mirror": [sg if scene.look.right_handed else -sg]},
                                 palm_dirs=palm_dirs)
                _add_hand(scene, hand)
            return
        # palm behind the object, fingers across the front, so the object stays visible
        back = -unit(horizontal(scene.view_dir))
        palm_dirs = directions_around(axis, back, [-75, -50, -25, 0, 25, 50, 75])
        hand = wrap_hand(scene, centre, axis, radius, prefs, palm_dirs=palm_dirs)
    else:
        if kind in ("pull", "open"):
            p = action_point(scene, w_out=0.3, w_cen=0.3, w_protr=1.5, w_up=0.2)
        elif kind == "move":
            p = action_point(scene, w_out=0.6, w_up=1.0, w_cen=0.2)
        elif lift:
            p = action_point(scene, w_out=0.2, w_up=1.5, w_cen=0.6)
        else:
            p = action_point(scene)
        centre, axis, radius = bar_near(scene, p)
        palm_dirs = None
        if kind in ("pull", "open"):    # hook the fingers behind the handle, the palm on its outer side
            n = scene.normal_at(centre)
            un = n - axis * (n @ axis)
            if np.linalg.norm(un) > 0.3:
                palm_dirs = directions_around(axis, un, [-30, -15, 0, 15, 30])
        if lift:
            prefs = {"up": 1.5, "noup": 0.0}
            palm_dirs = directions_around(axis, UP, [-40, -20, 0, 20, 40])
        hand = wrap_hand(scene, centre, axis, radius, prefs, palm_dirs=palm_dirs)
    if lift:
        lift_by = 0.04 + 0.04 * min(mesh.height, 1.0)
        scene.shift(np.array([0, 0, lift_by]), hands=[hand])
    _add_hand(scene, hand)


def _cap_like(scene):
    """Is the region a small cap or lid on top of a small object (bottles, kettles)?"""
    m, P = scene.mesh, scene.contact
    c = P.mean(0)
    ext = np.ptp(P[:, :2], axis=0).max()
    width = np.ptp(m.vertices[:, :2], axis=0).max()
    near_axis = np.linalg.norm(c[:2] - m.centre[:2]) < 0.25 * width + 0.005
    high = (c[2] - m.lo[2]) > 0.7 * m.height
    return near_axis and high and ext < 0.1 and m.height < 0.6 and ext < 0.8 * width


def plan_cap(scene):
    """Twist a cap/lid: one hand round the cap, the other round the body."""
    mesh, contact = scene.mesh, scene.contact
    choose_view(scene, els=(12, 25, 40))
    scene.stand_on_floor()
    zc = float(np.median(contact[:, 2]))
    centre, axis, radius = body_bar(scene, zc)
    centre[:2] = np.median(contact[:, :2], 0)
    radius = float(np.clip(np.percentile(np.linalg.norm(contact[:, :2] - centre[:2], axis=1), 70), 0.006, 0.06))
    hand = wrap_hand(scene, centre, axis, radius, {"noup": 0.2})
    _add_hand(scene, hand)
    cap_top = contact[:, 2].min()
    if cap_top - mesh.lo[2] > 0.08:
        zb = mesh.lo[2] + 0.45 * (cap_top - mesh.lo[2])
        body_centre, body_axis, body_radius = body_bar(scene, zb)
        palm_dirs = directions_around(body_axis, -hand.back, [-50, -25, 0, 25, 50])
        _add_hand(scene, wrap_hand(scene, body_centre, body_axis, body_radius, {"noup": 0.2}, palm_dirs=palm_dirs))


def plan_press(scene):
    """A pointing index finger touching the middle of the region, the other fingers curled."""
    mesh = scene.mesh
    if mesh.height > TALL:
        return plan_standing(scene, "press")
    choose_view(scene, els=(25, 40, 55))
    scene.stand_on_floor()
    seen = scene.visible_contact
    c = seen.mean(0)
    p = seen[int(np.argmin(np.linalg.norm(seen - c, axis=1) + 0.3 * scene.rng.random(len(seen)) * 0.02))]
    n = scene.normal_at(p)
    _add_hand(scene, pointing_hand(scene, p, n))


def plan_palm(scene):
    """A flat palm on the middle of the region (push; support on tables and tops; large unknown regions)."""
    mesh = scene.mesh
    if mesh.height > TALL:
        return plan_standing(scene, "push")
    choose_view(scene)
    scene.stand_on_floor()
    seen = scene.visible_contact
    c = seen.mean(0)
    p = seen[int(np.argmin(np.linalg.norm(seen - c, axis=1)))]
    n = scene.normal_at(p)
    _add_hand(scene, flat_hand(scene, p, n, {"fingers_up": 0.6 if abs(n[2]) < 0.7 else 0.0}))


def plan_standing(scene, kind):
    """A whole person at a tall object (door): hook on the handle (``pull``), flat palm on the panel (``push``),
    finger on a button (``press``).

    The person stands beside the action point, toward the middle of the object, and uses the arm nearer to it; the
    camera looks from the other side of the point, so the arm and hand are in front of the body."""
    mesh = scene.mesh
    floor = float(mesh.lo[2])
    scene.floor = floor
    contact = scene.contact
    _, _, E = principal_axes(mesh.vertices)
    thin = E[2] if abs(E[2][2]) < 0.7 else unit(horizontal(E[1]))
    n0 = unit(horizontal(thin))
    # the face the region is seen from (either one, by view, when both show it alike)
    vis = []
    for sg in (1.0, -1.0):
        scene.look_from(unit(n0 * sg + UP * 0.2))
        vis.append(scene.visible(contact).mean())
    if abs(vis[0] - vis[1]) < 0.15:
        n = n0 if scene.view % 2 == 0 else -n0
    else:
        n = n0 if vis[0] > vis[1] else -n0
    scene.look_from(unit(n + UP * 0.2))
    s = 1.0
    lat = unit(np.cross(n, UP))
    Pv = scene.visible_contact
    if kind == "push":
        target_z = floor + 1.2 * s
        mid = Pv.mean(0)
        p = Pv[int(np.argmin(np.abs(Pv[:, 2] - target_z) + 0.5 * np.abs((Pv - mid) @ lat)))]
    else:
        p = action_point(scene, w_out=0.2, w_cen=0.5, w_protr=1.0)
    side_sign = 1.0 if ((mesh.centre - p) @ lat) > 0 else -1.0
    if kind == "push":
        side_sign = 1.0 if scene.view % 2 == 0 else -1.0
    th = math.radians((45, 38, 58)[scene.view % 3] + scene.rng.normal(0, 4))
    el = math.radians((9, 14, 5)[scene.view % 3])
    d = n * math.cos(th) - lat * side_sign * math.sin(th)
    scene.look_from(unit(d * math.cos(el) + UP * math.sin(el)))
    facing = -n
    right = np.cross(facing, UP)
    hand_side = side_sign            # lat == -right: the arm on the point's side
    surf = contact[np.abs((contact - p) @ lat) < 0.1]
    front = float(max(((surf - p) @ n).max(), 0)) if len(surf) else 0.0
    hs = floor + 1.37 * s            # shoulder height
    reach = 0.47
    dz = hs - p[2]
    dh = math.sqrt(max(reach ** 2 - dz ** 2, 0.0))
    feet = p + n * (max(dh, 0.2) + front * 0.5) + lat * side_sign * 0.3 * s
    feet[2] = floor
    shoulder = feet + UP * 1.37 * s + right * hand_side * 0.18 * s
    mir = [1.0 if hand_side > 0 else -1.0]
    prefs = {"toward": unit(shoulder - p), "mirror": mir, "noup": 0.0, "outward": 0.0}
    if kind == "push":
        hand = flat_hand(scene, p, n, dict(prefs, fingers_up=0.8))
    elif kind == "press":
        hand = pointing_hand(scene, p, n, prefs)
    else:
        centre, axis, radius = bar_near(scene, p)
        un = n - axis * (n @ axis)
        palm_dirs = directions_around(axis, un, [-30, -15, 0, 15, 30])
        hand = wrap_hand(scene, centre, axis, radius, prefs, palm_dirs=palm_dirs)
    g = scene.new_group()
    add_standing_person(scene, feet, facing, s, {hand_side: hand}, g)
    scene.frame_points.append(np.array([feet, feet + UP * 1.75 * s]))
