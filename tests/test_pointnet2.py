"""affviz.models.pointnet2 against a loop-based re-statement of the classic PointNet++ layers.

The reference (``affviz.models._reference_pointnet2``) is written from the classic ``pointnet2_utils.py`` semantics
(FPS loop, ``query_ball_point`` by sort, 3-NN by sort); a checkpoint trained with the reference code must load into
the vectorised modules under the same names and give the same output for the same FPS start indices.
"""
import pytest
import torch

from affviz.models import pointnet2 as P
from affviz.models._reference_pointnet2 import (RefFeaturePropagation, RefPointNet2Decoder, RefPointNet2Encoder,
                                                RefSetAbstractionMsg, ref_farthest_point_sample, ref_index_points,
                                                ref_query_ball_point, ref_square_distance)
from affviz.models.pointnet2 import (FeaturePropagation, PointNet2Decoder, PointNet2Encoder, SetAbstractionMsg,
                                     ball_query, farthest_point_sample, index_points, square_distance,
                                     three_nn_interpolate)
from affviz.models.reference import randomise_batchnorm

ATOL = 1e-5


def cloud(B, N=2048, *, seed=0, surface=False):
    """(B, N, 3) points in (or on) the unit sphere, as the datasets' normalised objects."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, N, 3, generator=g)
    x = x / x.norm(dim=-1, keepdim=True)
    if not surface:
        x = x * torch.rand(B, N, 1, generator=g) ** (1 / 3)
    return x


def channels_first(x):
    return x.transpose(1, 2).contiguous()


def starts(B, N, seed):
    return torch.randint(0, N, (B,), generator=torch.Generator().manual_seed(seed))


def pair(fast, ref, seed=0):
    """Same (randomised) weights in both; eval mode."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in fast.parameters():
            p.copy_(torch.rand(p.shape, generator=g) * 0.6 - 0.3 if p.dim() == 1 else p)  # biases too
    randomise_batchnorm(fast, torch.Generator().manual_seed(seed))
    ref.load_state_dict(fast.state_dict(), strict=True)
    return fast.eval(), ref.eval()


# ------------------------------------------------------------------------------------------------------------- ops
def test_square_distance_is_bitwise_the_reference():
    a, b = cloud(2, 300, seed=1), cloud(2, 700, seed=2)
    assert torch.equal(square_distance(a, b), ref_square_distance(a, b))


def test_index_points_gathers_per_batch():
    pts = torch.randn(3, 50, 7)
    idx = torch.randint(0, 50, (3, 11, 5))
    assert torch.equal(index_points(pts, idx), ref_index_points(pts, idx))
    assert index_points(pts, idx[:, :, 0]).shape == (3, 11, 7)


@pytest.mark.parametrize("B", [1, 3])
@pytest.mark.parametrize("engine", ["numpy", "torch"])
def test_fps_equals_the_reference_loop(B, engine):
    for seed, (n, npoint) in enumerate([(2048, 512), (512, 128), (128, 64)]):
        xyz = cloud(B, n, seed=seed, surface=seed == 1)
        start = starts(B, n, seed)
        got = P._fps_numpy(xyz, npoint, start) if engine == "numpy" else P._fps_torch(xyz, npoint, start)
        assert got.shape == (B, npoint) and got.dtype == torch.long
        assert torch.equal(got, ref_farthest_point_sample(xyz, npoint, start))


def test_fps_without_start_draws_like_the_reference():
    xyz = cloud(2, 1000, seed=4)
    torch.manual_seed(11)
    got = farthest_point_sample(xyz, 64)
    torch.manual_seed(11)
    want = ref_farthest_point_sample(xyz, 64)
    assert torch.equal(got, want)
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert torch.equal(farthest_point_sample(xyz, 64, generator=g1),
                       ref_farthest_point_sample(xyz, 64, torch.randint(0, 1000, (2,), generator=g2)))


def test_fps_start_forms_and_errors():
    xyz = cloud(2, 100)
    assert torch.equal(farthest_point_sample(xyz, 10, start=0), farthest_point_sample(xyz, 10, start=torch.zeros(2,
                                                                                       dtype=torch.long)))
    assert torch.equal(farthest_point_sample(xyz, 10, start=7)[:, 0], torch.tensor([7, 7]))
    with pytest.raises(ValueError, match=r"expected \(2,\)"):
        farthest_point_sample(xyz, 10, start=torch.zeros(3, dtype=torch.long))
    with pytest.raises(ValueError, match=r"\[0, 100\)"):
        farthest_point_sample(xyz, 10, start=100)
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        farthest_point_sample(xyz.transpose(1, 2), 10, start=0)


