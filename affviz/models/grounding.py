"""The network shared by the default models: a slim PointNet++ and PointRefer-style token/point fusion.

``TokenGrounder`` maps a set of query tokens (question tokens for ``default-text``, ROI tokens of an interaction
image for ``default-image``) and an object's points to per-point logits, following LASO's PointRefer, docs/models.md §6:

- PointNet++ encoder: the reference's three MSG set-abstraction layers (512 / 128 / 64 centres, the same radii) with
  channel widths and neighbour counts scaled by ``width`` / ``nsample`` (the reference is 1.0 / 1.0), built from the
  vectorised layers of :mod:`affviz.models.pointnet2`;
- one shared "group - mix - ungroup" block (``gpb``) applied on the sa3 features, after fp3 and after fp2: token
  queries cross-attend to the points, an MLP-Mixer mixes along the token axis (so the token count is fixed) and
  channels, and the points cross-attend back to the tokens (+ FFN);
- a post-norm transformer decoder layer (tokens + learned positions ``pos1d`` attend to the fused features of the
  512 sa1 centres — the reference attends to every point; this is 4x cheaper) and
  the output: each decoded token's dot product with each point feature (/ sqrt(d)), averaged over real tokens.

Unlike the reference, padded tokens are masked in the block's attention and zeroed before the mixer (the defaults
are trained that way; a reference port must not do this). ``encode`` runs the point encoder once per object and
``decode`` runs the fusion for any number of queries on those objects (``owner`` maps each query to its object), so
training shares one encoder pass between all the affordances of an object.

Points are normalised inside (:func:`normalise`: centroid at the origin, farthest point at radius 1).
"""
from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from affviz.models.pointnet2 import FeaturePropagation, Level, SetAbstractionMsg, StartIndex

__all__ = ["normalise", "SlimPointNet2", "GroupMixBlock", "TokenGrounder", "DEFAULT_CONFIG", "item_levels"]

DEFAULT_CONFIG = {"d": 64, "heads": 4, "width": 0.5, "nsample": 0.25, "n_tokens": 32, "dropout": 0.0}


def normalise(points: Tensor) -> Tensor:
    """(B, N, 3) -> (B, N, 3) centred on the centroid and scaled so that the farthest point is at radius 1."""
    centred = points - points.mean(1, keepdim=True)
    radius = centred.norm(dim=-1).amax(1).clamp_min(1e-9)
    return centred / radius[:, None, None]


def _c(x: int, width: float) -> int:
    return max(8, int(round(x * width)))


def _k(x: int, scale: float) -> int:
    return max(4, int(round(x * scale)))


class SlimPointNet2(nn.Module):
    """PointNet++ encoder (sa1/sa2/sa3) with widths x ``width`` and neighbour counts x ``nsample``, and the three
    feature-propagation layers (fp3/fp2/fp1, outputs ``d`` channels) that the fusion calls between its blocks."""

    def __init__(self, *, d: int, width: float, nsample: float):
        super().__init__()
        c, k = (lambda x: _c(x, width)), (lambda x: _k(x, nsample))
        self.sa1 = SetAbstractionMsg(512, (0.1, 0.2, 0.4), (k(32), k(64), k(128)), 3,
                                     [[c(32), c(32), c(64)], [c(64), c(64), c(128)], [c(64), c(96), c(128)]])
        c1 = self.sa1.out_channels
        self.sa2 = SetAbstractionMsg(128, (0.4, 0.8), (k(64), k(128)), c1,
                                     [[c(128), c(128), c(256)], [c(128), c(196), c(256)]])
        c2 = self.sa2.out_channels
        self.sa3 = SetAbstractionMsg(64, (0.2, 0.4), (k(16), k(32)), c2,
                                     [[c(128), c(128), c(256)], [c(128), c(196), c(256)]])
        self.top = nn.Sequential(nn.Linear(self.sa3.out_channels, d), nn.LayerNorm(d))
        self.fp3 = FeaturePropagation(c2 + d, [2 * d, d])
        self.fp2 = FeaturePropagation(c1 + d, [2 * d, d])
        self.fp1 = FeaturePropagation(6 + d, [d, d])

    def forward(self, xyz: Tensor, *, start: StartIndex | Sequence[StartIndex] = 0,
                generator: torch.Generator | None = None) -> list[Level]:
        """xyz (B, 3, N) normalised -> [l0, l1, l2, l3]; l3's features projected to (B, d, 64)."""
        s1, s2, s3 = start if isinstance(start, (list, tuple)) else (start,) * 3
        l0 = Level(xyz, xyz)
        l1 = Level(*self.sa1(xyz, xyz, start=s1, generator=generator))
        l2 = Level(*self.sa2(l1.xyz, l1.points, start=s2, generator=generator))
        l3 = Level(*self.sa3(l2.xyz, l2.points, start=s3, generator=generator))
        l3 = Level(l3.xyz, self.top(l3.points.transpose(1, 2)).transpose(1, 2))
        return [l0, l1, l2, l3]


