"""The built-in default models: shipped weights load and run with networking disabled, outputs are deterministic,
shapes and ranges right, the registry lists them, the encoders do what they claim, and a tiny training run works.
"""
from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from affviz.models.registry import create_model, list_models
from affviz.paths import MODEL_WEIGHTS
from tests.hang import HANG_S

REPO = Path(__file__).resolve().parents[1]


def mug(n: int = 2048, *, seed: int = 0) -> np.ndarray:
    """(n, 3) points of a mug-like shape in metres, z up, not centred (as a dataset stores them)."""
    from affviz.benchmarks.pointnet2 import mug_cloud

    pts = mug_cloud(n, seed=seed)[:, [0, 2, 1]] * 0.06
    return (pts + np.array([0.3, -0.2, 0.05], dtype=np.float32)).astype(np.float32)


def picture(seed: int = 0, size: tuple[int, int] = (240, 320)) -> np.ndarray:
    """A synthetic "interaction image" (H, W, 3) uint8: a textured object region and a skin-coloured hand region
    (placed as in ``BOXES`` for the default size, scaled for others)."""
    rng = np.random.default_rng(seed)
    h, w = size
    img = np.zeros((h, w, 3), dtype=np.uint8) + np.array([200, 190, 180], dtype=np.uint8)
    ys, xs = slice(h * 60 // 240, h * 200 // 240), slice(w * 150 // 320, w * 260 // 320)
    img[ys, xs] = rng.integers(80, 140, (ys.stop - ys.start, xs.stop - xs.start, 3), dtype=np.uint8)
    img[h * 40 // 240:h * 120 // 240, w * 40 // 320:w * 170 // 320] = np.array([230, 180, 150], dtype=np.uint8)
    return img


BOXES = {"subject": (40.0, 40.0, 170.0, 120.0), "object": (150.0, 60.0, 260.0, 200.0)}


# --------------------------------------------------------------------------------------------- registry + weights
def test_registry_lists_the_default_models():
    names = list_models()
    assert "default-text" in names and "default-image" in names


@pytest.mark.parametrize("name", ["default-text", "default-image"])
def test_weights_ship_with_a_model_card(name):
    pt, card = MODEL_WEIGHTS / f"{name}.pt", MODEL_WEIGHTS / f"{name}.md"
    assert pt.is_file(), f"{pt} is missing: train it with 'affviz train {name}'"
    assert pt.stat().st_size <= 30 * 2 ** 20
    text = card.read_text(encoding="utf-8")
    assert "affviz train" in text and "AUC" in text


@pytest.mark.parametrize("name", ["default-text", "default-image"])
def test_weights_that_do_not_fit_are_listed_key_by_key(tmp_path, name):
    """The default models load through the same strict loader as the reference ports: the error lists the missing,
    unexpected and mis-shaped keys, names the file, and says how to retrain."""
    from affviz.core.errors import AffvizError

    ckpt = torch.load(MODEL_WEIGHTS / f"{name}.pt", map_location="cpu", weights_only=True)
    weights = ckpt["model"]
    dropped = next(iter(weights))
    del weights[dropped]
    weights["extra.weight"] = torch.zeros(1)
    resized = next(k for k, v in weights.items() if v.dim() == 2 and k != "extra.weight")
    weights[resized] = torch.zeros(weights[resized].shape[0] + 1, weights[resized].shape[1])
    bad = tmp_path / "bad.pt"
    torch.save(ckpt, bad)
    with pytest.raises(AffvizError) as e:
        create_model(name, checkpoint=bad)
    msg = str(e.value)
    assert str(bad) in msg and name in msg
    assert f"1 missing keys: {dropped}" in msg
    assert "1 unexpected keys: extra.weight" in msg
    assert f"1 shape mismatches: {resized} " in msg
    assert e.value.fix == f"retrain them with 'affviz train {name}'"


@pytest.fixture(scope="module")
def text_model():
    return create_model("default-text")


@pytest.fixture(scope="module")
def image_model():
    return create_model("default-image")


# ---------------------------------------------------------------------------------------- offline, in a subprocess
_OFFLINE = r"""
import json, os, socket, sys
import numpy as np
blocked = False
try:
    socket.create_connection(("1.1.1.1", 80), timeout=2).close()
except OSError:
    blocked = True
sys.path.insert(0, sys.argv[1])
from test_default_models import BOXES, mug, picture
from affviz.models.registry import create_model
pts = mug()
out = {"network_blocked": blocked}
t = create_model("default-text")
a = t.predict(pts, text="Where would you grasp this mug?")
b = t.predict(pts.copy(), text="Where would you grasp this mug?")
out["text"] = [a.shape[0], str(a.dtype), float(a.min()), float(a.max()), bool(np.allclose(a, b, rtol=0, atol=1e-4))]
i = create_model("default-image")
c = i.predict(pts, image=picture(), boxes=BOXES)
d = i.predict(pts, image=picture(), boxes=dict(BOXES))
out["image"] = [c.shape[0], str(c.dtype), float(c.min()), float(c.max()), bool(np.allclose(c, d, rtol=0, atol=1e-4))]
out["env"] = [os.environ.get("HF_HUB_OFFLINE"), os.environ.get("TRANSFORMERS_OFFLINE")]
print("RESULT " + json.dumps(out))
"""

_SITECUSTOMIZE = '''
import socket
def _refuse(*args, **kwargs):
    raise OSError("networking is disabled for this test process")
socket.socket.connect = _refuse
socket.socket.connect_ex = _refuse
socket.create_connection = _refuse
socket.getaddrinfo = _refuse
'''


def _unshare_works() -> bool:
    exe = shutil.which("unshare")
    if exe is None:
        return False
    try:
        return subprocess.run([exe, "-n", "true"], capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


def test_both_models_run_with_networking_disabled(tmp_path):
    """No network namespace at all (``unshare -n``) where possible; sockets refused by a sitecustomize always."""
    (tmp_path / "sitecustomize.py").write_text(_SITECUSTOMIZE)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("HF_", "TRANSFORMERS_"))}
    env["PYTHONPATH"] = os.pathsep.join([str(tmp_path), str(REPO), env.get("PYTHONPATH", "")])
    cmd = [sys.executable, "-c", _OFFLINE, str(Path(__file__).parent)]
    if _unshare_works():
        cmd = ["unshare", "-n", *cmd]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=HANG_S)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))
    res = json.loads(line[len("RESULT "):])
    assert res["network_blocked"]
    for key in ("text", "image"):
        n, dtype, lo, hi, same = res[key]
        assert (n, dtype) == (2048, "float32")
        assert 0.0 <= lo <= hi <= 1.0
        assert same, f"{key}: two calls with the same input differ"
    assert res["env"] == ["1", "1"]  # the model code turned the HF libraries offline


