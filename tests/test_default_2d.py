"""``default-2d`` (image + instruction -> pixel mask): shapes, determinism, a learnable toy task, bad input.

The toy set is written by the test as real PNG files: a dark noisy background with a red square ("grasp") and a
blue square ("contain") at random places; the soft label of an affordance is its square. Trained briefly on one
thread, the model must put the instruction's square above the rest (the instruction decides which square).
The module is imported inside the tests (not at collection), so the registry's other tests see the models they list.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from affviz.core.errors import AffvizError
from affviz.core.sample import ImageGrid, Sample, Task

pytestmark = pytest.mark.usefixtures("one_torch_thread")

QUESTIONS = {"grasp": "Hold the handle to pick it up", "contain": "Where would you pour the water in"}
SIZE = (48, 64)   # H, W: not square, so a row / column mix-up shows


class ToyImages:
    """A 2D dataset as the trainer reads one: ``tasks(split)``, ``sample(id)``, ``splits``, ``root``."""

    def __init__(self, root: Path, n: int, seed: int):
        self.root = root
        self.splits = ["train"]
        self._samples: dict[str, Sample] = {}
        rng = np.random.default_rng(seed)
        h, w = SIZE
        for i in range(n):
            rgb = rng.integers(0, 40, (h, w, 3)).astype(np.uint8)
            labels = {}
            taken = np.zeros((h, w), bool)
            for aff, colour in (("grasp", (230, 40, 40)), ("contain", (40, 40, 230))):
                while True:
                    s = int(rng.integers(12, 18))
                    r, c = int(rng.integers(0, h - s)), int(rng.integers(0, w - s))
                    if not taken[max(r - 2, 0):r + s + 2, max(c - 2, 0):c + s + 2].any():
                        break
                taken[r:r + s, c:c + s] = True
                rgb[r:r + s, c:c + s] = colour
                m = np.zeros((h, w), np.float32)
                m[r:r + s, c:c + s] = 1.0
                labels[aff] = m.reshape(-1)
            path = root / f"img_{i:02d}_rgb.png"
            Image.fromarray(rgb).save(path)
            grid = ImageGrid(path, h, w)
            sid = f"img_{i:02d}"
            self._samples[sid] = Sample(sid, "toy", "train", grid.points(), labels,
                                        {a: [q] for a, q in QUESTIONS.items()}, grid=grid)

    def sample(self, sample_id: str) -> Sample:
        return self._samples[sample_id]

    def tasks(self, split=None) -> list[Task]:
        return [Task(f"{sid}/{aff}", sid, aff, "train", question=QUESTIONS[aff])
                for sid in self._samples for aff in QUESTIONS if split in (None, "train")]


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return ToyImages(tmp_path_factory.mktemp("toy2d"), 12, seed=0)


@pytest.fixture(scope="module")
def trained(toy, tmp_path_factory):
    from affviz.models.default_2d import train_default_2d

    out = tmp_path_factory.mktemp("weights")
    return train_default_2d(toy, out=out, epochs=60, batch=8, lr=3e-3, seed=0, progress=False, evaluate=False)


def _margin(model, sample: Sample, aff: str) -> float:
    """Mean score inside the affordance's square minus the mean outside it."""
    p = model.predict(sample, QUESTIONS[aff])
    m = sample.labels[aff] >= 0.5
    return float(p[m].mean() - p[~m].mean())


