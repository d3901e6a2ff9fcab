"""QueryMe's network (affviz.models.queryme): shapes, masks, ablation switches, determinism, training, files."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from affviz.models import queryme as qm
from affviz.models.registry import ModelError

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TINY = dict(d=32, text_dim=24, asa_dim=16, heads=2, n_queries=16, n_layers=1, top_k=128, n_hoi=128, object_width=0.25,
            object_nsample=0.25, hoi_width=0.25, dropout=0.0)
N, N_HOI = 512, 400


def config(**kw) -> qm.QueryMeConfig:
    return qm.QueryMeConfig(**{**TINY, **kw})


def build(seed: int = 0, **kw) -> qm.QueryMe:
    torch.manual_seed(seed)
    return qm.QueryMe(config(**kw)).eval()


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def inputs(B: int = 2, seed: int = 1, text_dim: int = 24):
    g = gen(seed)
    xyz = torch.rand(B, N, 3, generator=g) * 2 - 1
    xyz = xyz / xyz.norm(dim=-1).amax(1)[:, None, None]
    hoi = torch.cat([torch.randn(B, N_HOI, 3, generator=g) * 3 + 5, torch.rand(B, N_HOI, 3, generator=g)], -1)
    text = (torch.randn(B, 3, text_dim, generator=g), torch.randn(B, 1, text_dim, generator=g))
    return xyz, hoi, text


def run(net, xyz, hoi=None, text=None, seed=0, **kw):
    with torch.no_grad():
        return net(xyz, hoi=hoi, text=text, generator=gen(seed), **kw)


def test_shapes_through_every_module():
    net = build()
    xyz, hoi, text = inputs()
    mask = torch.ones(2, N_HOI, dtype=torch.bool)
    with torch.no_grad():
        hx = qm._normalise_masked(hoi[..., :3], mask)
        assert torch.allclose(hx.norm(dim=-1).amax(1), torch.ones(2))
        assert net.asa is not None
        importance, anchors, at_anchors = net.asa(hx, mask, gen())
        assert importance.shape == (2, N_HOI) and anchors.shape == (2, 128) and anchors.dtype == torch.long
        assert torch.allclose(at_anchors, importance.gather(1, anchors), atol=1e-5)
        assert net.text is not None
        t_i, t_g = net.text(*text)
        assert t_i.shape == (2, 3, 32) and t_g.shape == (2, 1, 32)
        h_o, _, _ = net._hoi_tokens(hoi, mask, gen())
        assert h_o.shape == (2, 32, 32)   # M_f = the 32 sa2 centres
        memory, points = net.object(xyz, t_g, gen())
        assert memory.shape == (2, 512, 32) and points.shape == (2, N, 32)
        assert net.interaction is not None
        mem = {"text": torch.cat([t_i, t_g], 1), "hoi": torch.cat([h_o, net.interaction(t_i, h_o)], 1),
               "object": memory}
        assert mem["hoi"].shape == (2, 35, 32)
        q = net.layers[0](torch.zeros(2, 16, 32), mem, torch.zeros(2, 16, 32))
        assert q.shape == (2, 16, 32)
        assert net.decoder(points, q).shape == (2, N)
    out = run(net, xyz, hoi, text)
    assert out.logits.shape == (2, N) and torch.isfinite(out.logits).all()
    assert out.importance is not None and out.importance.shape == (2, N_HOI)
    assert out.anchors is not None and out.anchors.shape == (2, 128)
    assert out.queries is not None and out.queries.shape == (2, 16, 32)
    assert out.memories == ("text", "hoi", "object")


def test_masked_points_never_anchor_and_padding_changes_nothing():
    net = build()
    xyz, hoi, text = inputs(B=1)
    out = run(net, xyz, hoi, text)
    # The same cloud with 150 junk points interleaved, masked out.
    total = N_HOI + 150
    real_at = torch.sort(torch.randperm(total, generator=gen(5))[:N_HOI]).values
    padded = torch.full((1, total, 6), 50.0)
    padded[0, real_at] = hoi[0]
    mask = torch.zeros(1, total, dtype=torch.bool)
    mask[0, real_at] = True
    out_p = run(net, xyz, padded, text, hoi_mask=mask)
    assert out_p.anchors is not None and out.anchors is not None and out_p.importance is not None
    assert bool(mask[0, out_p.anchors[0]].all())
    assert torch.equal(real_at[out.anchors[0]], out_p.anchors[0])
    assert torch.isinf(out_p.importance[~mask]).all()
    assert torch.allclose(out_p.importance[mask], out.importance[0], atol=1e-5)
    assert torch.allclose(out_p.logits, out.logits, atol=1e-5)
    # Padding in a batch (the second cloud has only 100 real points, fewer than n_hoi and top_k).
    xyz2, hoi2, text2 = inputs(B=2)
    mask2 = torch.ones(2, N_HOI, dtype=torch.bool)
    mask2[1, 100:] = False
    out2 = run(net, xyz2, hoi2, text2, hoi_mask=mask2)
    assert out2.anchors is not None
    assert bool(mask2.gather(1, out2.anchors).all())
    assert len(set(out2.anchors[1].tolist())) == 100   # all of them, cycled
    importance, anchors = net.anchor_scores(hoi2, mask2, generator=gen())
    assert torch.equal(anchors, out2.anchors) and bool(mask2.gather(1, anchors).all())


def test_same_seed_same_output_other_seed_differs():
    net = build()
    xyz, hoi, text = inputs()
    a, b, c = run(net, xyz, hoi, text, seed=3), run(net, xyz, hoi, text, seed=3), run(net, xyz, hoi, text, seed=4)
    assert torch.equal(a.logits, b.logits) and torch.equal(a.anchors, b.anchors)
    assert not torch.equal(a.anchors, c.anchors)
    assert not torch.allclose(a.logits, c.logits)


def test_every_parameter_of_the_full_model_gets_a_gradient():
    net = build().train()
    xyz, hoi, text = inputs()
    net(xyz, hoi=hoi, text=text, generator=gen()).logits.sum().backward()
    unused = [n for n, p in net.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert unused == []


def _changes(net, xyz, hoi, text, *, new_hoi=None, new_text=None) -> bool:
    """Whether the output changes when the hoi or the text is replaced."""
    base = run(net, xyz, hoi, text).logits
    alt = run(net, xyz, hoi if new_hoi is None else new_hoi, text if new_text is None else new_text).logits
    return not torch.allclose(base, alt)


def test_use_text_false_removes_the_text():
    xyz, hoi, text = inputs()
    other = (text[0] + 1, text[1] - 1)
    assert _changes(build(), xyz, hoi, text, new_text=other)
    net = build(use_text=False)
    assert net.text is None and net.interaction is None and net.object.fuse is None
    assert not any(n.startswith("text.") or ".text." in n for n, _ in net.named_parameters())
    assert not _changes(net, xyz, hoi, text, new_text=other)
    out = run(net, xyz, hoi, None)
    assert out.memories == ("hoi", "object") and torch.equal(out.logits, run(net, xyz, hoi, text).logits)


def test_use_hoi_false_removes_the_interaction():
    xyz, hoi, text = inputs()
    other = torch.cat([hoi[..., :3].flip(1), hoi[..., 3:]], -1)
    assert _changes(build(), xyz, hoi, text, new_hoi=other)
    net = build(use_hoi=False)
    assert net.hoi is None and net.asa is None and net.interaction is None
    assert not _changes(net, xyz, hoi, text, new_hoi=other)
    out = run(net, xyz, None, text)
    assert out.memories == ("text", "object") and out.importance is None and out.anchors is None


def test_use_object_false_keeps_the_object_out_of_the_queries():
    xyz, hoi, text = inputs()

    def object_grads(net) -> list:
        q = net(xyz, hoi=hoi, text=text, generator=gen()).queries
        params = list(net.object.parameters())
        return [g for g in torch.autograd.grad(q.sum(), params, allow_unused=True) if g is not None]

    assert object_grads(build().train())
    net = build(use_object=False).train()
    layer = net.layers[0]
    assert isinstance(layer, qm.QueryLayer) and "object" not in layer.cross
    assert object_grads(net) == []   # the queries never saw P' (the decoder still needs the object's points)
    assert net(xyz, hoi=hoi, text=text, generator=gen()).memories == ("text", "hoi")


def test_all_memories_removed_leaves_the_position_coded_queries():
    xyz, hoi, text = inputs()
    net = build(use_text=False, use_hoi=False, use_object=False)
    assert len(net.layers) == 0
    out = run(net, xyz)
    assert out.memories == () and out.logits.shape == (2, N)


def test_cross_attention_false_drops_every_fusion():
    net = build(cross_attention=False)
    assert net.interaction is None and net.object.fuse is None and net.object.refine is None
    assert net.text is not None and net.text.i_from_g is None and net.text.g_from_i is None
    xyz, hoi, text = inputs()
    out = run(net, xyz, hoi, text)
    assert out.memories == ("text", "hoi", "object")
    mask = torch.ones(2, N_HOI, dtype=torch.bool)
    h_o, _, _ = net._hoi_tokens(hoi, mask, gen())
    assert h_o.shape[1] == 32   # H' = H'_o, no Eq. 5 tokens


def test_adaptive_false_has_no_asa():
    net = build(adaptive=False)
    assert net.asa is None and not any(k.startswith("asa.") for k in net.state_dict())
    assert "asa.conv.weight" in build().state_dict()
    xyz, hoi, text = inputs()
    mask = torch.ones(2, N_HOI, dtype=torch.bool)
    mask[0, ::3] = False
    out = run(net, xyz, hoi, text, hoi_mask=mask)
    assert out.importance is None and out.anchors is not None and bool(mask.gather(1, out.anchors).all())
    with pytest.raises(ValueError, match="no ASA"):
        net.anchor_scores(hoi)


def test_image_source_uses_the_image_and_ignores_hoi():
    net = build(hoi_source="image")
    assert net.asa is None and isinstance(net.hoi, qm.ImageHOIEncoder)
    xyz, hoi, text = inputs()
    image = torch.randn(2, 3, 64, 64, generator=gen(7))
    base = run(net, xyz, None, text, image=image)
    assert base.anchors is None and base.importance is None
    assert torch.equal(base.logits, run(net, xyz, hoi, text, image=image).logits)
    assert not torch.allclose(base.logits, run(net, xyz, None, text, image=image.flip(-1)).logits)
    with pytest.raises(ValueError, match="image"):
        run(net, xyz, hoi, text)


def test_bad_shapes_raise_clear_errors():
    net = build()
    xyz, hoi, text = inputs()
    cases = [
        (dict(xyz=xyz[..., :2]), "xyz must be"),
        (dict(xyz=xyz[:, :8]), "points"),
        (dict(hoi=None), "hoi must be"),
        (dict(hoi=hoi[..., :3]), "hoi must be"),
        (dict(hoi=hoi[:1]), "hoi must be"),
        (dict(hoi_mask=torch.ones(2, 5, dtype=torch.bool)), "hoi_mask"),
        (dict(hoi_mask=torch.zeros(2, N_HOI, dtype=torch.bool)), "real points"),
        (dict(text=None), "text"),
        (dict(text=(text[0][..., :10], text[1])), "t_i"),
        (dict(text=(text[0], text[1][:1])), "t_g"),
    ]
    for change, message in cases:
        kw = {"xyz": xyz, "hoi": hoi, "text": text, **change}
        with pytest.raises(ValueError, match=message):
            net(kw.pop("xyz"), **kw)
    with pytest.raises(ValueError, match="multiple of heads"):
        config(heads=5)
    with pytest.raises(ValueError, match="hoi_source"):
        config(hoi_source="2d")
    with pytest.raises(ValueError, match="logits"):
        qm.loss(torch.zeros(2, 3), torch.zeros(2, 4))


def test_a_few_training_steps_lower_the_loss():
    torch.manual_seed(0)
    net = qm.set_trainable(qm.QueryMe(config()).train())
    xyz, hoi, text = inputs()
    target = (xyz[..., 2] > 0.3).float()   # a cap of each object
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(5):
        value = qm.loss(net(xyz, hoi=hoi, text=text, generator=gen()).logits, target)
        opt.zero_grad()
        value.backward()
        opt.step()
        losses.append(float(value.detach()))
    assert losses[-1] < 0.7 * losses[0]   # 1.76 -> 0.71 at this seed


def test_set_trainable_freezes_the_backbone():
    net = qm.set_trainable(build(), backbone=False)
    assert not any(p.requires_grad for p in net.object.pointnet.parameters())
    assert all(p.requires_grad for p in net.decoder.parameters())
    assert all(p.requires_grad for p in qm.set_trainable(net).parameters())


def test_save_load_gives_identical_outputs(tmp_path):
    net = build(seed=3, use_object=False)
    path = tmp_path / "sub" / "queryme.pt"
    qm.save(path, net, meta={"epoch": 4, "split": "seen"})
    loaded, meta = qm.load(path)
    assert meta == {"epoch": 4, "split": "seen"} and loaded.config == net.config
    assert not loaded.training
    xyz, hoi, text = inputs()
    net.requires_grad_(False)   # as loaded: frozen parameters take attention's fused path, equal only then
    assert torch.equal(run(net, xyz, hoi, text, seed=9).logits, run(loaded, xyz, hoi, text, seed=9).logits)
    assert [p.name for p in tmp_path.joinpath("sub").iterdir()] == ["queryme.pt"]   # no temp file left


def test_load_refuses_other_files(tmp_path):
    text_file = tmp_path / "notes.pt"
    text_file.write_text("hello")
    other = tmp_path / "other.pt"
    torch.save({"model": {"w": torch.zeros(1)}, "config": {}}, other)
    bad_config = tmp_path / "bad.pt"
    net = build()
    qm.save(bad_config, net)
    blob = torch.load(bad_config, weights_only=True)
    blob["config"]["d"] = 48   # weights no longer fit
    torch.save(blob, bad_config)
    unknown = tmp_path / "unknown.pt"
    blob["config"] = {**dataclasses.asdict(net.config), "wings": 2}
    torch.save(blob, unknown)
    for path, message in [(tmp_path / "missing.pt", "does not exist"), (text_file, "not a readable"),
                          (other, "not a QueryMe checkpoint"), (bad_config, "shape mismatches"),
                          (unknown, "unknown fields")]:
        with pytest.raises(ModelError, match=message) as info:
            qm.load(path)
        assert str(path) in str(info.value)


def test_the_asa_sequence_follows_space():
    pts = torch.rand(1024, 3, generator=gen(2))
    order = qm.morton_order(pts)
    assert sorted(order.tolist()) == list(range(1024))
    step = (pts[order][1:] - pts[order][:-1]).norm(dim=-1).mean()
    shuffled = (pts[1:] - pts[:-1]).norm(dim=-1).mean()
    assert step < 0.4 * shuffled   # sequence neighbours of the 1D conv are mostly spatial neighbours
