"""The GREAT port (affviz.models.great): reference state-dict names, a DDP-saved checkpoint round trip through the
public loader (``module.`` keys, an old ``position_ids`` buffer), knowledge handling; the contract every model
keeps (shape, range, seeds, untouched inputs and generators) is tests/test_port_contract.py.
RoBERTa is a 1-layer config written by ``write_roberta_folder`` (the port reads the hidden size from it)."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from affviz.benchmarks.fixtures import write_roberta_folder
from affviz.core.errors import AffvizError
from affviz.models.great import GREATModel, split_human_knowledge
from affviz.models.registry import ModelError, create_model

HIDDEN = 32


@pytest.fixture(scope="module")
def roberta(tmp_path_factory):
    return write_roberta_folder(tmp_path_factory.mktemp("roberta"), num_hidden_layers=1, hidden_size=HIDDEN,
                                num_attention_heads=2, intermediate_size=64)


@pytest.fixture(scope="module")
def model(roberta) -> GREATModel:
    return GREATModel.random(roberta, seed=11)


@pytest.fixture(scope="module")
def ckpt(model, tmp_path_factory):
    # GREAT's train.py saves a DistributedDataParallel model: every key starts with "module."; checkpoints written
    # with older transformers also carry the RoBERTa position_ids buffers.
    state = {f"module.{k}": v for k, v in model.net.state_dict().items()}
    for enc in ("text_encoder", "text_encoder2"):
        state[f"module.{enc}.text_encoder.embeddings.position_ids"] = torch.arange(514)[None]
    path = tmp_path_factory.mktemp("great") / "best_seen.pt"
    torch.save({"model": state, "optimizer": {}, "Epoch": 64}, path)
    return path


@pytest.fixture(scope="module")
def query():
    rng = np.random.default_rng(3)
    points = (rng.normal(size=(2048, 3)) * [0.2, 0.4, 0.3] - [0.5, 1.0, 2.0]).astype(np.float32)
    image = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    knowledge = {"human": ["grasp the mug using the hand around the handle", " pour the water from the mouth",
                           " lift the mug with fingers"],
                 "object": "the handle of the mug: a curved loop on the side of the body."}
    return points, image, knowledge


def test_reference_state_dict_names_and_shapes(model):
    sd = model.net.state_dict()
    assert {k.split(".")[0] for k in sd} == {"img_encoder", "point_encoder", "text_encoder", "text_encoder2",
                                             "affordance_dictionary_fusion", "img_text_fusion", "decoder"}
    want = {
        "img_encoder.model.conv1.weight": (64, 3, 7, 7),
        "img_encoder.model.layer3.0.downsample.0.weight": (256, 128, 1, 1),
        "img_encoder.model.fc.weight": (1000, 512),
        "point_encoder.sa1.conv_blocks.1.0.weight": (64, 6, 1, 1),
        "point_encoder.sa3.bn_blocks.1.2.running_mean": (256,),
        "text_encoder.text_encoder.embeddings.word_embeddings.weight": (None, HIDDEN),
        "text_encoder.text_encoder.encoder.layer.0.attention.self.query.weight": (HIDDEN, HIDDEN),
        "text_encoder.text_encoder.pooler.dense.weight": (HIDDEN, HIDDEN),  # pooler_output is what GREAT uses
        "text_encoder.text_resizer.0.weight": (512, HIDDEN),
        "text_encoder.text_resizer.1.weight": (512,),
        "text_encoder2.text_encoder.pooler.dense.bias": (HIDDEN,),
        "text_encoder2.text_resizer.0.weight": (512, HIDDEN),
        "text_encoder2.text_resizer.1.bias": (512,),
        "affordance_dictionary_fusion.cross_atten.proj_hq.weight": (512, 512),
        "affordance_dictionary_fusion.cross_atten.proj_oq.weight": (512, 512),
        "affordance_dictionary_fusion.cross_atten.proj_hk.weight": (512, 512),
        "affordance_dictionary_fusion.cross_atten.proj_hv.weight": (512, 512),
        "affordance_dictionary_fusion.cross_atten.proj_ok.weight": (512, 512),
        "affordance_dictionary_fusion.cross_atten.proj_ov.bias": (512,),
        "affordance_dictionary_fusion.cross_atten.layernorm.weight": (512,),
        "affordance_dictionary_fusion.h_atten.query.weight": (512, 512),
        "affordance_dictionary_fusion.o_atten.ln.bias": (512,),
        "img_text_fusion.fusion.0.weight": (512, 1024, 1),
        "img_text_fusion.fusion.1.running_var": (512,),
        "img_text_fusion.reshape.0.weight": (24, 3),
        "img_text_fusion.reshape.2.running_mean": (24,),
        "img_text_fusion.reshape.5.weight": (49, 24),
        "decoder.fp3.mlp_convs.0.weight": (768, 1024, 1),
        "decoder.fp2.mlp_convs.0.weight": (768, 832, 1),
        "decoder.fp1.mlp_convs.0.weight": (512, 518, 1),
        "decoder.cmff.cross_atten1.proj_hq.weight": (512, 512),
        "decoder.cmff.cross_atten1.layernorm.bias": (512,),
        "decoder.cmff.fusion.0.weight": (512, 1024, 1),
        "decoder.cmff.fusion.1.weight": (512,),
        "decoder.cmff.fc.0.weight": (256, 512),
        "decoder.cmff.fc.2.running_var": (256,),
        "decoder.cmff.fc.5.weight": (512, 256),
        "decoder.cmff.fc.7.running_mean": (512,),
        "decoder.cmff.norm1.weight": (512,),  # unused by the reference, in its checkpoints
        "decoder.cmff.norm2.bias": (512,),
        "decoder.out_head.0.weight": (64, 512),
        "decoder.out_head.2.running_var": (64,),
        "decoder.out_head.5.weight": (1, 64),
        "decoder.reshape.0.weight": (392, 49),
        "decoder.reshape.2.running_mean": (392,),
        "decoder.reshape.5.weight": (2048, 392),  # 49 image tokens -> 2048 point slots
        "decoder.fusion.0.weight": (512, 1024, 1),
        "decoder.fusion.1.running_var": (512,),
    }
    for key, shape in want.items():
        assert key in sd, key
        got = tuple(sd[key].shape)
        assert all(w is None or w == g for w, g in zip(shape, got)) and len(got) == len(shape), (key, got)
    assert {k.split(".")[1] for k in sd if k.startswith("decoder.")} == {"fp3", "fp2", "fp1", "cmff", "out_head",
                                                                        "reshape", "fusion"}
    assert {k.split(".")[1] for k in sd if k.startswith("text_encoder")} == {"text_encoder", "text_resizer"}
    assert not any(k.endswith("position_ids") for k in sd)


def test_ddp_checkpoint_round_trip_through_the_public_loader(model, ckpt, roberta, query):
    points, image, knowledge = query
    loaded = create_model("great", checkpoint=ckpt, text_encoder=roberta)
    assert loaded.name == "great" and loaded.inputs == frozenset({"image", "knowledge"})  # GREAT reads no boxes
    a = model.predict(points, image=image, knowledge=knowledge, seed=42)
    b = loaded.predict(points, image=image, knowledge=knowledge, seed=42)
    assert np.array_equal(a, b)


def test_checkpoint_and_roberta_are_required(ckpt, monkeypatch):
    with pytest.raises(ModelError, match=r"great=PATH/TO/"):
        create_model("great")
    monkeypatch.delenv("AFFVIZ_ROBERTA", raising=False)
    with pytest.raises(ModelError, match="AFFVIZ_ROBERTA"):
        create_model("great", checkpoint=ckpt)


def test_wrong_checkpoint_names_the_keys(model, roberta, tmp_path):
    sd = {f"module.{k}": v for k, v in model.net.state_dict().items()}
    del sd["module.decoder.reshape.5.weight"], sd["module.img_text_fusion.reshape.0.bias"]
    sd["module.decoder.head.weight"] = torch.zeros(2)
    path = tmp_path / "bad.pt"
    torch.save({"model": sd, "optimizer": {}, "Epoch": 0}, path)
    with pytest.raises(ModelError) as info:
        create_model("great", checkpoint=path, text_encoder=roberta)
    msg = str(info.value)
    assert "decoder.reshape.5.weight" in msg and "img_text_fusion.reshape.0.bias" in msg
    assert "decoder.head.weight" in msg and "bad.pt" in msg


# Output shape, range, seeds, other point counts, untouched inputs and global generators:
# tests/test_port_contract.py (every registered model).
def test_the_knowledge_changes_the_output_and_a_raw_line_is_accepted(model, query):
    points, image, knowledge = query
    a = model.predict(points, image=image, knowledge=knowledge, seed=0)
    other = dict(knowledge, object="the rim of the mug.")
    assert not np.array_equal(a, model.predict(points, image=image, knowledge=other, seed=0))
    line = dict(knowledge, human=",".join(knowledge["human"]))
    assert np.array_equal(a, model.predict(points, image=image, knowledge=line, seed=0))


def test_predict_equals_the_string_forward(model, query):
    # predict caches the frozen text features; the network's own forward takes the strings (as the reference).
    from affviz.models.iagnet import reference_image
    from affviz.models.reference import fps_generator, reference_points

    points, image, knowledge = query
    xyz, _, _ = reference_points(points, dtype=np.float32)
    with torch.no_grad():
        direct = model.net(reference_image(image)[None], xyz, [",".join(knowledge["human"])], [knowledge["object"]],
                           generator=fps_generator(4))
    assert direct.shape == (1, 2048)
    np.testing.assert_array_equal(model.predict(points, image=image, knowledge=knowledge, seed=4), direct[0].numpy())


def test_knowledge_is_required_and_has_three_phrases(model, query):
    points, image, knowledge = query
    with pytest.raises(AffvizError, match="knowledge"):
        model.predict(points, image=image)
    with pytest.raises(AffvizError, match="exactly 3"):
        model.predict(points, image=image, knowledge=dict(knowledge, human=["a", "b"]))
    with pytest.raises(AffvizError, match="image"):
        model.predict(points, knowledge=knowledge)
    assert split_human_knowledge("a, b ,c") == ["a", " b ", "c"]  # split as the reference: spaces kept


def test_phrases_of_a_sample_are_encoded_together_and_padded(model, query):
    # The three phrases go through RoBERTa as one padded batch; padding is masked, so each phrase's pooled
    # vector equals its own encoding (to float rounding).
    phrases = query[2]["human"]
    with torch.no_grad():
        t_h, t_o = model.net.encode_knowledge([",".join(phrases)], [query[2]["object"]])
        alone = torch.cat([model.net.text_encoder.pooled([p]) for p in phrases])
    assert t_h.shape == (1, 3, 512) and t_o.shape == (1, 1, 512)
    torch.testing.assert_close(t_h[0], alone, rtol=1e-4, atol=1e-5)


def test_other_point_counts_and_float64(model, query):
    _, image, knowledge = query
    pts = np.random.default_rng(1).normal(size=(900, 3))
    out = model.predict(pts, image=image, knowledge=knowledge, seed=0)  # float64: normalised in float64
    assert out.shape == (900,) and np.isfinite(out).all()


def test_registry_lists_the_ports_without_importing_transformers():
    code = ("import sys; from affviz.models.registry import list_models; names = list_models(); "
            "assert 'iagnet' in names and 'great' in names, names; "
            "assert 'transformers' not in sys.modules, 'transformers imported at registry load'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_a_batch_gives_each_sample_its_own_output(model, query):
    from affviz.models.iagnet import reference_image
    from affviz.models.reference import reference_points

    points, image, knowledge = query
    imgs = torch.stack([reference_image(image), reference_image(image[:, ::-1].copy())])
    xyz = torch.cat([reference_points(points, dtype=np.float32)[0],
                     reference_points(points[::-1].copy(), dtype=np.float32)[0]])
    hk = [",".join(knowledge["human"]), "sit on the seat, lean on the back, rest the arms"]
    ok = [knowledge["object"], "the seat of the chair."]
    with torch.no_grad():
        both = model.net(imgs, xyz, hk, ok, start_index=0)
        for i in range(2):
            one = model.net(imgs[i:i + 1], xyz[i:i + 1], hk[i:i + 1], ok[i:i + 1], start_index=0)
            torch.testing.assert_close(both[i:i + 1], one, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(both[0], both[1])