class _Attention(nn.Module):
    """Multi-head cross-attention, pre-norm on both sides (queries (B, Lq, d), keys (B, Lk, d))."""

    def __init__(self, d: int, heads: int, dropout: float):
        super().__init__()
        self.norm_q, self.norm_k = nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)

    def forward(self, q: Tensor, k: Tensor, key_padding: Tensor | None = None) -> Tensor:
        kn = self.norm_k(k)
        return self.attn(self.norm_q(q), kn, kn, key_padding_mask=key_padding, need_weights=False)[0]


class GroupMixBlock(nn.Module):
    """PointRefer's ``gpb``: group (tokens <- points), MLP-Mixer over tokens and channels, ungroup (points <- tokens)
    with an FFN. Returns the new point features; the tokens themselves are not carried over between blocks."""

    def __init__(self, d: int, heads: int, n_tokens: int, dropout: float):
        super().__init__()
        self.group = _Attention(d, heads, dropout)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.token_mix = nn.Sequential(nn.Linear(n_tokens, 4 * n_tokens, bias=False), nn.GELU(),
                                       nn.Linear(4 * n_tokens, n_tokens, bias=False))
        self.channel_mix = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))
        self.ungroup = _Attention(d, heads, dropout)
        self.norm3 = nn.LayerNorm(d)
        self.ffn = nn.Sequential(nn.Linear(d, 2 * d), nn.GELU(), nn.Linear(2 * d, d))

    def forward(self, tokens: Tensor, mask: Tensor, points: Tensor) -> Tensor:
        """tokens (B, L, d), mask (B, L) True = real, points (B, M, d) -> points (B, M, d)."""
        keep = mask.unsqueeze(-1).to(tokens.dtype)
        g = (tokens + self.group(tokens, points)) * keep
        g = g + self.token_mix(self.norm1(g).transpose(1, 2)).transpose(1, 2) * keep
        g = g + self.channel_mix(self.norm2(g))
        p = points + self.ungroup(points, g, ~mask)
        return p + self.ffn(self.norm3(p))


class TokenGrounder(nn.Module):
    """Query tokens (B, L, d) + points -> per-point logits (B, N). See the module docstring."""

    def __init__(self, *, d: int = 128, heads: int = 4, width: float = 0.5, nsample: float = 0.5,
                 n_tokens: int = 32, dropout: float = 0.1):
        super().__init__()
        self.d, self.n_tokens = d, n_tokens
        self.points = SlimPointNet2(d=d, width=width, nsample=nsample)
        self.gpb = GroupMixBlock(d, heads, n_tokens, dropout)
        self.pos1d = nn.Parameter(torch.randn(1, n_tokens, d) * 0.02)
        self.decoder = nn.TransformerDecoderLayer(d, heads, dim_feedforward=4 * d, dropout=dropout,
                                                  batch_first=True, norm_first=False)
        self.decoder_norm = nn.LayerNorm(d)
        self.bias = nn.Parameter(torch.tensor(-1.0))

    def encode(self, xyz: Tensor, *, start: StartIndex | Sequence[StartIndex] = 0,
               generator: torch.Generator | None = None) -> list[Level]:
        """Normalised points (B, N, 3) -> encoder levels (channel-first, as :mod:`affviz.models.pointnet2`)."""
        return self.points(xyz.transpose(1, 2).contiguous(), start=start, generator=generator)

    def decode(self, levels: list[Level], tokens: Tensor, mask: Tensor, owner: Tensor | None = None,
               *, return_tokens: bool = False):
        """Levels of B objects, tokens (T, L, d), mask (T, L), owner (T,) object of each query (None: T == B)
        -> logits (T, N) (and the decoded tokens (T, L, d) with ``return_tokens``)."""
        l0, l1, l2, l3 = levels
        pts = self.points

        def block(feats: Tensor) -> Tensor:  # (T, C, M) -> (T, C, M)
            return self.gpb(tokens, mask, feats.transpose(1, 2)).transpose(1, 2)

        top = l3.points if owner is None else l3.points.index_select(0, owner)
        up = pts.fp3(l2.xyz, l3.xyz, l2.points, block(top), owner)   # T queries on B objects
        up = pts.fp2(l1.xyz, l2.xyz, l1.points, block(up), owner)
        mid = block(up)  # (T, d, 512)
        feats = pts.fp1(l0.xyz, l1.xyz, torch.cat([l0.xyz, l0.points], 1), mid, owner)  # (T, d, N)
        # The decoder's memory is the 512-centre level (4x cheaper than every point, as rich after the block).
        dec = self.decoder(tokens + self.pos1d, mid.transpose(1, 2), tgt_key_padding_mask=~mask)
        dec = self.decoder_norm(dec)
        logits = torch.bmm(dec, feats) / math.sqrt(self.d)  # (T, L, N)
        w = mask.to(logits.dtype)
        logits = (logits * w.unsqueeze(-1)).sum(1) / w.sum(1, keepdim=True).clamp_min(1.0) + self.bias
        return (logits, dec) if return_tokens else logits


