"""The highlighter's field and loop, proven end to end with the toy scorer (no CLIP)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from affviz.core.errors import AffvizError  # noqa: E402
from affviz.models.base import GroundingModel  # noqa: E402
from affviz.models.highlighter import (  # noqa: E402
    AUGMENTATIONS,
    HighlightConfig,
    HighlighterModel,
    NeuralHighlighter,
    RegionScorer,
    apply_warps,
    highlight,
    normalize_points,
    sample_warps,
)

# small and fast: the toy problem does not need the paper's 224 px, width 256 or lr 1e-3
FAST = HighlightConfig(steps=100, lr=1e-2, size=64, views=2, augs=1, width=64, depth=2, features=64, sigma=2.0)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def sphere(n: int = 1500, seed: int = 0) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 3)).astype(np.float32)
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


def test_toy_scorer_highlights_the_known_region():
    # a sphere (y up, as the config's default) moved and scaled away from the unit ball, its top cap the region
    pts = sphere() * 3.0 + np.array([10.0, -2.0, 5.0], np.float32)
    region = (pts[:, 1] - (-2.0)) / 3.0 > 0.5
    seen: list[int] = []
    res = highlight(pts, RegionScorer(region), FAST, seed=0, callback=lambda p: seen.append(p.step))
    assert res.probabilities.shape == (len(pts),) and res.probabilities.dtype == np.float32
    assert 0.0 <= res.probabilities.min() and res.probabilities.max() <= 1.0
    assert iou(res.probabilities > 0.5, region) >= 0.8
    assert res.history[-1][1] > res.history[0][1]
    assert seen == list(range(1, FAST.steps + 1)) and not res.stopped


def test_toy_scorer_on_a_box_side():
    g = np.random.default_rng(1)
    pts = g.uniform(-1, 1, size=(1500, 3)).astype(np.float32)
    axis = g.integers(0, 3, size=1500)
    pts[np.arange(1500), axis] = np.sign(pts[np.arange(1500), axis])     # on the faces of a cube
    pts[:, 2] *= 0.5
    region = pts[:, 0] > 0.6                                             # a slab at one side
    res = highlight(pts, RegionScorer(region), FAST, seed=3)
    assert iou(res.probabilities > 0.5, region) >= 0.8


def assert_seeded(pts, region, cfg, seed):
    """The same seed gives the same probabilities, the next seed others."""
    a = highlight(pts, RegionScorer(region), cfg, seed=seed).probabilities
    b = highlight(pts, RegionScorer(region), cfg, seed=seed).probabilities
    c = highlight(pts, RegionScorer(region), cfg, seed=seed + 1).probabilities
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_seeded_and_stoppable():
    pts = sphere(400)
    region = pts[:, 1] > 0.5
    cfg = HighlightConfig(steps=4, size=32, width=16, depth=1, features=8, report_every=2)
    assert_seeded(pts, region, cfg, 7)
    got = []

    def stop_at_two(p):
        got.append(p)
        return p.step == 2

    res = highlight(pts, RegionScorer(region), cfg, seed=7, callback=stop_at_two)
    assert res.stopped and res.steps_done == 2 and len(got) == 2
    assert got[0].probabilities is None and got[1].probabilities is not None
    assert np.array_equal(got[1].probabilities, res.probabilities)


def test_plain_scorer_gets_images_only():
    pts = sphere(300)
    shapes = []

    def scorer(images):
        shapes.append(tuple(images.shape))
        return images[:, 1].mean() - images[:, 2].mean()

    cfg = HighlightConfig(steps=2, size=32, views=3, augs=2, width=16, depth=1, features=8)
    highlight(pts, scorer, cfg)
    assert shapes == [(6, 3, 32, 32)] * 2


def test_field_and_augmentations():
    net = NeuralHighlighter(depth=3, width=32, features=16)
    p = net(normalize_points(sphere(50) * 5 + 3))
    assert p.shape == (50,) and bool(((p >= 0) & (p <= 1)).all())
    assert float(normalize_points(sphere(50) * 5 + 3).norm(dim=1).max()) == pytest.approx(1.0)
    g = torch.Generator().manual_seed(0)
    imgs = torch.rand(3, 3, 16, 16, generator=g)
    warps, bright = sample_warps(3, AUGMENTATIONS["none"], g)
    assert torch.allclose(apply_warps(imgs, warps, bright, torch.zeros(3)), imgs, atol=1e-5)
    for name in ("default", "balanced", "viewpoint"):
        warps, bright = sample_warps(3, AUGMENTATIONS[name], g)
        out = apply_warps(imgs.requires_grad_(True), warps, bright, torch.zeros(3))
        assert out.shape == imgs.shape and torch.isfinite(out).all()


def test_as_grounding_model_and_bad_input():
    prompts = []
    model = HighlighterModel(lambda prompt: prompts.append(prompt) or (lambda images: images.mean()),
                             HighlightConfig(steps=1, size=16, width=8, depth=1, features=4), strategy="question")
    assert isinstance(model, GroundingModel) and model.name == "highlighter" and model.inputs == {"text"}
    out = model.predict(sphere(100), text="A 3D render of a gray mug with  highlighted grasp regions.", seed=0)
    assert out.shape == (100,) and out.dtype == np.float32
    assert prompts == ["A 3D render of a gray mug with highlighted grasp regions."]
    with pytest.raises(AffvizError, match="prompt"):
        model.predict(sphere(100), text="  ")
    with pytest.raises(AffvizError, match="N >= 2"):
        model.predict(np.zeros((1, 3), np.float32), text="x")
    with pytest.raises(AffvizError, match="NaN"):
        model.predict(np.full((5, 3), np.nan, np.float32), text="x")
    with pytest.raises(AffvizError, match="augmentation"):
        model.with_config(augmentation="nope")
    # the paper's strategies make the prompt of the task's affordance and object class (the target input)
    basic = model.with_config(strategy="basic")
    assert basic.inputs == {"target"}
    basic.predict(sphere(50), target={"affordance": "grasp", "shape": "mug"})
    assert prompts[-1] == "A 3D render of a gray mug with highlighted grasp regions."
    with pytest.raises(AffvizError, match="affordance"):
        basic.predict(sphere(50), target=None)
    binary = model.with_config(threshold=0.5).predict(sphere(50), text="x")
    assert set(np.unique(binary)) <= {0.0, 1.0}
    with pytest.raises(AffvizError, match="threshold"):
        model.with_config(threshold=1.5)


def test_lighting_augmentation_is_the_papers_fourth_preset():
    # §5.1 "Lighting Transform": colour manipulations +-20 %, grayscale p=0.05, Gaussian blur sigma 0.1-0.5
    from affviz.models.highlighter import apply_lighting, sample_lighting

    aug = AUGMENTATIONS["lighting"]
    assert (aug.color, aug.contrast, aug.saturation, aug.grayscale_p, aug.blur) == (0.2, 0.2, 0.2, 0.05, (0.1, 0.5))
    n = 400
    light = sample_lighting(n, aug, torch.Generator().manual_seed(0))
    for factor in (light.contrast, light.saturation):
        assert float(factor.min()) >= 0.8 and float(factor.max()) <= 1.2 and float(factor.std()) > 0.05
    assert 0.1 <= float(light.sigma.min()) and float(light.sigma.max()) <= 0.5
    assert 5 <= int(light.grayscale.sum()) <= 40                          # ~ 0.05 x 400
    # seeded from the run's generator: the same seed draws the same changes, another seed others
    again = sample_lighting(n, aug, torch.Generator().manual_seed(0))
    other = sample_lighting(n, aug, torch.Generator().manual_seed(1))
    assert torch.equal(light.sigma, again.sigma) and torch.equal(light.grayscale, again.grayscale)
    assert not torch.equal(light.sigma, other.sigma)
    # no geometric change: the warps of the preset are the identity
    g = torch.Generator().manual_seed(2)
    imgs = torch.rand(n, 3, 12, 12, generator=g)
    warps, bright = sample_warps(n, aug, g)
    assert torch.allclose(warps, torch.eye(3).expand(n, 3, 3), atol=1e-5)
    assert float(bright.min()) >= 0.8 and float(bright.max()) <= 1.2
    # applied: in [0, 1], the grayscale draws have equal channels, the others keep their colour
    x = imgs.clone().requires_grad_(True)
    out = apply_lighting(x, light)
    assert out.shape == imgs.shape and float(out.detach().min()) >= 0.0 and float(out.detach().max()) <= 1.0
    spread = (out.detach().max(dim=1).values - out.min(dim=1).values).amax(dim=(1, 2))
    assert bool((spread[light.grayscale] < 1e-6).all()) and bool((spread[~light.grayscale] > 0.1).all())
    # the blur smooths: neighbouring pixels differ less than before
    def rough(a):
        return float((a[..., 1:] - a[..., :-1]).abs().mean())
    assert rough(out.detach()) < rough(imgs)
    # differentiable: every pixel gets a finite gradient, most of them non-zero
    (out * torch.rand(out.shape, generator=g)).sum().backward()
    assert x.grad is not None and bool(torch.isfinite(x.grad).all()) and float((x.grad != 0).float().mean()) > 0.9


def test_lighting_runs_in_the_loop_seeded_and_the_toy_region_is_still_found():
    pts = sphere(600)
    region = pts[:, 1] > 0.5
    cfg = HighlightConfig(steps=4, size=32, width=16, depth=1, features=8, augs=2, augmentation="lighting")
    assert_seeded(pts, region, cfg, 5)
    shapes = []

    def scorer(images):
        shapes.append(tuple(images.shape))
        return images[:, 1].mean()

    highlight(pts, scorer, cfg)
    assert shapes == [(4, 3, 32, 32)] * 4
    res = highlight(pts * 2 + 1, RegionScorer(region), replace(FAST, augmentation="lighting"), seed=0)
    assert iou(res.probabilities > 0.5, region) >= 0.8
