"""Drawing a planned scene: the framing camera, background (wall, floor, contact shadow), shading, outlines,
2x supersampling, and the object / agent coverage the boxes come from."""
from __future__ import annotations

import numpy as np
from PIL import Image
from scipy import ndimage

from .camera import Camera
from .geometry import unit
from .raster import rasterise_capsules, rasterise_triangles

FILL_LIGHT = unit(np.array([0.6, -0.2, -0.5]))


def framing_camera(scene, size):
    """Camera along the scene's view direction that frames the object's samples and the planner's extra points."""
    F = np.concatenate([scene.mesh.samples] + [np.asarray(p, np.float64).reshape(-1, 3)
                                               for p in scene.frame_points if len(p)])
    lo, hi = F.min(0), F.max(0)
    c = (lo + hi) / 2
    R = max(float(np.linalg.norm(hi - lo)) / 2, 0.05)
    dist = max(3.0 * R, R + 0.35)
    return Camera(c + scene.view_dir * dist, c, size).fit(F, 0.06)


def background(cam, rays, look, floor, capsule_points, mesh):
    """Wall gradient; with a floor: the floor plane (fading into the wall far away) with a soft contact shadow.
    Without one: a studio gradient with a vignette."""
    S = cam.size
    ys = (np.arange(S) + 0.5) / S
    top, bot = look.wall
    img = np.repeat((top[None, :] * (1 - ys[:, None]) + bot[None, :] * ys[:, None])[:, None, :], S, 1)
    if floor is None:
        yy, xx = np.mgrid[0:S, 0:S] / S - 0.5
        return img * (1 - 0.18 * (xx ** 2 + yy ** 2))[..., None]
    dz = rays[..., 2]
    hit = dz < -1e-6
    if cam.eye[2] <= floor:
        return img
    t = (floor - cam.eye[2]) / dz[hit]
    Pf = cam.eye + rays[hit] * t[:, None]
    ref = max(np.linalg.norm(mesh.centre - cam.eye), 0.2)
    fog = np.clip((t / ref - 1.2) / 3.0, 0, 1)[:, None]
    fl = look.floor[None, :] * (1 - fog) + bot[None, :] * 0.92 * fog
    # soft contact shadow: scene points splatted onto the floor plane, weighted by their height above it
    P = np.concatenate([mesh.samples, capsule_points]) if len(capsule_points) else mesh.samples
    h = P[:, 2] - floor
    scale = max(float(np.ptp(P[:, :2], axis=0).max()), 0.05)
    G = 96
    lo = P[:, :2].min(0) - 0.35 * scale
    cell = 1.7 * scale / G
    gi = ((P[:, :2] - lo) / cell).astype(int)
    ok = (gi >= 0).all(1) & (gi < G).all(1) & (h > -0.01)
    grid = np.zeros((G, G))
    np.add.at(grid, (gi[ok, 0], gi[ok, 1]), np.exp(-np.maximum(h[ok], 0) / (0.25 * scale + 0.02)))
    grid = ndimage.gaussian_filter(grid, 2.5)
    grid = grid / max(np.percentile(grid[grid > 0], 90) if (grid > 0).any() else 1, 1e-9)
    q = (Pf[:, :2] - lo) / cell
    val = ndimage.map_coordinates(grid, [q[:, 0], q[:, 1]], order=1, cval=0)
    img[hit] = fl * (1 - 0.42 * np.clip(val, 0, 1))[:, None]
    return img


def shade(n_cam, rays_cam, light, amb=0.36, kd=0.68):
    """Two-sided Lambert with ambient and a weak fill light (camera coordinates)."""
    flip = (n_cam * rays_cam).sum(-1) > 0
    n = np.where(flip[..., None], -n_cam, n_cam)
    lam = np.clip(n @ light, 0, None)
    fill = np.clip(n @ FILL_LIGHT, 0, None)
    return amb + kd * lam + 0.12 * fill


def output_depth(z_all):
    """(size, size) float32 z-depth (along the optical axis) of what each output pixel shows, 0 where nothing.

    ``z_all``: the 2x samples' depth (>= 1e5 where no triangle or capsule is hit). Per output pixel, the nearest of
    its four samples that hit the object, a prop or the agent, and only where at least two of the four do, so the
    pixel's colour is mostly that surface's. The floor and wall are backdrop: left out (they would take most of
    the points and of the stored size)."""
    n = z_all.shape[0] // 2
    z = np.where(z_all < 1e5, z_all, np.inf)
    quads = z.reshape(n, 2, n, 2).transpose(0, 2, 1, 3).reshape(n, n, 4)
    hits = np.isfinite(quads).sum(-1)
    return np.where(hits >= 2, quads.min(-1), 0).astype(np.float32)


