"""The differentiable point renderer: projection to the right pixel, occlusion, gradients."""
from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from affviz.models.point_render import auto_radius, look_at, orbit_cameras, render  # noqa: E402


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def fibonacci_sphere(n: int) -> torch.Tensor:
    i = torch.arange(n, dtype=torch.float32) + 0.5
    y = 1 - 2 * i / n
    r = torch.sqrt(1 - y * y)
    phi = i * math.pi * (3 - math.sqrt(5))
    return torch.stack([r * torch.cos(phi), y, r * torch.sin(phi)], dim=1)


def test_hand_computed_pixel():
    # camera on +z looking at the origin, y up: x world is image right, f = 112 / tan(30 deg)
    cams = look_at(torch.tensor([[0.0, 0.0, 2.5]]), torch.zeros(3), (0.0, 1.0, 0.0), fov=60.0)
    f = 112 / math.tan(math.radians(30))
    p = torch.tensor([[0.5, -0.25, 0.0]])
    img = render(p, torch.tensor([[1.0, 0.0, 0.0]]), cams, 224, radius=0.02)
    r, c = divmod(int(img[0, 0].argmax()), 224)
    assert (r, c) == (math.floor(112 + f * 0.25 / 2.5), math.floor(112 + f * 0.5 / 2.5))


@pytest.mark.parametrize("up", [(0.0, 0.0, 1.0), (0.0, 1.0, 0.0)])
def test_point_lands_on_expected_pixel_in_every_camera(up):
    az = torch.tensor([0.0, 45.0, 100.0, 180.0, 250.0, 330.0, 10.0, 200.0])
    el = torch.tensor([0.0, 20.0, -30.0, 60.0, 85.0, -85.0, 90.0, -90.0])
    cams = orbit_cameras(az, el, 2.5, fov=50.0, up=up)
    # the target is the image centre in every camera
    row, col, z = cams.project(torch.zeros(1, 3), 100)
    assert torch.allclose(row, torch.full_like(row, 50.0), atol=1e-4)
    assert torch.allclose(col, torch.full_like(col, 50.0), atol=1e-4)
    assert torch.allclose(z, torch.full_like(z, 2.5), atol=1e-5)
    for p in ([0.3, -0.2, 0.1], [-0.6, 0.5, 0.4], [0.05, 0.7, -0.3]):
        pt = torch.tensor([p])
        img = render(pt, torch.tensor([[1.0, 1.0, 1.0]]), cams, 100, radius=0.03)   # about 1.3 px
        row, col, _ = cams.project(pt, 100)
        # an independent projection: camera frame from the eye, the target and up, by hand
        for v in range(len(cams)):
            eye = cams.eye[v]
            fwd = -eye / eye.norm()
            right = torch.linalg.cross(fwd, torch.tensor(up))
            if right.norm() < 1e-6:   # looking along up: whatever right the cameras chose, it is perpendicular
                right = cams.rotation[v, 0]
            right = right / right.norm()
            cup = torch.linalg.cross(right, fwd)
            d = pt[0] - eye
            x, y, zz = d @ right, d @ cup, d @ fwd
            f = 50 / math.tan(math.radians(25))
            exp_r, exp_c = math.floor(50 - f * y / zz), math.floor(50 + f * x / zz)
            assert abs(float(row[v, 0]) - (50 - f * float(y / zz))) < 1e-3
            got = divmod(int(img[v, 0].argmax()), 100)
            assert got == (exp_r, exp_c), (v, got, (exp_r, exp_c))
            assert float(img[v, 0].max()) > 0.5


def test_empty_image_is_background():
    cams = orbit_cameras([0.0, 90.0], [10.0, 10.0])
    pts = torch.tensor([[500.0, 500.0, 500.0]])   # outside every view
    img = render(pts, torch.ones(1, 3), cams, 32, radius=0.01, background=(0.2, 0.4, 0.6))
    assert torch.allclose(img, torch.tensor([0.2, 0.4, 0.6]).reshape(1, 3, 1, 1).expand(2, 3, 32, 32))


