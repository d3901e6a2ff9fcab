"""SLOW reference PointNet++ layers, used only by tests and ``affviz bench pointnet2``. Never use it in a model.

A deliberately plain, loop-based re-statement of the semantics of the classic pure-PyTorch PointNet++ layers
(``pointnet2_utils.py`` of Pointnet_Pointnet2_pytorch, as vendored unchanged by IAG-Net, LASO/PointRefer and GREAT):

- farthest point sampling: one Python iteration per centre, a running "distance to the chosen set" initialised to
  1e10, updated where the new distance is strictly smaller, next centre = arg-max; the first centre is
  ``torch.randint(0, N, (B,))`` unless given;
- ball query: square distances by the expansion ``-2 a.b + |a|^2 + |b|^2`` (added in that order), every index whose
  distance exceeds ``radius**2`` set to ``N``, a full sort, the first ``nsample`` kept, ``N`` replaced by the first
  kept index;
- multi-scale set abstraction: grouped xyz minus the centre, **concatenated after** the grouped features, Conv2d 1x1 +
  BatchNorm2d + ReLU on ``(B, C, nsample, S)``, max over ``nsample``, branches concatenated;
- feature propagation: 3 nearest neighbours by a full sort of the square distances, weights ``1 / (d + 1e-8)``
  normalised to sum 1, ``points1`` (when given) **before** the interpolated features, Conv1d + BatchNorm1d + ReLU.

It is written for readability, not speed (the classic code needs ~250 ms per 2048-point sample on 2 CPU threads); its
state-dict names equal the classic ones, so weights can be shared with :mod:`affviz.models.pointnet2`.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["ref_square_distance", "ref_farthest_point_sample", "ref_query_ball_point", "ref_index_points",
           "BenchmarkPair",
           "RefSetAbstractionMsg", "RefFeaturePropagation", "RefPointNet2Encoder", "RefPointNet2Decoder"]


def ref_square_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, N, C), (B, M, C) -> (B, N, M) square distances by the dot-product expansion."""
    d = torch.bmm(a, b.transpose(1, 2)) * -2
    d = d + (a ** 2).sum(-1)[:, :, None]
    d = d + (b ** 2).sum(-1)[:, None, :]
    return d


