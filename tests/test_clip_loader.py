"""CLIP from the user's disk (affviz.models.clip_loader): a tiny random-weight CLIP folder, the differentiable scorer,
and the messages for a missing or wrong CLIP. Nothing is downloaded: the folder is written here."""
from __future__ import annotations

import json
import sys
import types

import pytest
import torch

from affviz.benchmarks.fixtures import write_clip_folder
from affviz.models.clip_loader import (CLIP_MEAN, CLIP_STD, ENV_VAR, ClipModel, clip_scorer, load_clip, preprocess,
                                       resolve_clip_path)
from affviz.models.registry import ModelError

pytestmark = pytest.mark.usefixtures("one_torch_thread")

@pytest.fixture(scope="module")
def clip(clip_folder) -> ClipModel:
    return load_clip(clip_folder)


def test_a_tiny_random_clip_folder_loads_frozen_with_its_own_input_size(clip, clip_folder):
    assert clip.image_size == 32 and clip.mean == CLIP_MEAN and clip.std == CLIP_STD
    assert str(clip_folder) in clip.source
    assert not any(p.requires_grad for p in clip.module.parameters())
    emb = clip.encode_text(["A 3D render of a gray knife with highlighted cut regions"])
    assert emb.shape == (1, 16) and torch.isfinite(emb).all()


def test_the_loaded_weights_are_the_saved_ones(clip, clip_folder, tmp_path):
    again = load_clip(clip_folder)
    x = torch.rand(2, 3, 32, 32)
    assert torch.allclose(clip.encode_image(preprocess(x, 32)), again.encode_image(preprocess(x, 32)))
    other = load_clip(write_clip_folder(tmp_path / "other", seed=1))
    assert not torch.allclose(clip.encode_image(preprocess(x, 32)), other.encode_image(preprocess(x, 32)))


def test_a_folder_with_tokenizer_json_only_loads_the_same_text_encoder(clip, clip_folder, tmp_path):
    from transformers import AutoTokenizer

    fast = tmp_path / "fast"
    AutoTokenizer.from_pretrained(str(clip_folder), local_files_only=True).save_pretrained(str(fast))
    for name in ("config.json", "model.safetensors"):
        (fast / name).write_bytes((clip_folder / name).read_bytes())
    for name in ("vocab.json", "merges.txt"):
        (fast / name).unlink(missing_ok=True)
    assert (fast / "tokenizer.json").is_file()
    text = ["A 3D render of a gray knife"]
    assert torch.allclose(load_clip(fast).encode_text(text), clip.encode_text(text), atol=1e-6)


def test_the_scorer_is_a_differentiable_mean_cosine_over_views(clip):
    score = clip_scorer(clip, "  A 3D render indicating the parts of the gray knife that can be used to cut. ")
    assert score.prompt.startswith("A 3D render")   # type: ignore[attr-defined]
    torch.manual_seed(0)
    images = torch.rand(3, 3, 48, 64, requires_grad=True)   # not CLIP's size, not square: resize + crop in torch
    s = score(images)
    assert s.ndim == 0 and torch.isfinite(s) and -1.0 <= s.item() <= 1.0
    s.backward()
    assert images.grad is not None and torch.isfinite(images.grad).all()
    assert (images.grad.abs().sum(dim=(1, 2, 3)) > 0).all()   # every view receives gradient
    # the mean over views: the score of the batch is the mean of the single-view scores
    with torch.no_grad():
        singles = torch.stack([score(images[i]) for i in range(3)])
        assert torch.allclose(singles.mean(), score(images), atol=1e-5)
    # the text is encoded once: changing the model's tokenizer afterwards does not matter (no re-encoding)
    calls = []
    clip2 = ClipModel(clip.encode_image, lambda t: calls.append(t) or clip.encode_text(t), clip.image_size,
                      module=clip.module)
    sc = clip_scorer(clip2, "a knife")
    sc(images.detach())
    sc(images.detach())
    assert len(calls) == 1


def test_gradient_ascent_on_the_score_raises_it(clip):
    score = clip_scorer(clip, "A 3D render of a gray knife with highlighted cut regions.")
    torch.manual_seed(0)
    logits = torch.zeros(2, 3, 32, 32, requires_grad=True)
    opt = torch.optim.Adam([logits], lr=0.05)
    first = score(torch.sigmoid(logits)).item()
    for _ in range(15):
        opt.zero_grad()
        (-score(torch.sigmoid(logits))).backward()
        opt.step()
    assert score(torch.sigmoid(logits)).item() > first


def test_preprocess_matches_clip_normalisation_and_shape():
    x = torch.full((1, 3, 40, 60), 0.5)
    y = preprocess(x, 32)
    assert y.shape == (1, 3, 32, 32)
    expect = (0.5 - torch.tensor(CLIP_MEAN)) / torch.tensor(CLIP_STD)
    assert torch.allclose(y[0, :, 16, 16], expect, atol=1e-4)
    with pytest.raises(ModelError, match=r"\(V, 3, H, W\)"):
        preprocess(torch.zeros(1, 4, 8, 8), 32)