def test_predict_shapes_and_range(trained, toy):
    model = trained["model"]
    s = toy.sample("img_00")
    out = model.predict(s, QUESTIONS["grasp"])
    assert out.shape == (SIZE[0] * SIZE[1],) and out.dtype == np.float32
    assert np.isfinite(out).all() and 0.0 <= out.min() and out.max() <= 1.0
    # the batch path gives the same masks as one at a time, each at its own size
    from affviz.core.images import read_image

    rgb = read_image(s.grid.path)
    big = np.kron(rgb, np.ones((2, 3, 1), np.uint8))
    masks = model.predict_batch([rgb, big], [QUESTIONS["grasp"], QUESTIONS["contain"]])
    assert masks[0].shape == SIZE and masks[1].shape == (2 * SIZE[0], 3 * SIZE[1])
    np.testing.assert_allclose(masks[0].reshape(-1), out, atol=1e-5)
    # the GroundingModel form: a 2D sample's own points are its pixels
    pts = s.points.copy()
    same = model.predict(pts, text=QUESTIONS["grasp"], image=rgb)
    np.testing.assert_allclose(same, out, atol=1e-5)
    assert np.array_equal(pts, s.points)


def test_training_lowers_the_loss_and_learns_the_instructed_square(trained, toy):
    losses = trained["losses"]
    assert len(losses) == trained["steps"] == 60 * 3
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10])
    model = trained["model"]
    for sid in ("img_00", "img_05", "img_11"):
        s = toy.sample(sid)
        for aff in QUESTIONS:
            assert _margin(model, s, aff) > 0.3, (sid, aff)
        # the instruction decides: grasp's square scores higher under the grasp instruction than under contain's
        g = s.labels["grasp"] >= 0.5
        assert model.predict(s, QUESTIONS["grasp"])[g].mean() > model.predict(s, QUESTIONS["contain"])[g].mean() + 0.3


def test_an_untrained_decoder_does_not_pass_the_toy_check(toy):
    from affviz.models.default_2d import Default2DModel, FiLMDecoder

    torch.manual_seed(0)
    model = Default2DModel(net=FiLMDecoder())
    assert max(_margin(model, toy.sample("img_00"), a) for a in QUESTIONS) < 0.3


def test_checkpoint_round_trip_through_the_registry(trained, toy):
    from affviz.models.default_2d import NAME
    from affviz.models.registry import create_model, list_models

    ckpt = trained["checkpoint"]
    assert ckpt.is_file() and ckpt.name == "default-2d.pt" and (ckpt.parent / "default-2d.md").is_file()
    assert NAME in list_models()
    loaded = create_model(NAME, checkpoint=ckpt)
    s = toy.sample("img_03")
    np.testing.assert_array_equal(loaded.predict(s, QUESTIONS["contain"]),
                                  trained["model"].predict(s, QUESTIONS["contain"]))


def test_training_is_deterministic_for_a_seed_and_leaves_the_global_generators(toy):
    from affviz.models.default_2d import train_default_2d

    before = torch.get_rng_state().clone(), np.random.get_state()[1].copy()
    runs = [train_default_2d(toy, out=None, max_steps=4, seed=s, progress=False) for s in (7, 7, 8)]
    assert torch.equal(before[0], torch.get_rng_state()) and np.array_equal(before[1], np.random.get_state()[1])
    assert runs[0]["losses"] == runs[1]["losses"] and runs[0]["losses"] != runs[2]["losses"]
    a, b = runs[0]["model"].net.state_dict(), runs[1]["model"].net.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    s = toy.sample("img_01")
    first, second = (r["model"].predict(s, QUESTIONS["grasp"]) for r in runs[:2])
    assert np.array_equal(first, second)


def test_a_file_that_is_not_an_image_is_named(trained, toy, tmp_path):
    bad = tmp_path / "broken_rgb.png"
    bad.write_text("not a picture\n")
    grid = ImageGrid(bad, SIZE[0], SIZE[1])
    s = Sample("broken", "toy", "test", grid.points(), {}, grid=grid)
    with pytest.raises(AffvizError) as err:
        trained["model"].predict(s, QUESTIONS["grasp"])
    assert err.value.file is not None and "broken_rgb.png" in err.value.file


