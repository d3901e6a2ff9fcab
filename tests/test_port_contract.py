"""The contract every registered model keeps (timm's test_models.py style), parametrised over the registry.

For each model of ``list_models()``: ``predict`` returns (N,) float32 scores, finite, in [0, 1], for the stored
point count, fewer and more, without CUDA; the same seed gives the same output and another seed another one (the
seed reaches the point sampling); the caller's points, image, boxes and knowledge are left as they were; the global
random generators (numpy, torch, ``random``) are not touched. Ports are built
with random weights from a config (RoBERTa from a tiny config folder): nothing is downloaded. A model added to the
registry without a builder here fails, so the contract covers every model.
"""
from __future__ import annotations

import copy
import random
from pathlib import Path

import numpy as np
import pytest
import torch

from affviz.benchmarks.fixtures import write_roberta_folder
from affviz.models.registry import create_model, list_models

QUESTION = "Where would you grasp the mug?"
KNOWLEDGE = {"human": ["grasp the mug using the hand around the handle", " pour the water from the mouth",
                       " lift the mug with fingers"],
             "object": "the handle of the mug: a curved loop on the side of the body."}
BOXES = {"subject": (12.6, 30.2, 210.9, 290.5), "object": (150.0, 80.4, 395.7, 299.0)}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def roberta(tmp_path_factory):
    return write_roberta_folder(tmp_path_factory.mktemp("roberta"), num_hidden_layers=1, hidden_size=32,
                                num_attention_heads=2, intermediate_size=64)


def _pointrefer(roberta):
    from affviz.models.pointrefer import PointReferModel

    return PointReferModel.random(roberta, seed=0)


def _iagnet(roberta):
    from affviz.models.iagnet import IAGNetModel

    return IAGNetModel.random(seed=3)


def _great(roberta):
    from affviz.models.great import GREATModel

    return GREATModel.random(roberta, seed=11)


def _highlighter(roberta):
    import tempfile

    from affviz.benchmarks.fixtures import write_clip_folder
    from affviz.models.highlighter import create

    clip = write_clip_folder(Path(tempfile.mkdtemp(prefix="affviz-contract-clip-")))
    return create(clip=clip, steps=3, size=32, views=1, augs=1, width=16, depth=1, features=16)


# name -> builder(roberta folder); the built-in defaults load their shipped weights (in the repository)
BUILDERS = {
    "default-text": lambda roberta: create_model("default-text"),
    "default-image": lambda roberta: create_model("default-image"),
    "pointrefer": _pointrefer,
    "iagnet": _iagnet,
    "great": _great,
    "highlighter": _highlighter,
    "queryme": lambda roberta: create_model("queryme"),
}
# an interaction image with its depth stored beside it, for the models that lift it (``image_path``)
DEPTH_IMAGE = Path(__file__).parents[1] / "static" / "demo" / "images" / "mug_katorlegaz_coffee-mug_grasp_0.jpg"

# registered models whose scores do not depend on the seed (they sample nothing); none of the built-ins
SEED_FREE: set[str] = set()

# 2D models (``is_2d``: ``predict(sample, question) -> (H*W,)`` on a picture, not points): their contract is in their
# own tests (tests/test_default_2d.py, tests/test_iagnet2d.py)
PICTURE_MODELS = {"default-2d", "iagnet-2d"}

_MODELS: dict = {}


def test_every_registered_model_is_covered():
    missing = set(list_models()) - set(BUILDERS) - PICTURE_MODELS
    assert not missing, f"{sorted(missing)} registered but with no builder in {__name__}.BUILDERS: add one"