def compose(scene, size, layers=False, surface=False, depth=False):
    """Draw the scene at 2x and box-filter it to ``size``: a dict with ``image``, the coverage ``obj_cov`` /
    ``agent_cov`` (fraction of each output pixel), the framing camera ``cam`` and, with ``layers``, the
    ``background``. With ``surface``, also what each of the 2x samples shows of the object: ``sample_face``
    ((2 size, 2 size) index into ``scene.mesh.faces``, -1 where the object is not seen) and ``sample_bary``
    (the hit point's perspective-correct barycentrics in that face). With ``depth``, also ``depth``: the z-depth
    of each output pixel in the camera ``cam`` (:func:`output_depth`)."""
    look = scene.look
    cam1 = framing_camera(scene, size)
    cam = cam1.scaled(2)
    S = cam.size
    m = scene.mesh
    # the object (material 0) and the props (1, 2, ...) in one triangle list; props are flat-shaded
    Vs, Fs, mats, cols, pn = [m.vertices], [m.faces], [np.zeros(len(m.faces), int)], [look.object], [m.corner_normals]
    off = len(m.vertices)
    for k, (V, F, col) in enumerate(scene.props):
        V = np.asarray(V, np.float64)
        F = np.asarray(F, np.int64)
        Vs.append(V)
        Fs.append(F + off)
        off += len(V)
        mats.append(np.full(len(F), k + 1))
        cols.append(np.asarray(col, np.float64))
        t = V[F]
        pn.append(np.repeat(unit(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]))[:, None], 3, 1))
    V, F, mat, colours, CN = (np.concatenate(Vs), np.concatenate(Fs), np.concatenate(mats), np.array(cols),
                              np.concatenate(pn))
    zb, fid, bary = rasterise_triangles(cam, V, F)
    zc, nc, colc, grpc, agc = rasterise_capsules(cam, scene.capsules)
    zm = np.where(zb > 0, 1.0 / np.maximum(zb, 1e-12), np.inf)
    rays = cam.rays()
    bg = background(cam, rays, look, scene.floor, scene.capsules.points(agent_only=False), m)
    img = bg.copy()
    cap_front = zc < zm
    show_mesh = (fid >= 0) & ~cap_front
    show_cap = np.isfinite(zc) & cap_front
    matpix = np.full((S, S), -1)
    R = cam.rotation
    if show_mesh.any():
        f = fid[show_mesh]
        nw = np.einsum("nk,nkj->nj", bary[show_mesh], CN[f])
        img[show_mesh] = colours[mat[f]] * shade(unit(nw @ R.T), rays[show_mesh] @ R.T, look.light)[:, None]
        matpix[show_mesh] = mat[f]
    if show_cap.any():
        img[show_cap] = colc[show_cap] * shade(nc[show_cap], rays[show_cap] @ R.T, look.light,
                                               amb=0.42, kd=0.62)[:, None]
    objpix = matpix == 0
    agentpix = show_cap & agc
    # outlines: the agent against anything else, and between its parts at depth jumps
    z_all = np.where(show_cap, zc, np.where(show_mesh, zm, 1e6))
    gid = np.where(show_cap, grpc, np.where(show_mesh, -2 - matpix, -1))
    edge = np.zeros((S, S), bool)
    if agentpix.any():
        jump = 0.006 + 0.004 * float(np.median(z_all[agentpix]))
        for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
            a = (slice(0, S - dy), slice(max(0, -dx), S - max(0, dx)))
            b = (slice(dy, S), slice(max(0, dx), S - max(0, -dx)))
            ga, gb = gid[a], gid[b]
            za, zbb = z_all[a], z_all[b]
            diff = (ga != gb) & ((ga < 0) | (gb < 0) | (np.abs(za - zbb) > jump) | ((ga // 10) != (gb // 10)))
            is_a, is_b = agentpix[a], agentpix[b]
            e = diff & (is_a | is_b)
            ea = e & ((za <= zbb) & is_a | ~is_b)     # the line goes on the nearer side
            edge[a] |= ea
            edge[b] |= e & ~ea
        edge = ndimage.binary_dilation(edge) & ndimage.binary_dilation(agentpix)
        img[edge] = img[edge] * 0.25 + np.clip(look.skin * 0.35, 0, 1) * 0.75
    # a faint silhouette line around the object
    sil = objpix & ~ndimage.binary_erosion(show_mesh | show_cap)
    img[sil] = img[sil] * 0.7
    img = np.clip(img, 0, 1)
    out = Image.fromarray((img * 255 + 0.5).astype(np.uint8)).resize((size, size), Image.Resampling.BOX)
    cov_obj = objpix.reshape(size, 2, size, 2).mean((1, 3))
    cov_ag = (agentpix | (edge & ~show_mesh)).reshape(size, 2, size, 2).mean((1, 3))
    res = dict(image=out, obj_cov=cov_obj, agent_cov=cov_ag, cam=cam1)
    if depth:
        res["depth"] = output_depth(z_all)
    if surface:     # the object's faces come first in F, so a face id of an object pixel indexes m.faces
        res["sample_face"] = np.where(objpix, fid, -1)
        res["sample_bary"] = bary
    if layers:
        res["background"] = Image.fromarray((np.clip(bg, 0, 1) * 255 + 0.5).astype(np.uint8)).resize(
            (size, size), Image.Resampling.BOX)
    return res


def coverage_box(cov, thr=0.25):
    """(x1, y1, x2, y2) around the pixels covered more than ``thr``, x2/y2 exclusive; None if there are none."""
    ys, xs = np.nonzero(cov > thr)
    if len(xs) == 0:
        return None
    return (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))