# -------------------------------------------------------------------------------------- behaviour of predict()
def test_text_model_is_deterministic_and_shaped(text_model):
    pts = mug()
    q = "Where would you grasp this mug?"
    a = text_model.predict(pts, text=q, seed=0)
    text_model.predict(pts, text="Which part of the mug holds its contents?", seed=0)  # other calls in between
    b = text_model.predict(pts, text=q, seed=0)
    assert a.shape == (2048,) and a.dtype == np.float32
    assert np.isfinite(a).all() and a.min() >= 0 and a.max() <= 1
    assert np.array_equal(a, b)
    # Points as stored: the model normalises, so a moved and scaled copy gives (nearly) the same map.
    c = text_model.predict(pts * 3.0 + 1.0, text=q, seed=0)
    assert np.abs(a - c).max() < 1e-3
    # Another seed starts sampling elsewhere: a slightly different but similar map.
    d = text_model.predict(pts, text=q, seed=1)
    assert np.corrcoef(a, d)[0, 1] > 0.8


def test_text_model_handles_other_point_counts(text_model):
    for n in (300, 1000, 6000):
        out = text_model.predict(mug(n), text="Where would you grasp this mug?")
        assert out.shape == (n,) and out.dtype == np.float32 and 0 <= out.min() <= out.max() <= 1


def test_text_model_reports_bad_input(text_model):
    from affviz.core.errors import AffvizError

    with pytest.raises(AffvizError):
        text_model.predict(mug(), text=None)
    with pytest.raises(AffvizError):
        text_model.predict(np.zeros((10, 2)), text="Where would you grasp this mug?")


def test_image_model_is_deterministic_and_shaped(image_model):
    pts = mug()
    a = image_model.predict(pts, image=picture(), boxes=BOXES, seed=0)
    image_model.predict(pts, image=picture(1), boxes=BOXES, seed=0)
    b = image_model.predict(pts, image=picture(), boxes=BOXES, seed=0)
    assert a.shape == (2048,) and a.dtype == np.float32
    assert np.isfinite(a).all() and a.min() >= 0 and a.max() <= 1
    assert np.array_equal(a, b)
    # Without boxes it still answers (whole image as the object box).
    c = image_model.predict(pts, image=picture(), boxes=None)
    assert c.shape == (2048,) and 0 <= c.min() <= c.max() <= 1
    probs = image_model.predict_affordance(pts, image=picture(), boxes=BOXES)
    assert abs(sum(probs.values()) - 1) < 1e-4 and set(probs) == set(image_model.affordances)