def wall_and_hidden(n: int = 70):
    s = torch.linspace(-1, 1, n)
    gy, gx = torch.meshgrid(s, s, indexing="ij")
    wall = torch.stack([gx.reshape(-1), gy.reshape(-1), torch.zeros(n * n)], dim=1)
    hidden = torch.tensor([[0.1, 0.05, -0.5]])
    pts = torch.cat([wall, hidden])
    cols = torch.cat([torch.full((n * n, 3), 0.5), torch.tensor([[1.0, 0.0, 0.0]])]).requires_grad_(True)
    return pts, cols


def test_occluded_point_gets_no_colour():
    pts, cols = wall_and_hidden()
    front = look_at(torch.tensor([[0.0, 0.0, 2.5]]), torch.zeros(3), (0.0, 1.0, 0.0))
    back = look_at(torch.tensor([[0.0, 0.0, -2.5]]), torch.zeros(3), (0.0, 1.0, 0.0))
    rad = auto_radius(pts)
    img = render(pts, cols, front, 128, radius=rad)
    im = img.detach()
    r, c = (int(v) for v in front.project(pts[-1:], 128)[0:2])
    assert abs(float(im[0, 0, r, c]) - float(im[0, 1, r, c])) < 1e-3          # gray, no red
    assert float((im[0, 0] - im[0, 1]).abs().max()) < 1e-3                     # nowhere red
    img.sum().backward()
    assert cols.grad is not None
    # (almost) no gradient to the hidden point, summed over the whole image
    assert float(cols.grad[-1].abs().max()) < 1e-3 * float(cols.grad[:-1].abs().max())
    # from behind, the same point is in front of the wall: red where it projects
    img_b = render(pts, cols.detach(), back, 128, radius=rad)
    rb, cb = (int(v) for v in back.project(pts[-1:], 128)[0:2])
    assert float(img_b[0, 0, rb, cb] - img_b[0, 1, rb, cb]) > 0.5


def test_gradients_finite_and_reach_visible_points():
    pts = fibonacci_sphere(1500).requires_grad_(True)
    g = torch.Generator().manual_seed(0)
    cols = torch.rand(1500, 3, generator=g).requires_grad_(True)
    cams = orbit_cameras([0.0, 120.0, 240.0], [20.0, -10.0, 45.0], up=(0.0, 1.0, 0.0))
    img = render(pts, cols, cams, 96)
    w = torch.rand(img.shape, generator=g) + 0.5
    (img * w).sum().backward()
    assert cols.grad is not None and pts.grad is not None
    assert torch.isfinite(cols.grad).all() and torch.isfinite(pts.grad).all()
    gnorm = cols.grad.norm(dim=1)
    with torch.no_grad():
        p = pts.detach()
        facing = torch.stack([((e - p) * p).sum(1) / (e - p).norm(dim=1) for e in cams.eye])   # (V, N) cos
    visible = (facing > 0.3).any(0)
    hidden = (facing < -0.3).all(0)
    assert bool(visible.any()) and bool(hidden.any())
    assert bool((gnorm[visible] > 0).all())                 # every clearly visible point gets a gradient
    assert float(gnorm[visible].median()) > 100 * float(gnorm[hidden].median() + 1e-12)
    assert float(pts.grad.norm(dim=1)[visible].max()) > 0


def test_opaque_surface_colour_and_per_view_colours():
    pts = fibonacci_sphere(3000)
    cams = orbit_cameras([0.0, 180.0], [0.0, 0.0], up=(0.0, 1.0, 0.0))
    cols = torch.stack([torch.tensor([1.0, 0.0, 0.0]).expand(3000, 3), torch.tensor([0.0, 0.0, 1.0]).expand(3000, 3)])
    img = render(pts, cols, cams, 64)
    centre = img[:, :, 28:36, 28:36].mean(dim=(2, 3))
    assert np.allclose(centre.numpy(), [[1, 0, 0], [0, 0, 1]], atol=0.03)