@pytest.mark.parametrize("radius,nsample", [(0.1, 32), (0.2, 64), (0.4, 128), (0.8, 128), (0.05, 16)])
def test_ball_query_equals_query_ball_point(radius, nsample):
    xyz = cloud(2, 2048, seed=3)
    new_xyz = ref_index_points(xyz, ref_farthest_point_sample(xyz, 512, starts(2, 2048, 3)))
    want = ref_query_ball_point(radius, nsample, xyz, new_xyz)
    assert torch.equal(ball_query(radius, nsample, xyz, new_xyz), want)
    # The ragged form lists exactly the distinct, in-order prefix of every padded row.
    nb = P._ball_query_sqdist(square_distance(new_xyz, xyz), radius, nsample, ragged_below=2.0)
    assert nb.idx is None
    count = nb.count.reshape(-1).tolist()
    rows = want.reshape(-1, nsample)
    expect = torch.cat([rows[i, :c] for i, c in enumerate(count)])
    assert torch.equal(nb.point, expect)
    assert torch.equal(nb.centre, torch.arange(len(count)).repeat_interleave(torch.tensor(count)))


def test_ball_query_rejects_a_centre_with_no_neighbour():
    xyz = cloud(1, 100)
    with pytest.raises(ValueError, match="no point within radius"):
        ball_query(0.1, 8, xyz, torch.full((1, 1, 3), 5.0))


def test_three_nn_interpolate_equals_the_reference():
    xyz1, xyz2 = cloud(2, 2048, seed=5), cloud(2, 512, seed=6)
    xyz2[:, :10] = xyz1[:, :10]  # coincident points: distances ~0, weights ~1e8, as fp1 sees them
    pts2 = torch.randn(2, 512, 40)
    d, idx = ref_square_distance(xyz1, xyz2).sort(-1)
    w = 1.0 / (d[..., :3] + 1e-8)
    w = w / w.sum(-1, keepdim=True)
    want = (ref_index_points(pts2, idx[..., :3]) * w[..., None]).sum(2)
    torch.testing.assert_close(three_nn_interpolate(xyz1, xyz2, pts2), want, atol=ATOL, rtol=1e-5)
    assert torch.equal(three_nn_interpolate(xyz1, xyz2[:, :1], pts2[:, :1]), pts2[:, :1].expand(2, 2048, 40))


# ----------------------------------------------------------------------------------------------------------- layers
def test_set_abstraction_equals_the_reference_layer():
    B = 2
    xyz = cloud(B, 2048, seed=7)
    feats = torch.randn(B, 16, 2048)
    fast, ref = pair(SetAbstractionMsg(256, [0.1, 0.3], [16, 48], 16, [[32, 64], [32, 48, 96]]),
                     RefSetAbstractionMsg(256, [0.1, 0.3], [16, 48], 16, [[32, 64], [32, 48, 96]]))
    s = starts(B, 2048, 7)
    with torch.no_grad():
        got_xyz, got = fast(channels_first(xyz), feats, start=s)
        want_xyz, want = ref(channels_first(xyz), feats, s)
    assert got.shape == (B, 160, 256) and fast.out_channels == 160
    assert torch.equal(got_xyz, want_xyz)
    torch.testing.assert_close(got, want, atol=ATOL, rtol=1e-5)


def test_set_abstraction_without_features_uses_xyz_only():
    xyz = cloud(1, 512, seed=8)
    fast, ref = pair(SetAbstractionMsg(64, [0.4], [32], 0, [[16, 32]]), RefSetAbstractionMsg(64, [0.4], [32], 0,
                                                                                            [[16, 32]]))
    assert fast.conv_blocks[0][0].weight.shape == (16, 3, 1, 1)
    with torch.no_grad():
        got = fast(channels_first(xyz), None, start=0)[1]
        want = ref(channels_first(xyz), None, torch.zeros(1, dtype=torch.long))[1]
    torch.testing.assert_close(got, want, atol=ATOL, rtol=1e-5)
    with pytest.raises(ValueError, match="expects 0"):
        fast(channels_first(xyz), torch.randn(1, 4, 512), start=0)


