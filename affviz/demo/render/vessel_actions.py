"""Planners of vessels and their content: pouring (a tilted vessel, or water from a faucet onto a hand) and
containing (liquid, fruit, paper balls, a ball dropped in, or a closed vessel held)."""
from __future__ import annotations

import math

import numpy as np

from .geometry import UP, azimuth_of, directions_around, horizontal, rotation, unit
from .hand import PALM_RADIUS
from .look import PROP, WATER
from .meshes import cup_mesh, disc_mesh
from .placement import bar_near, body_bar, flat_hand, surrounds_vertical_axis, wrap_hand
from .viewpoint import choose_view

GRAVITY = 9.81


def _add_hand(scene, hand):
    hand.add_to(scene.capsules, scene.look, scene.new_group())
    scene.frame_points.append(hand.keypoints()[0])


def _handle_point(scene, away):
    """Outermost body point on the side ``away`` (horizontal unit): a handle if it sticks out, else None."""
    m = scene.mesh
    S = m.samples
    v = horizontal(S - m.centre)
    rad = np.linalg.norm(v[:, :2], axis=1)
    cosang = (v @ away) / np.maximum(rad, 1e-9)
    zrel = (S[:, 2] - m.lo[2]) / max(m.height, 1e-9)
    sel = (cosang > 0.8) & (zrel > 0.2) & (zrel < 0.95)
    if sel.sum() < 5:
        return None
    i = np.argmax(np.where(sel, rad, -1))
    body_r = np.median(rad[(zrel > 0.2) & (zrel < 0.8)])
    return S[i] if rad[i] > 1.2 * body_r else None


def plan_pour(scene):
    """The vessel tilted toward the region (spout off the axis ~40 degrees, open rims ~62, small mouths ~105), a
    stream from the region's lowest point into a cup (a prop: neither object nor subject), a hand on the handle or
    the body. Fixed or tall things (faucets, showers): ``plan_faucet``."""
    mesh, contact = scene.mesh, scene.contact
    c = contact.mean(0)
    zrel = (c[2] - mesh.lo[2]) / max(mesh.height, 1e-9)
    vessel = mesh.height < 0.5 and zrel > 0.55 and np.ptp(contact[:, 2]) < 0.6 * mesh.height
    if not vessel:
        return plan_faucet(scene)
    off = horizontal(c - mesh.centre)
    width = np.ptp(mesh.vertices[:, :2], axis=0).max()
    if np.linalg.norm(off) > 0.18 * width:     # a spout off the axis
        s = unit(off)
        tilt = math.radians(40)
    else:
        # a ring (rim, mouth): pour away from a handle if there is one
        best = None
        for t in np.linspace(0, 2 * np.pi, 12, endpoint=False):
            d = np.array([math.cos(t), math.sin(t), 0])
            h = _handle_point(scene, d)
            if h is not None:
                r = np.linalg.norm(horizontal(h - mesh.centre))
                if best is None or r > best[0]:
                    best = (r, d)
        s = -best[1] if best is not None else unit(np.r_[scene.rng.normal(size=2), 0])
        ext = np.ptp(contact[:, :2], axis=0).max()
        tilt = math.radians(105) if ext < 0.45 * width else math.radians(62)
    tilt += scene.rng.normal(0, math.radians(4))
    handle = _handle_point(scene, -s)
    tilt_rotation = rotation(np.cross(UP, s), tilt)
    pivot = mesh.centre
    scene.repose(tilt_rotation, pivot - tilt_rotation @ pivot)
    if handle is not None:
        handle = tilt_rotation @ (handle - pivot) + pivot
    mesh = scene.mesh
    contact = scene.contact
    low = contact[np.argmin(contact[:, 2] - 0.3 * (contact @ s))]
    floor = mesh.lo[2] - 0.12 - 0.05 * mesh.height
    scene.floor = float(floor)
    cup_h = float(np.clip(0.3 * mesh.height + 0.05, 0.07, 0.12))
    cup_r = float(np.clip(0.2 * mesh.height + 0.02, 0.035, 0.07))
    top = floor + cup_h
    # stream: small horizontal speed, falls to just below the cup rim
    v0 = 0.35 + 0.3 * math.sin(tilt)
    dt = math.sqrt(max(2 * (low[2] - (top - 0.02)) / GRAVITY, 1e-4))
    ts = np.linspace(0, dt, 9)
    path = low[None] + s[None] * (v0 * ts)[:, None] - UP[None] * (0.5 * GRAVITY * ts ** 2)[:, None]
    rs = 0.0045 if tilt > math.radians(80) else 0.0055
    for i in range(len(path) - 1):
        scene.capsules.add(path[i], path[i + 1], rs * (1 - 0.25 * i / 8), rs * (1 - 0.25 * (i + 1) / 8),
                           scene.look.liquid, 900, agent=False)
    land = path[-1]
    cup_c = np.array([land[0], land[1], floor]) + s * cup_r * 0.15
    # keep the cup clear of the object
    for _ in range(10):
        d, _ = mesh.sample_tree.query(cup_c + UP * np.linspace(0, cup_h, 5)[:, None])
        if (d > cup_r + 0.01).all():
            break
        cup_c = cup_c + s * 0.01
    V, F = cup_mesh(cup_c, cup_r, cup_h)
    scene.props.append((V, F, scene.look.prop))
    V, F = disc_mesh(cup_c + UP * cup_h * 0.55, cup_r - 0.005)
    scene.props.append((V, F, scene.look.liquid))
    az0 = azimuth_of(np.cross(s, UP))
    sign = 1 if scene.view % 2 == 0 else -1
    choose_view(scene, az_center=az0 + (0 if sign > 0 else 180), az_span=40, els=(8, 20, 32), min_sep=20)
    if handle is not None:
        bar_centre, bar_axis, bar_radius = bar_near(scene.with_contact(mesh.samples), handle, radius=0.025)
        hand = wrap_hand(scene, bar_centre, bar_axis, bar_radius, {"noup": 0.1})
    else:    # round the body, across the vessel's tilted axis
        zb = mesh.lo[2] + 0.5 * mesh.height
        bar_centre, bar_axis, bar_radius = body_bar(scene, zb)
        bar_centre = scene.mesh.centre.copy()
        bar_axis = tilt_rotation @ UP
        sl = np.abs((mesh.samples - bar_centre) @ bar_axis) < 0.02
        Q = mesh.samples[sl] if sl.sum() > 5 else mesh.samples
        spread = np.linalg.norm(np.cross(Q - bar_centre, bar_axis), axis=1)
        bar_radius = float(np.clip(np.percentile(spread, 75), 0.01, 0.15))
        hand = wrap_hand(scene, bar_centre, bar_axis, bar_radius, {"noup": 0.1})
    hand.add_to(scene.capsules, scene.look, scene.new_group())
    scene.frame_points += [hand.keypoints()[0], path, V]
    scene.frame_points.append(cup_mesh(cup_c, cup_r, cup_h)[0])


