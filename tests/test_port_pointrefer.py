"""The PointRefer (LASO) port: reference state-dict names, checkpoint round trips, the reference's semantics.

RoBERTa is built from a small config (``write_roberta_folder``) so that the file stays fast; everything after the
text encoder has the reference's full sizes. ``restated`` below is an independent, plain re-statement of the
reference forward (from yl3800/LASO model/PointRefer.py, attention.py, mm_group.py) that reads the weights by
their reference names and uses the slow loop-based PointNet++ of ``_reference_pointnet2``.
"""
from __future__ import annotations

import subprocess
import sys
import threading

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from affviz.benchmarks.fixtures import write_roberta_folder
from affviz.core.errors import AffvizError
from affviz.models._reference_pointnet2 import RefPointNet2Decoder, RefPointNet2Encoder
from affviz.models.pointrefer import PointRefer, PointReferModel
from affviz.models.reference import pc_normalize, randomise_batchnorm
from affviz.models.registry import ModelError, create_model, list_models
from affviz.models.roberta import ENV_VAR

QUESTION = "Where would you grasp the mug?"
SMALL = dict(num_hidden_layers=1, hidden_size=32, num_attention_heads=2, intermediate_size=64)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return write_roberta_folder(tmp_path_factory.mktemp("roberta"), **SMALL)


@pytest.fixture(scope="module")
def model(folder):
    m = PointReferModel.random(folder, seed=0)
    randomise_batchnorm(m.net, torch.Generator().manual_seed(1))
    return m


@pytest.fixture(scope="module")
def ckpt(model, tmp_path_factory):
    f = tmp_path_factory.mktemp("ckpt") / "best_model.pt"
    torch.save({"model": model.net.state_dict(), "optimizer": {}, "Epoch": 3}, f)  # as LASO's train.py
    return f


@pytest.fixture(scope="module")
def points():
    rng = np.random.default_rng(7)
    p = rng.normal(size=(2048, 3)) * [0.3, 0.1, 0.2] + [1.0, -2.0, 0.5]
    return p.astype(np.float32)


# ------------------------------------------------------------------------------------------------- names
REFERENCE_SHAPES = {
    "pos1d": (1, 40, 512),
    "text_resizer.0.weight": (512, 32), "text_resizer.1.weight": (512,),
    "point_encoder.sa1.conv_blocks.0.0.weight": (32, 6, 1, 1),
    "point_encoder.sa1.bn_blocks.2.2.running_var": (128,),
    "point_encoder.sa2.conv_blocks.1.1.weight": (196, 128, 1, 1),
    "point_encoder.sa3.conv_blocks.0.0.weight": (128, 515, 1, 1),
    "gpb.group_layer.norm_key.weight": (512,),
    "gpb.group_layer.attn.q_lin.weight": (512, 512), "gpb.group_layer.attn.q_lin.bias": (512,),
    "gpb.group_layer.attn.k_lin.bias": (512,),
    "gpb.mixer.layers.0.norm1.weight": (512,), "gpb.mixer.layers.0.norm2.bias": (512,),
    "gpb.mixer.layers.0.patch_mixer.0.weight": (256, 40), "gpb.mixer.layers.0.patch_mixer.3.weight": (40, 256),
    "gpb.mixer.layers.0.channel_mixer.0.weight": (2048, 512), "gpb.mixer.layers.0.channel_mixer.3.bias": (512,),
    "gpb.un_group_layer.norm_query.weight": (512,), "gpb.un_group_layer.norm_key.weight": (512,),
    "gpb.un_group_layer.attn.v_lin.bias": (512,), "gpb.un_group_layer.attn.out_lin.0.weight": (512, 512),
    "gpb.un_group_layer.ffn.fc1.weight": (2048, 512), "gpb.un_group_layer.ffn.fc2.weight": (512, 2048),
    "gpb.un_group_layer.norm2.weight": (512,),
    "decoder.layers.0.self_attn.q_lin.weight": (512, 512), "decoder.layers.0.self_attn.v_lin.weight": (512, 512),
    "decoder.layers.0.multihead_attn.out_lin.0.bias": (512,),
    "decoder.layers.0.linear1.weight": (2048, 512), "decoder.layers.0.linear2.weight": (512, 2048),
    "decoder.layers.0.norm3.weight": (512,), "decoder.norm.weight": (512,),
    "fp3.mlp_convs.0.weight": (768, 1024, 1), "fp2.mlp_convs.0.weight": (768, 832, 1),
    "fp1.mlp_convs.0.weight": (512, 518, 1), "fp1.mlp_bns.1.running_mean": (512,),
    "out_head.0.weight": (64, 512), "out_head.2.running_mean": (64,), "out_head.5.weight": (1, 64),
    "text_encoder.embeddings.word_embeddings.weight": (282, 32),
    "text_encoder.encoder.layer.0.attention.self.query.weight": (32, 32),
    "text_encoder.encoder.layer.0.output.LayerNorm.weight": (32,),
    "text_encoder.pooler.dense.weight": (32, 32),
}
# Not in the reference: the decoder's projections have no bias, the group layer has no value/output projection
# and its "norm_query" (a GELU) no weights; pool has no weights.
ABSENT = ["decoder.layers.0.self_attn.q_lin.bias", "decoder.layers.0.self_attn.k_lin.bias",
          "decoder.layers.0.self_attn.v_lin.bias", "decoder.layers.0.multihead_attn.v_lin.bias",
          "gpb.group_layer.attn.v_lin.weight", "gpb.group_layer.attn.out_lin.0.weight",
          "gpb.group_layer.norm_query.weight", "gpb.group_layer.norm_value.weight", "pool.weight"]


