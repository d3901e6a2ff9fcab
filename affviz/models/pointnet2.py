"""One vectorised pure-PyTorch PointNet++ core, shared by every model in affviz.

The layers reproduce the classic pure-PyTorch PointNet++ (``pointnet2_utils.py`` of Pointnet_Pointnet2_pytorch, the
file IAG-Net, LASO/PointRefer and GREAT vendor unchanged): the same state-dict names, the same channel layouts, the same
sampled centres and neighbourhoods for the same start index, the same outputs to float tolerance, several times faster.

Reference semantics kept here (read from ``yyvhang/IAGNet`` and ``yawen-shao/GREAT_code``, ``model/pointnet2_utils.py``
and ``model/IAGNet.py`` / ``model/GREAT.py``; LASO's ``model/PointRefer.py`` builds the same ``Point_Encoder``):

- ``farthest_point_sample`` starts at ``torch.randint(0, N, (B,))`` (one draw per set-abstraction layer, from the
  global CPU generator unless a ``generator`` is given), keeps a running distance to the chosen set initialised to
  ``1e10`` and takes the arg-max. Distances are ``((xyz - centre) ** 2).sum(-1)``, so the chosen indices are identical.
- ``ball_query`` (``query_ball_point``) uses the expansion ``-2 a.b + |a|^2 + |b|^2`` (summed in that order), keeps
  indices with ``d <= radius**2`` in ascending order, the first ``nsample`` of them, and pads with the first one.
- ``SetAbstractionMsg``: per radius, grouped features are **followed** by the grouped xyz minus the centre (conv input
  ``in_channel + 3``: ``[features, xyz - centre]``); Conv2d 1x1 + BatchNorm2d + ReLU; max over ``nsample``; branch
  outputs concatenated in radius order. ``points=None`` means xyz only (then ``in_channel`` must be 0).
- ``FeaturePropagation``: 3 nearest neighbours by square distance, weights ``1 / (d + 1e-8)`` normalised; a single
  coarse point is broadcast; ``points1`` (when given) comes **before** the interpolated features; Conv1d + BatchNorm1d
  + ReLU.
- The encoder (``Point_Encoder``) feeds sa1 the xyz themselves as features (``normal_channel=False``: ``l0_points =
  l0_xyz = xyz``, sa1 ``in_channel = 3``, conv input 6); with normals the input is (B, 6, N), ``l0_xyz`` its first 3
  channels and ``l0_points`` all 6. The decoders build fp1's input as ``cat([l0_xyz, l0_points])`` (3 + 3 channels)
  before the 512 interpolated ones: 518 (521 with normals).

Speed (2 CPU threads, one 2048-point sample; ``affviz bench pointnet2``): FPS runs in numpy for CPU tensors (about a
quarter of the per-step overhead of torch ops); ball queries use one distance matrix per layer, a cumulative count and
``searchsorted`` instead of a sort; in eval mode BatchNorm is folded into the convolutions, the first layer of every
MLP is applied per point before grouping (``W [f_j; x_j - c] = W f_j + W_x x_j - W_x c``), the MLP runs only on the
distinct neighbours of each centre (the padding repeats the first one and cannot change the max), in chunks that stay
in cache; feature propagation projects the coarse features before interpolating them. Training mode (BatchNorm with
batch statistics) takes a dense path whose statistics equal the reference's.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "square_distance", "index_points", "farthest_point_sample", "ball_query", "three_nn", "three_nn_interpolate",
    "SetAbstractionMsg", "FeaturePropagation", "PointNet2Encoder", "PointNet2Decoder", "Level", "StartIndex",
]

# Rows of grouped features processed at once in eval mode: keeps intermediates (rows x 128 channels) in L2 and below
# the size at which the C allocator maps and unmaps fresh pages on every call.
_CHUNK_ROWS = 8192
# Use the distinct-neighbour path when the neighbourhoods are less full than this.
_RAGGED_BELOW = 0.95

# A start index for farthest point sampling: an int for every cloud, a LongTensor (B,), or None (draw it).
StartIndex = int | Tensor | None


# --------------------------------------------------------------------------------------------------------------- ops
def square_distance(src: Tensor, dst: Tensor) -> Tensor:
    """Square distances, (B, N, C) x (B, M, C) -> (B, N, M), by the reference's expansion.

    ``-2 src.dst + |src|^2 + |dst|^2``, added in that order, so that ball queries and 3-NN see the very same values
    as the reference (it can be slightly negative for coincident points).
    """
    d = torch.bmm(src, dst.transpose(1, 2))
    d.mul_(-2)
    d.add_((src ** 2).sum(-1).unsqueeze(2))
    d.add_((dst ** 2).sum(-1).unsqueeze(1))
    return d


def index_points(points: Tensor, idx: Tensor) -> Tensor:
    """Gather per batch: points (B, N, C), idx (B, *S) long -> (B, *S, C)."""
    B, N, C = points.shape
    flat = idx.reshape(B, -1)
    if B > 1:
        flat = flat + torch.arange(B, device=idx.device).mul_(N).unsqueeze(1)
    out = points.reshape(B * N, C).index_select(0, flat.reshape(-1))
    return out.view(*idx.shape, C)


def _start_indices(start, B: int, N: int, device, generator) -> Tensor:
    if start is None:
        # As the reference: torch.randint(0, N, (B,)) on the CPU generator (or the one given), then moved.
        gdev = generator.device if generator is not None else torch.device("cpu")
        return torch.randint(0, N, (B,), generator=generator, dtype=torch.long, device=gdev).to(device)
    if isinstance(start, int):
        start = torch.full((B,), start, dtype=torch.long)
    start = torch.as_tensor(start, dtype=torch.long).to(device).reshape(-1)
    if start.numel() == 1 and B > 1:
        start = start.expand(B)
    if start.shape != (B,):
        raise ValueError(f"farthest_point_sample: start has shape {tuple(start.shape)}, expected ({B},) "
                         "(one start index per cloud in the batch)")
    if B and (int(start.min()) < 0 or int(start.max()) >= N):
        raise ValueError(f"farthest_point_sample: start indices must lie in [0, {N}), got {start.tolist()}")
    return start


def _fps_numpy(xyz: Tensor, npoint: int, start: Tensor) -> Tensor:
    a = xyz.detach().numpy()
    B, N, _ = a.shape
    coords = np.ascontiguousarray(np.moveaxis(a, 2, 0))  # (3, B, N)
    out = np.empty((B, npoint), dtype=np.int64)
    best = np.full((B, N), 1e10, dtype=a.dtype)  # the classic code: float32 (so it fails on float64 xyz)
    diff = np.empty_like(coords)
    d = np.empty((B, N), dtype=a.dtype)
    rows = np.arange(B)
    cur = start.numpy().astype(np.int64)
    for i in range(npoint):
        out[:, i] = cur
        np.subtract(coords, coords[:, rows, cur][:, :, None], out=diff)
        np.multiply(diff, diff, out=diff)
        # (dx^2 + dy^2) + dz^2: the order of the reference's sum over the last axis, so identical values.
        np.add(diff[0], diff[1], out=d)
        np.add(d, diff[2], out=d)
        np.minimum(best, d, out=best)
        cur = best.argmax(1)
    return torch.from_numpy(out)


def _fps_torch(xyz: Tensor, npoint: int, start: Tensor) -> Tensor:
    B, N, _ = xyz.shape
    xyz = xyz.detach().contiguous()
    flat = xyz.view(B * N, 3)
    offset = torch.arange(B, device=xyz.device) * N
    out = torch.empty(npoint + 1, B, dtype=torch.long, device=xyz.device)
    out[0] = start
    best = torch.full((B, N), 1e10, dtype=xyz.dtype, device=xyz.device)
    diff = torch.empty_like(xyz)
    d = torch.empty(B, N, dtype=xyz.dtype, device=xyz.device)
    vmax = torch.empty(B, dtype=xyz.dtype, device=xyz.device)
    centre = torch.empty(B, 3, dtype=xyz.dtype, device=xyz.device)
    for i in range(npoint):
        torch.index_select(flat, 0, out[i] if B == 1 else out[i] + offset, out=centre)
        torch.sub(xyz, centre.view(B, 1, 3), out=diff)
        diff.mul_(diff)
        torch.sum(diff, -1, out=d)
        torch.minimum(best, d, out=best)
        torch.max(best, -1, out=(vmax, out[i + 1]))
    return out[:npoint].t().contiguous()


def farthest_point_sample(xyz: Tensor, npoint: int, *, start: StartIndex = None,
                          generator: torch.Generator | None = None) -> Tensor:
    """Farthest point sampling: xyz (B, N, 3) -> (B, npoint) long indices.

    The first centre is ``start`` (a LongTensor (B,), or an int for every cloud) or, when None, drawn as the
    reference does: ``torch.randint(0, N, (B,), generator=generator)``. The loop runs over the centres only; each
    step is vectorised over batch and points (numpy for CPU tensors, torch otherwise).
    """
    if xyz.dim() != 3 or xyz.shape[-1] != 3:
        raise ValueError(f"farthest_point_sample: xyz must be (B, N, 3), got {tuple(xyz.shape)}")
    B, N, _ = xyz.shape
    if N == 0:
        raise ValueError("farthest_point_sample: the cloud has no points")
    start = _start_indices(start, B, N, xyz.device, generator)
    if xyz.device.type == "cpu" and xyz.dtype in (torch.float32, torch.float64):
        return _fps_numpy(xyz, npoint, start.cpu())
    return _fps_torch(xyz, npoint, start)


@dataclass(frozen=True)
class _Neighbours:
    """Ball-query result. ``idx`` (B, S, K) padded as the reference, or ``None`` when only the ragged form was built:
    ``centre`` / ``point`` (M,) list the distinct neighbours centre by centre (flat centre index b * S + s, point
    index within its cloud), ascending; ``count`` (B, S) = min(points in the ball, K)."""
    idx: Tensor | None
    centre: Tensor | None
    point: Tensor | None
    count: Tensor


def _ball_query_sqdist(sqdist: Tensor, radius: float, nsample: int, *, ragged_below: float = 0.0) -> _Neighbours:
    """Ball query from square distances (B, S, N). The ragged form is built instead of the padded one when the balls
    hold fewer than ``ragged_below * nsample`` distinct points on average."""
    B, S, N = sqdist.shape
    inside = sqdist > radius ** 2
    inside.logical_not_()  # not "<=": a NaN distance counts as inside, as in the reference
    cum = inside.cumsum(-1, dtype=torch.int32)  # cum[..., n] = rank of point n among those inside, from 1
    count = cum[..., -1].clamp(max=nsample)
    if bool((count == 0).any()):
        raise ValueError(f"ball_query: a query point has no point within radius {radius} (its index would be "
                         f"{N}, out of range); query points must be near the cloud, e.g. sampled from it")
    if int(count.sum()) < ragged_below * B * S * nsample:
        keep = inside.logical_and_(cum <= nsample)
        centre, point = keep.view(B * S, N).nonzero(as_tuple=True)
        return _Neighbours(None, centre, point, count)
    want = torch.arange(1, nsample + 1, dtype=torch.int32, device=sqdist.device).expand(B, S, nsample).contiguous()
    idx = torch.searchsorted(cum, want)  # position of the k-th point inside the ball, N when there is none
    idx = torch.where(idx >= N, idx[..., :1], idx)
    return _Neighbours(idx, None, None, count)


def ball_query(radius: float, nsample: int, xyz: Tensor, new_xyz: Tensor) -> Tensor:
    """Classic ``query_ball_point``: xyz (B, N, 3), new_xyz (B, S, 3) -> (B, S, nsample) long.

    Indices of the points within ``radius`` (by square distance) in ascending order, the first ``nsample``, padded
    with the first of them.
    """
    idx = _ball_query_sqdist(square_distance(new_xyz, xyz), radius, nsample).idx
    assert idx is not None  # without ragged_below the padded form is built
    return idx


def three_nn(xyz1: Tensor, xyz2: Tensor) -> tuple[Tensor, Tensor]:
    """For each of xyz1 (B, N, 3) its 3 nearest of xyz2 (B, S, 3): indices (B, N, 3), weights (B, N, 3).

    Weights are ``1 / (d^2 + 1e-8)`` normalised to sum 1, as the reference ``PointNetFeaturePropagation``.
    """
    if xyz2.shape[1] < 3:
        raise ValueError(f"three_nn: need at least 3 coarse points, got {xyz2.shape[1]}")
    d, idx = square_distance(xyz1, xyz2).topk(3, dim=-1, largest=False, sorted=True)
    w = 1.0 / (d + 1e-8)
    w = w / w.sum(-1, keepdim=True)
    return idx, w


def _interpolate(points2: Tensor, idx: Tensor, w: Tensor) -> Tensor:
    """sum_k w[b, n, k] * points2[b, idx[b, n, k]]: (B, S, C), (B, N, 3), (B, N, 3) -> (B, N, C)."""
    B, N, _ = idx.shape
    C = points2.shape[-1]
    g = index_points(points2, idx).view(B * N, 3, C)
    return torch.bmm(w.reshape(B * N, 1, 3).to(g.dtype), g).view(B, N, C)


def three_nn_interpolate(xyz1: Tensor, xyz2: Tensor, points2: Tensor) -> Tensor:
    """Inverse-distance 3-NN interpolation of points2 (B, S, C) at xyz1 (B, N, 3) from xyz2 (B, S, 3) -> (B, N, C).

    A single coarse point (S == 1) is broadcast, as in the reference.
    """
    B, N, _ = xyz1.shape
    if xyz2.shape[1] == 1:
        return points2.expand(B, N, points2.shape[-1])
    idx, w = three_nn(xyz1, xyz2)
    return _interpolate(points2, idx, w)


# ----------------------------------------------------------------------------------------------------------- modules
def _linear(conv: nn.Module) -> tuple[Tensor, Tensor | None]:
    """Weight (out, in) and bias of a 1x1 convolution, the linear layer it is on channel-last rows."""
    assert isinstance(conv, (nn.Conv1d, nn.Conv2d))  # the layers of a ModuleList are typed as any Module
    return conv.weight.reshape(conv.weight.shape[0], -1), conv.bias


def _fold_inputs(conv: nn.Module, bn: nn.Module) -> tuple:
    """What a fold depends on: the tensors themselves (held, so never freed and reused) with their in-place version
    counters (``load_state_dict`` and optimisers bump them), and eps."""
    tensors = (conv.weight, conv.bias, bn.weight, bn.bias, bn.running_mean, bn.running_var)
    return tuple((t, t._version) if t is not None else (None, 0) for t in tensors) + (bn.eps,)


def _same_inputs(a: tuple, b: tuple) -> bool:
    return all(x[0] is y[0] and x[1] == y[1] for x, y in zip(a[:-1], b[:-1])) and a[-1] == b[-1]


def _folded(conv: nn.Module, bn: nn.Module) -> tuple[Tensor, Tensor]:
    """Weight (out, in) and bias of conv 1x1 followed by BatchNorm in eval mode.

    Without gradients the result is kept on the BatchNorm module until a weight or statistic changes (27 folds
    per forward of the reference encoder and decoder: a few ms of every pass otherwise)."""
    assert isinstance(bn, (nn.BatchNorm1d, nn.BatchNorm2d))
    assert bn.running_mean is not None and bn.running_var is not None  # checked by _can_fold
    if torch.is_grad_enabled():   # a fold that is part of a graph is never kept
        return _fold(conv, bn)
    inputs = _fold_inputs(conv, bn)
    kept = bn.__dict__.get("_affviz_fold")
    if kept is not None and _same_inputs(kept[0], inputs):
        return kept[1]
    with torch.inference_mode(False), torch.no_grad():   # plain tensors, usable outside inference mode too
        out = _fold(conv, bn)
    bn.__dict__["_affviz_fold"] = (inputs, out)
    return out


def _fold(conv: nn.Module, bn: nn.Module) -> tuple[Tensor, Tensor]:
    assert isinstance(bn, (nn.BatchNorm1d, nn.BatchNorm2d))
    assert bn.running_mean is not None and bn.running_var is not None
    w, bias = _linear(conv)
    b = bias if bias is not None else torch.zeros_like(bn.running_mean)
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps) if bn.affine else torch.rsqrt(bn.running_var + bn.eps)
    shift = (b - bn.running_mean) * scale
    if bn.affine:
        shift = shift + bn.bias
    return w * scale.unsqueeze(1), shift


def _can_fold(bns) -> bool:
    return all(not bn.training and bn.running_mean is not None for bn in bns)


def _bn_rows(bn: nn.Module, x: Tensor) -> Tensor:
    """Apply a BatchNorm{1,2}d to channel-last rows x (M, C): statistics over the M rows, as over (B, H, W)."""
    return bn(x.view(x.shape[0], x.shape[1], 1, 1) if isinstance(bn, nn.BatchNorm2d) else x).view_as(x)


class SetAbstractionMsg(nn.Module):
    """Multi-scale grouping set abstraction (reference ``PointNetSetAbstractionMsg``; same state-dict names).

    ``conv_blocks.{i}.{j}`` Conv2d 1x1 and ``bn_blocks.{i}.{j}`` BatchNorm2d for radius ``i``, layer ``j``; the first
    layer of every branch takes ``in_channel + 3`` channels ordered ``[features, xyz - centre]``.
    """

    def __init__(self, npoint: int, radii: Sequence[float], nsamples: Sequence[int], in_channel: int,
                 mlps: Sequence[Sequence[int]]):
        super().__init__()
        if not (len(radii) == len(nsamples) == len(mlps)):
            raise ValueError(f"SetAbstractionMsg: {len(radii)} radii, {len(nsamples)} nsamples and {len(mlps)} "
                             "mlps; give one of each per scale")
        self.npoint = int(npoint)
        self.radii = [float(r) for r in radii]
        self.nsamples = [int(k) for k in nsamples]
        self.in_channel = int(in_channel)
        self.conv_blocks = nn.ModuleList()
        self.bn_blocks = nn.ModuleList()
        for mlp in mlps:
            convs, bns, c = nn.ModuleList(), nn.ModuleList(), self.in_channel + 3
            for out in mlp:
                convs.append(nn.Conv2d(c, out, 1))
                bns.append(nn.BatchNorm2d(out))
                c = out
            self.conv_blocks.append(convs)
            self.bn_blocks.append(bns)
        self._out_channels = sum(mlp[-1] for mlp in mlps)

    @property
    def out_channels(self) -> int:
        return self._out_channels

    def forward(self, xyz: Tensor, points: Tensor | None, *, start: StartIndex = None,
                generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """xyz (B, 3, N), points (B, D, N) | None -> new_xyz (B, 3, npoint), new_points (B, out_channels, npoint).

        Channel-first like the reference. ``start``/``generator`` go to :func:`farthest_point_sample`.
        """
        xyz_l = xyz.transpose(1, 2).contiguous()
        B, N, _ = xyz_l.shape
        D = 0 if points is None else points.shape[1]
        if D != self.in_channel:
            raise ValueError(f"SetAbstractionMsg: points have {D} channels, the layer expects {self.in_channel}")
        feats = xyz_l if points is None else torch.cat([points.transpose(1, 2), xyz_l], -1)  # (B, N, D + 3)
        fps = farthest_point_sample(xyz_l, self.npoint, start=start, generator=generator)
        new_xyz = index_points(xyz_l, fps)  # (B, S, 3)
        sqdist = square_distance(new_xyz, xyz_l)  # one matrix for every radius
        outs = []
        for i, (radius, k) in enumerate(zip(self.radii, self.nsamples)):
            convs, bns = self.conv_blocks[i], self.bn_blocks[i]
            if _can_fold(bns):
                nb = _ball_query_sqdist(sqdist, radius, k, ragged_below=_RAGGED_BELOW)
                outs.append(self._branch_eval(feats, new_xyz, nb, k, convs, bns))
            else:
                nb = _ball_query_sqdist(sqdist, radius, k)
                outs.append(self._branch_train(feats, new_xyz, nb.idx, convs, bns))
        return new_xyz.transpose(1, 2), torch.cat(outs, -1).transpose(1, 2)

    @staticmethod
    def _first_layer(feats, new_xyz, w, b):
        """Per-point part W [f; x] + b and per-centre part W_x c of the first layer."""
        proj = F.linear(feats, w, b)  # (B, N, C1)
        centre = F.linear(new_xyz, w[:, -3:])  # (B, S, C1)
        return proj, centre

    def _branch_train(self, feats, new_xyz, idx, convs, bns):
        B, S, K = idx.shape
        w0, b0 = _linear(convs[0])
        proj, centre = self._first_layer(feats, new_xyz, w0, b0)
        h = (index_points(proj, idx) - centre.unsqueeze(2)).reshape(B * S * K, -1)
        h = F.relu(_bn_rows(bns[0], h))
        for conv, bn in zip(list(convs)[1:], list(bns)[1:]):
            h = F.relu(_bn_rows(bn, F.linear(h, *_linear(conv))))
        return h.view(B, S, K, -1).amax(2)

    def _branch_eval(self, feats, new_xyz, nb: _Neighbours, K: int, convs, bns):
        B, S = nb.count.shape
        N = feats.shape[1]
        layers = [_folded(c, b) for c, b in zip(convs, bns)]
        w0, b0 = layers[0]
        proj, centre = self._first_layer(feats, new_xyz, w0, b0)
        proj = proj.reshape(B * N, -1)
        centre = centre.reshape(B * S, -1)
        rest = [(w.t(), b) for w, b in layers[1:]]
        c_out = layers[-1][0].shape[0]
        rows = B * S

        def mlp(h: Tensor) -> Tensor:
            h.relu_()
            for wt, b in rest:
                h = torch.addmm(b, h, wt).relu_()
            return h

        outs = []
        if nb.idx is None:
            assert nb.point is not None and nb.centre is not None  # the ragged form
            # Only the distinct neighbours: the reference pads with copies of the first, which cannot change the max.
            # After the last ReLU every value is >= 0, so a zero-initialised max is exact.
            count = nb.count.reshape(rows)
            offsets = [0] + count.cumsum(0).tolist()
            step = max(1, (_CHUNK_ROWS * rows) // max(offsets[-1], 1))
            point = nb.point if B == 1 else nb.point + torch.div(nb.centre, S, rounding_mode="floor").mul_(N)
            for s0 in range(0, rows, step):
                s1 = min(rows, s0 + step)
                r0, r1 = offsets[s0], offsets[s1]
                local = nb.centre[r0:r1] - s0
                h = proj.index_select(0, point[r0:r1])
                h = mlp(h.sub_(centre[s0:s1].index_select(0, local)))
                out = h.new_zeros(s1 - s0, c_out)
                outs.append(out.scatter_reduce(0, local.unsqueeze(1).expand(r1 - r0, c_out), h, "amax"))
        else:
            flat_idx = nb.idx.reshape(rows, K)
            if B > 1:
                flat_idx = flat_idx + torch.arange(B, device=flat_idx.device).repeat_interleave(S).mul_(N).unsqueeze(1)
            step = max(1, _CHUNK_ROWS // K)
            for s0 in range(0, rows, step):
                s1 = min(rows, s0 + step)
                h = proj.index_select(0, flat_idx[s0:s1].reshape(-1)).view(s1 - s0, K, -1)
                h = mlp(h.sub_(centre[s0:s1].unsqueeze(1)).view((s1 - s0) * K, -1))
                outs.append(h.view(s1 - s0, K, c_out).amax(1))
        return torch.cat(outs).view(B, S, c_out)


class FeaturePropagation(nn.Module):
    """Feature propagation (reference ``PointNetFeaturePropagation``; ``mlp_convs.{k}`` Conv1d, ``mlp_bns.{k}``
    BatchNorm1d). Input channels ``[points1, interpolated points2]``."""

    def __init__(self, in_channel: int, mlp: Sequence[int]):
        super().__init__()
        self.in_channel = int(in_channel)
        self.mlp_convs = nn.ModuleList()
        self.mlp_bns = nn.ModuleList()
        c = self.in_channel
        for out in mlp:
            self.mlp_convs.append(nn.Conv1d(c, out, 1))
            self.mlp_bns.append(nn.BatchNorm1d(out))
            c = out

    def forward(self, xyz1: Tensor, xyz2: Tensor, points1: Tensor | None, points2: Tensor,
                owner: Tensor | None = None) -> Tensor:
        """xyz1 (B, 3, N), xyz2 (B, 3, S), points1 (B, D1, N) | None, points2 (T, D2, S) -> (T, mlp[-1], N).

        ``owner`` (T,): the object (0 … B-1) each row of ``points2`` belongs to — T queries on B objects (the
        default models' fusion) share the 3-NN search and the ``points1`` half of the first layer, with the values
        of the call on the replicated inputs; None (the reference's call): T == B, row t on object t."""
        xyz1_l, xyz2_l = xyz1.transpose(1, 2).contiguous(), xyz2.transpose(1, 2).contiguous()
        p2 = points2.transpose(1, 2)
        _, N, _ = xyz1_l.shape
        T, S = p2.shape[0], xyz2_l.shape[1]
        D1 = 0 if points1 is None else points1.shape[1]
        if D1 + p2.shape[-1] != self.in_channel:
            raise ValueError(f"FeaturePropagation: {D1} + {p2.shape[-1]} input channels, the layer expects "
                             f"{self.in_channel}")

        def per_query(t: Tensor) -> Tensor:   # an object's tensor for each of its queries
            return t if owner is None else t.index_select(0, owner)

        fold = _can_fold(self.mlp_bns)
        convs = list(self.mlp_convs)
        layers: list[tuple[Tensor, Tensor | None]]
        if fold:
            layers = [_folded(c, b) for c, b in zip(convs, self.mlp_bns)]
        else:
            layers = [_linear(c) for c in convs]
        w0, b0 = layers[0]
        # First layer W [p1; interp(p2)] = W1 p1 + interp(W2 p2): project the S coarse points, then interpolate.
        q = F.linear(p2, w0[:, D1:])  # (T, S, C1)
        if S == 1:
            h = q.expand(T, N, q.shape[-1])
        else:
            idx, w = three_nn(xyz1_l, xyz2_l)  # once per object
            h = _interpolate(q, per_query(idx), per_query(w))
        if points1 is not None:
            h = per_query(F.linear(points1.transpose(1, 2), w0[:, :D1], b0)).add_(h)
        elif b0 is not None:
            h = h + b0
        h = h.reshape(T * N, -1)
        if fold:
            h.relu_()
            for w, b in layers[1:]:
                assert b is not None  # a folded layer always has a bias
                h = torch.addmm(b, h, w.t()).relu_()
        else:
            h = F.relu(_bn_rows(self.mlp_bns[0], h))
            for (w, b), bn in zip(layers[1:], list(self.mlp_bns)[1:]):
                h = F.relu(_bn_rows(bn, F.linear(h, w, b)))
        return h.view(T, N, -1).transpose(1, 2)


class Level(NamedTuple):
    """One level of the encoder: xyz (B, 3, N_l) and features (B, C_l, N_l), channel-first as in the reference."""
    xyz: Tensor
    points: Tensor


def _per_layer_starts(start_index, n: int) -> list:
    if start_index is None or isinstance(start_index, (int, Tensor)):
        return [start_index] * n
    starts = list(start_index)
    if len(starts) != n:
        raise ValueError(f"start_index: give one start (int, LongTensor (B,) or None) for all layers or {n} of "
                         f"them, got {len(starts)}")
    return starts


class PointNet2Encoder(nn.Module):
    """The three MSG layers of IAG-Net / PointRefer / GREAT ``Point_Encoder`` (state-dict ``sa1``/``sa2``/``sa3``).

    sa1: 512 centres, radii (0.1, 0.2, 0.4), nsample (32, 64, 128) -> 320 channels; sa2: 128, (0.4, 0.8), (64, 128)
    -> 512; sa3: ``n_p`` (64), (0.2, 0.4), (16, 32) -> 512. sa1's features are the input channels themselves (xyz,
    or xyz + normals with ``normal_channel``).
    """

    def __init__(self, *, n_p: int = 64, normal_channel: bool = False):
        super().__init__()
        self.normal_channel = normal_channel
        extra = 3 if normal_channel else 0
        self.sa1 = SetAbstractionMsg(512, (0.1, 0.2, 0.4), (32, 64, 128), 3 + extra,
                                     [[32, 32, 64], [64, 64, 128], [64, 96, 128]])
        self.sa2 = SetAbstractionMsg(128, (0.4, 0.8), (64, 128), 128 + 128 + 64, [[128, 128, 256], [128, 196, 256]])
        self.sa3 = SetAbstractionMsg(n_p, (0.2, 0.4), (16, 32), 256 + 256, [[128, 128, 256], [128, 196, 256]])

    def forward(self, xyz: Tensor, *, start_index: StartIndex | Sequence[StartIndex] = None,
                generator: torch.Generator | None = None) -> list[Level]:
        """xyz (B, 3, N) (or (B, 6, N) with normals) -> [l0, l1, l2, l3] :class:`Level` s.

        ``start_index``: None (each layer draws ``torch.randint(0, N_l, (B,), generator=generator)``, in the
        reference's order sa1, sa2, sa3), an int or LongTensor (B,) used by all three layers, or a sequence of three.
        """
        channels = 6 if self.normal_channel else 3
        if xyz.dim() != 3 or xyz.shape[1] != channels:
            raise ValueError(f"PointNet2Encoder: input must be (B, {channels}, N), got {tuple(xyz.shape)}"
                             + (" (points as (B, N, 3)? transpose them)" if xyz.dim() == 3 and
                                xyz.shape[-1] == channels else ""))
        s1, s2, s3 = _per_layer_starts(start_index, 3)
        l0 = Level(xyz[:, :3] if self.normal_channel else xyz, xyz)
        l1 = Level(*self.sa1(l0.xyz, l0.points, start=s1, generator=generator))
        l2 = Level(*self.sa2(l1.xyz, l1.points, start=s2, generator=generator))
        l3 = Level(*self.sa3(l2.xyz, l2.points, start=s3, generator=generator))
        return [l0, l1, l2, l3]


class PointNet2Decoder(nn.Module):
    """fp3 (512 + emb_dim -> [768, 512]), fp2 (832 -> [768, 512]), fp1 (518 -> [512, 512]) wired as the reference
    decoders: ``fp1(l0.xyz, l1.xyz, cat([l0.xyz, l0.points]), ...)``. Models that transform features between the
    layers (PointRefer's ``gpb``) call ``fp3``/``fp2``/``fp1`` themselves."""

    def __init__(self, *, emb_dim: int = 512, normal_channel: bool = False):
        super().__init__()
        self.fp3 = FeaturePropagation(512 + emb_dim, [768, 512])
        self.fp2 = FeaturePropagation(832, [768, 512])
        self.fp1 = FeaturePropagation(518 + (3 if normal_channel else 0), [512, 512])

    def forward(self, levels: Sequence[Level], top: Tensor | None = None) -> Tensor:
        """levels from :class:`PointNet2Encoder`; ``top`` (B, emb_dim, N_3) replaces l3's features -> (B, 512, N)."""
        l0, l1, l2, l3 = levels
        up = self.fp3(l2.xyz, l3.xyz, l2.points, l3.points if top is None else top)
        up = self.fp2(l1.xyz, l2.xyz, l1.points, up)
        return self.fp1(l0.xyz, l1.xyz, torch.cat([l0.xyz, l0.points], 1), up)