def test_models_declare_their_inputs(text_model, image_model):
    from affviz.models.base import GroundingModel

    assert isinstance(text_model, GroundingModel) and isinstance(image_model, GroundingModel)
    assert text_model.inputs == frozenset({"text"}) and text_model.name == "default-text"
    assert image_model.inputs == frozenset({"image", "boxes"}) and image_model.name == "default-image"


# ---------------------------------------------------------------------------------------------------- encoders
def test_text_encoder_matches_transformers():
    pytest.importorskip("transformers")
    from transformers import AutoModel, AutoTokenizer

    from affviz.models.text_encoder import TextEncoder

    enc = TextEncoder(n_tokens=32)
    tok = AutoTokenizer.from_pretrained(enc.path, local_files_only=True)
    ref = AutoModel.from_pretrained(enc.path, local_files_only=True).eval()
    for q in ("Where would you grasp this mug?", "word " * 50):
        e = tok(q, padding="max_length", truncation=True, max_length=32, return_tensors="pt")
        with torch.no_grad():
            want = ref(**e).last_hidden_state[0]
        feats, mask = enc.encode(q)
        assert torch.equal(mask, e["attention_mask"][0].bool())
        assert torch.allclose(feats[mask], want[mask], atol=1e-4)
        assert (feats[~mask] == 0).all()


def test_roi_align_samples_the_box_bilinearly():
    from affviz.models.image_encoder import box_mask, box_to_grid, roi_align

    # A map whose value is the x coordinate of the cell centre: bin averages are the bin centres' x.
    fmap = (torch.arange(7.0) + 0.5).view(1, 1, 1, 7).expand(2, 3, 7, 7).contiguous()
    boxes = torch.tensor([[1.0, 1.0, 5.0, 5.0], [2.0, 0.0, 4.0, 7.0]])
    out = roi_align(fmap, boxes, size=4, sampling=2)
    assert out.shape == (2, 3, 4, 4)
    assert torch.allclose(out[0, 0, 0], torch.tensor([1.5, 2.5, 3.5, 4.5]), atol=1e-5)
    assert torch.allclose(out[1, 0, 2], torch.tensor([2.25, 2.75, 3.25, 3.75]), atol=1e-5)
    m = box_mask(torch.tensor([[0.5, 0.0, 2.0, 7.0]]))
    assert torch.allclose(m[0, 0, 0, :3], torch.tensor([0.5, 1.0, 0.0]))
    assert torch.allclose(box_to_grid((0, 0, 112, 224), 224, 224), torch.tensor([0.0, 0.0, 3.5, 7.0]))
    assert torch.allclose(box_to_grid((0, 0, 112, 224), 224, 224, flip=True), torch.tensor([3.5, 0.0, 7.0, 7.0]))


def test_focal_dice_loss_prefers_the_right_answer():
    from affviz.models.training import focal_dice_loss

    target = torch.zeros(2, 100)
    target[:, :20] = 1.0
    good = (target * 2 - 1) * 5
    assert focal_dice_loss(good, target) < focal_dice_loss(torch.zeros(2, 100), target) < focal_dice_loss(-good,
                                                                                                            target)


def test_augment_keeps_labels_aligned():
    from affviz.models.training import augment

    pts = mug()
    rng = np.random.default_rng(0)
    for _ in range(5):
        q, idx = augment(pts, rng, partial=1.0)
        assert q.shape == (2048, 3) and idx.shape == (2048,)
        assert np.linalg.norm(q, axis=1).max() < 1.1
        # z (up) is only scaled and shifted: the vertical order of points survives a rotation about z.
        z = pts[idx, 2]
        assert np.corrcoef(z, q[:, 2])[0, 1] > 0.95