def test_state_dict_names_and_shapes_are_the_reference(model):
    sd = model.net.state_dict()
    for key, shape in REFERENCE_SHAPES.items():
        assert key in sd, key
        assert tuple(sd[key].shape) == shape, key
    for key in ABSENT:
        assert key not in sd, key
    tops = {k.split(".")[0] for k in sd}
    assert tops == {"text_encoder", "text_resizer", "point_encoder", "pos1d", "gpb", "decoder", "fp3", "fp2", "fp1",
                    "out_head"}
    assert not any(k.endswith("position_ids") for k in sd)
    assert model.net.text_resizer[1].eps == 1e-12


def test_point_layers_have_the_classic_pointnet2_names(model):
    sd = model.net.state_dict()
    enc = {f"point_encoder.{k}": tuple(v.shape) for k, v in RefPointNet2Encoder().state_dict().items()}
    dec = {k: tuple(v.shape) for k, v in RefPointNet2Decoder().state_dict().items()}
    ours = {k: tuple(v.shape) for k, v in sd.items() if k.startswith(("point_encoder.", "fp"))}
    assert ours == {**enc, **dec}


# ------------------------------------------------------------------------------------------ re-statement
def _ln(x, sd, p, eps=1e-5):
    return F.layer_norm(x, x.shape[-1:], sd[p + "weight"], sd[p + "bias"], eps)


def _lin(x, sd, p):
    return F.linear(x, sd[p + "weight"], sd.get(p + "bias"))


def _attn(q_in, k_in, v_in, sd, p, keep=None, *, v_proj=True, out_proj=True, heads=4):
    q, k = _lin(q_in, sd, p + "q_lin."), _lin(k_in, sd, p + "k_lin.")
    v = _lin(v_in, sd, p + "v_lin.") if v_proj else v_in
    B, D = q.shape[0], q.shape[-1]
    dh = D // heads
    q, k, v = (t.reshape(B, -1, heads, dh).transpose(1, 2) for t in (q, k, v))
    mask = None if keep is None else keep[:, None, None, :]
    o = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=1.0 / dh)  # (1/sqrt(dh))^2
    o = o.transpose(1, 2).reshape(B, -1, D)
    return _lin(o, sd, p + "out_lin.0.") if out_proj else o


