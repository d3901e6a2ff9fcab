"""A differentiable point-cloud renderer in pure torch (CPU or GPU), for the Point Cloud Affordance Highlighter.

What the paper gives (*Point Cloud Affordance Highlighter*, §3.2): the 3D Highlighter pipeline is adapted to
point clouds by "a differentiable point cloud renderer ... where each point is represented as a ball in 3D space"
(they used PyTorch3D, which does not build for affviz's pinned torch), views of the object from several cameras,
a black background by default (§5.1 found other backgrounds worse). It gives no splat radius, falloff, blending rule,
field of view or camera distance.

What this module chooses:

- **Cameras**: perspective look-at cameras (:class:`Cameras`), square pixels, vertical field of view ``fov``
  (degrees). Camera frame: x right, y up, z forward (depth). A point at camera coordinates (x, y, z) lands at
  continuous pixel position ``col = W/2 + f x / z``, ``row = H/2 - f y / z`` with ``f = (H/2) / tan(fov/2)``; pixel
  (r, c) covers [r, r+1) x [c, c+1), so the point is drawn on pixel ``(floor(row), floor(col))``.
  :func:`orbit_cameras` places them on a sphere around a target by azimuth / elevation about an ``up`` axis.
- **Points as soft Gaussian discs**: each point splats ``alpha = opacity * exp(-d^2 / (2 s^2))`` on the pixels
  within ``cutoff * s`` of its projected centre, where ``s = f * radius / z`` is its world ``radius`` seen at its
  depth (so near points are bigger, as balls are). ``radius`` defaults to :func:`auto_radius` (the mean
  nearest-neighbour distance, so the discs of an unevenly sampled surface overlap with few holes).
- **z-ordered alpha compositing** (front to back): per pixel, the fragments sorted by depth, ``C = sum_k c_k a_k
  prod_{j<k} (1 - a_j) + bg * prod_k (1 - a_k)``. An opaque enough front surface hides what is behind it; colours
  and (through ``alpha``) positions get gradients. Done without loops: all fragments of all views are sorted once by
  (view, pixel, depth); the transmittance is an exclusive segmented cumulative sum of ``log(1 - a)`` in float64
  (float32 would lose the small terms against the running sum). Fragments are ordered by one sort of
  ``pixel * N + depth rank``.
- **Background**: a colour (3,), or an image (3, H, W) / (V, 3, H, W) (the paper's "dynamic background" experiment).

The cost is linear in the fragments, ``V * N * (2 ceil(cutoff s_max) + 1)^2``; ``affviz bench`` (and
``_bench()`` below) measure it.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

Tensor = torch.Tensor


@dataclass(frozen=True)
class Cameras:
    """V perspective cameras: ``rotation`` (V, 3, 3) whose rows are the camera's right, up and forward axes in
    world coordinates, ``eye`` (V, 3) their positions, ``fov`` the vertical field of view in degrees."""

    rotation: Tensor
    eye: Tensor
    fov: float = 60.0

    def __len__(self) -> int:
        return int(self.eye.shape[0])

    def focal(self, size: int) -> float:
        """The focal length in pixels for an image ``size`` pixels high."""
        return (size / 2.0) / math.tan(math.radians(self.fov) / 2.0)

    def to_camera(self, points: Tensor) -> Tensor:
        """World points (N, 3) -> camera coordinates (V, N, 3) (x right, y up, z depth)."""
        rel = points[None, :, :] - self.eye[:, None, :]
        return torch.einsum("vij,vnj->vni", self.rotation, rel)

    def project(self, points: Tensor, size: int) -> tuple[Tensor, Tensor, Tensor]:
        """World points (N, 3) -> (row, col, depth), each (V, N): continuous pixel coordinates in a ``size`` x
        ``size`` image (pixel (r, c) covers [r, r+1) x [c, c+1)) and the depth along the view axis."""
        cam = self.to_camera(points)
        z = cam[..., 2]
        f = self.focal(size)
        zs = torch.where(z > 1e-6, z, torch.ones_like(z))
        col = size / 2.0 + f * cam[..., 0] / zs
        row = size / 2.0 - f * cam[..., 1] / zs
        return row, col, z


def look_at(eye: Tensor, target: Tensor, up: Sequence[float] | Tensor = (0.0, 0.0, 1.0),
            fov: float = 60.0) -> Cameras:
    """Cameras at ``eye`` (V, 3) looking at ``target`` ((3,) or (V, 3)) with ``up`` as the image's up direction
    (where a camera looks along ``up`` another perpendicular axis is used)."""
    eye = torch.as_tensor(eye, dtype=torch.float32)
    target = torch.as_tensor(target, dtype=torch.float32, device=eye.device).expand_as(eye)
    upv = torch.as_tensor(up, dtype=torch.float32, device=eye.device).expand_as(eye)
    fwd = torch.nn.functional.normalize(target - eye, dim=-1)
    right = torch.linalg.cross(fwd, upv, dim=-1)
    bad = right.norm(dim=-1) < 1e-6
    if bool(bad.any()):
        alt = torch.tensor([1.0, 0.0, 0.0], device=eye.device).expand_as(eye)
        alt2 = torch.tensor([0.0, 1.0, 0.0], device=eye.device).expand_as(eye)
        fallback = torch.linalg.cross(fwd, alt, dim=-1)
        fallback = torch.where((fallback.norm(dim=-1) < 1e-6)[:, None], torch.linalg.cross(fwd, alt2, dim=-1),
                               fallback)
        right = torch.where(bad[:, None], fallback, right)
    right = torch.nn.functional.normalize(right, dim=-1)
    cam_up = torch.linalg.cross(right, fwd, dim=-1)
    return Cameras(torch.stack([right, cam_up, fwd], dim=1), eye, float(fov))


def _basis(up: Sequence[float] | Tensor) -> tuple[Tensor, Tensor, Tensor]:
    u = torch.nn.functional.normalize(torch.as_tensor(up, dtype=torch.float32), dim=0)
    helper = torch.tensor([1.0, 0.0, 0.0]) if abs(float(u[0])) < 0.9 else torch.tensor([0.0, 1.0, 0.0])
    a = torch.nn.functional.normalize(helper - (helper @ u) * u, dim=0)
    b = torch.linalg.cross(u, a, dim=0)
    return a, b, u


def orbit_cameras(azimuth: Tensor | Sequence[float], elevation: Tensor | Sequence[float], distance: float = 2.5, *,
                  fov: float = 60.0, up: Sequence[float] | Tensor = (0.0, 0.0, 1.0),
                  target: Sequence[float] | Tensor = (0.0, 0.0, 0.0)) -> Cameras:
    """Cameras on a sphere of ``distance`` around ``target``, at ``azimuth`` / ``elevation`` (degrees, same length)
    about the ``up`` axis, looking at the target with ``up`` up. Elevation +90 looks straight down ``-up``."""
    az = torch.deg2rad(torch.as_tensor(azimuth, dtype=torch.float32).reshape(-1))
    el = torch.deg2rad(torch.as_tensor(elevation, dtype=torch.float32).reshape(-1))
    a, b, u = _basis(up)
    d = (torch.cos(el) * torch.cos(az))[:, None] * a + (torch.cos(el) * torch.sin(az))[:, None] * b \
        + torch.sin(el)[:, None] * u
    tgt = torch.as_tensor(target, dtype=torch.float32)
    return look_at(tgt + distance * d, tgt, u, fov)


def auto_radius(points: Tensor, *, sample: int = 2048, factor: float = 1.0) -> float:
    """``factor`` x the mean nearest-neighbour distance (over at most ``sample`` points, deterministic stride)."""
    n = points.shape[0]
    if n < 2:
        return 0.05 * float(points.abs().max().clamp_min(1.0))
    idx = torch.arange(0, n, max(1, n // sample), device=points.device)[:sample]
    q = points[idx].detach()
    best = torch.full((q.shape[0],), float("inf"), device=points.device)
    for start in range(0, n, 4096):
        chunk = points[start:start + 4096].detach()
        d = torch.cdist(q, chunk)
        own = (idx[:, None] == torch.arange(start, start + chunk.shape[0], device=points.device)[None, :])
        d = d.masked_fill(own | (d < 1e-9), float("inf"))
        best = torch.minimum(best, d.min(dim=1).values)
    finite = best[torch.isfinite(best)]
    return factor * float(finite.mean()) if finite.numel() else 0.01


def render(points: Tensor, colors: Tensor, cameras: Cameras, size: int = 224, *, radius: float | None = None,
           opacity: float = 0.98, cutoff: float = 2.5, background: Tensor | Sequence[float] = (0.0, 0.0, 0.0),
           max_half: int = 16, near: float = 1e-3) -> Tensor:
    """Render ``points`` (N, 3) with per-point ``colors`` (N, 3) (or (V, N, 3)) from each camera: (V, 3, size, size).

    Differentiable in ``colors``, ``points`` and ``background``. ``radius`` is each disc's world-space Gaussian
    scale (default :func:`auto_radius`), ``opacity`` its peak alpha (< 1 keeps ``log(1 - a)`` finite), ``cutoff``
    its extent in scales, ``max_half`` caps the half-width of a disc in pixels; points closer than ``near`` to a
    camera plane, or behind it, are not drawn.
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {tuple(points.shape)}")
    dev = points.device
    n_views, n = len(cameras), points.shape[0]
    if colors.ndim == 2:
        colors = colors[None].expand(n_views, n, 3)
    if radius is None:
        radius = auto_radius(points)
    bg = torch.as_tensor(background, dtype=colors.dtype, device=dev)
    if bg.ndim == 1:
        bg = bg[None, :, None, None].expand(n_views, 3, size, size)
    elif bg.ndim == 3:
        bg = bg[None].expand(n_views, 3, size, size)
    row, col, z = cameras.project(points, size)
    f = cameras.focal(size)
    visible = z > near
    s = f * radius / torch.where(visible, z, torch.ones_like(z))        # (V, N) scale in pixels
    s_max = float(s.detach()[visible].max()) if bool(visible.any()) else 1.0
    half = max(1, min(max_half, math.ceil(cutoff * s_max)))
    w = 2 * half + 1
    offs = torch.arange(-half, half + 1, device=dev)
    with torch.no_grad():   # which pixels each disc touches, in (pixel, depth) order: integer work, no graph
        rowd, cold = row.detach(), col.detach()
        r0, c0 = torch.floor(rowd).long(), torch.floor(cold).long()
        pr = r0[..., None, None] + offs[:, None]                        # (V, N, w, 1)
        pc = c0[..., None, None] + offs[None, :]                        # (V, N, 1, w)
        d2 = (pr + 0.5 - rowd[..., None, None]) ** 2 + (pc + 0.5 - cold[..., None, None]) ** 2
        lim = (cutoff * cutoff) * s.detach() ** 2
        keep = ((d2 <= lim[..., None, None]) & visible[..., None, None] & (pr >= 0) & (pr < size)
                & (pc >= 0) & (pc < size))
        flat = keep.reshape(-1).nonzero().squeeze(1)
        vn = flat // (w * w)                                            # index into (V * N)
        k = flat % (w * w)
        prs = r0.reshape(-1).index_select(0, vn) + (k // w - half)
        pcs = c0.reshape(-1).index_select(0, vn) + (k % w - half)
        pix = ((vn // n) * size + prs) * size + pcs                    # global pixel index over all views
        rank = torch.empty_like(r0)
        rank.scatter_(1, torch.argsort(z.detach(), dim=1), torch.arange(n, device=dev).expand(n_views, n))
        order = torch.argsort(pix * n + rank.reshape(-1).index_select(0, vn))   # unique keys: (pixel, depth rank)
        vn, prs, pcs, pix = (t.index_select(0, order) for t in (vn, prs, pcs, pix))
    dr = prs.to(row.dtype) + 0.5 - row.reshape(-1).index_select(0, vn)
    dc = pcs.to(col.dtype) + 0.5 - col.reshape(-1).index_select(0, vn)
    sf = s.reshape(-1).index_select(0, vn)
    alpha = opacity * torch.exp(-(dr * dr + dc * dc) / (2.0 * sf * sf))
    logt = torch.log1p(-alpha.to(torch.float64))
    incl = torch.cumsum(logt, dim=0)
    excl = incl - logt
    m = pix.numel()
    first = torch.ones(m, dtype=torch.bool, device=dev)
    if m > 1:
        first[1:] = pix[1:] != pix[:-1]
    seg = torch.cumsum(first.long(), dim=0) - 1
    excl = excl - excl[first].index_select(0, seg)                                      # exclusive sum within the pixel
    weight = (alpha.to(torch.float64) * torch.exp(excl)).to(colors.dtype)
    n_pix = n_views * size * size
    img = torch.zeros(n_pix, 3, dtype=colors.dtype, device=dev)
    img = img.index_add(0, pix, weight[:, None] * colors.reshape(-1, 3).index_select(0, vn))
    total = torch.zeros(n_pix, dtype=torch.float64, device=dev).index_add(0, pix, logt)
    trans = torch.exp(total).to(colors.dtype)
    img = img.reshape(n_views, size, size, 3).permute(0, 3, 1, 2)
    return img + trans.reshape(n_views, 1, size, size) * bg


def _bench(n: int = 4096, views: int = 4, size: int = 224, repeats: int = 3) -> dict[str, float]:
    """Seconds per forward and per forward+backward of a ``views``-view batch of an ``n``-point sphere."""
    import time

    g = torch.Generator().manual_seed(0)
    pts = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=1)
    cols = torch.rand(n, 3, generator=g, requires_grad=True)
    cams = orbit_cameras(torch.linspace(0, 360, views + 1)[:-1], torch.full((views,), 20.0))
    rad = auto_radius(pts)
    render(pts, cols, cams, size, radius=rad)
    t0 = time.perf_counter()
    for _ in range(repeats):
        with torch.no_grad():
            render(pts, cols, cams, size, radius=rad)
    fwd = (time.perf_counter() - t0) / repeats
    t0 = time.perf_counter()
    for _ in range(repeats):
        render(pts, cols, cams, size, radius=rad).sum().backward()
    both = (time.perf_counter() - t0) / repeats
    return {"forward_s": fwd, "forward_backward_s": both}