def test_bad_input_to_the_scorer_gets_a_clear_message(clip):
    with pytest.raises(ModelError, match="prompt is empty"):
        clip_scorer(clip, "   ")
    score = clip_scorer(clip, "a knife")
    with pytest.raises(ModelError, match="V >= 1"):
        score(torch.zeros(0, 3, 32, 32))


def test_random_weights_only_when_asked(clip_folder, tmp_path):
    bare = write_clip_folder(tmp_path / "bare", weights=False)
    with pytest.raises(ModelError) as err:
        load_clip(bare)
    msg = str(err.value)
    assert "model.safetensors or pytorch_model.bin" in msg and str(bare) in msg
    clip = load_clip(bare, random_weights=True)
    assert clip.encode_image(torch.zeros(1, 3, 32, 32)).shape == (1, 16)


def test_env_var_names_the_clip(clip_folder, monkeypatch):
    monkeypatch.setenv(ENV_VAR, str(clip_folder))
    assert resolve_clip_path(None) == clip_folder
    monkeypatch.delenv(ENV_VAR)
    with pytest.raises(ModelError) as err:
        resolve_clip_path(None)
    assert "--clip" in str(err.value) and ENV_VAR in str(err.value) and "downloads nothing" in str(err.value)


def test_missing_or_wrong_files_say_what_to_put_where(clip_folder, tmp_path):
    with pytest.raises(ModelError, match="does not exist") as err:
        load_clip(tmp_path / "nowhere")
    assert "config.json" in str(err.value) and "--clip" in str(err.value)

    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ModelError) as err:
        load_clip(empty)
    msg = str(err.value)
    assert "config.json" in msg and "model.safetensors" in msg and "vocab.json + merges.txt" in msg
    assert str(empty) in msg

    roberta = tmp_path / "roberta"
    roberta.mkdir()
    for name in ("vocab.json", "merges.txt", "model.safetensors"):
        (roberta / name).write_bytes((clip_folder / name).read_bytes())
    (roberta / "config.json").write_text(json.dumps({"model_type": "roberta"}))
    with pytest.raises(ModelError, match="not a CLIP config .*'roberta'"):
        load_clip(roberta)

    broken = tmp_path / "broken"
    broken.mkdir()
    for name in ("vocab.json", "merges.txt", "config.json"):
        (broken / name).write_bytes((clip_folder / name).read_bytes())
    (broken / "model.safetensors").write_bytes(b"not safetensors at all")
    with pytest.raises(ModelError, match="weights cannot be loaded") as err:
        load_clip(broken)
    assert "model.safetensors" in str(err.value)

    (broken / "config.json").write_text("{not json")
    with pytest.raises(ModelError, match="not readable JSON"):
        load_clip(broken)

    with pytest.raises(ModelError, match="give the folder"):
        load_clip(clip_folder / "config.json")
    text = tmp_path / "clip.txt"
    text.write_text("hello")
    with pytest.raises(ModelError, match="neither a folder nor a checkpoint"):
        load_clip(text)


def test_an_open_clip_checkpoint_without_open_clip_says_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "open_clip", None)   # as here: not installed
    ckpt = tmp_path / "ViT-B-32.pt"
    ckpt.write_bytes(b"\0")
    with pytest.raises(ModelError) as err:
        load_clip(ckpt)
    msg = str(err.value)
    assert "open_clip_torch" in msg and "transformers CLIP folder" in msg and str(ckpt) in msg


def test_an_open_clip_checkpoint_goes_through_open_clip(tmp_path, monkeypatch):
    """With ``open_clip`` importable the file and the architecture go to it (a stand-in module here)."""
    seen = {}

    class Visual(torch.nn.Module):
        image_size = (24, 24)

        def __init__(self):
            super().__init__()
            self.proj = torch.nn.Linear(3 * 24 * 24, 8)

    class Model(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.visual = Visual()
            self.text = torch.nn.Embedding(10, 8)

        def encode_image(self, x):
            return self.visual.proj(x.flatten(1))

        def encode_text(self, ids):
            return self.text(ids).mean(1)

    def create(name, pretrained):
        seen["args"] = (name, pretrained)
        return Model(), None, None

    def get_tokenizer(name):
        return lambda texts: torch.zeros(len(texts), 5, dtype=torch.long)

    fake = types.SimpleNamespace(create_model_and_transforms=create, get_tokenizer=get_tokenizer)
    monkeypatch.setitem(sys.modules, "open_clip", fake)
    ckpt = tmp_path / "model.safetensors"
    ckpt.write_bytes(b"\0")
    clip = load_clip(ckpt, arch="ViT-L-14")
    assert seen["args"] == ("ViT-L-14", str(ckpt)) and clip.image_size == 24
    images = torch.rand(2, 3, 30, 30, requires_grad=True)
    clip_scorer(clip, "a knife")(images).backward()
    assert images.grad is not None and images.grad.abs().sum() > 0

    def failing(name, pretrained):
        raise RuntimeError("size mismatch")

    monkeypatch.setitem(sys.modules, "open_clip", types.SimpleNamespace(create_model_and_transforms=failing))
    with pytest.raises(ModelError, match="architecture 'ViT-B-32'.*size mismatch"):
        load_clip(ckpt)