def _gpb(t, x, sd):
    q = F.gelu(t)
    k = _ln(x, sd, "gpb.group_layer.norm_key.")
    g = _attn(q, k, k, sd, "gpb.group_layer.attn.", v_proj=False, out_proj=False) + q
    m = "gpb.mixer.layers.0."
    h = _ln(g, sd, m + "norm1.").transpose(1, 2)
    h = F.linear(F.gelu(F.linear(h, sd[m + "patch_mixer.0.weight"])), sd[m + "patch_mixer.3.weight"])
    h = g + h.transpose(1, 2)
    h = h + _lin(F.gelu(_lin(_ln(h, sd, m + "norm2."), sd, m + "channel_mixer.0.")), sd, m + "channel_mixer.3.")
    g = h + g
    u = "gpb.un_group_layer."
    kk = _ln(g, sd, u + "norm_key.")
    y = _attn(_ln(x, sd, u + "norm_query."), kk, kk, sd, u + "attn.") + x
    return y + _lin(F.gelu(_lin(_ln(y, sd, u + "norm2."), sd, u + "ffn.fc1.")), sd, u + "ffn.fc2.")


def restated(net: PointRefer, ids, mask, xyz, starts=(None, None, None), *, seed=None):
    """The reference forward, re-stated. ``starts`` None: drawn from torch's global generator, as the reference,
    seeded with ``seed`` (``seed_torch``) just before the forward when given."""
    sd = net.state_dict()
    renc, rdec = RefPointNet2Encoder().eval(), RefPointNet2Decoder().eval()
    renc.load_state_dict({k[len("point_encoder."):]: v for k, v in sd.items() if k.startswith("point_encoder.")})
    rdec.load_state_dict({k: v for k, v in sd.items() if k.startswith("fp")})
    if seed is not None:
        torch.manual_seed(seed)
    with torch.no_grad():
        hidden = net.text_encoder(input_ids=ids, attention_mask=mask).last_hidden_state
        t = _ln(_lin(hidden, sd, "text_resizer.0."), sd, "text_resizer.1.", eps=1e-12)
        keep = mask.bool()
        (x0, p0), (x1, p1), (x2, p2), (x3, p3) = renc(xyz, starts)

        def gpb(feats):
            return _gpb(t, feats.transpose(1, 2), sd).transpose(1, 2)

        up = rdec.fp3(x2, x3, p2, gpb(p3))
        up = rdec.fp2(x1, x2, p1, gpb(up))
        up = rdec.fp1(x0, x1, torch.cat([x0, p0], 1), gpb(up))
        mem, pos, d = up.transpose(1, 2), sd["pos1d"], "decoder.layers.0."
        h = _ln(t + _attn(t + pos, t + pos, t, sd, d + "self_attn.", keep), sd, d + "norm1.")
        h = _ln(h + _attn(h + pos, mem, mem, sd, d + "multihead_attn."), sd, d + "norm2.")
        h = _ln(h + _lin(F.relu(_lin(h, sd, d + "linear1.")), sd, d + "linear2."), sd, d + "norm3.")
        h = _ln(h, sd, "decoder.norm.") * keep[..., None]
        return torch.sigmoid((h @ up).sum(1) / keep.sum(1, keepdim=True))


def test_forward_equals_the_restated_reference(model, points):
    xyz = torch.from_numpy(pc_normalize(points).T.astype(np.float32))[None]
    xyz = torch.cat([xyz, xyz.flip(2)])  # a batch of two
    ids, mask = model.tokenize([QUESTION, "Where can I sit?"])
    assert (mask[1] == 0).any()  # padding present: the gpb sees it, the decoder masks it
    starts = [torch.tensor([5, 2000]), torch.tensor([0, 511]), torch.tensor([7, 100])]
    with torch.no_grad():
        got = model.net(ids, mask, xyz, start_index=starts)
    want = restated(model.net, ids, mask, xyz, starts)
    assert got.shape == (2, 2048)
    torch.testing.assert_close(got, want, atol=2e-5, rtol=1e-4)


def test_predict_draws_the_starts_as_the_reference_after_seed_torch(model, points):
    """seed_torch(s) then three torch.randint draws (sa1, sa2, sa3) from the global generator, batch size 1."""
    got = model.predict(points, text=QUESTION, seed=11)
    ids, mask = model.tokenize([QUESTION])
    xyz = torch.from_numpy(pc_normalize(points).T.astype(np.float32))[None]
    want = restated(model.net, ids, mask, xyz, seed=11)[0].numpy()
    np.testing.assert_allclose(got, want, atol=2e-5, rtol=1e-4)