@pytest.mark.parametrize("with_points1", [True, False])
@pytest.mark.parametrize("S", [1, 128])
def test_feature_propagation_equals_the_reference_layer(with_points1, S):
    B, N = 2, 512
    xyz1, xyz2 = cloud(B, N, seed=9), cloud(B, S, seed=10)
    p1, p2 = (torch.randn(B, 24, N) if with_points1 else None), torch.randn(B, 40, S)
    c_in = 40 + (24 if with_points1 else 0)
    fast, ref = pair(FeaturePropagation(c_in, [64, 32]), RefFeaturePropagation(c_in, [64, 32]))
    with torch.no_grad():
        got = fast(channels_first(xyz1), channels_first(xyz2), p1, p2)
        want = ref(channels_first(xyz1), channels_first(xyz2), p1, p2)
    assert got.shape == (B, 32, N)
    torch.testing.assert_close(got, want, atol=ATOL, rtol=1e-5)


# ----------------------------------------------------------------------------------------------- encoder + decoder
def encoder_pair(normal_channel=False, seed=0):
    nc = normal_channel
    enc, renc = pair(PointNet2Encoder(normal_channel=nc), RefPointNet2Encoder(normal_channel=nc), seed)
    dec, rdec = pair(PointNet2Decoder(normal_channel=nc), RefPointNet2Decoder(normal_channel=nc), seed + 1)
    return enc, dec, renc, rdec


@pytest.mark.parametrize("normal_channel", [False, True])
def test_encoder_and_decoder_equal_the_reference(normal_channel):
    B = 2
    enc, dec, renc, rdec = encoder_pair(normal_channel)
    xyz = cloud(B, 2048, seed=12, surface=True)
    x = torch.cat([xyz, cloud(B, 2048, seed=13, surface=True)], -1) if normal_channel else xyz
    x = channels_first(x)
    s = [starts(B, n, 20 + i) for i, n in enumerate((2048, 512, 128))]
    with torch.no_grad():
        levels = enc(x, start_index=s)
        ref_levels = renc(x, s)
        out, want = dec(levels), rdec(ref_levels)
    shapes = [(3, 2048), (320, 512), (512, 128), (512, 64)]
    for (lx, lp), (rx, rp), (c, n) in zip(levels, ref_levels, shapes):
        assert torch.equal(lx, rx)
        assert lp.shape == (B, c if n != 2048 else (6 if normal_channel else 3), n)
        torch.testing.assert_close(lp, rp, atol=ATOL, rtol=1e-5)
    assert out.shape == (B, 512, 2048)
    torch.testing.assert_close(out, want, atol=ATOL, rtol=1e-5)


def test_seeded_like_the_reference_three_draws_per_forward():
    enc, dec, renc, rdec = encoder_pair()
    x = channels_first(cloud(2, 2048, seed=14))
    with torch.no_grad():
        torch.manual_seed(3)
        got = dec(enc(x))
        torch.manual_seed(3)
        want = rdec(renc(x))
    torch.testing.assert_close(got, want, atol=ATOL, rtol=1e-5)


def test_training_mode_equals_the_reference():
    """Batch statistics (BatchNorm over B x nsample x S), running-stat updates and gradients as the reference.

    In float64: in float32 the two sum their ~10^5-element batch statistics in different orders, which BatchNorm
    amplifies to ~1e-4 after six layers; in float64 any layout difference would still show."""
    enc, dec, renc, rdec = encoder_pair(seed=4)
    for m in (enc, dec, renc, rdec):
        m.double().train()
    x = channels_first(cloud(2, 1024, seed=15)).double()
    s = [torch.tensor([0, 5])] * 3
    out, want = dec(enc(x, start_index=s)), rdec(renc(x, s))
    torch.testing.assert_close(out, want, atol=1e-9, rtol=1e-9)
    (out ** 2).mean().backward()
    (want ** 2).mean().backward()
    fast_params = dict(enc.named_parameters()) | {f"dec.{k}": v for k, v in dec.named_parameters()}
    ref_params = dict(renc.named_parameters()) | {f"dec.{k}": v for k, v in rdec.named_parameters()}
    assert fast_params.keys() == ref_params.keys()
    for name, p in fast_params.items():
        torch.testing.assert_close(p.grad, ref_params[name].grad, atol=1e-10, rtol=1e-7, msg=name)
    buffers, ref_buffers = dict(enc.named_buffers()), dict(renc.named_buffers())
    assert buffers.keys() == ref_buffers.keys()
    for name, b in buffers.items():
        torch.testing.assert_close(b, ref_buffers[name], atol=1e-10, rtol=1e-9, msg=name)
    assert int(buffers["sa1.bn_blocks.0.0.num_batches_tracked"]) == 1


