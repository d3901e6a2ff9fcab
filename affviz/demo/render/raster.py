"""Depth-buffered drawing: triangles (scanline spans, vectorised), point splats, and shaded capsules."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import ndimage


def rasterise_triangles(cam, vertices, faces, chunk=350_000):
    """Z-buffer ``faces`` (indices into ``vertices``) seen by ``cam``.

    Returns per pixel: inverse depth (0 = empty), face id (-1 = none), perspective-correct barycentrics."""
    W = H = cam.size
    zbuf = np.zeros(W * H, np.float32)
    fid = np.full(W * H, -1, np.int64)
    bary = np.zeros((W * H, 3), np.float32)
    if len(faces) == 0:
        return zbuf.reshape(H, W), fid.reshape(H, W), bary.reshape(H, W, 3)
    x, y, z = cam.project(vertices)
    X, Y, Zt = x[faces].astype(np.float32), y[faces].astype(np.float32), z[faces]
    ok = (Zt > 1e-3).all(1)
    x0, x1, x2 = X.T
    y0, y1, y2 = Y.T
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    ok &= np.abs(area) > 1e-7
    ix0 = np.maximum(np.ceil(X.min(1) - 0.5), 0).astype(np.int64)
    ix1 = np.minimum(np.floor(X.max(1) - 0.5), W - 1).astype(np.int64)
    iy0 = np.maximum(np.ceil(Y.min(1) - 0.5), 0).astype(np.int64)
    iy1 = np.minimum(np.floor(Y.max(1) - 0.5), H - 1).astype(np.int64)
    ok &= (ix1 >= ix0) & (iy1 >= iy0) & np.isfinite(X).all(1) & np.isfinite(Y).all(1)
    idx = np.nonzero(ok)[0]
    if len(idx) == 0:
        return zbuf.reshape(H, W), fid.reshape(H, W), bary.reshape(H, W, 3)
    # edge functions: barycentric b1 = A1 x + B1 y + C1, b2 = A2 x + B2 y + C2
    inv = np.where(area == 0, 0, 1.0 / np.where(area == 0, 1, area)).astype(np.float32)
    A1, B1 = (y2 - y0) * inv, -(x2 - x0) * inv
    C1 = -(A1 * x0 + B1 * y0)
    A2, B2 = -(y1 - y0) * inv, (x1 - x0) * inv
    C2 = -(A2 * x0 + B2 * y0)
    iz = (1.0 / np.maximum(Zt, 1e-6)).astype(np.float32)
    # scanline spans: one (triangle, row) pair per covered row, the row's x-range from the edge crossings
    rows = (iy1 - iy0 + 1)[idx]
    tri = np.repeat(idx, rows)
    row = iy0[tri] + (np.arange(int(rows.sum())) - np.repeat(np.cumsum(rows) - rows, rows))
    yc = row.astype(np.float32) + 0.5
    xl = np.full(len(tri), np.inf, np.float32)
    xr = np.full(len(tri), -np.inf, np.float32)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        ya, yb, xa, xb = Y[tri, i], Y[tri, j], X[tri, i], X[tri, j]
        dy = yb - ya
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (yc - ya) / dy
        v = (dy != 0) & (t >= -1e-6) & (t <= 1 + 1e-6)
        xe = np.where(v, xa + t * (xb - xa), np.nan)
        xl = np.where(v, np.minimum(xl, xe), xl)
        xr = np.where(v, np.maximum(xr, xe), xr)
    pl = np.maximum(np.ceil(xl - 0.5 - 1e-4), 0)
    pr = np.minimum(np.floor(xr - 0.5 + 1e-4), W - 1)
    good = np.isfinite(pl) & np.isfinite(pr) & (pr >= pl)
    tri, row, pl = tri[good], row[good], pl[good].astype(np.int64)
    n = (pr[good].astype(np.int64) - pl + 1)
    cs = np.cumsum(n)
    # the spans' pixels, in chunks of about ``chunk`` pixels to bound memory
    keep = []
    s0 = 0
    while s0 < len(tri):
        base = cs[s0 - 1] if s0 else 0
        s1 = max(int(np.searchsorted(cs, base + chunk, side="right")), s0 + 1)
        nn = n[s0:s1]
        tot = int(nn.sum())
        k = np.repeat(np.arange(s0, s1), nn)
        px = pl[k] + (np.arange(tot) - np.repeat(np.cumsum(nn) - nn, nn))
        py = row[k]
        tt = tri[k]
        fx = px.astype(np.float32) + 0.5
        fy = py.astype(np.float32) + 0.5
        b1 = A1[tt] * fx + B1[tt] * fy + C1[tt]
        b2 = A2[tt] * fx + B2[tt] * fy + C2[tt]
        b0 = 1 - b1 - b2
        m = (b0 >= -1e-3) & (b1 >= -1e-3) & (b2 >= -1e-3)
        b0, b1, b2, tt = b0[m], b1[m], b2[m], tt[m]
        pix = py[m] * W + px[m]
        q = b0 * iz[tt, 0] + b1 * iz[tt, 1] + b2 * iz[tt, 2]
        np.maximum.at(zbuf, pix, q)
        kk = q >= zbuf[pix]
        keep.append((pix[kk], q[kk], tt[kk], b0[kk], b1[kk], b2[kk]))
        s0 = s1
    if not keep:
        return zbuf.reshape(H, W), fid.reshape(H, W), bary.reshape(H, W, 3)
    pix, q, tt, b0, b1, b2 = (np.concatenate(a) for a in zip(*keep))
    win = q >= zbuf[pix]
    pix, tt = pix[win], tt[win]
    bb = np.stack([b0[win] * iz[tt, 0], b1[win] * iz[tt, 1], b2[win] * iz[tt, 2]], 1)
    fid[pix] = tt
    bary[pix] = bb / np.maximum(bb.sum(1, keepdims=True), 1e-12)
    return zbuf.reshape(H, W), fid.reshape(H, W), bary.reshape(H, W, 3)


def splat_depth(cam, points):
    """Coarse inverse-depth map from a dense surface sample (holes closed with a 3x3 max filter)."""
    S = cam.size
    x, y, z = cam.project(points)
    ok = (z > 1e-3) & (x >= 0) & (x < S) & (y >= 0) & (y < S)
    zb = np.zeros(S * S)
    np.maximum.at(zb, y[ok].astype(int) * S + x[ok].astype(int), 1.0 / z[ok])
    zb = zb.reshape(S, S)
    return np.maximum(zb, ndimage.grey_closing(zb, size=3) * 0.999)


class Capsule(NamedTuple):
    """A cone between two spheres; ``group`` tells parts apart for outlines, ``agent`` counts for the subject box."""
    a: np.ndarray
    b: np.ndarray
    radius_a: float
    radius_b: float
    colour: np.ndarray
    group: int
    agent: bool


class Capsules:
    """Capsules (cones with spherical caps): the agent and small round props, drawn in this order."""

    def __init__(self):
        self.rows: list[Capsule] = []

    def add(self, a, b, radius_a, radius_b, colour, group, agent=True):
        self.rows.append(Capsule(np.asarray(a, np.float64), np.asarray(b, np.float64), float(radius_a),
                                 float(radius_b), np.asarray(colour, np.float64), int(group), bool(agent)))

    def ball(self, centre, radius, colour, group, agent=True):
        self.add(centre, centre, radius, radius, colour, group, agent)

    def points(self, agent_only=True):
        """Ends and middles of the capsules (of the agent's only, by default): for framing and shadows."""
        P = [p for c in self.rows if c.agent or not agent_only for p in (c.a, c.b, (c.a + c.b) / 2)]
        return np.array(P).reshape(-1, 3)


def rasterise_capsules(cam, capsules):
    """Per pixel: depth (inf = none), camera-space normal, colour, group and whether it is the agent."""
    S = cam.size
    z = np.full((S, S), np.inf)
    nrm = np.zeros((S, S, 3))
    col = np.zeros((S, S, 3))
    grp = np.full((S, S), -1, np.int64)
    ag = np.zeros((S, S), bool)
    near = 0.02
    for a, b, ra, rb, c, g, agent in capsules.rows:
        A, B = cam.to_camera(a), cam.to_camera(b)
        if A[2] < near and B[2] < near:
            continue
        if A[2] < near or B[2] < near:    # clip at the near plane
            if A[2] < near:
                A, B, ra, rb = B, A, rb, ra
            t = (near - A[2]) / (B[2] - A[2])
            B = A + t * (B - A)
            rb = ra + t * (rb - ra)
        pa = np.array([cam.cx + cam.focal * A[0] / A[2], cam.cy - cam.focal * A[1] / A[2]])
        pb = np.array([cam.cx + cam.focal * B[0] / B[2], cam.cy - cam.focal * B[1] / B[2]])
        Ra, Rb = cam.focal * ra / A[2], cam.focal * rb / B[2]
        lo = np.floor(np.minimum(pa - Ra, pb - Rb)).astype(int)
        hi = np.ceil(np.maximum(pa + Ra, pb + Rb)).astype(int)
        lo, hi = np.maximum(lo, 0), np.minimum(hi, S - 1)
        if (hi < lo).any():
            continue
        ys, xs = np.mgrid[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1] + 0.5
        d = pb - pa
        L2 = d @ d
        t = np.clip(((xs - pa[0]) * d[0] + (ys - pa[1]) * d[1]) / L2, 0, 1) if L2 > 1e-9 else np.zeros_like(xs)
        qx, qy = xs - (pa[0] + t * d[0]), ys - (pa[1] + t * d[1])
        R = Ra + t * (Rb - Ra)
        dist2 = qx * qx + qy * qy
        ins = dist2 < R * R
        if not ins.any():
            continue
        h = np.sqrt(np.clip(1 - dist2 / np.maximum(R * R, 1e-12), 0, 1))
        zz = A[2] + t * (B[2] - A[2]) - h * (ra + t * (rb - ra))
        sl = (slice(lo[1], hi[1] + 1), slice(lo[0], hi[0] + 1))
        upd = ins & (zz < z[sl])
        if not upd.any():
            continue
        z[sl][upd] = zz[upd]
        Rs = np.maximum(R, 1e-9)
        nrm[sl][upd] = np.stack([qx / Rs, -qy / Rs, -h], -1)[upd]
        col[sl][upd] = c
        grp[sl][upd] = g
        ag[sl][upd] = agent
    return z, nrm, col, grp, ag
