"""The hand model: a right hand as capsules in its own frame, posed by finger chains, and placed in the world.

Local frame: x across the knuckles (thumb side -x), y wrist -> fingers, z the back of the hand. A left hand is the
mirror image (x negated when placed)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import unit

# per finger, index to little: knuckle x, knuckle y, phalanx lengths (proximal, middle, distal), radius
FINGERS = [(-0.027, 0.086, (0.040, 0.024, 0.020), 0.0088),
           (-0.009, 0.090, (0.045, 0.028, 0.021), 0.0092),
           (0.009, 0.087, (0.042, 0.026, 0.020), 0.0088),
           (0.026, 0.079, (0.033, 0.020, 0.018), 0.0078)]
PALM_RADIUS = 0.0125
THUMB_BASE = (-0.031, 0.016, -0.006)
THUMB_LENGTHS = (0.036, 0.031, 0.026)
THUMB_RADIUS = 0.0102
# capsule groups within a hand (fingers are 1..4): outlines are drawn between groups
PALM, THUMB, FOREARM, SLEEVE = 0, 5, 6, 7


def chain_joints(y0, z0, heading, flex, lengths):
    """Joint positions (..., n+1, 2) of planar chains in (y, z); angles bend toward -z (the palm side)."""
    heading = np.asarray(heading, np.float64)
    angle = heading
    out = [np.stack(np.broadcast_arrays(np.full_like(angle, y0), np.full_like(angle, z0)), -1)]
    y, z = np.full_like(angle, y0), np.full_like(angle, z0)
    for bend, length in zip(flex, lengths):
        angle = angle + bend
        y = y + length * np.cos(angle)
        z = z - length * np.sin(angle)
        out.append(np.stack([y, z], -1))
    return np.stack(out, -2)


def fit_wrap(y0, z0, lengths, bar, radius, heading_range, flex1_range, flex2_range, n=14):
    """Chain angles (heading, first flex, second flex) whose joints hug a circle (centre ``bar``, ``radius``) in the
    (y, z) plane, by grid search; a fixed heading range means the first joint bends instead (fingers)."""
    fixed = heading_range[0] == heading_range[1]
    h = (np.full((1, 1, 1), heading_range[0]) if fixed
         else np.linspace(heading_range[0], heading_range[1], n)[:, None, None])
    f1 = np.linspace(flex1_range[0], flex1_range[1], n)[None, :, None]
    f2 = np.linspace(flex2_range[0], flex2_range[1], n)[None, None, :]
    h, f1, f2 = np.broadcast_arrays(h, f1, f2)
    J = chain_joints(y0, z0, h, (f1, f2, 0.75 * f2) if fixed else (f1 * 0, f2, 0.75 * f2), lengths)
    mids = (J[..., 1:, :] + J[..., :-1, :]) / 2
    P = np.concatenate([J[..., 1:, :], mids[..., 1:, :]], -2)
    d = np.linalg.norm(P - np.asarray(bar), axis=-1)
    cost = np.abs(d - radius).sum(-1) + 6 * np.clip(radius * 0.92 - d, 0, None).sum(-1) + 0.002 * (f1 + f2)
    i = np.unravel_index(np.argmin(cost), cost.shape)
    return float(h[i]), float(f1[i]), float(f2[i])


def hand_capsules(pose, bar_radius=0.02):
    """Capsules (a, b, ra, rb, group) of a right hand in ``pose`` ("wrap", "point", "cup" or "flat") in its local
    frame, and the local centre of the bar a "wrap" hand closes around."""
    caps = []
    for x, knuckle_y, _, _ in FINGERS:
        caps.append(((x * 0.7, 0.014, 0.0), (x, knuckle_y - 0.008, 0.0), PALM_RADIUS, PALM_RADIUS * 0.95, PALM))
    caps.append(((-0.021, 0.008, 0.0), (0.021, 0.008, 0.0), 0.019, 0.019, PALM))
    r = bar_radius
    thick = min(max((r - 0.01) / 0.04, 0.0), 1.0)
    bar_y = 0.072 * (1 - thick) + 0.046 * thick
    bar = (bar_y, -(PALM_RADIUS + r + 0.001))
    for k, (x, knuckle_y, lengths, fr) in enumerate(FINGERS):
        y0, z0 = knuckle_y, -0.003
        if pose == "wrap":
            _, f1, f2 = fit_wrap(y0, z0, lengths, bar, r + fr, (0.0, 0.0), (0.0, 1.7), (0.0, 1.9))
            flex = (f1, f2, 0.75 * f2)
        elif pose == "point":
            flex = (0.04, 0.05, 0.03) if k == 0 else (1.45, 1.65, 1.1)
        elif pose == "cup":
            flex = (0.25, 0.35, 0.2)
        else:  # flat
            flex = (0.06, 0.08, 0.05)
        J = chain_joints(y0, z0, 0.0, flex, lengths)
        spread = 1.0 + (0.18 if pose == "flat" else 0.0) * np.linspace(0, 1, 4)
        radii = (fr, fr * 0.95, fr * 0.88, fr * 0.8)
        for j in range(3):
            caps.append(((x * spread[j], *J[j]), (x * spread[j + 1], *J[j + 1]), radii[j], radii[j + 1], 1 + k))
    bx, by, bz = THUMB_BASE
    if pose == "wrap" and r < 0.014:    # thin bar: the thumb closes over the curled index finger
        heading, flex, tip_x = 0.85, (0.0, 0.55, 0.45), -0.03
    elif pose == "wrap":
        heading, _, f2 = fit_wrap(by, bz, THUMB_LENGTHS, bar, r + THUMB_RADIUS, (0.1, 2.0), (0.0, 0.0), (-0.4, 1.1))
        flex, tip_x = (0.0, f2, 0.75 * f2), -0.047
    elif pose == "point":
        heading, flex, tip_x = 0.55, (0.0, 0.45, 0.5), -0.012
    elif pose == "cup":
        heading, flex, tip_x = 0.35, (0.0, 0.2, 0.2), -0.062
    else:
        heading, flex, tip_x = 0.12, (0.0, 0.0, 0.0), -0.078
    J = chain_joints(by, bz, heading, flex, THUMB_LENGTHS)
    xs = np.linspace(bx, tip_x, 4)
    rr = (THUMB_RADIUS * 1.15, THUMB_RADIUS, THUMB_RADIUS * 0.93, THUMB_RADIUS * 0.85)
    for j in range(3):
        caps.append(((xs[j], *J[j]), (xs[j + 1], *J[j + 1]), rr[j], rr[j + 1], THUMB))
    return caps, np.array([0.0, *bar])


def index_tip():
    """Local position of the pointing index finger's tip."""
    x, knuckle_y, lengths, fr = FINGERS[0]
    J = chain_joints(knuckle_y, -0.003, 0.0, (0.04, 0.05, 0.03), lengths)
    d = J[3] - J[2]
    d = d / np.linalg.norm(d)
    return np.array([x, *(J[3] + d * fr * 0.8)])


