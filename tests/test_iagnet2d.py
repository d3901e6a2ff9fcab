"""IAG-Net 2D (affviz.models.iagnet2d): shapes, range, determinism, learning a toy set, checkpoints, bad input.

Everything is tiny and local: a BERT built from a small BertConfig saved into a folder with its own vocab.txt (no
download), a ResNet-50 shrunk through the config, real PNG files for the images.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from affviz.core.errors import AffvizError
from affviz.core.sample import ImageGrid, Sample

transformers = pytest.importorskip("transformers")

from affviz.models import iagnet2d  # noqa: E402
from affviz.models.resnet import ResNet50  # noqa: E402

WORDS = ["use", "the", "knife", "to", "cut", "grasp", "cup", "hand", "over", "mug"]
TINY = {"base_width": 4, "blocks": [1, 1, 1, 1], "dim": 16, "n_tokens": 8, "heads": 5, "rates": [1, 2],
        "reduction": 4, "gnn_layers": 2, "pos_dim": 8, "input_size": 32}


@pytest.fixture(scope="module")
def bert_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bert")
    (folder / "vocab.txt").write_text("\n".join(["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", *WORDS]) + "\n")
    cfg = transformers.BertConfig(vocab_size=5 + len(WORDS), hidden_size=16, num_hidden_layers=1,
                                  num_attention_heads=2, intermediate_size=32, max_position_embeddings=16)
    torch.manual_seed(0)
    transformers.BertModel(cfg).save_pretrained(str(folder))
    return folder


def _image_sample(path, h, w, box, *, rng, sid="img"):
    """A dark noisy picture with a bright square (the 'part'); its label is the square."""
    rgb = (rng.random((h, w, 3)) * 60).astype(np.uint8)
    r0, c0, r1, c1 = box
    rgb[r0:r1, c0:c1] = 230
    Image.fromarray(rgb).save(path)
    mask = np.zeros((h, w), np.float32)
    mask[r0:r1, c0:c1] = 1.0
    grid = ImageGrid(path=path, height=h, width=w)
    return Sample(id=sid, object_class="knife", split="train", points=grid.points(),
                  labels={"cut": mask.reshape(-1)}, questions={"cut": ["use the knife to cut"]}, grid=grid)


def test_shapes_range_and_determinism_on_non_square_images(bert_dir, tmp_path):
    rng = np.random.default_rng(0)
    a = _image_sample(tmp_path / "a.png", 40, 56, (5, 10, 20, 30), rng=rng)
    b = _image_sample(tmp_path / "b.png", 37, 23, (2, 2, 10, 10), rng=rng)
    model = iagnet2d.IAGNet2DModel.build(bert_dir, config=TINY, seed=3)
    pa, pb = model.predict(a, "use the knife to cut"), model.predict(b, "grasp the cup")
    assert pa.shape == (40 * 56,) and pa.dtype == np.float32
    assert pb.shape == (37 * 23,) and pb.dtype == np.float32
    for p in (pa, pb):
        assert np.isfinite(p).all() and p.min() >= 0.0 and p.max() <= 1.0
    again = iagnet2d.IAGNet2DModel.build(bert_dir, config=TINY, seed=3)
    np.testing.assert_array_equal(again.predict(a, "use the knife to cut"), pa)
    other = iagnet2d.IAGNet2DModel.build(bert_dir, config=TINY, seed=4)
    assert not np.array_equal(other.predict(a, "use the knife to cut"), pa)
    # the instruction reaches the mask
    assert not np.array_equal(model.predict(a, "hand over the mug"), pa)


def test_every_named_part_is_built():
    bert = transformers.BertModel(transformers.BertConfig(vocab_size=20, hidden_size=16, num_hidden_layers=1,
                                                          num_attention_heads=2, intermediate_size=32))
    net = iagnet2d.IAGNet2D(bert)  # paper defaults: full ResNet-50, 5 heads
    names = set(net.state_dict())
    assert len(net.vsma) == 5
    blocks = {k.split(".")[1] for k in names if k.startswith("backbone.layer")}
    assert blocks == {"layer1", "layer2", "layer3", "layer4"}
    assert "backbone.layer3.5.conv3.weight" in names and "backbone.layer4.0.downsample.1.running_var" in names
    assert tuple(net.state_dict()["backbone.fc.weight"].shape) == (1000, 2048)
    resnet_params = sum(p.numel() for p in net.backbone.parameters())
    assert resnet_params == 25_557_032  # torchvision resnet50's parameter count


def test_training_lowers_the_loss_and_checkpoint_round_trips(bert_dir, tmp_path):
    rng = np.random.default_rng(1)
    items = []
    for i in range(4):
        r, c = rng.integers(0, 16, 2)
        s = _image_sample(tmp_path / f"t{i}.png", 32, 40, (r, c, r + 14, c + 16), rng=rng, sid=f"t{i}")
        items.append((s, "cut", "use the knife to cut"))
    cfg = {**TINY, "heads": 2}
    out = tmp_path / "ckpt" / "iagnet-2d.pt"
    run = iagnet2d.train_iagnet2d(items, bert=bert_dir, config=cfg, epochs=120, batch=4, lr=0.1, seed=0,
                                  out=out, progress=False)
    losses = run["losses"]
    assert run["steps"] == 120 and len(losses) == 120
    assert np.mean(losses[-5:]) < 0.3 * np.mean(losses[:3]), (losses[:3], losses[-5:])
    # deterministic for a seed
    short = [iagnet2d.train_iagnet2d(items, bert=bert_dir, config=cfg, epochs=3, batch=4, lr=0.1, seed=0,
                                     progress=False)["losses"] for _ in range(2)]
    assert short[0] == short[1] and short[0][0] == losses[0]
    # the learned mask is brighter on the square than off it
    s = items[0][0]
    pred = run["model"].predict(s, "use the knife to cut")
    lab = s.labels["cut"] > 0.5
    assert pred[lab].mean() > pred[~lab].mean() + 0.5
    assert ((pred >= 0.5) & lab).sum() / ((pred >= 0.5) | lab).sum() > 0.5  # IoU of the thresholded mask
    # the checkpoint goes through the project's helpers and gives the same output
    loaded = iagnet2d.IAGNet2DModel.from_checkpoint(out, bert=bert_dir)
    np.testing.assert_allclose(loaded.predict(s, "use the knife to cut"), pred, rtol=0, atol=1e-6)
    assert loaded.config["heads"] == 2


def test_dependency_graph_from_a_parser_callable(bert_dir):
    _, tok = iagnet2d.load_bert(bert_dir)

    def parser(text):  # "use the knife to cut": use <- root, the -> knife, knife -> use, to -> cut, cut -> use
        return text.split(), [0, 2, 0, 4, 0]

    ids, mask, adj = iagnet2d.token_graph("use the knife to cut", tok, 8, parser)
    chain = iagnet2d.token_graph("use the knife to cut", tok, 8)[2]
    assert mask.tolist() == [True] * 7 + [False]
    # token 1 is "use" (after [CLS]); token 5 is "cut": linked by the parse, not by the chain
    assert adj[1, 5] > 0 and chain[1, 5] == 0
    assert torch.allclose(adj, adj.T)


def test_bert_folder_without_config_is_refused(tmp_path, bert_dir):
    folder = tmp_path / "bert-no-config"
    folder.mkdir()
    (folder / "vocab.txt").write_text((bert_dir / "vocab.txt").read_text())
    with pytest.raises(AffvizError) as err:
        iagnet2d.IAGNet2DModel.build(folder, config=TINY)
    assert "config.json" in str(err.value) and str(folder) in str(err.value)


def test_a_non_image_file_is_refused_naming_it(bert_dir, tmp_path):
    bad = tmp_path / "not_an_image_rgb.jpg"
    bad.write_text("this is text, not a JPEG\n")
    grid = ImageGrid(path=bad, height=4, width=5)
    s = Sample(id="bad", object_class="knife", split="train", points=grid.points(),
               labels={"cut": np.zeros(20, np.float32)}, grid=grid)
    model = iagnet2d.IAGNet2DModel.build(bert_dir, config=TINY)
    with pytest.raises(AffvizError) as err:
        model.predict(s, "use the knife to cut")
    assert str(bad) in str(err.value)
    with pytest.raises(AffvizError) as err:
        iagnet2d.train_iagnet2d([(s, "cut", "use the knife to cut")], bert=bert_dir, config=TINY, epochs=1,
                                progress=False, out=tmp_path / "never.pt")
    assert str(bad) in str(err.value)
    assert not (tmp_path / "never.pt").exists()


def test_train_command_on_a_umd_dataset(bert_dir, tmp_path, capsys):
    scipy_io = pytest.importorskip("scipy.io")
    root = tmp_path / "umd"
    rng = np.random.default_rng(2)
    rows = ["image,instruction,affordance,split"]
    for i in range(3):
        folder = root / "tools" / "knife_01"
        folder.mkdir(parents=True, exist_ok=True)
        stem = f"knife_01_{i:08d}"
        rgb = (rng.random((24, 30, 3)) * 60).astype(np.uint8)
        gt = np.zeros((24, 30), np.uint8)
        gt[4:12, 6:20] = 2  # cut
        gt[14:20, 6:20] = 1  # grasp
        rgb[gt > 0] = 220
        Image.fromarray(rgb).save(folder / f"{stem}_rgb.png")
        scipy_io.savemat(folder / f"{stem}_label.mat", {"gt_label": gt})
        rows += [f"tools/knife_01/{stem},use the knife to cut,cut,train",
                 f"tools/knife_01/{stem},grasp the knife,grasp,train"]
    (root / "instructions.csv").write_text("\n".join(rows) + "\n")
    out = tmp_path / "run" / "iagnet-2d.pt"
    import json

    assert iagnet2d.main(["--dataset", str(root), "--bert", str(bert_dir), "--out", str(out), "--epochs", "2",
                          "--batch", "3", "--config", json.dumps({**TINY, "heads": 1})]) == 0
    assert "4 steps on 6 tasks" in capsys.readouterr().out
    model = iagnet2d.create(out, bert=bert_dir)
    from affviz.formats import open_dataset

    sample = open_dataset(root).sample("tools/knife_01/knife_01_00000000")
    mask = model.predict(sample, "grasp the knife")
    assert mask.shape == (24 * 30,)
    # the GroundingModel form (points = the sample's pixel centres, the image given) gives the same values
    from affviz.core.images import read_image

    same = iagnet2d.create(out, text_encoder=bert_dir).predict(sample.points, text="grasp the knife",
                                                                 image=read_image(sample.grid.path))
    np.testing.assert_array_equal(same, mask)
    with pytest.raises(AffvizError, match="unknown keys"):
        iagnet2d.main(["--dataset", str(root), "--bert", str(bert_dir), "--config", '{"widht": 3}'])


def test_bad_checkpoint_parser_and_mask_are_refused_naming_them(bert_dir, tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(AffvizError) as err:
        iagnet2d.IAGNet2DModel.from_checkpoint(junk, bert=bert_dir)
    assert str(junk) in str(err.value)
    with pytest.raises(AffvizError) as err:
        iagnet2d.IAGNet2DModel.build(bert_dir, config=TINY, parser=tmp_path / "no-such-parser")
    assert "no-such-parser" in str(err.value)
    rng = np.random.default_rng(0)
    s = _image_sample(tmp_path / "a.png", 10, 12, (1, 1, 5, 5), rng=rng)
    s.labels["cut"] = np.zeros(7, np.float32)  # not H*W values
    with pytest.raises(AffvizError) as err:
        iagnet2d.train_iagnet2d([(s, "cut", "use the knife to cut")], bert=bert_dir, config=TINY, progress=False)
    assert str(tmp_path / "a.png") in str(err.value) and "7 values" in str(err.value)


def test_backbone_weights_load_with_torchvision_names(bert_dir, tmp_path):
    torch.manual_seed(7)
    resnet = ResNet50(TINY["base_width"], TINY["blocks"])
    path = tmp_path / "resnet50.pth"
    torch.save(resnet.state_dict(), path)  # what torchvision's resnet50 file holds: a bare state dict
    s = _image_sample(tmp_path / "a.png", 16, 16, (2, 2, 8, 8), rng=np.random.default_rng(0))
    run = iagnet2d.train_iagnet2d([(s, "cut", "use the knife to cut")], bert=bert_dir, config=TINY, max_steps=0,
                                  backbone=path, progress=False)
    got = run["model"].net.backbone.state_dict()
    for key, value in resnet.state_dict().items():
        assert torch.equal(got[key], value), key
    wrong = tmp_path / "resnet18ish.pth"
    torch.save({"conv1.weight": torch.zeros(1)}, wrong)
    with pytest.raises(AffvizError) as err:
        iagnet2d.train_iagnet2d([(s, "cut", "use the knife to cut")], bert=bert_dir, config=TINY, max_steps=0,
                                backbone=wrong, progress=False)
    assert str(wrong) in str(err.value)
