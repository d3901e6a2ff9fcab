"""The ``queryme`` model affviz runs: training on real demo files, the checkpoint through the registry, predict on
tasks, the viewer's interaction, eval and the noise sweep, and bad input (knowledge text, missing depth, ablations).

The dataset is a real subset of the bundled demo (its points, labels, interaction images, stored depth and
knowledge text, copied into a new ``affviz.json``), so each training run lifts a few dozen images, not 519.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from affviz.core.errors import AffvizError
from affviz.evaluation import query_of
from affviz.formats import open_dataset
from affviz.models.lifting import LiftUnavailable
from affviz.models.registry import ModelError, open_model
from affviz.paths import DEMO_DATASET

TINY = {"d": 32, "heads": 2, "n_queries": 16, "n_layers": 1, "object_width": 0.25, "object_nsample": 0.25,
        "top_k": 256, "n_hoi": 64, "dropout": 0.0}
CLASSES = ("mug", "bottle")


def demo_subset(root: Path, classes=CLASSES) -> Path:
    """The demo's objects of ``classes`` (train and test), their images, depth files and knowledge, as a dataset."""
    manifest = json.loads((DEMO_DATASET / "affviz.json").read_text())
    samples = [s for s in manifest["samples"] if s["class"] in classes]
    ids = {s["id"] for s in samples}
    images = [im for im in manifest["images"] if im["class"] in classes and im["instance"] in ids]
    root.mkdir(parents=True)
    for rel in [p for s in samples for p in (s["points"], s["mesh"], s["labels"])] + \
               [p for im in images for p in (im["path"], im["path"] + ".depth.npz")] + \
               [manifest["questions"], manifest["knowledge"]]:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(DEMO_DATASET / rel, root / rel)
    (root / "affviz.json").write_text(json.dumps(dict(manifest, samples=samples, images=images)))
    return root


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return demo_subset(tmp_path_factory.mktemp("qm") / "data")


@pytest.fixture(scope="module")
def trained(tiny, tmp_path_factory) -> Path:
    from affviz.models.queryme_training import train_queryme

    out = tmp_path_factory.mktemp("qm-weights")
    train_queryme(dataset=tiny, out=out, epochs=1, batch=4, lr=1e-3, config=TINY, threads=1, progress=False,
                  evaluate=False)
    return out / "queryme.pt"


def _task(ds, split="test"):
    t = next(t for t in ds.tasks(split) if t.image is not None)
    return t, ds.sample(t.sample_id)


def test_a_trained_checkpoint_answers_a_task_through_the_registry(tiny, trained):
    ds = open_dataset(tiny)
    model = open_model(f"queryme={trained}")
    assert model.name == "queryme[queryme]" and model.inputs == {"image", "knowledge", "image_path"}
    task, sample = _task(ds)
    query = query_of(task, model.inputs, sample.object_class)
    assert Path(query["image_path"]) == task.image.path and query["knowledge"]["object"]
    a = model.predict(sample.points, **query, seed=3)
    assert a.shape == (len(sample.points),) and a.dtype == np.float32 and 0 <= a.min() <= a.max() <= 1
    np.testing.assert_array_equal(a, model.predict(sample.points, **query, seed=3))
    # Points as stored, in any number: the scores come back for every point.
    more = np.concatenate([sample.points, sample.points[:100] + 1e-3])
    assert model.predict(more, **query).shape == (len(more),)


def test_the_interaction_is_the_lifted_image_and_the_anchors_asa_picks(tiny, trained):
    ds = open_dataset(tiny)
    model = open_model(f"queryme={trained}")
    task, _ = _task(ds)
    query = query_of(task, model.inputs)
    cloud, anchors = model.interaction(image=query["image"], image_path=query["image_path"])
    assert cloud.ndim == 2 and cloud.shape[1] == 6 and 0 < len(cloud) <= 4096
    assert anchors is not None and anchors.shape == (TINY["n_hoi"],)
    assert anchors.min() >= 0 and anchors.max() < len(cloud)
    # The anchors are the top of ASA's importance: a different image gives a different cloud and anchors.
    other = next(t for t in ds.tasks("train") if t.image is not None and t.image.path != task.image.path)
    q2 = query_of(other, model.inputs)
    cloud2, _ = model.interaction(image=q2["image"], image_path=q2["image_path"])
    assert not np.array_equal(cloud[:100], cloud2[:100])


def test_an_interrupted_training_run_resumes_to_the_same_weights(tiny, tmp_path, monkeypatch):
    import affviz.models.queryme as qm
    from affviz.models.queryme_training import train_queryme

    kwargs = dict(dataset=tiny, epochs=3, batch=8, lr=1e-3, config=TINY, threads=1, progress=False,
                  evaluate=False, seed=1)
    whole = train_queryme(out=tmp_path / "a", **kwargs)
    loss = qm.loss
    calls = {"n": 0}

    def failing(*args, **kw):
        calls["n"] += 1
        if calls["n"] == whole["steps"] - 1:
            raise KeyboardInterrupt("killed")
        return loss(*args, **kw)

    monkeypatch.setattr(qm, "loss", failing)
    with pytest.raises(KeyboardInterrupt):
        train_queryme(out=tmp_path / "b", resume=True, **kwargs)
    assert (tmp_path / "b" / ".queryme.resume.pt").is_file()
    monkeypatch.setattr(qm, "loss", loss)
    resumed = train_queryme(out=tmp_path / "b", resume=True, **kwargs)
    assert resumed["losses"] == whole["losses"]
    assert not (tmp_path / "b" / ".queryme.resume.pt").exists()
    a, b = qm.load(tmp_path / "a" / "queryme.pt")[0], qm.load(tmp_path / "b" / "queryme.pt")[0]
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