# ------------------------------------------------------------------------------------------------ tiny training
def _tiny_dataset(root: Path) -> Path:
    """3 train objects + 1 test object (a mug class), 2 affordances, questions and interaction images."""
    from PIL import Image

    (root / "points").mkdir(parents=True)
    (root / "labels").mkdir()
    (root / "images").mkdir()
    samples, images = [], []
    for i in range(4):
        pts = mug(600, seed=i)
        centred = pts - pts.mean(0)
        grasp = (centred[:, 0] > 0.02).astype(np.float32)              # the handle side
        contain = (centred[:, 2] < -0.02).astype(np.float32)           # the bottom
        sid = f"mug_{i}"
        np.save(root / "points" / f"{sid}.npy", pts)
        np.savez(root / "labels" / f"{sid}.npz", grasp=grasp, contain=contain)
        samples.append({"id": sid, "class": "mug", "split": "test" if i == 3 else "train",
                        "points": f"points/{sid}.npy", "labels": f"labels/{sid}.npz"})
        for aff, seed in (("grasp", 10 + i), ("contain", 20 + i)):
            path = f"images/{sid}_{aff}.png"
            Image.fromarray(picture(seed, (96, 96))).save(root / path)
            images.append({"path": path, "class": "mug", "affordance": aff, "instance": sid,
                           "subject_box": [10, 10, 60, 50], "object_box": [40, 20, 90, 90]})
    with (root / "questions.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["Object", "Affordance", "Question0", "Question1"])
        w.writerow(["mug", "grasp", "Where would you grasp this mug?", "Which part of the mug do you hold?"])
        w.writerow(["mug", "contain", "Which part of the mug holds its contents?", "Where does the coffee go?"])
    (root / "affviz.json").write_text(json.dumps({"format": "affviz", "version": 1, "samples": samples,
                                                  "questions": "questions.csv", "images": images}))
    return root


TINY = {"d": 32, "width": 0.25, "nsample": 0.25, "dropout": 0.0}
STILL = {"rotate": False, "scale": None, "jitter": 0.0, "partial": 0.0, "num_points": 600}


@pytest.mark.parametrize("name", ["default-text", "default-image"])
def test_a_tiny_training_run_lowers_the_loss_and_loads(tmp_path, name):
    from affviz.models.training import train

    ds = _tiny_dataset(tmp_path / "data")
    out = tmp_path / "weights"
    res = train(name, dataset=ds, out=out, epochs=12, batch=4, lr=3e-3, threads=1, config=TINY, progress=False,
                augment=STILL, evaluate=True, card=True)
    losses = res["losses"]
    assert len(losses) == 12
    assert np.mean(losses[-3:]) < np.mean(losses[:3])
    ckpt = torch.load(out / f"{name}.pt", map_location="cpu", weights_only=True)
    assert set(ckpt) >= {"model", "config", "epoch"} and ckpt["epoch"] == 12
    card = (out / f"{name}.md").read_text()
    assert "affviz train" in card and "| overall |" in card
    model = create_model(name, checkpoint=out / f"{name}.pt")
    query = ({"text": "Where would you grasp this mug?"} if name == "default-text"
             else {"image": picture(10, (96, 96)), "boxes": {"subject": (10, 10, 60, 50), "object": (40, 20, 90, 90)}})
    pred = model.predict(mug(600, seed=3), **query)
    assert pred.shape == (600,) and 0 <= pred.min() <= pred.max() <= 1


def test_train_command_line_reports_unknown_models(capsys):
    from affviz.models.training import main

    with pytest.raises(SystemExit):
        main(["no-such-model"])
    assert "invalid choice" in capsys.readouterr().err


def test_model_card_documents_the_shipped_figures():
    """The cards carry the command that reproduces the weights and the test-split table."""
    for name in ("default-text", "default-image"):
        card = (MODEL_WEIGHTS / f"{name}.md").read_text(encoding="utf-8")
        assert f"affviz train {name}" in card
        assert "| overall |" in card


def test_an_interrupted_training_run_resumes_to_the_same_result(tmp_path, monkeypatch):
    import affviz.models.default_text as dt
    from affviz.models.training import SNAPSHOT_EVERY, train

    ds = _tiny_dataset(tmp_path / "data")
    kwargs = dict(dataset=ds, epochs=SNAPSHOT_EVERY + 3, batch=4, lr=3e-3, threads=1, config=TINY, progress=False,
                  augment=STILL, evaluate=False, card=False)
    whole = train("default-text", out=tmp_path / "a", **kwargs)

    forward = dt.TextRecipe.forward
    calls = {"n": 0}

    def failing(self, *args, **kw):
        calls["n"] += 1
        if calls["n"] == SNAPSHOT_EVERY + 2:
            raise KeyboardInterrupt("killed")
        return forward(self, *args, **kw)

    monkeypatch.setattr(dt.TextRecipe, "forward", failing)
    with pytest.raises(KeyboardInterrupt):
        train("default-text", out=tmp_path / "b", resume=True, **kwargs)
    assert (tmp_path / "b" / ".default-text.resume.pt").is_file()
    monkeypatch.setattr(dt.TextRecipe, "forward", forward)
    resumed = train("default-text", out=tmp_path / "b", resume=True, **kwargs)
    assert resumed["losses"] == whole["losses"]
    assert not (tmp_path / "b" / ".default-text.resume.pt").exists()
    a = torch.load(tmp_path / "a" / "default-text.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "b" / "default-text.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