def ref_index_points(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """points (B, N, C), idx (B, ...) -> (B, ..., C)."""
    out = []
    for b in range(points.shape[0]):
        out.append(points[b][idx[b]])
    return torch.stack(out)


def ref_farthest_point_sample(xyz: torch.Tensor, npoint: int, start: torch.Tensor | None = None) -> torch.Tensor:
    """xyz (B, N, 3) -> (B, npoint) indices, one loop step per centre."""
    B, N, _ = xyz.shape
    if start is None:
        start = torch.randint(0, N, (B,), dtype=torch.long)
    chosen = torch.zeros(B, npoint, dtype=torch.long)
    best = torch.full((B, N), 1e10, dtype=xyz.dtype)  # the classic code: float32 (so it fails on float64 xyz)
    current = start.clone()
    rows = torch.arange(B)
    for i in range(npoint):
        chosen[:, i] = current
        centre = xyz[rows, current].reshape(B, 1, 3)
        d = ((xyz - centre) ** 2).sum(-1)
        closer = d < best
        best[closer] = d[closer]
        current = best.max(-1).indices
    return chosen


def ref_query_ball_point(radius: float, nsample: int, xyz: torch.Tensor, new_xyz: torch.Tensor) -> torch.Tensor:
    """(B, N, 3), (B, S, 3) -> (B, S, nsample): in-radius indices ascending, padded with the first one."""
    B, N, _ = xyz.shape
    S = new_xyz.shape[1]
    d = ref_square_distance(new_xyz, xyz)
    idx = torch.arange(N).expand(B, S, N).clone()
    idx[d > radius ** 2] = N
    idx = idx.sort(-1).values[:, :, :nsample]
    first = idx[:, :, :1].expand_as(idx)
    return torch.where(idx == N, first, idx)


class RefSetAbstractionMsg(nn.Module):
    def __init__(self, npoint, radii, nsamples, in_channel, mlps):
        super().__init__()
        self.npoint, self.radii, self.nsamples = npoint, list(radii), list(nsamples)
        self.conv_blocks = nn.ModuleList()
        self.bn_blocks = nn.ModuleList()
        for mlp in mlps:
            convs, bns, c = nn.ModuleList(), nn.ModuleList(), in_channel + 3
            for out in mlp:
                convs.append(nn.Conv2d(c, out, 1))
                bns.append(nn.BatchNorm2d(out))
                c = out
            self.conv_blocks.append(convs)
            self.bn_blocks.append(bns)

    def forward(self, xyz, points, start=None):
        """xyz (B, 3, N), points (B, D, N) | None -> (B, 3, S), (B, sum of last widths, S)."""
        xyz = xyz.transpose(1, 2)
        points = None if points is None else points.transpose(1, 2)
        B, N, _ = xyz.shape
        S = self.npoint
        new_xyz = ref_index_points(xyz, ref_farthest_point_sample(xyz, S, start))
        outs = []
        for i, (radius, k) in enumerate(zip(self.radii, self.nsamples)):
            idx = ref_query_ball_point(radius, k, xyz, new_xyz)
            g_xyz = ref_index_points(xyz, idx) - new_xyz.reshape(B, S, 1, 3)
            g = g_xyz if points is None else torch.cat([ref_index_points(points, idx), g_xyz], -1)
            g = g.permute(0, 3, 2, 1)  # (B, C, K, S)
            convs, bns = self.conv_blocks[i], self.bn_blocks[i]
            assert isinstance(convs, nn.ModuleList) and isinstance(bns, nn.ModuleList)
            for conv, bn in zip(convs, bns):
                g = F.relu(bn(conv(g)))
            outs.append(g.max(2).values)
        return new_xyz.transpose(1, 2), torch.cat(outs, 1)


class RefFeaturePropagation(nn.Module):
    def __init__(self, in_channel, mlp):
        super().__init__()
        self.mlp_convs = nn.ModuleList()
        self.mlp_bns = nn.ModuleList()
        c = in_channel
        for out in mlp:
            self.mlp_convs.append(nn.Conv1d(c, out, 1))
            self.mlp_bns.append(nn.BatchNorm1d(out))
            c = out

    def forward(self, xyz1, xyz2, points1, points2):
        """xyz1 (B, 3, N), xyz2 (B, 3, S), points1 (B, D1, N) | None, points2 (B, D2, S) -> (B, D', N)."""
        xyz1, xyz2, points2 = xyz1.transpose(1, 2), xyz2.transpose(1, 2), points2.transpose(1, 2)
        B, N, _ = xyz1.shape
        if xyz2.shape[1] == 1:
            interp = points2.expand(B, N, points2.shape[-1])
        else:
            d, idx = ref_square_distance(xyz1, xyz2).sort(-1)
            d, idx = d[:, :, :3], idx[:, :, :3]
            w = 1.0 / (d + 1e-8)
            w = w / w.sum(-1, keepdim=True)
            interp = (ref_index_points(points2, idx) * w[..., None]).sum(2)
        x = interp if points1 is None else torch.cat([points1.transpose(1, 2), interp], -1)
        x = x.transpose(1, 2)
        for conv, bn in zip(self.mlp_convs, self.mlp_bns):
            x = F.relu(bn(conv(x)))
        return x


class RefPointNet2Encoder(nn.Module):
    """The three MSG layers of IAG-Net / PointRefer / GREAT ``Point_Encoder`` (normal_channel=False)."""

    def __init__(self, n_p: int = 64, normal_channel: bool = False):
        super().__init__()
        extra = 3 if normal_channel else 0
        self.normal_channel = normal_channel
        self.sa1 = RefSetAbstractionMsg(512, [0.1, 0.2, 0.4], [32, 64, 128], 3 + extra,
                                        [[32, 32, 64], [64, 64, 128], [64, 96, 128]])
        self.sa2 = RefSetAbstractionMsg(128, [0.4, 0.8], [64, 128], 320, [[128, 128, 256], [128, 196, 256]])
        self.sa3 = RefSetAbstractionMsg(n_p, [0.2, 0.4], [16, 32], 512, [[128, 128, 256], [128, 196, 256]])

    def forward(self, xyz, starts=(None, None, None)):
        l0_points = xyz
        l0_xyz = xyz[:, :3] if self.normal_channel else xyz
        l1 = self.sa1(l0_xyz, l0_points, starts[0])
        l2 = self.sa2(*l1, starts[1])
        l3 = self.sa3(*l2, starts[2])
        return [(l0_xyz, l0_points), l1, l2, l3]


class RefPointNet2Decoder(nn.Module):
    """fp3 / fp2 / fp1 as the reference decoders wire them (sa3 features go straight into fp3 here)."""

    def __init__(self, emb_dim: int = 512, normal_channel: bool = False):
        super().__init__()
        self.fp3 = RefFeaturePropagation(512 + emb_dim, [768, 512])
        self.fp2 = RefFeaturePropagation(832, [768, 512])
        self.fp1 = RefFeaturePropagation(518 + (3 if normal_channel else 0), [512, 512])

    def forward(self, levels, top=None):
        (x0, p0), (x1, p1), (x2, p2), (x3, p3) = levels
        up = self.fp3(x2, x3, p2, p3 if top is None else top)
        up = self.fp2(x1, x2, p1, up)
        return self.fp1(x0, x1, torch.cat([x0, p0], 1), up)


# ------------------------------------------------------------------------------------- helpers for tests and benchmarks
class BenchmarkPair:
    """The reference and the fast encoder + fp3/fp2/fp1 on one cloud, with the same weights, in eval mode, no grad,
    every FPS starting at index 0, on ``threads`` CPU threads (restored by :meth:`close`)."""

    def __init__(self, points, *, threads: int = 2, seed: int = 0):
        from affviz.models.pointnet2 import PointNet2Decoder, PointNet2Encoder
        from affviz.models.reference import randomise_batchnorm

        self._threads = torch.get_num_threads()
        torch.set_num_threads(threads)
        torch.manual_seed(seed)
        self._enc, self._dec = PointNet2Encoder().eval(), PointNet2Decoder().eval()
        randomise_batchnorm(self._enc, torch.Generator().manual_seed(seed))
        randomise_batchnorm(self._dec, torch.Generator().manual_seed(seed + 1))
        self._renc, self._rdec = RefPointNet2Encoder().eval(), RefPointNet2Decoder().eval()
        self._renc.load_state_dict(self._enc.state_dict())
        self._rdec.load_state_dict(self._dec.state_dict())
        self._x = torch.as_tensor(points, dtype=torch.float32).reshape(1, -1, 3).transpose(1, 2).contiguous()
        self._zero = torch.zeros(1, dtype=torch.long)
        with torch.no_grad():
            self.max_abs_diff = float((self.reference() - self.fast()).abs().max())

    def reference(self) -> torch.Tensor:
        with torch.no_grad():
            return self._rdec(self._renc(self._x, (self._zero,) * 3))

    def fast(self) -> torch.Tensor:
        with torch.no_grad():
            return self._dec(self._enc(self._x, start_index=0))

    def close(self) -> None:
        torch.set_num_threads(self._threads)