def test_eval_mode_is_differentiable():
    enc, dec, _, _ = encoder_pair()
    x = channels_first(cloud(1, 1024, seed=16)).requires_grad_()
    dec(enc(x, start_index=0)).sum().backward()
    assert enc.sa1.conv_blocks[2][2].weight.grad is not None and dec.fp1.mlp_convs[0].weight.grad is not None
    assert torch.isfinite(x.grad).all()


def test_state_dict_names_are_the_reference_names():
    keys = PointNet2Encoder().state_dict()
    mlps = {"sa1": [[32, 32, 64], [64, 64, 128], [64, 96, 128]], "sa2": [[128, 128, 256], [128, 196, 256]],
            "sa3": [[128, 128, 256], [128, 196, 256]]}
    want = set()
    for sa, branches in mlps.items():
        for i, mlp in enumerate(branches):
            for j in range(len(mlp)):
                want |= {f"{sa}.conv_blocks.{i}.{j}.weight", f"{sa}.conv_blocks.{i}.{j}.bias"}
                want |= {f"{sa}.bn_blocks.{i}.{j}.{n}" for n in
                         ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")}
    assert set(keys) == want
    assert keys["sa1.conv_blocks.0.0.weight"].shape == (32, 6, 1, 1)  # [xyz as features (3), xyz - centre (3)]
    assert keys["sa2.conv_blocks.1.0.weight"].shape == (128, 323, 1, 1)
    assert keys["sa3.conv_blocks.1.1.weight"].shape == (196, 128, 1, 1)
    assert PointNet2Encoder(normal_channel=True).state_dict()["sa1.conv_blocks.2.0.weight"].shape == (64, 9, 1, 1)
    dec = PointNet2Decoder().state_dict()
    assert {k for k in dec if k.endswith("weight")} == {f"fp{i}.{m}.{k}.weight" for i in (1, 2, 3)
                                                        for m in ("mlp_convs", "mlp_bns") for k in (0, 1)}
    assert dec["fp3.mlp_convs.0.weight"].shape == (768, 1024, 1)
    assert dec["fp2.mlp_convs.0.weight"].shape == (768, 832, 1)
    assert dec["fp1.mlp_convs.0.weight"].shape == (512, 518, 1)


def test_seeded_generator_is_deterministic_and_leaves_the_global_rng_alone():
    enc, dec, _, _ = encoder_pair()
    x = channels_first(cloud(2, 2048, seed=17))
    with torch.no_grad():
        state = torch.get_rng_state()
        a = dec(enc(x, generator=torch.Generator().manual_seed(42)))
        assert torch.equal(torch.get_rng_state(), state)
        b = dec(enc(x, generator=torch.Generator().manual_seed(42)))
        lv_a = enc(x, generator=torch.Generator().manual_seed(42))
        lv_c = enc(x, generator=torch.Generator().manual_seed(43))
    assert torch.equal(a, b)
    assert not torch.equal(lv_a[1].xyz, lv_c[1].xyz)


def test_a_sample_does_not_depend_on_its_batch_when_starts_are_fixed():
    enc, dec, _, _ = encoder_pair()
    x = channels_first(cloud(3, 2048, seed=18))
    with torch.no_grad():
        together = dec(enc(x, start_index=0))
        alone = [dec(enc(x[i:i + 1], start_index=0)) for i in range(3)]
    for i in range(3):
        torch.testing.assert_close(together[i:i + 1], alone[i], atol=ATOL, rtol=1e-5)


def test_encoder_rejects_points_last_input():
    with pytest.raises(ValueError, match=r"\(B, 3, N\).*transpose"):
        PointNet2Encoder()(cloud(1, 256), start_index=0)
    with pytest.raises(ValueError, match="3 of them"):
        PointNet2Encoder()(channels_first(cloud(1, 256)), start_index=[0, 0])