@pytest.fixture(params=[m for m in list_models() if m not in PICTURE_MODELS])
def model(request, roberta, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # nothing may need CUDA
    name = request.param
    assert name in BUILDERS, f"{name} is registered but has no builder in {__name__}.BUILDERS: add one"
    if name not in _MODELS:      # built once per session: random ports take seconds
        _MODELS[name] = BUILDERS[name](roberta)
    return _MODELS[name]


def _query(model, n):
    rng = np.random.default_rng(n)
    points = (rng.normal(size=(n, 3)) * [0.3, 0.2, 0.5] + [1.0, -2.0, 0.5]).astype(np.float32)
    query = {}
    if "text" in model.inputs:
        query["text"] = QUESTION
    if "image" in model.inputs:
        query["image"] = np.random.default_rng(1).integers(0, 256, (300, 400, 3), dtype=np.uint8)
    if "image_path" in model.inputs:
        from affviz.core.images import read_image

        query["image"], query["image_path"] = read_image(DEPTH_IMAGE), DEPTH_IMAGE
    if "boxes" in model.inputs:
        query["boxes"] = dict(BOXES)
    if "knowledge" in model.inputs:
        query["knowledge"] = copy.deepcopy(KNOWLEDGE)
    if "target" in model.inputs:
        query["target"] = {"affordance": "grasp", "shape": "mug"}
    return points, query


def _global_rng_state():
    name, keys, pos, has_gauss, gauss = np.random.get_state()
    return (name, keys.copy(), pos, has_gauss, gauss), torch.get_rng_state().clone(), random.getstate()


def _same_rng_state(a, b):
    return (a[0][0] == b[0][0] and np.array_equal(a[0][1], b[0][1]) and a[0][2:] == b[0][2:]
            and torch.equal(a[1], b[1]) and a[2] == b[2])


def check_scores(model, n):
    """(n,) float32, finite, in [0, 1]; the same seed gives the same scores."""
    points, query = _query(model, n)
    out = model.predict(points, seed=0, **query)
    assert isinstance(out, np.ndarray) and out.shape == (n,) and out.dtype == np.float32
    assert np.isfinite(out).all() and out.min() >= 0.0 and out.max() <= 1.0
    assert np.array_equal(out, model.predict(points, seed=0, **query)), "the same seed gave other scores"


def check_seed_is_used(model):
    """Another seed, other scores: the seed reaches the model's sampling."""
    points, query = _query(model, 2048)
    assert not np.array_equal(model.predict(points, seed=0, **query), model.predict(points, seed=1, **query)), \
        "the seed changes nothing: pass it to the sampling, or list the model in SEED_FREE"


def check_untouched(model):
    """The caller's inputs and the global generators are as they were after ``predict``."""
    points, query = _query(model, 2048)
    kept_points, kept_query = points.copy(), copy.deepcopy(query)
    before = _global_rng_state()
    model.predict(points, seed=5, **query)
    assert _same_rng_state(before, _global_rng_state()), "predict used or reseeded a global random generator"
    assert points.dtype == kept_points.dtype and np.array_equal(points, kept_points)
    assert set(query) == set(kept_query)
    for key, value in kept_query.items():
        if isinstance(value, np.ndarray):
            assert query[key].dtype == value.dtype and np.array_equal(query[key], value), key
        else:
            assert query[key] == value, key


@pytest.mark.slow      # building and running the five models: minutes on a 2-core machine
@pytest.mark.parametrize("n", [2048, 1000, 3000])  # as the networks run, fewer (tiled), more (a seeded subset)
def test_scores_shape_range_and_seed(model, n):
    check_scores(model, n)


@pytest.mark.slow
def test_the_seed_is_used(model):
    if model.name.split("[")[0] in SEED_FREE:
        pytest.skip("samples nothing")
    check_seed_is_used(model)


@pytest.mark.slow
def test_inputs_and_global_generators_are_untouched(model):
    check_untouched(model)


# ---------------------------------------------------------------------------------- the checks catch breakage
class _Plugin:
    """A plugin model as a user might write one, with one way of breaking the contract."""

    name = "broken"
    inputs = frozenset({"text", "image", "boxes"})

    def __init__(self, fault):
        self.fault, self.calls = fault, 0

    def predict(self, points, *, text=None, image=None, boxes=None, knowledge=None, seed=0):
        self.calls += 1
        n = len(points)
        out = np.random.default_rng(seed).random(n).astype(np.float32)
        if self.fault == "column":
            return out[:, None]
        if self.fault == "float64":
            return out.astype(np.float64)
        if self.fault == "logits":
            return out * 4 - 2
        if self.fault == "nan":
            out[0] = np.nan
        if self.fault == "unseeded":
            out = np.random.default_rng().random(n).astype(np.float32)
        if self.fault == "ignores-seed":
            out = np.random.default_rng(0).random(n).astype(np.float32)
        if self.fault == "global-numpy":
            np.random.seed(seed)
        if self.fault == "global-torch":
            torch.rand(1)
        if self.fault == "global-random":
            random.random()
        if self.fault == "centres-points":
            points -= points.mean(0)
        if self.fault == "scales-boxes":
            boxes["subject"] = tuple(v / 2 for v in boxes["subject"])
        if self.fault == "image-in-place":
            image[..., 0] = 0
        return out


def test_a_plugin_that_keeps_the_contract_passes():
    check_scores(_Plugin(None), 300)
    check_seed_is_used(_Plugin(None))
    check_untouched(_Plugin(None))


def test_the_seed_check_catches_a_model_that_ignores_it():
    with pytest.raises(AssertionError):
        check_seed_is_used(_Plugin("ignores-seed"))


@pytest.mark.parametrize("fault", ["column", "float64", "logits", "nan", "unseeded"])
def test_the_score_check_catches(fault):
    with pytest.raises(AssertionError):
        check_scores(_Plugin(fault), 300)


@pytest.mark.parametrize("fault", ["global-numpy", "global-torch", "global-random", "centres-points",
                                   "scales-boxes", "image-in-place"])
def test_the_untouched_check_catches(fault):
    with pytest.raises(AssertionError):
        check_untouched(_Plugin(fault))