# --------------------------------------------------------------------------------------------- loading
def test_checkpoint_round_trip_is_bitwise(model, ckpt, folder, points):
    loaded = create_model("pointrefer", checkpoint=ckpt, text_encoder=folder)
    assert loaded.name == "pointrefer" and loaded.inputs == frozenset({"text"})
    for seed in (0, 3):
        assert np.array_equal(loaded.predict(points, text=QUESTION, seed=seed),
                              model.predict(points, text=QUESTION, seed=seed))


def test_ddp_prefix_and_old_position_ids_are_fixed(model, folder, points, tmp_path):
    sd = {f"module.{k}": v for k, v in model.net.state_dict().items()}
    sd["module.text_encoder.embeddings.position_ids"] = torch.arange(514)[None]
    f = tmp_path / "ddp.pt"
    torch.save({"model": sd, "optimizer": {}, "Epoch": 0}, f)
    loaded = create_model("pointrefer", checkpoint=f, text_encoder=folder)
    assert np.array_equal(loaded.predict(points, text=QUESTION), model.predict(points, text=QUESTION))


def test_missing_and_unexpected_keys_are_named(model, folder, tmp_path):
    sd = dict(model.net.state_dict())
    del sd["gpb.mixer.layers.0.norm1.weight"]
    sd["gpb.group_layer.attn.v_lin.weight"] = torch.zeros(512, 512)
    f = tmp_path / "odd.pt"
    torch.save({"model": sd}, f)
    with pytest.raises(ModelError) as e:
        create_model("pointrefer", checkpoint=f, text_encoder=folder)
    msg = str(e.value)
    assert "gpb.mixer.layers.0.norm1.weight" in msg and "gpb.group_layer.attn.v_lin.weight" in msg
    assert "odd.pt" in msg and "PointRefer" in msg


def test_roberta_config_mismatch_is_a_shape_error_naming_config(model, tmp_path):
    other = write_roberta_folder(tmp_path / "rb", **dict(SMALL, hidden_size=48))
    f = tmp_path / "c.pt"
    torch.save({"model": model.net.state_dict()}, f)
    with pytest.raises(ModelError, match="shape mismatches: text_encoder") as e:
        create_model("pointrefer", checkpoint=f, text_encoder=other)
    assert "config.json" in e.value.fix


def test_n_groups_is_read_from_pos1d(folder, tmp_path, points):
    m20 = PointReferModel.random(folder, n_groups=20, seed=2)
    f = tmp_path / "g20.pt"
    torch.save({"model": m20.net.state_dict(), "optimizer": {}, "Epoch": 1}, f)
    loaded = create_model("pointrefer", checkpoint=f, text_encoder=folder)
    assert loaded.net.n_groups == 20
    ids, mask = loaded.tokenize(["a b " * 40])  # truncated to 20 tokens, </s> kept
    assert ids.shape == (1, 20) and int(ids[0, -1]) == loaded.tokenizer.eos_token_id and bool(mask.all())
    assert np.array_equal(loaded.predict(points, text=QUESTION), m20.predict(points, text=QUESTION))


def test_checkpoint_and_roberta_folder_are_required(tmp_path, monkeypatch, ckpt):
    monkeypatch.delenv(ENV_VAR, raising=False)
    with pytest.raises(ModelError) as e:
        create_model("pointrefer")
    assert "--model pointrefer=" in str(e.value) and ENV_VAR in str(e.value)
    with pytest.raises(ModelError) as e:
        create_model("pointrefer", checkpoint=ckpt)
    assert "config.json" in str(e.value) and ENV_VAR in str(e.value)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "vocab.json").write_text("{}")
    monkeypatch.setenv(ENV_VAR, str(empty))
    with pytest.raises(ModelError) as e:
        create_model("pointrefer", checkpoint=ckpt)
    msg = str(e.value)
    assert "config.json" in msg and "merges.txt" in msg and "tokenizer.json" in msg and str(empty) in msg
    assert "checkpoint" in e.value.fix  # the weights come from the checkpoint
    with pytest.raises(ModelError, match="does not take"):
        create_model("pointrefer", checkpoint=ckpt, text_encoder=empty, n_groupz=3)


