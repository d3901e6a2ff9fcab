"""People as rounded capsules: a head (with face, hair, neck, shoulders), a whole body, a standing person."""
from __future__ import annotations

import math

import numpy as np

from .geometry import UP, horizontal, perpendicular_pair, unit


def add_head(caps, look, centre, facing, up, group, scale=1.0, shoulders=True, hair=True):
    """Head (slightly tall), hair cap, nose, eyes, ears, neck and optionally shoulders and upper torso.

    Returns the point under the neck (the shoulders' centre when drawn) and the head's side direction."""
    c, s = centre, scale
    facing, up = unit(facing), unit(up)
    side = np.cross(facing, up)
    rh = 0.082 * s
    caps.add(c - up * 0.018 * s, c + up * 0.018 * s, rh, rh * 0.98, look.skin, group)
    caps.add(c - up * 0.045 * s + facing * 0.035 * s, c - up * 0.075 * s + facing * 0.025 * s,
             0.05 * s, 0.04 * s, look.skin, group)                                          # jaw / chin
    if hair:
        caps.add(c + up * 0.03 * s - facing * 0.022 * s, c + up * 0.012 * s - facing * 0.04 * s,
                 rh * 1.04, rh * 1.02, look.hair, group + 1)
    caps.ball(c + facing * rh * 0.98 - up * 0.01 * s, 0.014 * s, look.skin * 0.97, group + 2)       # nose
    for sg in (-1, 1):
        caps.ball(c + facing * rh * 0.86 + side * sg * 0.032 * s + up * 0.012 * s, 0.0095 * s,
                  np.array([0.12, 0.10, 0.10]), group + 3)                                  # eyes
        caps.add(c + side * sg * rh * 0.95 - up * 0.005 * s, c + side * sg * rh * 0.95 - up * 0.03 * s,
                 0.016 * s, 0.013 * s, look.skin * 0.95, group + 4)                          # ears
    neck0 = c - up * 0.09 * s - facing * 0.01 * s
    neck1 = neck0 - up * 0.07 * s
    caps.add(neck0, neck1, 0.045 * s, 0.05 * s, look.skin, group + 5)
    if shoulders:
        sh = neck1 - up * 0.035 * s
        caps.add(sh - side * 0.15 * s, sh + side * 0.15 * s, 0.055 * s, 0.055 * s, look.cloth, group + 6)
        caps.add(sh - up * 0.06 * s, sh - up * 0.4 * s, 0.13 * s, 0.14 * s, look.cloth, group + 6)
        return sh, side
    return neck1, side


def elbow_position(shoulder, wrist, upper_arm, forearm, pole):
    """Two-bone inverse kinematics: the elbow joining ``shoulder`` to ``wrist``, bent toward ``pole``."""
    d = wrist - shoulder
    L = np.linalg.norm(d)
    L = min(L, (upper_arm + forearm) * 0.999)
    dn = unit(d)
    a = (upper_arm * upper_arm - forearm * forearm + L * L) / (2 * L)
    h = math.sqrt(max(upper_arm * upper_arm - a * a, 0))
    bend = pole - dn * (pole @ dn)
    p = unit(bend) if np.linalg.norm(bend) > 1e-6 else perpendicular_pair(dn)[0]
    return shoulder + dn * a + p * h


def add_person(caps, look, group, pelvis, facing, scale, torso_dir=None, knees=None, ankles=None, feet=None,
               arms=None, head=True):
    """A rounded person: pelvis, torso, head, legs (given joints, by side -1/1) and arms (list of
    (shoulder side, wrist or None, elbow)). Returns the shoulders and hips by side."""
    s, g = scale, group
    facing = unit(horizontal(facing))
    right = np.cross(facing, UP)
    td = UP if torso_dir is None else unit(torso_dir)
    chest = pelvis + td * 0.30 * s
    neck = pelvis + td * 0.50 * s
    caps.add(pelvis - right * 0.08 * s, pelvis + right * 0.08 * s, 0.11 * s, 0.11 * s, look.pants, g)
    for sg in (-1, 1):
        caps.add(pelvis + right * sg * 0.045 * s + td * 0.04 * s, chest + right * sg * 0.055 * s,
                 0.115 * s, 0.125 * s, look.cloth, g + 1)
        caps.add(chest + right * sg * 0.055 * s, neck - td * 0.06 * s + right * sg * 0.06 * s,
                 0.125 * s, 0.1 * s, look.cloth, g + 1)
    shoulders = {sg: neck - td * 0.05 * s + right * sg * 0.18 * s for sg in (-1, 1)}
    caps.add(shoulders[-1], shoulders[1], 0.075 * s, 0.075 * s, look.cloth, g + 1)
    if head:
        hc = neck + td * 0.15 * s + facing * 0.015 * s
        add_head(caps, look, hc, facing, td, g + 10, s, shoulders=False)
    hips = {sg: pelvis + right * sg * 0.09 * s for sg in (-1, 1)}
    if knees is not None:
        for sg in (-1, 1):
            k, a = knees[sg], ankles[sg]
            caps.add(hips[sg], k, 0.085 * s, 0.065 * s, look.pants, g + 2 + (sg > 0))
            caps.add(k, a, 0.062 * s, 0.045 * s, look.pants, g + 2 + (sg > 0))
            f = feet[sg]
            caps.add(a, f, 0.045 * s, 0.04 * s, np.array([0.15, 0.13, 0.12]), g + 4 + (sg > 0))
    for side, wrist, elbow in (arms or []):
        sh = shoulders[side]
        caps.add(sh, elbow, 0.055 * s, 0.045 * s, look.cloth, g + 6 + (side > 0))
        if wrist is not None:
            caps.add(elbow, wrist, 0.043 * s, 0.03 * s, look.cloth, g + 6 + (side > 0))
    return shoulders, hips


def add_standing_person(scene, feet_centre, facing, scale, hands, group):
    """A person standing on ``feet_centre``; ``hands``: {side: HandPose or None}. Straight legs, arms reaching the
    given hands (IK), the others hanging. Returns the pelvis."""
    s, g = scale, group
    facing = unit(horizontal(facing))
    right = np.cross(facing, UP)
    pelvis = feet_centre + UP * 0.93 * s
    knees, ankles, feet = {}, {}, {}
    for sg in (-1, 1):
        h = feet_centre + right * sg * 0.1 * s
        knees[sg] = h + UP * 0.5 * s + facing * 0.01 * s
        ankles[sg] = h + UP * 0.08 * s
        feet[sg] = h + UP * 0.04 * s + facing * 0.15 * s
    arms = []
    neck = pelvis + UP * 0.5 * s
    for sg in (-1, 1):
        sh = neck - UP * 0.05 * s + right * sg * 0.18 * s
        hand = hands.get(sg)
        if hand is not None:
            el = elbow_position(sh, hand.wrist, 0.29 * s, 0.27 * s, -UP + right * sg * 0.5)
            arms.append((sg, None, el))
            hand.add_to(scene.capsules, scene.look, g + 40 + 10 * (sg > 0), elbow=el)
        else:
            el = sh - UP * 0.28 * s + right * sg * 0.03 * s
            w = el - UP * 0.25 * s + facing * 0.05 * s
            arms.append((sg, w, el))
            scene.capsules.ball(w - UP * 0.04 * s, 0.04 * s, scene.look.skin, g + 30 + (sg > 0))
    add_person(scene.capsules, scene.look, g, pelvis, facing, s, knees=knees, ankles=ankles, feet=feet, arms=arms)
    return pelvis
