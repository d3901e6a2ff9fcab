"""Planners of a whole body on furniture: sitting on a seat, leaning back into a backrest, lying on a bed."""
from __future__ import annotations

import math

import numpy as np

from .geometry import UP, azimuth_of, horizontal, principal_axes, unit
from .hand_actions import plan_palm
from .person import add_person, elbow_position
from .viewpoint import choose_view


def plan_sit(scene, kind="sit"):
    """A seated person on the seat, facing away from the backrest, scaled to the seat height (children's chairs).

    ``kind="support"`` (the region is a chair's back): the same person leaning back into it."""
    mesh, contact = scene.mesh, scene.contact
    floor = float(mesh.lo[2])
    scene.floor = floor
    samples = mesh.samples
    if kind == "sit":
        seat = contact
    else:    # the seat: the most common height of upward surfaces
        up = ((np.abs(mesh.sample_normals[:, 2]) > 0.85) & (samples[:, 2] > floor + 0.15 * mesh.height)
              & (samples[:, 2] < floor + 0.75 * mesh.height))
        if up.sum() < 10:
            return plan_palm(scene)
        zs = samples[up, 2]
        hist, edges = np.histogram(zs, bins=20)
        k = int(np.argmax(hist))
        seat = samples[up][(zs >= edges[k] - 0.02) & (zs <= edges[k + 1] + 0.02)]
    seat_z = float(np.percentile(seat[:, 2], 90))
    seat_xy = np.median(seat[:, :2], 0)
    back = samples[samples[:, 2] > seat_z + 0.12]
    if kind != "sit":
        back = contact
    if len(back) >= 10 and np.linalg.norm(np.median(back[:, :2], 0) - seat_xy) > 0.03:
        facing = unit(np.r_[seat_xy - np.median(back[:, :2], 0), 0])
    else:
        facing = unit(np.r_[scene.rng.normal(size=2), 0])
    hseat = seat_z - floor
    scale = float(np.clip(hseat / 0.45, 0.6, 1.1))
    az0 = azimuth_of(facing)
    choose_view(scene, az_center=az0, az_span=75, els=(8, 18, 30), min_sep=25,
                weight=lambda az, el: 0.45 + 0.55 * abs(math.sin(2 * math.radians(az - az0))))
    right = np.cross(facing, UP)
    along = (seat[:, :2] - seat_xy) @ facing[:2]
    back_edge = seat_xy + facing[:2] * (np.percentile(along, 8) if len(along) else -0.15)
    lean = math.radians(5 if kind == "sit" else 16)
    tree = mesh.sample_tree
    pelvis = np.r_[back_edge + facing[:2] * 0.13 * scale, seat_z + 0.1 * scale]
    for _ in range(12):    # forward until the back clears the backrest
        td = unit(UP * math.cos(lean) - facing * math.sin(lean))
        seg = pelvis + td[None] * np.linspace(0.05, 0.5, 8)[:, None] * scale
        d, _ = tree.query(seg)
        if (d < 0.12 * scale).sum() == 0:
            break
        pelvis = pelvis + facing * 0.025 * scale
    if kind != "sit":
        for _ in range(10):   # lean back until the back touches the backrest
            td2 = unit(UP * math.cos(lean + 0.06) - facing * math.sin(lean + 0.06))
            seg = pelvis + td2[None] * np.linspace(0.1, 0.5, 8)[:, None] * scale
            if (tree.query(seg)[0] < 0.12 * scale).any() or lean > math.radians(32):
                break
            lean += 0.06
    td = unit(UP * math.cos(lean) - facing * math.sin(lean))
    knees, ankles, feet = {}, {}, {}
    for sg in (-1, 1):
        hip = pelvis + right * sg * 0.09 * scale
        k = hip + facing * 0.42 * scale + UP * 0.02 * scale
        knees[sg] = k
        drop = k[2] - (floor + 0.08 * scale)
        if drop > 0.46 * scale:
            a = k - UP * 0.44 * scale + facing * 0.05 * scale
        else:
            a = np.r_[k[:2] + facing[:2] * 0.08 * scale, floor + 0.08 * scale]
        ankles[sg] = a
        feet[sg] = a + facing * 0.15 * scale - UP * 0.04 * scale
    neck = pelvis + td * 0.5 * scale
    arms = []
    for sg in (-1, 1):     # hands on the thighs
        sh = neck - td * 0.05 * scale + right * sg * 0.18 * scale
        wrist = pelvis + right * sg * 0.13 * scale + facing * 0.3 * scale + UP * 0.11 * scale
        el = elbow_position(sh, wrist, 0.29 * scale, 0.27 * scale, -UP - facing * 0.3 + right * sg * 0.3)
        arms.append((sg, wrist, el))
        scene.capsules.add(wrist, wrist + facing * 0.08 * scale - UP * 0.01, 0.032 * scale, 0.028 * scale,
                           scene.look.skin, scene.n_groups + 90 + (sg > 0))
    g = scene.new_group()
    add_person(scene.capsules, scene.look, g, pelvis, facing, scale, torso_dir=td, knees=knees, ankles=ankles,
               feet=feet, arms=arms)
    scene.frame_points.append(scene.capsules.points())


def plan_lie(scene):
    """A person lying on the region along its long axis, seen from beside."""
    mesh, contact = scene.mesh, scene.contact
    scene.floor = float(mesh.lo[2])
    c, w, E = principal_axes(contact)
    ax = unit(horizontal(E[0]))
    top = float(np.percentile(contact[:, 2], 90))
    choose_view(scene, az_center=azimuth_of(np.cross(ax, UP)), az_span=60, els=(20, 35))
    scale = 1.0
    pelvis = np.r_[c[:2], top + 0.1]
    facing = ax
    right = np.cross(facing, UP)
    td = -ax
    knees, ankles, feet = {}, {}, {}
    for sg in (-1, 1):
        hip = pelvis + right * sg * 0.09
        knees[sg] = hip + ax * 0.45 + UP * 0.03
        ankles[sg] = knees[sg] + ax * 0.42
        feet[sg] = ankles[sg] + UP * 0.14
    g = scene.new_group()
    neck = pelvis + td * 0.5
    arms = [(sg, neck + td * -0.4 + right * sg * 0.25, neck - td * 0.2 + right * sg * 0.24) for sg in (-1, 1)]
    add_person(scene.capsules, scene.look, g, pelvis, UP, scale, torso_dir=td, knees=knees, ankles=ankles, feet=feet,
               arms=arms)
    scene.frame_points.append(scene.capsules.points())


def plan_support(scene):
    """A chair's back: leaning back into it; a large horizontal region below 0.65 m (a bed): lying on it;
    otherwise a flat palm."""
    mesh, contact = scene.mesh, scene.contact
    samples = mesh.samples
    floor = mesh.lo[2]
    up = ((np.abs(mesh.sample_normals[:, 2]) > 0.85) & (samples[:, 2] > floor + 0.15 * mesh.height)
          & (samples[:, 2] < floor + 0.7 * mesh.height))
    c = contact.mean(0)
    if up.mean() > 0.08 and c[2] > np.median(samples[up, 2]) + 0.08 and mesh.height > 0.5:
        return plan_sit(scene, "support")
    _, w, E = principal_axes(contact)
    if abs(E[2][2]) > 0.85 and np.sqrt(w[0]) * 3.4 > 1.2 and c[2] - floor < 0.65:
        return plan_lie(scene)
    return plan_palm(scene)
