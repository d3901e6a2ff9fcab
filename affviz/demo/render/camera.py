"""The pinhole camera (z up): projection, framing, per-pixel rays; orbit directions around an object."""
from __future__ import annotations

import math

import numpy as np

from .geometry import UP, unit

FIELD_OF_VIEW = 30.0   # degrees, before ``fit`` reframes


class Camera:
    """Looks from ``eye`` at ``target`` with the world's z up; square image of ``size`` pixels.

    ``rotation`` rows are the camera's right, up and forward directions; pixels have y down."""

    def __init__(self, eye, target, size, fov=FIELD_OF_VIEW):
        self.eye = np.asarray(eye, np.float64)
        forward = unit(np.asarray(target, np.float64) - self.eye)
        right = np.cross(forward, UP)
        right = unit(right) if np.linalg.norm(right) > 1e-6 else np.array([1.0, 0, 0])
        self.rotation = np.stack([right, np.cross(right, forward), forward])
        self.size = size
        self.focal = 0.5 * size / math.tan(math.radians(fov) / 2)
        self.cx = self.cy = size / 2

    @property
    def forward(self):
        return self.rotation[2]

    def to_camera(self, points):
        """Camera coordinates (right, up, depth)."""
        return (np.asarray(points, np.float64) - self.eye) @ self.rotation.T

    def project(self, points):
        """Pixel x, pixel y and depth of each point."""
        c = self.to_camera(points)
        depth = c[..., 2]
        safe = np.maximum(depth, 1e-6)
        return self.cx + self.focal * c[..., 0] / safe, self.cy - self.focal * c[..., 1] / safe, depth

    def pixels(self, points):
        """(..., 2) pixel positions."""
        x, y, _ = self.project(points)
        return np.stack([x, y], -1)

    def fit(self, points, margin=0.07):
        """Set focal length and principal point so ``points`` fill the image but a ``margin`` (in place)."""
        c = self.to_camera(points)
        c = c[c[:, 2] > 0.02]
        if len(c) == 0:
            return self
        xn, yn = c[:, 0] / c[:, 2], c[:, 1] / c[:, 2]
        span = max(xn.max() - xn.min(), yn.max() - yn.min(), 1e-6)
        self.focal = (1 - 2 * margin) * self.size / span
        self.cx = self.size / 2 - self.focal * (xn.max() + xn.min()) / 2
        self.cy = self.size / 2 + self.focal * (yn.max() + yn.min()) / 2
        return self

    def scaled(self, k):
        """The same view at ``k`` times the resolution."""
        c = Camera.__new__(Camera)
        c.eye, c.rotation, c.size = self.eye, self.rotation, int(round(self.size * k))
        c.focal, c.cx, c.cy = self.focal * k, self.cx * k, self.cy * k
        return c

    def rays(self):
        """(size, size, 3) unit world directions through the pixel centres."""
        ys, xs = np.mgrid[0:self.size, 0:self.size] + 0.5
        d = np.stack([(xs - self.cx) / self.focal, -(ys - self.cy) / self.focal, np.ones_like(xs)], -1)
        return unit(d @ self.rotation)


def orbit_direction(azimuth, elevation):
    """Unit direction from an object's centre toward a camera at ``azimuth``/``elevation`` degrees."""
    az, el = math.radians(azimuth), math.radians(elevation)
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