def plan_faucet(scene):
    """Water falls from the spout's far end onto a cupped hand (the object stays put)."""
    mesh, contact = scene.mesh, scene.contact
    scene.stand_on_floor()
    base = mesh.samples[mesh.samples[:, 2] < mesh.lo[2] + 0.1 * mesh.height]
    bxy = np.median(base[:, :2], 0) if len(base) else mesh.centre[:2]
    rad = np.linalg.norm(contact[:, :2] - bxy, axis=1)
    sc = rad / max(rad.max(), 1e-6) - 0.5 * (contact[:, 2] - contact[:, 2].min()) / max(np.ptp(contact[:, 2]), 1e-6)
    p0 = contact[int(np.argmax(sc))]
    p0 = p0 - UP * 0.004
    s = unit(horizontal(p0 - np.r_[bxy, p0[2]])) if rad.max() > 0.01 else np.array([1.0, 0, 0])
    choose_view(scene, az_center=azimuth_of(np.cross(s, UP)) + (0 if scene.view % 2 == 0 else 180), az_span=45,
                els=(10, 22, 35), min_sep=20)
    L = float(np.clip(0.5 * mesh.height, 0.12, 0.3))
    path = p0[None] - UP[None] * np.linspace(0, L, 6)[:, None]
    for i in range(len(path) - 1):
        scene.capsules.add(path[i], path[i + 1], 0.005, 0.0045, WATER, 900, agent=False)
    hand_p = path[-1] - UP * 0.01
    scene.floor = float(min(mesh.lo[2], hand_p[2] - 0.15))
    hand = flat_hand(scene, hand_p, UP, {"fingers_up": 0.0, "noup": 0.0}, pose="cup")
    # turn the chosen hand palm up under the stream
    hand.back = -UP
    hand.across = np.cross(hand.fingers, hand.back)
    hand.origin = hand_p - (PALM_RADIUS + 0.004) * hand.back - 0.05 * hand.fingers
    hand.forearm_local = np.array([0.0, -1.0, -0.3])
    hand.add_to(scene.capsules, scene.look, scene.new_group())
    scene.frame_points += [hand.keypoints()[0], path]


