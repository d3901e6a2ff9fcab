"""Vectors and frames: unit vectors, rotations, perpendicular pairs, principal axes (z up, metres)."""
from __future__ import annotations

import math

import numpy as np

UP = np.array([0.0, 0.0, 1.0])


def unit(v):
    """``v`` scaled to length 1 along its last axis (zero vectors stay zero)."""
    v = np.asarray(v, np.float64)
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def rotation(axis, angle):
    """Rotation matrix by ``angle`` radians about ``axis`` (Rodrigues)."""
    k = unit(axis)
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * cross + (1 - math.cos(angle)) * (cross @ cross)


def perpendicular_pair(axis, hint=None):
    """Unit u, v with (axis, u, v) orthonormal, u as close to ``hint`` as possible."""
    a = unit(axis)
    h = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
    if hint is not None and np.linalg.norm(np.cross(a, hint)) > 1e-3:
        h = np.asarray(hint, np.float64)
    u = unit(h - a * (h @ a))
    return u, np.cross(a, u)


def directions_around(axis, hint, degrees):
    """Unit directions perpendicular to ``axis``, at the given angles from the one nearest ``hint``."""
    e1, e2 = perpendicular_pair(axis, hint=hint)
    return [math.cos(t) * e1 + math.sin(t) * e2 for t in np.radians(degrees)]


def horizontal(v):
    """``v`` with its z component set to 0 (not renormalised)."""
    w = np.array(v, np.float64)
    w[..., 2] = 0
    return w


def azimuth_of(v):
    """Azimuth of ``v`` in degrees, counter-clockwise from +x."""
    return math.degrees(math.atan2(v[1], v[0]))


def principal_axes(points):
    """Centre, variances (descending) and axes (rows: major, middle, minor) of a point set."""
    centre = points.mean(0)
    if len(points) < 3:
        return centre, np.ones(3) * 1e-6, np.eye(3)
    w, vectors = np.linalg.eigh(np.cov((points - centre).T))
    order = np.argsort(w)[::-1]
    return centre, np.maximum(w[order], 0), vectors[:, order].T
