"""QueryMe (the network only): 3D affordance grounding from an object's points, a lifted 3D HOI cloud and text.

Re-implemented from Sec. 3 of the paper (no code or weights are public). ``QueryMe(config)(xyz, hoi=, text=)``
returns per-point logits; the GroundingModel wrapper, the registry entry and training live elsewhere and call the
API here (:class:`QueryMeConfig`, :class:`QueryMe`, :func:`loss`, :func:`save`, :func:`load`, :func:`set_trainable`).

Pipeline (paper section -> module):

- 3.2 ``AdaptiveSpatialAttention`` (ASA) on the lifted HOI cloud ``H`` (B, N', 6): a random global sample of
  ``N_s = round(p * n_real)`` real points, ``Phi`` (MLP 3 -> d) on their coordinates, a 1D convolution along the
  sampled sequence, an importance predictor -> ``s_j``, Eq. 1-2 inverse-squared-distance interpolation to every
  lifted point, Eq. 3 top-k, ``M_p`` uniform samples of the top-k = the anchors.
- 3.3 ``TextFusion`` (T_i, T_g -> T'), ``HOIEncoder`` (2-layer PointNet++ on the anchors -> H'_o, Eq. 5 -> H'_i,
  Eq. 6 H' = [H'_o; H'_i]), ``ObjectEncoder`` (PointNet++ + feature propagation -> P', deepest level fused with T'_g).
- 3.4 ``QueryLayer`` x n (Algorithm 1): zero-initialised learned queries at FPS positions of the object, phi_pos,
  per layer cross-attention to T' -> H' -> P' (each: residual + LayerNorm, FFN), re-added phi_pos, self-attention.
- 3.5 ``AffordanceDecoder``: Eq. 7 and :func:`loss` (Eq. 8, focal + Dice = :func:`training.focal_dice_loss`).

Choices the paper leaves open (each with its reason):

- Inputs are already normalised object points (the wrapper calls :func:`grounding.normalise`). The lifted HOI
  cloud comes in camera/world units from the reconstruction, so it is normalised *inside* (centroid of its real
  points at the origin, farthest real point at radius 1): the HOI PointNet++ radii and ASA's grid need a known scale.
- ASA global sampling is uniform random without replacement over the real points (the paper: "a global sampling
  strategy"; FPS would cost ~N_s sequential steps and defeat the "lightweight" aim). ``N_s`` follows each cloud's
  own real-point count, and the random keys are drawn per cloud over its real points only, so padding a cloud
  changes neither which points are drawn nor any output.
- The sampled sequence is sorted by a Morton (Z-order) code of the coordinates (10 bits per axis over the cloud's
  bounding box): a random order would make the 1D convolution's neighbours arbitrary, while a space-filling curve
  keeps most sequence neighbours spatial neighbours, which is what "spatial continuity along the sequence" needs.
  One conv layer ("a 1D convolutional layer": kernel 3, ReLU, residual) after ``Phi`` (Linear-ReLU-Linear 3 -> d,
  with ASA's own d = ``asa_dim``, 128 by default: ASA only outputs a score, and at d = 256 its conv alone cost more
  than the HOI PointNet++);
  sequences of different clouds are padded at the end with zeros, the same as the conv's own zero padding, so a
  cloud's scores do not depend on the others. The conv runs as one matmul over shifted copies (same weights as
  ``nn.Conv1d``; the CPU conv kernel is ~6x slower at this size). Importance predictor: MLP d -> d/2 -> 1.
- ``s_j`` are unbounded logits. Eq. 1's epsilon is 1e-6 (in normalised units) and Eq. 2 sums over *all* N_s
  samples (dense (N', N_s) weights; it is a weighted average, as written, not a 3-NN one). Padded points get
  importance ``-inf`` so that they are never in the top-k.
- Eq. 3 keeps ``k_b = min(k, n_real)`` points; the ``M_p`` anchors are a random permutation of them (without
  replacement; cycled when ``k_b < M_p``).
- Top-k selection has no gradient, and the paper does not say how the importance predictor learns. Here
  ``sigmoid(s_hat)`` of each anchor is one input channel of the HOI PointNet++ (with rgb), so the grounding loss
  trains ASA through it. Eq. 2 is evaluated twice: for all N' points without gradient (the ranking; the returned
  ``importance`` is detached) and for the M_p anchors with it (8x less memory and time in training).
  rgb (expected in [0, 1]) is given as features: the interaction image's colour separates the hand from the object
  and the background, which is the point of the 3D HOI branch.
- HOI PointNet++: sa1 128 centres (radii 0.1 / 0.2, 16 / 32 neighbours), sa2 32 centres (0.4 / 0.8, 32 / 64), the
  classic MSG widths x ``hoi_width`` (0.5 by default, for speed); M_f = 32 tokens = Linear([features, centre
  xyz]) + LayerNorm (the centre is appended because the SA features only hold relative positions and the queries
  need to know where a token is).
- Text: two projections text_dim -> d + LayerNorm ("two RoBERTa with independent parameters": the frozen backbone
  is outside, the branches differ from the projection on); bidirectional cross-attention with residual + LayerNorm
  (T_i <- T_g, T_g <- T_i, each branch its own attention); the shallow projection head is a residual MLP + LayerNorm.
  T' = [T'_i; T'_g] (4 tokens) is the text memory. Any number of hk phrases works (GREAT's setup gives 3).
- Eq. 5: one cross-attention (T'_i queries, H'_o keys/values) with residual + LayerNorm.
- Object encoder: :class:`grounding.SlimPointNet2` (sa1/sa2/sa3 at 512/128/64 centres, widths x ``object_width``,
  neighbours x ``object_nsample``; defaults 0.5 / 0.25, as the default models, to meet the CPU budget — 1.0 / 1.0
  is the classic encoder and about 120 ms slower) and its fp3/fp2/fp1 back to all N points (fp1 one layer, not
  two: a projection follows it). The "deepest features" are the 64 sa3 tokens, fused with T'_g by cross-attention
  (residual) + residual MLP, before fp3, so the fusion reaches every point. The paper's "intermediate features P'
  ... projection and normalization ... key and value" of Algorithm 1 are read as the fp2 level (the 512 sa1
  centres): LayerNorm(Linear(fp2)) (B, 512, d), 4x cheaper for the queries than every point; the per-point features
  of Eq. 7 are LayerNorm(Linear(fp1)) (B, N, d).
- Algorithm 1: post-norm residuals as written (``LayerNorm(q + CrossAttn)``, then ``LayerNorm(q + FFN)``,
  ``LayerNorm(q + SelfAttn)``); phi_pos = Linear-ReLU-Linear 3 -> d; the query positions are an FPS of the object
  (K = ``n_queries``); the same phi_pos(pos) is re-added before every self-attention; FFN = Linear-ReLU-Linear
  d -> 2d -> d. Every MLP uses ReLU: GELU costs ~50x ReLU in this CPU build of torch (7 ms vs 0.1 ms per 256k
  values) and the paper names no activation.
- Eq. 7: the point features attend to the final queries (points are the attention's queries, so that every point
  gets its own fused feature), ``LayerNorm(P' + Attn(P', q))``, then f = MLP d -> d -> 1 (one logit per point).
- Ablations (Tables 2 and 3) build only the modules they use, so a removed part has no parameters:
  ``use_text=False`` never reads ``text`` (no T', no Eq. 5, no T'_g fusion); ``use_hoi=False`` never reads ``hoi`` or
  ``image``; ``use_object=False`` removes P' from Algorithm 1's loop only (Eq. 7 still needs per-point features of the
  object, so the object encoder stays); with all three removed the loop has no memory, and the decoder gets what
  Table 2's text says remains: the position-coded learnable queries, which the point features attend to
  (``memories == ()``; no query layer is built, as each layer would only self-attend the position codes).
  ``cross_attention=False`` ("x CroAtt"): no hk<->ok attention (the projections and heads stay), no Eq. 5
  (H' = H'_o), no T'_g fusion into the object. ``adaptive=False`` ("x Adapt"): no ASA; the anchors are M_p uniform
  samples of all real lifted points and the HOI PointNet++ gets rgb only. ``hoi_source="image"`` ("x 3DHOI"):
  ResNet-18 layer4 of the image, 49 tokens + learned positions, replace H'_o (Eq. 5 still applies);
  the ResNet is built with random weights (``hoi.backbone`` is an :class:`resnet.ImgEncoder`, state-dict names
  ``model.*``): whoever trains it loads ImageNet weights into it first.
- Randomness: FPS starts (object sa1-3, query FPS, HOI sa1-2) and ASA / anchor sampling all draw from
  ``generator`` (the global CPU generator without one). Drawn in a fixed order, so one seed gives one output.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import NamedTuple

import torch
from torch import Tensor, nn

from affviz.core.errors import FormatError
from affviz.models.checkpoints import load_torch_file, load_weights
from affviz.models.grounding import SlimPointNet2, _c
from affviz.models.pointnet2 import FeaturePropagation, SetAbstractionMsg, farthest_point_sample, index_points
from affviz.models.registry import ModelError
from affviz.models.resnet import ImgEncoder
from affviz.models.training import focal_dice_loss
from affviz.store.atomic import replace_file

__all__ = [
    "QueryMeConfig", "QueryMeOutput", "QueryMe", "AdaptiveSpatialAttention", "TextFusion", "HOIEncoder",
    "ImageHOIEncoder", "ObjectEncoder", "QueryLayer", "AffordanceDecoder", "loss", "save", "load", "set_trainable",
    "morton_order", "FORMAT",
]

FORMAT = "affviz-queryme-1"   # the "format" entry of a checkpoint written by save()
MEMORY_ORDER = ("text", "hoi", "object")   # Algorithm 1's fixed order T' -> H' -> P'
_EPS = 1e-6                   # Eq. 1's epsilon, normalised units
_MORTON_BITS = 10


@dataclass(frozen=True)
class QueryMeConfig:
    """Everything that builds a :class:`QueryMe`; ``asdict`` of it is stored in checkpoints."""

    d: int = 256                 # model width (every token and point feature)
    text_dim: int = 768          # width of the text backbone's pooled features (RoBERTa-base 768, MiniLM 384)
    heads: int = 8               # attention heads everywhere (d must be divisible by it)
    n_queries: int = 64          # K learnable queries at FPS positions of the object
    n_layers: int = 2            # n in Algorithm 1
    sample_ratio: float = 0.25   # ASA's global sampling fraction p (N_s = p * real lifted points)
    asa_dim: int = 128           # ASA's feature width (Phi: R^3 -> R^asa_dim, the conv, the predictor; added)
    top_k: int = 1024            # Eq. 3's k (candidates kept by importance)
    n_hoi: int = 512             # M_p anchors sampled uniformly from the top-k, fed to the HOI PointNet++
    object_width: float = 0.5    # PointNet++ channel multiplier of the object encoder (speed knob; 1.0 = classic)
    object_nsample: float = 0.25  # PointNet++ neighbour-count multiplier of the object encoder (speed knob)
    hoi_width: float = 0.5       # PointNet++ channel multiplier of the HOI encoder (added; 1.0 = the classic widths)
    dropout: float = 0.1         # dropout in attention weights and FFNs (training only)
    use_text: bool = True        # Table 2: text memory T' (and every other use of the text) present
    use_hoi: bool = True         # Table 2: HOI memory H' present
    use_object: bool = True      # Table 2: object memory P' in Algorithm 1's loop
    cross_attention: bool = True  # Table 3 "x CroAtt" when False: no hk<->ok attention, no Eq. 5, no ok->object
    adaptive: bool = True        # Table 3 "x Adapt" when False: no ASA, anchors uniform over the whole lifted cloud
    hoi_source: str = "3d"       # "3d" (lifted cloud) or "image" (Table 3 "x 3DHOI": ResNet-18 tokens of the image)

    def __post_init__(self):
        if self.d <= 0 or self.heads <= 0 or self.d % self.heads:
            raise ValueError(f"QueryMeConfig: d={self.d} must be a positive multiple of heads={self.heads}")
        if self.hoi_source not in ("3d", "image"):
            raise ValueError(f"QueryMeConfig: hoi_source must be '3d' or 'image', got {self.hoi_source!r}")
        if not 0.0 < self.sample_ratio <= 1.0:
            raise ValueError(f"QueryMeConfig: sample_ratio must be in (0, 1], got {self.sample_ratio}")
        for name in ("text_dim", "asa_dim", "n_queries", "n_layers", "top_k", "n_hoi"):
            if getattr(self, name) < (0 if name == "n_layers" else 1):
                raise ValueError(f"QueryMeConfig: {name} must be positive, got {getattr(self, name)}")
        if self.object_width <= 0 or self.object_nsample <= 0 or self.hoi_width <= 0:
            raise ValueError("QueryMeConfig: object_width, object_nsample and hoi_width must be positive")

    @property
    def memories(self) -> tuple[str, ...]:
        """The memories Algorithm 1 attends to, in order."""
        on = {"text": self.use_text, "hoi": self.use_hoi, "object": self.use_object}
        return tuple(m for m in MEMORY_ORDER if on[m])

    @property
    def uses_asa(self) -> bool:
        return self.use_hoi and self.hoi_source == "3d" and self.adaptive


class QueryMeOutput(NamedTuple):
    logits: Tensor                # (B, N) per object point, before the sigmoid
    importance: Tensor | None     # (B, N') ASA's interpolated importance (-inf at padding); None without ASA/HOI
    anchors: Tensor | None        # (B, M_p) long indices into the lifted cloud of the HOI PointNet++'s points
    memories: tuple[str, ...]     # the memories Algorithm 1 attended to, in order
    queries: Tensor | None = None  # (B, K, d) the final queries q^(n) (added: for tests and inspection)


# ------------------------------------------------------------------------------------------------ small blocks
def _mlp(i: int, h: int, o: int, dropout: float = 0.0) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.ReLU(), nn.Dropout(dropout), nn.Linear(h, o))


class _CrossAttn(nn.Module):
    """``LayerNorm(q + MHA(q, kv, kv))`` (post-norm, as Algorithm 1 writes it)."""

    def __init__(self, d: int, heads: int, dropout: float):
        super().__init__()
        self.attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.norm = nn.LayerNorm(d)

    def forward(self, q: Tensor, kv: Tensor) -> Tensor:
        return self.norm(q + self.attn(q, kv, kv, need_weights=False)[0])


class _FFN(nn.Module):
    """``LayerNorm(x + MLP(x))``."""

    def __init__(self, d: int, dropout: float, hidden: int | None = None):
        super().__init__()
        self.mlp = _mlp(d, hidden or 2 * d, d, dropout)
        self.drop = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(d)

    def forward(self, x: Tensor) -> Tensor:
        return self.norm(x + self.drop(self.mlp(x)))


def _normalise_masked(xyz: Tensor, mask: Tensor) -> Tensor:
    """(B, N', 3) -> centred on the real points' centroid, farthest real point at radius 1."""
    w = mask.unsqueeze(-1).to(xyz.dtype)
    centre = (xyz * w).sum(1, keepdim=True) / w.sum(1, keepdim=True).clamp_min(1.0)
    c = (xyz - centre) * w
    radius = c.norm(dim=-1).amax(1).clamp_min(1e-9)
    return c / radius[:, None, None]


def morton_order(xyz: Tensor) -> Tensor:
    """(L, 3) -> the permutation (L,) sorting the points along a Z-order curve over their bounding box."""
    lo, hi = xyz.amin(0), xyz.amax(0)
    cells = (1 << _MORTON_BITS) - 1
    q = ((xyz - lo) / (hi - lo).clamp_min(1e-9) * cells).round().long().clamp(0, cells)
    code = torch.zeros(xyz.shape[0], dtype=torch.long, device=xyz.device)
    for bit in range(_MORTON_BITS):
        for axis in range(3):
            code |= ((q[:, axis] >> bit) & 1) << (3 * bit + axis)
    return torch.argsort(code, stable=True)


def _uniform_pick(n_valid: Tensor, count: int, width: int, generator, device) -> Tensor:
    """For each row b: ``count`` positions in [0, n_valid[b]) in random order, without replacement where possible
    (cycled when n_valid < count). Draws (B, width) keys, a size that does not depend on padding."""
    B = n_valid.shape[0]
    keys = torch.rand(B, width, generator=generator, device=generator.device if generator else "cpu").to(device)
    keys = keys.masked_fill(torch.arange(width, device=device) >= n_valid[:, None], 2.0)
    perm = keys.argsort(1)
    slot = torch.arange(count, device=device) % n_valid[:, None].clamp_min(1)
    return perm.gather(1, slot)


def _conv1d_rows(conv: nn.Conv1d, x: Tensor) -> Tensor:
    """``conv`` (stride 1, 'same' zero padding) on channel-last rows x (B, S, C) -> (B, S, out), as one matmul
    over the stacked shifted copies (the CPU's 1D convolution kernels are several times slower at these sizes)."""
    k = conv.kernel_size[0]
    pad = k // 2
    xp = nn.functional.pad(x, (0, 0, pad, k - 1 - pad))
    windows = torch.cat([xp[:, t:t + x.shape[1]] for t in range(k)], -1)       # (B, S, k * C), tap-major
    w = conv.weight.permute(0, 2, 1).reshape(conv.out_channels, -1)            # (out, k * C), same order
    return nn.functional.linear(windows, w, conv.bias)


def _interpolate(xyz: Tensor, p: Tensor, s: Tensor, valid: Tensor) -> Tensor:
    """Eq. 1-2: scores s (B, S) of samples p (B, S, 3) at points xyz (B, M, 3); invalid samples weigh 0."""
    # |x|^2 + |p|^2 + eps - 2 x.p in one pass, then in place (the weights need no gradient: the coordinates are
    # inputs); the clamp only catches rounding below eps. One bmm gives both sums of Eq. 2.
    base = (xyz * xyz).sum(-1, keepdim=True) + ((p * p).sum(-1) + _EPS).unsqueeze(1)
    w = torch.baddbmm(base, xyz, p.transpose(1, 2), alpha=-2).clamp_(min=_EPS).reciprocal_()
    weighted = torch.stack([s, torch.ones_like(s)], -1) * valid.unsqueeze(-1).to(s.dtype)
    num, den = torch.bmm(w, weighted).unbind(-1)
    return num / den.clamp_min(1e-12)


def _sample_real(mask: Tensor, count: int, generator) -> Tensor:
    """``count`` uniform random real points of each cloud (B, count), without replacement (cycled when a cloud has
    fewer). Keys are drawn per cloud over its real points only, so padding cannot change the draw."""
    out = torch.empty(mask.shape[0], count, dtype=torch.long, device=mask.device)
    gdev = generator.device if generator is not None else "cpu"
    for b in range(mask.shape[0]):
        real = mask[b].nonzero().squeeze(1)
        order = real[torch.rand(real.numel(), generator=generator, device=gdev).to(mask.device).argsort()]
        out[b] = order[torch.arange(count, device=mask.device) % real.numel()]
    return out


# ------------------------------------------------------------------------------------------------ Sec. 3.2 ASA
class AdaptiveSpatialAttention(nn.Module):
    """ASA: importance of every lifted point and the M_p anchors (see the module docstring)."""

    def __init__(self, d: int, *, sample_ratio: float, top_k: int, n_hoi: int, kernel: int = 3):
        super().__init__()
        self.sample_ratio, self.top_k, self.n_hoi = sample_ratio, top_k, n_hoi
        self.phi = _mlp(3, d, d)
        self.conv = nn.Conv1d(d, d, kernel, padding=kernel // 2)
        self.score = _mlp(d, d // 2, 1)

    def sample(self, xyz: Tensor, mask: Tensor, generator) -> tuple[Tensor, Tensor]:
        """Global sampling + space-filling order: indices (B, S) into the cloud, valid (B, S) (False = padding)."""
        B, _, _ = xyz.shape
        n_real = mask.sum(1)
        n_s = [max(1, int(round(self.sample_ratio * int(n)))) for n in n_real]
        S = max(n_s)
        idx = torch.zeros(B, S, dtype=torch.long, device=xyz.device)
        valid = torch.zeros(B, S, dtype=torch.bool, device=xyz.device)
        gdev = generator.device if generator is not None else "cpu"
        for b in range(B):  # per cloud, over its real points only: padding cannot change the draw
            real = mask[b].nonzero().squeeze(1)
            keys = torch.rand(real.numel(), generator=generator, device=gdev).to(xyz.device)
            chosen = real[keys.argsort()[:n_s[b]]]
            chosen = chosen[morton_order(xyz[b, chosen])]
            idx[b, :n_s[b]] = chosen
            valid[b, :n_s[b]] = True
        return idx, valid

    def forward(self, xyz: Tensor, mask: Tensor, generator=None) -> tuple[Tensor, Tensor, Tensor]:
        """Normalised xyz (B, N', 3), mask (B, N') -> importance (B, N') (detached, -inf at padding), anchors
        (B, M_p), and the anchors' importance (B, M_p) with its gradient (the only path that trains ASA)."""
        idx, valid = self.sample(xyz, mask, generator)
        p = index_points(xyz, idx)                       # (B, S, 3)
        keep = valid.unsqueeze(-1).to(p.dtype)           # (B, S, 1)
        h = self.phi(p) * keep                           # (B, S, d), zeros after each cloud's sequence
        h = (h + _conv1d_rows(self.conv, h).relu_()) * keep
        s = self.score(h).squeeze(-1)                    # (B, S) s_j
        # Eq. 2 for every point ranks them (no gradient: top-k has none); with the gradient only at the anchors,
        # so training never stores the (B, N', N_s) weights.
        with torch.no_grad():
            imp = _interpolate(xyz, p, s, valid).masked_fill_(~mask, float("-inf"))
        anchors = self.pick(imp, mask, generator)
        return imp, anchors, _interpolate(index_points(xyz, anchors), p, s, valid)

    def pick(self, importance: Tensor, mask: Tensor, generator) -> Tensor:
        """Eq. 3 top-k, then M_p uniform samples of it -> (B, M_p) indices into the cloud."""
        k = min(self.top_k, importance.shape[1])
        top = importance.detach().topk(k, dim=1).indices               # -inf (padding) last
        k_b = mask.sum(1).clamp(max=k)
        pos = _uniform_pick(k_b, self.n_hoi, self.top_k, generator, importance.device)
        return top.gather(1, pos)


# ------------------------------------------------------------------------------------------------ Sec. 3.3
class TextFusion(nn.Module):
    """T_i (B, L_i, text_dim), T_g (B, L_g, text_dim) -> T'_i (B, L_i, d), T'_g (B, L_g, d)."""

    def __init__(self, text_dim: int, d: int, heads: int, dropout: float, *, cross_attention: bool):
        super().__init__()
        self.proj_i = nn.Sequential(nn.Linear(text_dim, d), nn.LayerNorm(d))
        self.proj_g = nn.Sequential(nn.Linear(text_dim, d), nn.LayerNorm(d))
        self.i_from_g = _CrossAttn(d, heads, dropout) if cross_attention else None
        self.g_from_i = _CrossAttn(d, heads, dropout) if cross_attention else None
        self.head_i, self.head_g = _FFN(d, dropout), _FFN(d, dropout)

    def forward(self, t_i: Tensor, t_g: Tensor) -> tuple[Tensor, Tensor]:
        ti, tg = self.proj_i(t_i), self.proj_g(t_g)
        if self.i_from_g is not None and self.g_from_i is not None:
            ti, tg = self.i_from_g(ti, tg), self.g_from_i(tg, ti)
        return self.head_i(ti), self.head_g(tg)


class HOIEncoder(nn.Module):
    """Eq. 4: a 2-layer PointNet++ on the M_p anchors (xyz + rgb [+ importance]) -> H'_o (B, 32, d)."""

    def __init__(self, d: int, *, importance_channel: bool, width: float = 1.0):
        super().__init__()
        c_in = 3 + int(importance_channel)
        c = lambda x: _c(x, width)  # noqa: E731
        self.sa1 = SetAbstractionMsg(128, (0.1, 0.2), (16, 32), c_in, [[c(32), c(32), c(64)], [c(64), c(64), c(128)]])
        self.sa2 = SetAbstractionMsg(32, (0.4, 0.8), (32, 64), self.sa1.out_channels,
                                     [[c(128), c(128), c(256)], [c(128), c(196), c(256)]])
        self.out = nn.Sequential(nn.Linear(self.sa2.out_channels + 3, d), nn.LayerNorm(d))

    def forward(self, xyz: Tensor, feats: Tensor, generator=None) -> Tensor:
        """xyz (B, M_p, 3), feats (B, M_p, C) -> (B, M_f, d)."""
        x1, f1 = self.sa1(xyz.transpose(1, 2).contiguous(), feats.transpose(1, 2).contiguous(), start=None,
                          generator=generator)
        x2, f2 = self.sa2(x1, f1, start=None, generator=generator)
        return self.out(torch.cat([f2, x2], 1).transpose(1, 2))


class ImageHOIEncoder(nn.Module):
    """Table 3 "x 3DHOI": ResNet-18 layer4 of the interaction image -> 49 tokens (B, 49, d)."""

    def __init__(self, d: int):
        super().__init__()
        self.backbone = ImgEncoder()
        self.out = nn.Sequential(nn.Linear(512, d), nn.LayerNorm(d))
        self.pos = nn.Parameter(torch.randn(1, 49, d) * 0.02)

    def forward(self, image: Tensor) -> Tensor:
        f = self.backbone(image).flatten(2).transpose(1, 2)   # (B, 49, 512) for 224 x 224
        pos = self.pos if f.shape[1] == 49 else self.pos.new_zeros(1, f.shape[1], self.pos.shape[-1])
        return self.out(f) + pos


class ObjectEncoder(nn.Module):
    """PointNet++ (SlimPointNet2) with the deepest level fused with T'_g, propagated back. Returns the memory P'
    (B, 512, d) (the intermediate fp2 level at the sa1 centres) and the per-point features (B, N, d) (fp1)."""

    def __init__(self, d: int, heads: int, dropout: float, *, width: float, nsample: float, fuse_text: bool):
        super().__init__()
        self.pointnet = SlimPointNet2(d=d, width=width, nsample=nsample)
        # One layer instead of SlimPointNet2's two at full resolution: the projection below follows it anyway.
        self.pointnet.fp1 = FeaturePropagation(6 + d, [d])
        self.fuse = _CrossAttn(d, heads, dropout) if fuse_text else None
        self.refine = _FFN(d, dropout) if fuse_text else None
        self.memory = nn.Sequential(nn.Linear(d, d), nn.LayerNorm(d))
        self.out = nn.Sequential(nn.Linear(d, d), nn.LayerNorm(d))

    def forward(self, xyz: Tensor, t_g: Tensor | None, generator=None) -> tuple[Tensor, Tensor]:
        l0, l1, l2, l3 = self.pointnet(xyz.transpose(1, 2).contiguous(), start=None, generator=generator)
        top = l3.points
        if self.fuse is not None and self.refine is not None and t_g is not None:
            top = self.refine(self.fuse(top.transpose(1, 2), t_g)).transpose(1, 2)
        pn = self.pointnet
        up = pn.fp3(l2.xyz, l3.xyz, l2.points, top)
        mid = pn.fp2(l1.xyz, l2.xyz, l1.points, up)                           # (B, d, 512)
        up = pn.fp1(l0.xyz, l1.xyz, torch.cat([l0.xyz, l0.points], 1), mid)   # (B, d, N)
        return self.memory(mid.transpose(1, 2)), self.out(up.transpose(1, 2))


# ------------------------------------------------------------------------------------------------ Sec. 3.4 / 3.5
class QueryLayer(nn.Module):
    """One layer of Algorithm 1 over the given memories (lines 4-11)."""

    def __init__(self, d: int, heads: int, dropout: float, memories: tuple[str, ...]):
        super().__init__()
        self.memories = memories
        self.cross = nn.ModuleDict({m: _CrossAttn(d, heads, dropout) for m in memories})
        self.ffn = nn.ModuleDict({m: _FFN(d, dropout) for m in memories})
        self.self_attn = _CrossAttn(d, heads, dropout)

    def forward(self, q: Tensor, memory: Mapping[str, Tensor], pos: Tensor) -> Tensor:
        for m in self.memories:
            q = self.ffn[m](self.cross[m](q, memory[m]))
        q = q + pos
        return self.self_attn(q, q)


class AffordanceDecoder(nn.Module):
    """Eq. 7: points attend to the queries, ``LayerNorm(P' + Attn(P', q))``, then f: MLP d -> d -> 1."""

    def __init__(self, d: int, heads: int, dropout: float):
        super().__init__()
        self.attend = _CrossAttn(d, heads, dropout)
        self.head = _mlp(d, d, 1)

    def forward(self, points: Tensor, queries: Tensor) -> Tensor:
        return self.head(self.attend(points, queries)).squeeze(-1)


# ------------------------------------------------------------------------------------------------ the network
class QueryMe(nn.Module):
    """See the module docstring. ``forward(xyz, hoi=, hoi_mask=, text=, image=, generator=)`` -> QueryMeOutput."""

    def __init__(self, config: QueryMeConfig = QueryMeConfig()):
        super().__init__()
        if not isinstance(config, QueryMeConfig):
            raise TypeError(f"QueryMe: config must be a QueryMeConfig, got {type(config).__name__}")
        self.config = c = config
        text_fusion = c.use_text and c.cross_attention
        self.text = (TextFusion(c.text_dim, c.d, c.heads, c.dropout, cross_attention=c.cross_attention)
                     if c.use_text else None)
        self.asa = (AdaptiveSpatialAttention(c.asa_dim, sample_ratio=c.sample_ratio, top_k=c.top_k, n_hoi=c.n_hoi)
                    if c.uses_asa else None)
        self.hoi: nn.Module | None = None
        if c.use_hoi:
            self.hoi = (HOIEncoder(c.d, importance_channel=c.adaptive, width=c.hoi_width) if c.hoi_source == "3d"
                        else ImageHOIEncoder(c.d))
        self.interaction = _CrossAttn(c.d, c.heads, c.dropout) if (c.use_hoi and text_fusion) else None  # Eq. 5
        self.object = ObjectEncoder(c.d, c.heads, c.dropout, width=c.object_width, nsample=c.object_nsample,
                                    fuse_text=text_fusion)
        self.query = nn.Parameter(torch.zeros(1, c.n_queries, c.d))   # "initialised to zero", learned
        self.pos = _mlp(3, c.d, c.d)
        self.layers = nn.ModuleList(QueryLayer(c.d, c.heads, c.dropout, c.memories) for _ in range(c.n_layers)
                                    ) if c.memories else nn.ModuleList()
        self.decoder = AffordanceDecoder(c.d, c.heads, c.dropout)

    # ---------------------------------------------------------------------------------------- input checks
    def _check(self, xyz, hoi, hoi_mask, text, image) -> Tensor | None:
        c = self.config
        if not isinstance(xyz, Tensor) or xyz.dim() != 3 or xyz.shape[-1] != 3:
            raise ValueError(f"QueryMe: xyz must be (B, N, 3), got {_shape(xyz)}")
        B, N, _ = xyz.shape
        if N < max(c.n_queries, 3):
            raise ValueError(f"QueryMe: the object has {N} points; at least {max(c.n_queries, 3)} are needed "
                             "(one per query)")
        if c.use_text:
            if text is None or len(text) != 2:
                raise ValueError("QueryMe: text=(t_i (B, L, text_dim), t_g (B, 1, text_dim)) is required "
                                 "with use_text=True")
            for name, t in zip(("t_i", "t_g"), text):
                if not isinstance(t, Tensor) or t.dim() != 3 or t.shape[0] != B or t.shape[2] != c.text_dim \
                        or t.shape[1] == 0:
                    raise ValueError(f"QueryMe: text {name} must be ({B}, L, {c.text_dim}), got {_shape(t)}")
        if c.use_hoi and c.hoi_source == "image":
            if not isinstance(image, Tensor) or image.dim() != 4 or image.shape[:2] != (B, 3):
                raise ValueError(f"QueryMe: image must be ({B}, 3, 224, 224) with hoi_source='image', "
                                 f"got {_shape(image)}")
        if c.use_hoi and c.hoi_source == "3d":
            return _check_hoi(hoi, hoi_mask, B)
        return None

    def forward(self, xyz: Tensor, *, hoi: Tensor | None = None, hoi_mask: Tensor | None = None,
                text: tuple[Tensor, Tensor] | None = None, image: Tensor | None = None,
                generator: torch.Generator | None = None) -> QueryMeOutput:
        c = self.config
        mask = self._check(xyz, hoi, hoi_mask, text, image)
        memory: dict[str, Tensor] = {}
        t_i = t_g = None
        if self.text is not None and text is not None:
            t_i, t_g = self.text(text[0], text[1])
            memory["text"] = torch.cat([t_i, t_g], 1)
        importance = anchors = None
        if c.use_hoi:
            if isinstance(self.hoi, ImageHOIEncoder):
                assert image is not None
                h_o = self.hoi(image)
            else:
                assert hoi is not None and mask is not None
                h_o, importance, anchors = self._hoi_tokens(hoi, mask, generator)
            h = h_o
            if self.interaction is not None and t_i is not None:
                h = torch.cat([h_o, self.interaction(t_i, h_o)], 1)     # Eq. 5-6
            memory["hoi"] = h
        object_memory, points = self.object(xyz, t_g if self.object.fuse is not None else None, generator)
        if c.use_object:
            memory["object"] = object_memory
        fps = farthest_point_sample(xyz.detach(), c.n_queries, start=None, generator=generator)
        pos = self.pos(index_points(xyz, fps))
        q = self.query.expand(xyz.shape[0], -1, -1) + pos               # Algorithm 1, lines 1-2
        for layer in self.layers:
            q = layer(q, memory, pos)
        return QueryMeOutput(self.decoder(points, q), importance, anchors, c.memories, q)

    def _hoi_tokens(self, hoi: Tensor, mask: Tensor, generator) -> tuple[Tensor, Tensor | None, Tensor]:
        xyz = _normalise_masked(hoi[..., :3], mask)
        rgb = hoi[..., 3:6]
        if self.asa is not None:
            importance, anchors, anchor_importance = self.asa(xyz, mask, generator)
            gate = torch.sigmoid(anchor_importance).unsqueeze(-1)                # the gradient path into ASA
            feats = torch.cat([index_points(rgb, anchors), gate], -1)
        else:
            importance = None
            anchors = _sample_real(mask, self.config.n_hoi, generator)
            feats = index_points(rgb, anchors)
        assert isinstance(self.hoi, HOIEncoder)
        return self.hoi(index_points(xyz, anchors), feats, generator), importance, anchors

    @torch.no_grad()
    def anchor_scores(self, hoi: Tensor, hoi_mask: Tensor | None = None,
                      generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """ASA alone, for the viewer: (importance (B, N') with -inf at padding, anchors (B, M_p) indices)."""
        if self.asa is None:
            raise ValueError("QueryMe.anchor_scores: this network has no ASA module (needs use_hoi=True, "
                             "adaptive=True and hoi_source='3d')")
        if not isinstance(hoi, Tensor) or hoi.dim() != 3:
            raise ValueError(f"QueryMe.anchor_scores: hoi must be (B, N', 6), got {_shape(hoi)}")
        mask = _check_hoi(hoi, hoi_mask, hoi.shape[0])
        importance, anchors, _ = self.asa(_normalise_masked(hoi[..., :3], mask), mask, generator)
        return importance, anchors


def _shape(x) -> str:
    return str(tuple(x.shape)) if isinstance(x, Tensor) else type(x).__name__


def _check_hoi(hoi, hoi_mask, B: int) -> Tensor:
    if not isinstance(hoi, Tensor) or hoi.dim() != 3 or hoi.shape[0] != B or hoi.shape[2] != 6:
        raise ValueError(f"QueryMe: hoi must be ({B}, N', 6) xyz + rgb with use_hoi=True, got {_shape(hoi)}")
    if hoi_mask is None:
        mask = torch.ones(hoi.shape[:2], dtype=torch.bool, device=hoi.device)
    elif not isinstance(hoi_mask, Tensor) or tuple(hoi_mask.shape) != tuple(hoi.shape[:2]):
        raise ValueError(f"QueryMe: hoi_mask must be {tuple(hoi.shape[:2])} (True = real point), "
                         f"got {_shape(hoi_mask)}")
    else:
        mask = hoi_mask.bool()
    few = int(mask.sum(1).min()) if B else 0
    if few < 3:
        raise ValueError(f"QueryMe: a lifted HOI cloud has {few} real points; at least 3 are needed")
    return mask


# ------------------------------------------------------------------------------------------------ loss, files
def loss(logits: Tensor, target: Tensor) -> Tensor:
    """Eq. 8: focal + Dice on per-point logits and (soft) targets (B, N) (:func:`training.focal_dice_loss`)."""
    if logits.shape != target.shape:
        raise ValueError(f"queryme.loss: logits {tuple(logits.shape)} and target {tuple(target.shape)} differ")
    return focal_dice_loss(logits, target.to(logits.dtype))


def save(path: str | Path, net: QueryMe, *, meta: dict | None = None) -> None:
    """``{'format', 'config', 'model', 'meta'}`` to ``path``, replaced atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
    blob = {"format": FORMAT, "config": asdict(net.config), "model": state, "meta": dict(meta or {})}
    replace_file(path, lambda f: torch.save(blob, f))


def load(path: str | Path) -> tuple[QueryMe, dict]:
    """A file written by :func:`save` -> (network in eval mode, frozen; its meta). ModelError on any other file."""
    path = Path(path)
    hint = "give a QueryMe checkpoint written by affviz.models.queryme.save (or retrain it)"
    try:
        blob = load_torch_file(path, allow_pickles=False)
    except FormatError as exc:
        raise ModelError(f"cannot read the QueryMe checkpoint: {exc.problem}", file=path, fix=hint) from exc
    if not isinstance(blob, dict) or blob.get("format") != FORMAT or not isinstance(blob.get("model"), dict) \
            or not isinstance(blob.get("config"), dict):
        top = ", ".join(map(str, list(blob)[:8])) if isinstance(blob, dict) else type(blob).__name__
        raise ModelError(f"not a QueryMe checkpoint (expected format {FORMAT!r}; top level: {top or 'empty'})",
                         file=path, fix=hint)
    known = {f.name for f in fields(QueryMeConfig)}
    unknown = sorted(set(blob["config"]) - known)
    if unknown:
        raise ModelError(f"the QueryMe checkpoint's config has unknown fields {unknown}", file=path,
                         fix="it was written by a newer affviz; upgrade")
    try:
        config = QueryMeConfig(**blob["config"])
    except (TypeError, ValueError) as exc:
        raise ModelError(f"the QueryMe checkpoint's config is invalid: {exc}", file=path, fix=hint) from exc
    net = load_weights(QueryMe(config), blob["model"], file=path, model="queryme", fix=hint)
    meta = blob.get("meta")
    return net, dict(meta) if isinstance(meta, dict) else {}


def set_trainable(net: QueryMe, *, backbone: bool = True) -> QueryMe:
    """Make every parameter trainable, except the pretrained-style backbones (object PointNet++ and the image
    ResNet-18 of ``hoi_source='image'``) when ``backbone=False``. Returns ``net``."""
    net.requires_grad_(True)
    if not backbone:
        net.object.pointnet.requires_grad_(False)
        if isinstance(net.hoi, ImageHOIEncoder):
            net.hoi.backbone.requires_grad_(False)
    return net


def n_parameters(net: nn.Module) -> int:
    """Number of parameters (for reports)."""
    return sum(p.numel() for p in net.parameters())

