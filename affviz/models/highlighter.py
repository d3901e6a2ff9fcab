"""The Point Cloud Affordance Highlighter: a neural field on the points optimised at test time through renders.

What the paper gives (*Point Cloud Affordance Highlighter*, after 3D Highlighter): a small network predicts
a highlight probability per point; the points are rendered from several views with the highlight colour blended
into a gray object ("A 3D render of a gray knife with highlighted cut regions"); the negative CLIP cosine similarity
between the renders (after augmentation) and a text prompt is the loss, minimised for a fixed 500 iterations. Its grid
(§4, Tables 1-5): learning rate {1e-3, 1e-4, 1e-5}, network depth {3, 4, 5}, views {2, 3, 4, 5, 7}, augmentations
{1, 3}; the best configurations mostly use lr 1e-3, depth 4, 3 augmentations, 2 views (Table 2 config 5, Table 5
bottle), which are the defaults here. §5.1: augmentation "Default" (perspective distortion p=0.8, scale 0.5, a
fixed-scale crop) on no (black) background did best; "Balanced" (crop 95-100 %, perspective p=0.7 scale 0.3,
colour +-10 %), "Viewpoint" (rotation +-15 deg, translation +-10 %, scale +-10 %, perspective p=0.9 scale 0.6)
and "Lighting" (colour manipulations +-20 %, grayscale conversion p=0.05, Gaussian blur sigma 0.1-0.5) are the
others offered here.

What this module chooses (the paper does not say): the field is Gaussian Fourier features of the normalised
points (256 frequencies, sigma 5, plus the raw coordinates) into an MLP of ``depth`` hidden layers of ``width`` 256
with LayerNorm and ReLU, one logit, sigmoid (the two-way softmax of 3D Highlighter is the same function). Points
are centred and scaled into the unit ball. Gray is (0.71, 0.71, 0.71), the highlight colour (0.8, 1.0, 0.0)
(3D Highlighter's yellow-green), blending ``c = (1 - p) gray + p highlight``. Each step draws ``views`` cameras at
uniform azimuth and elevation in [-30, 60] deg about the object's up axis (distance 2.5, 60 deg field of view, see
:mod:`affviz.models.point_render`), renders them, and makes ``augs`` augmented copies of each (``augs = 0``: the
renders themselves); the scorer sees all ``views x augs`` images at once and its value is maximised with Adam.
Everything random (network initialisation, Fourier matrix, cameras, augmentations) comes from ``seed``.

The "Lighting" preset's reading of the paper's one line (what it leaves open): "colour manipulations +-20 %" is
torchvision-style colour jitter with brightness, contrast and saturation factors each uniform in [0.8, 1.2]
(contrast blends with the image's mean gray level, saturation with its grayscale); then the whole image becomes its
grayscale (ITU-R 601 luma weights) with probability 0.05, then a Gaussian blur of sigma uniform in [0.1, 0.5] pixels
(a separable 5-tap kernel, reflect padding). No geometric change. Every factor is drawn per image from the run's
generator, after the geometric warps (the other presets draw nothing more, so their runs are unchanged); all of it
is differentiable in the pixels.

The scorer is any ``score(images (B, 3, H, W) in [0, 1]) -> scalar tensor`` (higher is better; the CLIP scorer is
mean cosine similarity). A scorer with a true ``wants_views`` attribute is called ``score(images, views=...)`` with
the :class:`ViewBatch` that made them, so it can render its own targets from the same cameras and augmentations
(the toy :class:`RegionScorer` the tests use).
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from torch import nn

from affviz.core.errors import AffvizError
from affviz.models.point_render import Cameras, auto_radius, orbit_cameras, render
from affviz.models.prompts import STRATEGIES, PromptTable, default_prompt_table, load_prompt_table
from affviz.models.registry import register_model

Tensor = torch.Tensor

GRAY = (180 / 255, 180 / 255, 180 / 255)
HIGHLIGHT = (204 / 255, 1.0, 0.0)


# --------------------------------------------------------------------------------------------------- the field
class FourierFeatures(nn.Module):
    """``[x, sin(2 pi B x), cos(2 pi B x)]`` with a fixed Gaussian ``B`` (features x 3) of scale ``sigma``."""

    def __init__(self, features: int = 256, sigma: float = 5.0, *, generator: torch.Generator | None = None):
        super().__init__()
        self.register_buffer("B", torch.randn(features, 3, generator=generator) * sigma)
        self.out_dim = 3 + 2 * features

    def forward(self, x: Tensor) -> Tensor:
        b: Tensor = self.B  # type: ignore[assignment]  # a registered buffer; nn.Module's __getattr__ is untyped
        proj = 2 * math.pi * x @ b.T
        return torch.cat([x, torch.sin(proj), torch.cos(proj)], dim=-1)


class NeuralHighlighter(nn.Module):
    """Positional encoding + MLP: points (N, 3) in the unit ball -> highlight probability (N,) in [0, 1]."""

    def __init__(self, depth: int = 4, width: int = 256, *, features: int = 256, sigma: float = 5.0,
                 generator: torch.Generator | None = None):
        super().__init__()
        if depth < 1 or width < 1:
            raise ValueError("depth and width must be at least 1")
        self.encode = FourierFeatures(features, sigma, generator=generator)
        layers: list[nn.Module] = []
        dim = self.encode.out_dim
        for _ in range(depth):
            layers += [nn.Linear(dim, width), nn.LayerNorm(width), nn.ReLU()]
            dim = width
        layers.append(nn.Linear(dim, 1))
        self.mlp = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return torch.sigmoid(self.mlp(self.encode(x))).squeeze(-1)


def normalize_points(points: np.ndarray | Tensor) -> Tensor:
    """Float32 points centred on their bounding box and scaled into the unit ball."""
    p = torch.from_numpy(np.array(points, dtype=np.float32))   # a copy: the input may be read-only
    centre = (p.max(dim=0).values + p.min(dim=0).values) / 2
    p = p - centre
    scale = float(p.norm(dim=1).max())
    return p / (scale if scale > 0 else 1.0)


# ------------------------------------------------------------------------------------------- augmentations
@dataclass(frozen=True)
class Augmentation:
    """A random geometric / colour transform of a render, drawn per image (the paper's §5.1 presets)."""

    crop: tuple[float, float] = (1.0, 1.0)          # area fraction of a square random crop, resized back
    perspective_p: float = 0.0                      # probability and strength of a random perspective warp
    perspective_scale: float = 0.0
    rotate: float = 0.0                             # degrees, +-
    translate: float = 0.0                          # fraction of the image, +-
    scale: float = 0.0                              # fraction, +-
    color: float = 0.0                              # brightness jitter, +-
    contrast: float = 0.0                           # contrast jitter, +- (blend with the mean gray level)
    saturation: float = 0.0                         # saturation jitter, +- (blend with the grayscale)
    grayscale_p: float = 0.0                        # probability of turning the image to grayscale
    blur: tuple[float, float] = (0.0, 0.0)          # Gaussian blur sigma range in pixels ((0, 0): none)

    @property
    def lighting(self) -> bool:
        """Whether this preset changes more than geometry and brightness (contrast, saturation, gray, blur)."""
        return bool(self.contrast or self.saturation or self.grayscale_p or self.blur[1] > 0)


AUGMENTATIONS = {
    "none": Augmentation(),
    "default": Augmentation(perspective_p=0.8, perspective_scale=0.5),
    "balanced": Augmentation(crop=(0.95, 1.0), perspective_p=0.7, perspective_scale=0.3, color=0.1),
    "viewpoint": Augmentation(perspective_p=0.9, perspective_scale=0.6, rotate=15.0, translate=0.1, scale=0.1),
    "lighting": Augmentation(color=0.2, contrast=0.2, saturation=0.2, grayscale_p=0.05, blur=(0.1, 0.5)),
}


def _homography(src: Tensor, dst: Tensor) -> Tensor:
    """3x3 matrices (B, 3, 3) mapping the 4 points ``src`` (B, 4, 2) to ``dst`` (B, 4, 2)."""
    b = src.shape[0]
    x, y = src[..., 0], src[..., 1]
    u, v = dst[..., 0], dst[..., 1]
    zero, one = torch.zeros_like(x), torch.ones_like(x)
    rows_u = torch.stack([x, y, one, zero, zero, zero, -u * x, -u * y], dim=-1)
    rows_v = torch.stack([zero, zero, zero, x, y, one, -v * x, -v * y], dim=-1)
    a = torch.cat([rows_u, rows_v], dim=1)
    rhs = torch.cat([u, v], dim=1)
    h = torch.linalg.solve(a, rhs)
    return torch.cat([h, torch.ones(b, 1)], dim=1).reshape(b, 3, 3)


def sample_warps(n: int, aug: Augmentation, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """``n`` random warps: homographies (n, 3, 3) from output to input normalised coordinates, brightness (n,)."""
    def uni(lo: float, hi: float, size: tuple[int, ...] = (n,)) -> Tensor:
        return lo + (hi - lo) * torch.rand(size, generator=generator)

    corners = torch.tensor([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]).expand(n, 4, 2)
    # perspective: the whole image squeezed into a random inward quadrilateral (as torchvision's RandomPerspective)
    inward = uni(0.0, aug.perspective_scale, (n, 4, 2)) * (torch.rand((n, 1, 1), generator=generator)
                                                           < aug.perspective_p)
    quad = corners - corners.sign() * inward
    warp = _homography(quad, corners)
    # crop (square, area fraction in aug.crop), then rotation / translation / scale about the centre
    side = torch.sqrt(uni(*aug.crop))
    cx = uni(-1.0, 1.0) * (1 - side)
    cy = uni(-1.0, 1.0) * (1 - side)
    theta = torch.deg2rad(uni(-aug.rotate, aug.rotate))
    s = 1.0 / (1.0 + uni(-aug.scale, aug.scale))
    tx = uni(-aug.translate, aug.translate) * 2
    ty = uni(-aug.translate, aug.translate) * 2
    aff = torch.zeros(n, 3, 3)
    aff[:, 0, 0] = side * s * torch.cos(theta)
    aff[:, 0, 1] = -side * s * torch.sin(theta)
    aff[:, 1, 0] = side * s * torch.sin(theta)
    aff[:, 1, 1] = side * s * torch.cos(theta)
    aff[:, 0, 2] = cx - tx * side
    aff[:, 1, 2] = cy - ty * side
    aff[:, 2, 2] = 1.0
    bright = 1.0 + uni(-aug.color, aug.color)
    return aff @ warp, bright


def apply_warps(images: Tensor, warps: Tensor, bright: Tensor, fill: Tensor) -> Tensor:
    """Resample ``images`` (n, 3, H, W) through ``warps``; outside the source is ``fill`` (3,)."""
    n, _, h, w = images.shape
    ys = (torch.arange(h, dtype=images.dtype) + 0.5) / h * 2 - 1
    xs = (torch.arange(w, dtype=images.dtype) + 0.5) / w * 2 - 1
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    grid = torch.stack([gx, gy, torch.ones_like(gx)], dim=-1).reshape(1, -1, 3)
    src = grid @ warps.transpose(1, 2)
    src = src[..., :2] / src[..., 2:].clamp_min(1e-6)
    src = src.reshape(n, h, w, 2)
    # sample (image - fill) with zero padding: outside the source becomes exactly the fill colour
    f = fill.reshape(1, 3, 1, 1)
    out = nn.functional.grid_sample(images - f, src, mode="bilinear", padding_mode="zeros",
                                    align_corners=False) + f
    return (out * bright.reshape(n, 1, 1, 1)).clamp(0.0, 1.0)


@dataclass
class Lighting:
    """Per-image colour changes of the "lighting" preset (each (n,)): contrast and saturation factors, whether to
    turn to grayscale (bool), and the blur sigma in pixels (0: none)."""

    contrast: Tensor
    saturation: Tensor
    grayscale: Tensor
    sigma: Tensor


def sample_lighting(n: int, aug: Augmentation, generator: torch.Generator) -> Lighting:
    """``n`` random colour changes of ``aug`` (brightness is :func:`sample_warps`'): factors uniform in
    ``1 +- aug.contrast`` / ``1 +- aug.saturation``, grayscale with probability ``aug.grayscale_p``, blur sigma
    uniform in ``aug.blur``."""
    def uni(lo: float, hi: float) -> Tensor:
        return lo + (hi - lo) * torch.rand(n, generator=generator)

    return Lighting(contrast=uni(1 - aug.contrast, 1 + aug.contrast),
                    saturation=uni(1 - aug.saturation, 1 + aug.saturation),
                    grayscale=torch.rand(n, generator=generator) < aug.grayscale_p,
                    sigma=uni(*aug.blur))


_LUMA = (0.299, 0.587, 0.114)
_BLUR_RADIUS = 2   # a 5-tap kernel: 4 sigma at the paper's largest sigma 0.5


def _gray(images: Tensor) -> Tensor:
    w = torch.tensor(_LUMA, dtype=images.dtype, device=images.device).reshape(1, 3, 1, 1)
    return (images * w).sum(dim=1, keepdim=True)


def apply_lighting(images: Tensor, light: Lighting) -> Tensor:
    """``images`` (n, 3, H, W) in [0, 1] with ``light``'s contrast, saturation, grayscale and blur, in that order
    (differentiable; values stay in [0, 1])."""
    n = images.shape[0]
    col = (n, 1, 1, 1)
    gray = _gray(images)
    mean = gray.mean(dim=(1, 2, 3), keepdim=True)
    out = (light.contrast.reshape(col) * (images - mean) + mean).clamp(0.0, 1.0)
    gray = _gray(out)
    out = (light.saturation.reshape(col) * (out - gray) + gray).clamp(0.0, 1.0)
    out = torch.where(light.grayscale.reshape(col), _gray(out).expand_as(out), out)
    sigma = light.sigma.to(images.dtype)
    if bool((sigma > 0).any()):
        taps = torch.arange(-_BLUR_RADIUS, _BLUR_RADIUS + 1, dtype=images.dtype)
        k = torch.exp(-taps[None, :] ** 2 / (2 * sigma.clamp_min(1e-3)[:, None] ** 2))
        k = k / k.sum(dim=1, keepdim=True)
        k = torch.where((sigma > 0)[:, None], k, (taps == 0).to(k.dtype)[None, :])   # sigma 0: identity
        k = k.repeat_interleave(3, dim=0)                                            # (n * 3, taps)
        h, w = out.shape[-2:]
        flat = out.reshape(1, n * 3, h, w)
        flat = nn.functional.pad(flat, (_BLUR_RADIUS,) * 4, mode="reflect")
        flat = nn.functional.conv2d(flat, k.reshape(n * 3, 1, 1, -1), groups=n * 3)
        flat = nn.functional.conv2d(flat, k.reshape(n * 3, 1, -1, 1), groups=n * 3)
        out = flat.reshape(n, 3, h, w)
    return out


# ---------------------------------------------------------------------------------------------- the loop
@dataclass(frozen=True)
class HighlightConfig:
    """The optimisation's parameters (defaults: the paper's best configurations, see the module docstring)."""

    steps: int = 500
    lr: float = 1e-3
    depth: int = 4
    width: int = 256
    features: int = 256
    sigma: float = 5.0
    views: int = 2
    augs: int = 3
    augmentation: str = "default"
    size: int = 224
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)    # the official datasets are y-up
    elevation: tuple[float, float] = (-30.0, 60.0)
    distance: float = 2.5
    fov: float = 60.0
    radius_factor: float = 1.0
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gray: tuple[float, float, float] = GRAY
    highlight: tuple[float, float, float] = HIGHLIGHT
    report_every: int = 10
    threshold: float | None = None    # None: the probabilities; else the highlight mask p >= threshold (IoU's)

    def check(self) -> None:
        if self.steps < 0 or self.views < 1 or self.augs < 0 or self.size < 8 or self.lr <= 0:
            raise AffvizError(f"bad highlighter parameters: steps {self.steps}, views {self.views}, augs "
                              f"{self.augs}, size {self.size}, lr {self.lr}",
                              fix="steps >= 0, views >= 1, augs >= 0, size >= 8, lr > 0")
        if self.threshold is not None and not 0.0 <= self.threshold < 1.0:
            raise AffvizError(f"bad highlighter threshold {self.threshold}", fix="a threshold in [0, 1), or none")
        if self.augmentation not in AUGMENTATIONS:
            raise AffvizError(f"unknown augmentation {self.augmentation!r}",
                              fix=f"one of {', '.join(sorted(AUGMENTATIONS))}")


@dataclass
class ViewBatch:
    """The cameras and augmentations of one step, so a scorer can render targets exactly as the images were."""

    points: Tensor                  # normalised (N, 3)
    cameras: Cameras
    size: int
    radius: float
    background: Tensor
    augs: int
    warps: Tensor | None = None     # (views * augs, 3, 3)
    bright: Tensor | None = None
    lighting: Lighting | None = None    # the "lighting" preset's colour changes, one per augmented image

    def render(self, colors: Tensor) -> Tensor:
        """``colors`` (N, 3) rendered and augmented as this step's images: (views * max(augs, 1), 3, H, W)."""
        img = render(self.points, colors, self.cameras, self.size, radius=self.radius, background=self.background)
        return self.augment(img)

    def augment(self, images: Tensor) -> Tensor:
        if self.augs == 0 or self.warps is None or self.bright is None:
            return images
        rep = images.repeat_interleave(self.augs, dim=0)
        out = apply_warps(rep, self.warps, self.bright, self.background)
        return out if self.lighting is None else apply_lighting(out, self.lighting)


@dataclass
class Progress:
    """What the callback sees: the step done (1-based), the loss (-score), the score, seconds so far, and every
    ``report_every`` steps (and at the end) the current per-point probabilities."""

    step: int
    steps: int
    loss: float
    score: float
    elapsed: float
    probabilities: np.ndarray | None = None


@dataclass
class HighlightResult:
    probabilities: np.ndarray                     # (N,) float32 in [0, 1]
    steps_done: int
    stopped: bool
    history: list[tuple[int, float, float]] = field(default_factory=list)   # (step, score, elapsed)
    prompt: str = ""


Scorer = Callable[..., Tensor]


def highlight(points: np.ndarray, scorer: Scorer, config: HighlightConfig | None = None, *, seed: int = 0,
              callback: Callable[[Progress], object] | None = None) -> HighlightResult:
    """Optimise a :class:`NeuralHighlighter` on ``points`` (N, 3) so that ``scorer`` of its renders is maximal.

    ``callback(progress)`` is called after every step; a truthy return value stops the run, which keeps the
    current result (``stopped``). Deterministic for a given ``seed`` (on one machine and thread count).
    """
    cfg = config or HighlightConfig()
    cfg.check()
    pts_np = np.asarray(points, dtype=np.float32)
    if pts_np.ndim != 2 or pts_np.shape[1] != 3 or pts_np.shape[0] < 2:
        raise AffvizError(f"the highlighter needs a point cloud of at least 2 points (an (N, 3) array, N >= 2), "
                          f"got shape {pts_np.shape}",
                          fix="give the object's points (x, y, z per row; a dataset sample has thousands): it "
                              "highlights a part of an object, and one point has no parts")
    if not np.isfinite(pts_np).all():
        bad = int((~np.isfinite(pts_np)).any(axis=1).sum())
        raise AffvizError(f"the point cloud holds NaN or infinite coordinates ({bad} of {len(pts_np)} points)",
                          fix="drop those points (or fix the file they came from) before highlighting")
    if float(np.ptp(pts_np, axis=0).max()) == 0.0:
        raise AffvizError(f"the point cloud's {len(pts_np)} points are all at one place {pts_np[0].tolist()}",
                          fix="give the object's points: a cloud with some extent to render and highlight")
    pts = normalize_points(pts_np)
    gen = torch.Generator().manual_seed(int(seed))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        net = NeuralHighlighter(cfg.depth, cfg.width, features=cfg.features, sigma=cfg.sigma, generator=gen)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    radius = auto_radius(pts, factor=cfg.radius_factor)
    gray = torch.tensor(cfg.gray)
    hl = torch.tensor(cfg.highlight)
    bg = torch.tensor(cfg.background)
    aug = AUGMENTATIONS[cfg.augmentation]
    wants_views = bool(getattr(scorer, "wants_views", False))
    history: list[tuple[int, float, float]] = []
    t0 = time.perf_counter()
    stopped = False
    step = 0
    for step in range(1, cfg.steps + 1):
        az = torch.rand(cfg.views, generator=gen) * 360.0
        el = cfg.elevation[0] + (cfg.elevation[1] - cfg.elevation[0]) * torch.rand(cfg.views, generator=gen)
        cams = orbit_cameras(az, el, cfg.distance, fov=cfg.fov, up=cfg.up)
        batch = ViewBatch(pts, cams, cfg.size, radius, bg, cfg.augs)
        if cfg.augs:
            batch.warps, batch.bright = sample_warps(cfg.views * cfg.augs, aug, gen)
            if aug.lighting:
                batch.lighting = sample_lighting(cfg.views * cfg.augs, aug, gen)
        p = net(pts)
        colors = (1 - p)[:, None] * gray + p[:, None] * hl
        images = batch.render(colors)
        score = scorer(images, views=batch) if wants_views else scorer(images)
        loss = -score
        opt.zero_grad()
        loss.backward()
        opt.step()
        elapsed = time.perf_counter() - t0
        history.append((step, float(score.detach()), elapsed))
        if callback is not None:
            probs = None
            if step % max(1, cfg.report_every) == 0 or step == cfg.steps:
                probs = _probabilities(net, pts)
            if callback(Progress(step, cfg.steps, float(loss.detach()), float(score.detach()), elapsed, probs)):
                stopped = True
                break
    return HighlightResult(_probabilities(net, pts), step, stopped, history)


def _probabilities(net: NeuralHighlighter, pts: Tensor) -> np.ndarray:
    with torch.no_grad():
        return net(pts).numpy().astype(np.float32).clip(0.0, 1.0)


# ------------------------------------------------------------------------------------------- toy scorer
class RegionScorer:
    """A differentiable stand-in for CLIP that knows the answer: it rewards highlight colour on the pixels where
    the points of ``region`` (N,) bool are seen and penalises it on the rest of the object (the mean, over the
    object's pixels, of the highlight-likeness times +1 / -1). Needs no model; proves renderer, field and loop."""

    wants_views = True

    def __init__(self, region: np.ndarray, *, gray: tuple[float, float, float] = GRAY,
                 highlight: tuple[float, float, float] = HIGHLIGHT):
        self.region = torch.as_tensor(np.asarray(region, dtype=bool))
        self.gray = torch.tensor(gray).reshape(1, 3, 1, 1)
        axis = torch.tensor(highlight) - torch.tensor(gray)
        self.axis = (axis / (axis @ axis)).reshape(1, 3, 1, 1)

    def __call__(self, images: Tensor, *, views: ViewBatch) -> Tensor:
        with torch.no_grad():
            ind = self.region.to(images.dtype)[:, None].expand(-1, 3)
            inside = views.render(ind)[:, :1]
            obj = views.render(torch.ones_like(ind))[:, :1]
            bg = views.background.reshape(1, 3, 1, 1)
            inside = inside - bg[:, :1]
            obj = obj - bg[:, :1]
        like = ((images - self.gray) * self.axis).sum(dim=1, keepdim=True)
        return (like * (2 * inside - obj)).sum() / obj.sum().clamp_min(1e-6)


# -------------------------------------------------------------------------------------- as a GroundingModel
QUESTION = "question"   # the strategy that takes the typed question itself as the prompt
PROMPT_STRATEGIES = (*STRATEGIES, QUESTION)


class HighlighterModel:
    """The highlighter as a grounding model. ``scorer_for(prompt)`` makes the scorer (CLIP with the prompt, or a
    test's); ``strategy`` is one of the paper's (:data:`affviz.models.prompts.STRATEGIES`: the prompt is made from
    the task's affordance and object class, the ``target`` input) or ``"question"`` (the typed question is the
    prompt, the ``text`` input). ``progressive``: the page runs it in the background with progress and Stop."""

    name = "highlighter"
    progressive = True

    def __init__(self, scorer_for: Callable[[str], Scorer], config: HighlightConfig | None = None, *,
                 strategy: str = "basic", prompts: PromptTable | None = None):
        if strategy not in PROMPT_STRATEGIES:
            raise AffvizError(f"unknown prompt strategy {strategy!r}", fix=f"one of {', '.join(PROMPT_STRATEGIES)}")
        self.scorer_for = scorer_for
        self.config = config or HighlightConfig()
        self.config.check()
        self.strategy = strategy
        self.prompts = prompts or default_prompt_table()

    @property
    def inputs(self) -> frozenset[str]:
        return frozenset({"text"}) if self.strategy == QUESTION else frozenset({"target"})

    def with_config(self, *, strategy: str | None = None, **changes) -> HighlighterModel:
        """The same model (same CLIP, same prompt table) with other parameters (:class:`HighlightConfig`'s)."""
        model = HighlighterModel(self.scorer_for, replace(self.config, **changes), strategy=strategy or self.strategy,
                                 prompts=self.prompts)
        model.name = self.name
        return model

    def prompt_for(self, *, text: str | None = None, target: dict | None = None) -> str:
        """The prompt this model optimises for: the question (strategy ``question``), else the strategy's template
        filled with ``target``'s affordance and shape (object class)."""
        if self.strategy == QUESTION:
            if not text or not text.strip():
                raise AffvizError("the highlighter's prompt is empty", fix="type a question, or pick one of the "
                                  f"prompt strategies {', '.join(STRATEGIES)}")
            return " ".join(text.split())
        if not target or not str(target.get("affordance") or "").strip():
            raise AffvizError(f"the {self.strategy!r} prompt needs the affordance (and the object class)",
                              fix="ground a dataset task, or use the 'question' strategy with a typed prompt")
        return self.prompts.prompt(str(target["affordance"]), target.get("shape"), self.strategy)

    def predict(self, points: np.ndarray, *, text: str | None = None, target: dict | None = None, seed: int = 0,
                callback: Callable[[Progress], object] | None = None, **_query) -> np.ndarray:
        return self.run(points, text=text, target=target, seed=seed, callback=callback).probabilities

    def run(self, points: np.ndarray, *, text: str | None = None, target: dict | None = None, seed: int = 0,
            callback: Callable[[Progress], object] | None = None) -> HighlightResult:
        """:func:`highlight` with this model's prompt and parameters; ``probabilities`` are thresholded into
        {0, 1} when the config has a ``threshold``."""
        prompt = self.prompt_for(text=text, target=target)
        result = highlight(points, self.scorer_for(prompt), self.config, seed=seed, callback=callback)
        result.prompt = prompt
        if self.config.threshold is not None:
            result.probabilities = (result.probabilities >= self.config.threshold).astype(np.float32)
        return result


@register_model("highlighter")
def create(checkpoint=None, *, clip=None, prompts=None, strategy: str = "basic", arch: str | None = None,
           **config) -> HighlighterModel:
    """Point Cloud Affordance Highlighter: label-free CLIP test-time optimisation (--clip PATH or $AFFVIZ_CLIP)"""
    from affviz.models.clip_loader import clip_scorer, load_clip
    from affviz.models.registry import ModelError

    if checkpoint is not None:
        raise ModelError("the highlighter has no checkpoint: it is optimised on each object at test time",
                         file=checkpoint, fix="give the CLIP with --clip PATH (or $AFFVIZ_CLIP) instead")
    table = load_prompt_table(prompts)
    model = load_clip(clip, arch=arch)
    return HighlighterModel(lambda prompt: clip_scorer(model, prompt), HighlightConfig(**config),
                            strategy=strategy, prompts=table)