def test_the_checkpoint_records_its_ablation_and_a_spec_must_match_it(trained):
    with pytest.raises(ModelError, match="trained with use_hoi=True, not False"):
        open_model(f"queryme[use_hoi=false]={trained}")
    assert open_model(f"queryme[use_hoi=true,use_text=true]={trained}").config.use_hoi
    with pytest.raises(ModelError, match="does not take colour"):
        open_model(f"queryme[colour=1]={trained}")


def test_knowledge_that_is_not_three_phrases_or_missing_is_refused_clearly(tiny, trained):
    ds = open_dataset(tiny)
    model = open_model(f"queryme={trained}")
    task, sample = _task(ds)
    query = query_of(task, model.inputs)
    with pytest.raises(AffvizError, match="queryme needs exactly 3 comma-separated"):
        model.predict(sample.points, **dict(query, knowledge={"human": "grip the handle, lift", "object": "A mug."}))
    with pytest.raises(AffvizError, match="empty phrase"):
        model.predict(sample.points, **dict(query, knowledge={"human": "grip, , lift", "object": "A mug."}))
    with pytest.raises(AffvizError, match="needs the task's knowledge text") as err:
        model.predict(sample.points, **dict(query, knowledge=None))
    assert "use_text=false" in err.value.fix


def test_an_image_without_depth_and_no_depth_model_names_the_choices(tiny, trained):
    ds = open_dataset(tiny)
    model = open_model(f"queryme={trained}")
    task, sample = _task(ds)
    query = query_of(task, model.inputs)
    with pytest.raises(LiftUnavailable) as err:   # an uploaded image: no file, so no stored depth
        model.predict(sample.points, **dict(query, image_path=None))
    text = str(err.value) + (err.value.fix or "")
    assert "--depth-model" in text and "hoi_source" in text


def test_train_eval_and_the_noise_sweep_on_the_command_line(tiny, trained, tmp_path, capsys):
    from affviz.cli import main

    out = tmp_path / "w"
    assert main(["train", "queryme", "--dataset", str(tiny), "--out", str(out), "--max-steps", "1", "--no-eval",
                 "--quiet", "--config", json.dumps(TINY)]) == 0
    assert (out / "queryme.pt").is_file()
    capsys.readouterr()
    report = tmp_path / "eval.json"
    # Two checkpoints side by side (the card's comparison with default-image is run by hand: it takes a minute).
    assert main(["eval", str(tiny), "--model", f"queryme={trained}", "--model", f"queryme={out / 'queryme.pt'}",
                 "--split", "test", "--json", str(report)]) == 0
    evs = json.loads(report.read_text())
    assert [e["model"] for e in evs] == ["queryme[queryme]", "queryme[queryme]#2"]
    n_test = len(open_dataset(tiny).tasks("test"))
    assert all(len(e["rows"]) == n_test and not e["skipped"] for e in evs)
    assert main(["eval", str(tiny), "--model", f"queryme={trained}", "--split", "test", "--noise-sweep", "0,0.5",
                 "--plot", str(tmp_path / "sweep.png")]) == 0
    assert "queryme[queryme]" in capsys.readouterr().out and (tmp_path / "sweep.png").is_file()


def test_piadv2_trains_with_a_depth_model_or_as_the_2d_image_ablation(tmp_path, tiny_dpt):
    """PIADv2 images have no stored depth: a depth model lifts them, or Table 3's "x 3DHOI" reads the image."""
    from affviz.models.queryme_training import train_queryme
    from tests.fixtures.piadv2 import build_piadv2

    root = tmp_path / "PIADv2"
    build_piadv2(root, setting="Unseen_obj", splits=("train", "test"))
    with pytest.raises(LiftUnavailable, match="--depth-model"):
        train_queryme(dataset=root, setting="Unseen_obj", out=tmp_path / "x", max_steps=1, config=TINY,
                      progress=False, evaluate=False)
    lifted = train_queryme(dataset=root, setting="Unseen_obj", out=tmp_path / "a", max_steps=1, config=TINY,
                           depth_model=tiny_dpt, progress=False, evaluate=False)
    image = train_queryme(dataset=root, setting="Unseen_obj", out=tmp_path / "b", max_steps=1,
                          config=dict(TINY, hoi_source="image"), progress=False, evaluate=True)
    assert np.isfinite(lifted["losses"]).all() and np.isfinite(image["losses"]).all()
    ds = open_dataset(root, setting="Unseen_obj")
    model = open_model(f"queryme[hoi_source=image]={image['checkpoint']}")
    task, sample = _task(ds)
    assert model.predict(sample.points, **query_of(task, model.inputs)).shape == (len(sample.points),)
    with_depth = open_model(f"queryme={lifted['checkpoint']}", options={"depth_model": tiny_dpt})
    assert with_depth.predict(sample.points, **query_of(task, with_depth.inputs)).shape == (len(sample.points),)
    card = (tmp_path / "b" / "queryme.md").read_text()
    assert "Held-out test split" in card and "setting Unseen_obj" in card