def test_an_image_of_another_size_than_its_grid_is_refused(trained, toy, tmp_path):
    src = toy.sample("img_00").grid
    grid = ImageGrid(src.path, src.height + 1, src.width)
    s = Sample("img_00", "toy", "train", grid.points(), {}, grid=grid)
    with pytest.raises(AffvizError, match="pixels") as err:
        trained["model"].predict(s, QUESTIONS["grasp"])
    assert err.value.file == str(src.path)


def test_a_3d_sample_and_an_empty_instruction_are_refused(trained, toy):
    obj = Sample("mug_01", "mug", "test", np.zeros((10, 3), np.float32))
    with pytest.raises(AffvizError, match="not an image"):
        trained["model"].predict(obj, QUESTIONS["grasp"])
    with pytest.raises(AffvizError, match="instruction"):
        trained["model"].predict(toy.sample("img_00"), "  ")


def _write_umd(root: Path, n: int, seed: int) -> None:
    """A UMD-layout folder: tools/knife_01/knife_01_<frame>_rgb.png + _label.mat (gt_label: 1 grasp = the grey
    handle, 2 cut = the bright blade) and instructions.csv, the last two frames in split test."""
    from scipy.io import savemat

    rng = np.random.default_rng(seed)
    folder = root / "tools" / "knife_01"
    folder.mkdir(parents=True)
    h, w = SIZE
    rows = ["image,instruction,affordance,split"]
    for i in range(n):
        rgb = rng.integers(0, 40, (h, w, 3)).astype(np.uint8)
        label = np.zeros((h, w), np.uint8)
        r, c = int(rng.integers(4, h - 12)), int(rng.integers(2, w - 44))
        label[r:r + 8, c:c + 16] = 1
        label[r + 2:r + 6, c + 16:c + 40] = 2
        rgb[label == 1] = (120, 120, 120)
        rgb[label == 2] = (240, 240, 250)
        stem = f"knife_01_{i + 1:08d}"
        Image.fromarray(rgb).save(folder / f"{stem}_rgb.png")
        savemat(folder / f"{stem}_label.mat", {"gt_label": label})
        split = "test" if i >= n - 2 else "train"
        rows += [f"tools/knife_01/{stem},Hold the knife by its handle,grasp,{split}",
                 f"tools/knife_01/{stem},Use the knife to cut,cut,{split}"]
    (root / "instructions.csv").write_text("\n".join(rows) + "\n", encoding="utf-8")


def test_the_command_trains_on_a_umd_folder_and_writes_weights_and_card(tmp_path, capsys):
    from affviz.formats import open_dataset
    from affviz.models.default_2d import main
    from affviz.models.registry import create_model

    root, out = tmp_path / "umd", tmp_path / "models"
    _write_umd(root, 10, seed=1)
    assert main(["default-2d", "--dataset", str(root), "--out", str(out), "--epochs", "40", "--lr", "3e-3",
                 "--quiet"]) == 0
    assert "test: mIoU" in capsys.readouterr().out
    card = (out / "default-2d.md").read_text(encoding="utf-8")
    assert "## Test split" in card and "affviz train default-2d --dataset" in card and "| affordance cut |" in card
    ds = open_dataset(root)
    model = create_model("default-2d", checkpoint=out / "default-2d.pt")
    for t in ds.tasks("test"):
        s = ds.sample(t.sample_id)
        p, m = model.predict(s, t.question), s.labels[t.affordance] >= 0.5
        assert p[m].mean() > p[~m].mean() + 0.3, t.id


def test_training_without_2d_tasks_says_so(toy, tmp_path):
    from affviz.models.default_2d import train_default_2d

    class NoTasks(ToyImages):
        def tasks(self, split=None):
            return []

    empty = NoTasks.__new__(NoTasks)
    empty.root, empty.splits, empty._samples = tmp_path, ["train"], {}
    with pytest.raises(AffvizError, match="no train tasks"):
        train_default_2d(empty, out=tmp_path, progress=False)
    assert not any(tmp_path.iterdir())