def capsule_keypoints(capsules):
    """Ends and middle of each local capsule, and the group of each point."""
    P, group = [], []
    for a, b, _, _, g in capsules:
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        P += [a, b, (a + b) / 2]
        group += [g] * 3
    return np.array(P), np.array(group)


@dataclass
class HandPose:
    """A hand placed in the world: local -> world is origin + (mirror x) across + y fingers + z back
    (mirror = -1 for a left hand)."""
    capsules: list
    origin: np.ndarray
    across: np.ndarray
    fingers: np.ndarray
    back: np.ndarray
    mirror: float
    forearm_local: np.ndarray  # forearm direction in local coordinates (before mirroring)

    def to_world(self, p):
        p = np.asarray(p, np.float64)
        return (self.origin + (self.mirror * p[..., 0:1]) * self.across + p[..., 1:2] * self.fingers
                + p[..., 2:3] * self.back)

    @property
    def wrist(self):
        return self.to_world(np.array([0.0, 0.004, 0.0]))

    @property
    def forearm_direction(self):
        return unit(self.to_world(self.forearm_local) - self.to_world(np.zeros(3)))

    def keypoints(self):
        """World keypoints of the hand's capsules (for framing and scoring) and their groups."""
        K, group = capsule_keypoints(self.capsules)
        return self.to_world(K), group

    def add_to(self, caps, look, group, elbow=None):
        """Add the hand, forearm and sleeve to ``caps``; the arm goes toward ``elbow`` if given, else along the
        forearm direction out of the picture."""
        for a, b, ra, rb, g in self.capsules:
            caps.add(self.to_world(np.asarray(a)), self.to_world(np.asarray(b)), ra, rb, look.skin, group + g)
        w0 = self.wrist
        far = None
        if elbow is None:
            d = self.forearm_direction
            elbow = w0 + d * 0.27
            far = w0 + d * 0.75
        d = unit(elbow - w0)
        caps.add(w0, w0 + d * 0.11, 0.022, 0.027, look.skin, group + FOREARM)
        caps.add(w0 + d * 0.095, elbow, 0.034, 0.040, look.cloth, group + SLEEVE)
        if far is not None:
            caps.add(elbow, far, 0.041, 0.048, look.cloth, group + SLEEVE)


def wrap_frame(axis, palm_direction, flip):
    """Axes (across, fingers, back) of a hand whose knuckle line runs along ``axis`` (sign ``flip``)."""
    across = unit(axis) * flip
    back = unit(palm_direction - across * (palm_direction @ across))
    return across, np.cross(back, across), back