def test_env_var_names_the_folder(folder, ckpt, monkeypatch, points):
    monkeypatch.setenv(ENV_VAR, str(folder))
    loaded = create_model("pointrefer", checkpoint=ckpt)
    assert loaded.predict(points, text=QUESTION).shape == (2048,)
    assert "pointrefer" in list_models()


# -------------------------------------------------------------------------------------------- behaviour
# Output shape, range, seeds, other point counts, untouched inputs and global generators:
# tests/test_port_contract.py (every registered model).
def test_the_question_is_read_and_scale_does_not_matter(model, points):
    a = model.predict(points, text=QUESTION, seed=0)
    assert a.std() > 0
    assert not np.array_equal(a, model.predict(points, text="Where can I sit?", seed=0))
    # Scale and translation do not matter (pc_normalize), float64 input is accepted.
    b = model.predict(points.astype(np.float64) * 2.0, text=QUESTION, seed=0)
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_forward_leaves_inputs_alone(model, points):
    xyz = torch.from_numpy(pc_normalize(points).T.astype(np.float32))[None]
    ids, mask = model.tokenize([QUESTION])
    copies = [t.clone() for t in (xyz, ids, mask)]
    with torch.no_grad():
        model.net(ids, mask, xyz, start_index=0)
    assert all(torch.equal(a, b) for a, b in zip((xyz, ids, mask), copies))


def test_padding_tokens_reach_the_gpb_but_not_the_decoder_average(model, points):
    """gpb runs without the text mask: the features of padded tokens change the output. With the gpb's points
    held fixed, the decoder (masked self-attention, zeroed padded tokens, mean over real tokens) ignores them."""
    xyz = torch.from_numpy(pc_normalize(points).T.astype(np.float32))[None]
    ids, mask = model.tokenize(["Where can I sit?"])
    pad = ~mask.bool()
    with torch.no_grad():
        t, keep = model.net.forward_text(ids, mask)
        t2 = t.clone()
        t2[pad] += 3.0
        base = model.net.forward_fusion(t, keep, xyz, start_index=0)
        assert not torch.allclose(base, model.net.forward_fusion(t2, keep, xyz, start_index=0), atol=1e-4)
        gpb = model.net.gpb
        try:  # freeze what the gpb returns: only the decoder sees the change then
            seen = {}

            def frozen(tokens, pts):
                key = pts.shape[1]
                if key not in seen:
                    seen[key] = type(gpb).forward(gpb, tokens, pts)
                return seen[key]

            gpb.forward = frozen
            a = model.net.forward_fusion(t, keep, xyz, start_index=0)
            b = model.net.forward_fusion(t2, keep, xyz, start_index=0)
        finally:
            del gpb.forward
    torch.testing.assert_close(a, base)
    torch.testing.assert_close(a, b, atol=1e-6, rtol=0)


def test_token_count_must_be_n_groups(model, points):
    xyz = torch.zeros(1, 3, 2048)
    with pytest.raises(ValueError, match="n_groups"):
        model.net(torch.zeros(1, 12, dtype=torch.long), torch.ones(1, 12, dtype=torch.long), xyz)
    with pytest.raises(AffvizError, match="question"):
        model.predict(points)


def test_threads_share_one_model(model, points):
    want = {s: model.predict(points, text=QUESTION, seed=s) for s in range(3)}
    got, errors = {}, []

    def run(s):
        try:
            got[s] = model.predict(points, text=QUESTION, seed=s)
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(s,)) for s in range(3)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors and all(np.array_equal(got[s], want[s]) for s in want)


def test_importing_the_port_does_not_import_transformers():
    code = ("import sys, affviz.models.pointrefer, affviz.models.roberta, affviz.models.checkpoints; "
            "from affviz.models.registry import list_models; list_models(); "
            "print('transformers' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