def plan_contain(scene):
    """Liquid / fruit / paper balls inside open vessels (small ones also held by a hand from behind), a hand holding
    small closed ones (bottles, kettles), a ball dropped in at the top of the others (bags, bins); a cavity hidden
    behind a closed door (an oven): a hand holding a ball up beside it."""
    mesh, contact = scene.mesh, scene.contact
    top = float(contact[:, 2].max())
    cxy = np.median(contact[:, :2], 0)
    rad = np.linalg.norm(contact[:, :2] - cxy, axis=1)
    near_top = contact[:, 2] > top - 0.15 * max(np.ptp(contact[:, 2]), 1e-3)
    rtop = float(np.median(rad[near_top])) if len(contact) else 0.02
    # open at the top: looking down the middle, the first surface is well below the top (an inner bottom)
    column = mesh.samples[np.linalg.norm(mesh.samples[:, :2] - cxy, axis=1) < 0.5 * rtop]
    depth0 = top - float(np.percentile(contact[:, 2], 3))
    open_top = len(column) == 0 or float(column[:, 2].max()) < top - 0.35 * max(depth0, 1e-3)
    choose_view(scene, els=(40, 52, 65) if open_top else (15, 30, 45))
    scene.stand_on_floor()
    depth = top - float(np.percentile(contact[:, 2], 3))
    width = float(np.ptp(mesh.vertices[:, :2], axis=0).max())
    small = mesh.height < 0.3 and width < 0.3
    rng = scene.rng
    if open_top and depth > 0.02:
        level = float(np.percentile(contact[:, 2], 3)) + 0.72 * depth
        band = contact[np.abs(contact[:, 2] - level) < 0.12 * depth + 0.004]
        rl = float(np.median(np.linalg.norm(band[:, :2] - cxy, axis=1))) if len(band) else 0.03
        bowl = width > 1.6 * mesh.height
        if small and not (bowl and width > 0.2):    # liquid, the vessel held from behind
            V, F = disc_mesh(np.r_[cxy, level], max(rl - 0.003, 0.005))
            scene.props.append((V, F, scene.look.liquid))
            bar_centre, bar_axis, bar_radius = body_bar(scene, mesh.lo[2] + 0.4 * mesh.height)
            back = -unit(horizontal(scene.view_dir))
            palm_dirs = directions_around(bar_axis, back, [-60, -35, -10, 10, 35, 60])
            _add_hand(scene, wrap_hand(scene, bar_centre, bar_axis, bar_radius, {}, palm_dirs=palm_dirs))
            return
        if bowl:     # fruit
            nb = int(rng.integers(3, 6))
            rb = float(np.clip(rl * 0.35, 0.02, 0.045))
            for k in range(nb):
                ang = 2 * np.pi * k / nb + rng.uniform(0, 0.5)
                pos = np.r_[cxy + (rl - rb * 1.1) * 0.55 * np.array([math.cos(ang), math.sin(ang)]),
                            level - 0.2 * depth + rb * 0.6]
                scene.capsules.ball(pos, rb, np.array(PROP[k % 4]) * 0.95, 800 + k, agent=False)
            return
        nb = int(rng.integers(4, 8))   # bin / big vase: paper balls inside + one being dropped in
        rb = float(np.clip(rl * 0.25, 0.025, 0.05))
        for k in range(nb):
            ang = rng.uniform(0, 2 * np.pi)
            rr = rng.uniform(0, max(rl - rb * 1.2, 0.001))
            pos = np.r_[cxy + rr * np.array([math.cos(ang), math.sin(ang)]), level + rng.uniform(-0.3, 0.3) * rb]
            scene.capsules.ball(pos, rb, np.array([0.95, 0.95, 0.92]) * rng.uniform(0.85, 1.0), 800 + k, agent=False)
    elif not open_top and max(width, mesh.height) < 0.45 and surrounds_vertical_axis(scene):   # held
        bar_centre, bar_axis, bar_radius = body_bar(scene, mesh.lo[2] + 0.4 * mesh.height)
        _add_hand(scene, wrap_hand(scene, bar_centre, bar_axis, bar_radius, {}))
        return
    if scene.visible(contact).mean() < 0.15:
        # a cavity hidden inside (an oven behind its door): hold a ball up in front of it, on the camera side
        h = unit(horizontal(scene.view_dir))
        c = contact.mean(0)
        front = float(((mesh.samples - c) @ h).max())
        bc = c + h * (front + 0.07)
        rb = 0.035
        scene.capsules.ball(bc, rb, scene.look.prop, 850, agent=False)
        hand = wrap_hand(scene, bc, unit(np.cross(h, UP)), rb, {"cover": 0.5},
                         palm_dirs=[unit(h + 0.3 * UP), h, unit(h - 0.3 * UP)])
        hand.add_to(scene.capsules, scene.look, scene.new_group())
        scene.frame_points += [hand.keypoints()[0], bc[None]]
        return
    _drop_item(scene, np.r_[cxy, top], open_top)


def _drop_item(scene, opening, open_top):
    """A ball falling (or pushed half-way) in at the ``opening``, released by a hand just above it."""
    rb = 0.035
    bc = opening + UP * (rb + 0.02 if open_top else rb * 0.3)
    scene.capsules.ball(bc, rb, scene.look.prop, 850, agent=False)
    hand = flat_hand(scene, bc + UP * (rb + 0.035), UP, {"fingers_up": 0.0, "noup": 0.0, "up": 0.8}, pose="cup")
    hand.add_to(scene.capsules, scene.look, scene.new_group())
    scene.frame_points += [hand.keypoints()[0], bc[None]]