def item_levels(levels: Sequence[Level], row: int) -> list[Level]:
    """The levels of one cloud of a stacked batch, as (1, C, N_l) views: what a batch-of-one encoder pass gives."""
    return [Level(lv.xyz[row:row + 1], lv.points[row:row + 1]) for lv in levels]


def encoded_in_groups(encoder, points: Sequence[np.ndarray], seeds: Sequence[int], lock) -> Iterator[
        tuple[int, list[Level], np.ndarray | None, int]]:
    """The default models' batch path: yield ``(i, levels, idx, n)`` for every item, the clouds of equal point count
    through ``encoder`` stacked (each sampling starting at its own ``seed % N``, as ``predict`` does); ``levels`` are
    item i's (:func:`item_levels`), ``idx`` and ``n`` what :func:`spread_scores` needs. ``lock`` is held while the
    caller works on an item (the modules are not re-entrant)."""
    from affviz.models.base import same_size_groups

    prepared = [prepare_points(p, seed=s) for p, s in zip(points, seeds)]
    for group in same_size_groups([prepared[i][0].shape[1] for i in range(len(prepared))]):
        xyz = torch.cat([prepared[i][0] for i in group])
        start = torch.tensor([int(seeds[i]) % xyz.shape[1] for i in group], dtype=torch.long)
        with lock:
            levels = encoder(xyz, start=start)   # the cost: PointNet++ with its FPS loops
            for row, i in enumerate(group):
                yield i, item_levels(levels, row), prepared[i][1], prepared[i][2]


# --------------------------------------------------------------------------------------------- point handling
MIN_POINTS = 512          # sa1 samples 512 centres
MAX_POINTS = 4096         # above this, predict on a subsample and carry the scores to every point


def checked_xyz(points) -> np.ndarray:
    """The (N, 3) coordinates of ``points`` (extra columns dropped); an AffvizError for other shapes or NaN/inf."""
    from affviz.core.errors import AffvizError

    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] < 3 or p.shape[0] == 0:
        raise AffvizError(f"points must be (N, 3), got shape {p.shape}")
    p = p[:, :3]
    if not np.isfinite(p).all():
        raise AffvizError(f"{int((~np.isfinite(p).all(1)).sum())} points have NaN or infinite coordinates")
    return p


SUBSET = 2048   # how many points a cloud above the maximum is cut to (the reference networks run on exactly this)


def resample_index(n: int, *, minimum: int, maximum: int, seed: int = 0) -> np.ndarray | None:
    """Which of ``n`` points a network runs on: None (all, in stored order) when ``minimum <= n <= maximum``; fewer
    are tiled to ``minimum`` (``0, 1, …, n-1, 0, 1, …``); more become a seeded subset of :data:`SUBSET` in stored
    order. :func:`spread_scores` carries the scores back to every point. The default models
    (:func:`prepare_points`) and the reference ports (``reference.reference_points``) resample by it."""
    if n < minimum:
        return np.resize(np.arange(n), minimum)
    if n > maximum:
        return np.sort(np.random.default_rng(seed).choice(n, SUBSET, replace=False))
    return None


def prepare_points(points: np.ndarray, *, seed: int = 0) -> tuple[Tensor, np.ndarray | None, int]:
    """Points as stored (N, 3) -> (normalised (1, M, 3) tensor, index of the points used or None, N).

    Fewer than 512 points are tiled; more than ``MAX_POINTS`` are subsampled (seeded), the others get the score of
    their nearest used point (:func:`spread_scores`)."""
    p = checked_xyz(points).astype(np.float32, copy=False)
    n = p.shape[0]
    idx = resample_index(n, minimum=MIN_POINTS, maximum=MAX_POINTS, seed=seed)
    used = p if idx is None else p[idx]
    return normalise(torch.from_numpy(np.array(used, dtype=np.float32))[None]), idx, n


def spread_scores(scores: np.ndarray, points: np.ndarray, idx: np.ndarray | None, n: int) -> np.ndarray:
    """Scores of the used points -> scores of all ``n`` points (identity, first n of a tiling, or nearest used)."""
    if idx is None:
        return scores
    if len(idx) >= n and np.array_equal(idx[:n], np.arange(n)):
        return scores[:n]
    p = torch.from_numpy(np.asarray(points, dtype=np.float32)[:, :3])
    used = p[torch.from_numpy(idx)]
    nearest = torch.cat([torch.cdist(chunk, used).argmin(1) for chunk in p.split(8192)])
    return scores[nearest.numpy()]
