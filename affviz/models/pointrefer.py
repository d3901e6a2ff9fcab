"""``pointrefer``: a faithful CPU port of PointRefer (LASO, Li et al. CVPR 2024): question + points -> (N,) scores.

A checkpoint trained with the reference code (``torch.save({'model': state_dict, 'optimizer': ..., 'Epoch': ...})``)
loads strictly after the two documented key fixes (:mod:`affviz.models.checkpoints`: a leading ``module.`` stripped,
``*position_ids`` dropped) and gives the reference's output for the same input and farthest-point-sampling starts.
RoBERTa comes from a local folder (:mod:`affviz.models.roberta`: ``config.json`` + tokenizer files); its fine-tuned
weights are in the checkpoint.

Read (never copied) from ``yl3800/LASO``: ``model/PointRefer.py`` (``PointRefer``, ``Point_Encoder``,
``forward_text``: the wiring, sizes and names), ``model/attention.py`` (``MultiheadAttention``,
``TransformerDecoderLayer``, ``TransformerDecoder``), ``model/mm_group.py`` (``GPBlock``, ``LightGroupAttnBlock``,
``FullAttnCatBlock``, ``MLPMixer``/``MLPMixerLayer``, ``Mlp``), ``data_utils/shapenetpart.py`` (``pc_normalize``,
points (3, 2048) per sample), ``utils/util.py`` (``seed_torch``), ``eval_lyc.py`` (eval mode, no grad, 3 passes
seeded 0, 1, 2), ``train.py`` (the checkpoint dict). ``model/pointmeta.py`` is unrelated (an unused stub). LASO's
``model/pointnet2_utils.py`` is the classic pure-PyTorch PointNet++ that :mod:`affviz.models.pointnet2` reproduces.

Reference behaviour reproduced on purpose (the traps):

- attention (``_Attention``): logits are scaled **twice**, ``(q / sqrt(d_h)) k^T * d_h^-0.5`` (= ``q k^T / d_h``);
  key masks are True = keep (``~mask`` filled with -inf); the decoder's projections have **no bias** (q, k and v;
  ``out_lin.0`` has one), the ``gpb``'s have one (``qkv_bias=True``).
- ``gpb.group_layer``: the "norm_query" is a GELU, keys are LayerNorm-ed, values are the normalised keys (no value
  projection, ``value_is_key``), no output projection, and the residual adds the **GELU-ed** query; ``q_lin`` takes
  ``emb_dim`` inputs (``lan_dim``).
- ``gpb.mixer``: one MLP-Mixer layer (token axis n_groups -> 256 -> n_groups without bias, channels 512 -> 2048 ->
  512, both pre-norm with residuals) and then **another** residual: ``gt = mixer(gt) + gt``.
- ``gpb.un_group_layer``: queries = points (LayerNorm), keys = values = tokens (LayerNorm), residual with the raw
  points, then ``x + ffn(norm2(x))``.
- ``gpb`` is called **without** the text mask (padded tokens take part in all three blocks, in the mixer too), the
  same block (weights) after sa3, after fp3 and after fp2.
- questions are padded / truncated to exactly ``n_groups`` tokens (the mixer is a Linear over that axis;
  ``n_groups`` is read from the shape of ``pos1d``); RoBERTa gets ``input_ids`` and ``attention_mask``.
- decoder: one post-norm layer (self-attention with the text mask, q = k = tokens + ``pos1d``, v = tokens; cross-
  attention with q = tokens + ``pos1d``, k = v = point features, no mask; ReLU FFN 2048; dropout 0) and a final
  LayerNorm.
- head: decoded tokens times the mask, ``einsum('blc,bcn->bln')`` with the 2048 point features, **sum over tokens
  divided by the number of real tokens** (no 1/sqrt(d)), sigmoid. ``out_head`` (Linear, BatchNorm1d, Linear) is in
  the state dict but unused; ``pool`` (AdaptiveAvgPool1d) is unused and has no weights.
- points: ``pc_normalize`` (centroid, then divide by the largest norm), (1, 3, 2048); farthest point sampling starts
  at ``torch.randint(0, N_l, (B,))`` once per SA layer (sa1, sa2, sa3): :meth:`PointReferModel.predict` draws them
  from ``torch.Generator().manual_seed(seed)``, the very draws the reference makes after ``seed_torch(seed)`` with
  batch size 1.

Not reproduced: ``forward`` takes token ids instead of strings (the wrapper tokenises as ``forward_text`` does);
``.cuda()``/device assumptions; the unused constructor arguments ``proj_dim``, ``N_raw``, ``num_affordance``,
``local_rank``, ``freeze_text_encoder``. The reference hard-codes the ``gpb`` width at 512; here it is ``emb_dim``
(the same for every LASO checkpoint, whose ``emb_dim`` is 512).
"""
from __future__ import annotations

import math
import threading
from collections import OrderedDict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from affviz.core.errors import AffvizError
from affviz.models.grounding import spread_scores
from affviz.models.pointnet2 import FeaturePropagation, PointNet2Encoder, StartIndex
from affviz.models.reference import N_POINTS, fps_generator, fps_starts, reference_points
from affviz.models.registry import ModelError, register_model

if TYPE_CHECKING:
    from transformers import PreTrainedModel

__all__ = ["PointRefer", "PointReferModel", "create"]

NAME = "pointrefer"
_TEXT_CACHE = 64  # questions whose RoBERTa features are kept


# ----------------------------------------------------------------------------------------------------- layers
class _Attention(nn.Module):
    """LASO's ``MultiheadAttention``: (B, Lq, dq), (B, Lk, d), (B, Lk, d) -> (B, Lq, d); ``keep`` (B, Lk) True = key
    takes part. Missing projections (``v_lin``/``out_lin`` None) pass the input through."""

    fold_keys = True   # False: project keys and values as the reference does (``affviz bench ports``' baseline)

    def __init__(self, dim: int, heads: int, *, bias: bool = False, q_dim: int | None = None,
                 v_project: bool = True, out_project: bool = True):
        super().__init__()
        if dim % heads:
            raise ValueError(f"attention width {dim} is not a multiple of {heads} heads")
        self.dim, self.heads = dim, heads
        self.q_lin = nn.Linear(q_dim or dim, dim, bias=bias)
        self.k_lin = nn.Linear(dim, dim, bias=bias)
        self.v_lin = nn.Linear(dim, dim, bias=bias) if v_project else None
        # Sequential(Linear, Dropout(0)) in the reference: the key is out_lin.0.
        self.out_lin = nn.Sequential(nn.Linear(dim, dim)) if out_project else None

    def forward(self, query: Tensor, key: Tensor, value: Tensor, keep: Tensor | None = None) -> Tensor:
        B, Lq, _ = query.shape
        dh = self.dim // self.heads

        def split(x: Tensor) -> Tensor:
            return x.reshape(B, -1, self.heads, dh).transpose(1, 2)

        q = split(self.q_lin(query))
        if self._fold_keys(query, key, value):
            out = self._folded_keys(q, key, keep)
        else:
            k = split(self.k_lin(key))
            v = split(self.v_lin(value) if self.v_lin is not None else value)
            # The reference scales twice: q / sqrt(d_h), then the logits by d_h^-0.5.
            logits = torch.matmul(q / math.sqrt(dh), k.transpose(2, 3)) * dh ** -0.5
            if keep is not None:
                logits = logits.masked_fill(~keep.bool()[:, None, None, :], float("-inf"))
            out = torch.matmul(logits.softmax(-1), v)
        out = out.transpose(1, 2).reshape(B, Lq, self.dim)
        return self.out_lin(out) if self.out_lin is not None else out

    def _fold_keys(self, query: Tensor, key: Tensor, value: Tensor) -> bool:
        """Whether to fold the key and value projections into the query side: the same values in another order of
        sums, cheaper when a few queries read many keys without bias (the decoder's 40 tokens over 2048 points:
        2 x 2048 x 512^2 multiply-adds of projections against 2 x 4 x 40 x 2048 x 512)."""
        return (self.fold_keys and key is value and self.v_lin is not None and self.k_lin.bias is None
                and self.v_lin.bias is None and not torch.is_grad_enabled() and self.heads * query.shape[1] < self.dim
                and key.shape[1] > query.shape[1])

    def _folded_keys(self, q: Tensor, memory: Tensor, keep: Tensor | None) -> Tensor:
        """(q W_k) m^T instead of q (m W_k^T)^T and (a m) W_v^T instead of a (m W_v^T): q (B, H, Lq, d_h) -> (B, H,
        Lq, d_h) attention output over the raw memory (B, Lk, dim)."""
        assert self.v_lin is not None
        dh = self.dim // self.heads
        wk = self.k_lin.weight.view(self.heads, dh, -1)      # (H, d_h, dim): head h's rows of W_k
        wv = self.v_lin.weight.view(self.heads, dh, -1)
        qk = torch.matmul(q / math.sqrt(dh) * dh ** -0.5, wk)  # (B, H, Lq, dim); the reference's two scalings
        logits = torch.matmul(qk, memory.transpose(1, 2).unsqueeze(1))  # (B, H, Lq, Lk)
        if keep is not None:
            logits = logits.masked_fill(~keep.bool()[:, None, None, :], float("-inf"))
        ctx = torch.matmul(logits.softmax(-1), memory.unsqueeze(1))    # (B, H, Lq, dim)
        return torch.matmul(ctx, wv.transpose(1, 2))                    # (B, H, Lq, d_h)


class _GroupLayer(nn.Module):
    """``LightGroupAttnBlock``: tokens (queries) gather from points (keys = values)."""

    def __init__(self, dim: int, heads: int, q_dim: int):
        super().__init__()
        self.norm_query = nn.GELU()  # sic: named norm, it is an activation (no weights)
        self.norm_key = nn.LayerNorm(dim)
        self.attn = _Attention(dim, heads, bias=True, q_dim=q_dim, v_project=False, out_project=False)

    def forward(self, tokens: Tensor, points: Tensor) -> Tensor:
        q = self.norm_query(tokens)
        k = self.norm_key(points)
        return self.attn(q, k, k) + q  # residual with the GELU-ed query, as the reference


class _MixerLayer(nn.Module):
    """``MLPMixerLayer`` (dropouts 0 keep the reference's Sequential indices 0 and 3)."""

    def __init__(self, n_tokens: int, dim: int):
        super().__init__()
        hidden = int(0.5 * dim)
        self.patch_mixer = nn.Sequential(nn.Linear(n_tokens, hidden, bias=False), nn.GELU(), nn.Dropout(0.0),
                                         nn.Linear(hidden, n_tokens, bias=False), nn.Dropout(0.0))
        self.channel_mixer = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Dropout(0.0),
                                           nn.Linear(4 * dim, dim), nn.Dropout(0.0))
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.patch_mixer(self.norm1(x).transpose(1, 2)).transpose(1, 2)
        return x + self.channel_mixer(self.norm2(x))


class _Mixer(nn.Module):
    def __init__(self, n_tokens: int, dim: int):
        super().__init__()
        self.layers = nn.Sequential(_MixerLayer(n_tokens, dim))

    def forward(self, x: Tensor) -> Tensor:
        return self.layers(x)


class _Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class _UngroupLayer(nn.Module):
    """``FullAttnCatBlock``: points (queries) read the tokens (keys = values), then an FFN."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.norm_query = nn.LayerNorm(dim)
        self.norm_key = nn.LayerNorm(dim)
        self.attn = _Attention(dim, heads, bias=True)
        self.ffn = _Mlp(dim, 4 * dim)
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, points: Tensor, tokens: Tensor, keep: Tensor | None = None) -> Tensor:
        k = self.norm_key(tokens)
        x = self.attn(self.norm_query(points), k, k, keep) + points
        return self.ffn(self.norm2(x)) + x


class _GroupMixUngroup(nn.Module):
    """``GPBlock`` (depth 1, 4 + 4 heads, ffn ratio 4, qkv bias)."""

    def __init__(self, dim: int, n_tokens: int, text_dim: int, heads: int = 4):
        super().__init__()
        self.group_layer = _GroupLayer(dim, heads, text_dim)
        self.mixer = _Mixer(n_tokens, dim)
        self.un_group_layer = _UngroupLayer(dim, heads)

    def forward(self, tokens: Tensor, points: Tensor) -> Tensor:
        """tokens (B, L, text_dim), points (B, M, dim) -> points (B, M, dim). No mask: as PointRefer calls it."""
        g = self.group_layer(tokens, points)
        g = self.mixer(g) + g  # a second residual around the mixer, as the reference
        return self.un_group_layer(points, g)


class _DecoderLayer(nn.Module):
    """Post-norm ``TransformerDecoderLayer`` (ReLU, dropout 0)."""

    def __init__(self, dim: int, heads: int, ffn: int = 2048):
        super().__init__()
        self.self_attn = _Attention(dim, heads)
        self.multihead_attn = _Attention(dim, heads)
        self.linear1 = nn.Linear(dim, ffn)
        self.linear2 = nn.Linear(ffn, dim)
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.norm3 = nn.LayerNorm(dim)

    def forward(self, tgt: Tensor, memory: Tensor, keep: Tensor, query_pos: Tensor) -> Tensor:
        q = tgt + query_pos
        tgt = self.norm1(tgt + self.self_attn(q, q, tgt, keep))
        tgt = self.norm2(tgt + self.multihead_attn(tgt + query_pos, memory, memory))
        return self.norm3(tgt + self.linear2(F.relu(self.linear1(tgt))))


class _Decoder(nn.Module):
    def __init__(self, dim: int, heads: int, num_layers: int = 1):
        super().__init__()
        self.layers = nn.ModuleList(_DecoderLayer(dim, heads) for _ in range(num_layers))
        self.norm = nn.LayerNorm(dim)

    def forward(self, tgt: Tensor, memory: Tensor, keep: Tensor, query_pos: Tensor) -> Tensor:
        for layer in self.layers:
            tgt = layer(tgt, memory, keep, query_pos)
        return self.norm(tgt)


class _SwapAxes(nn.Module):
    def forward(self, x: Tensor) -> Tensor:
        return x.transpose(1, 2)


# ------------------------------------------------------------------------------------------------------ network
class PointRefer(nn.Module):
    """The reference network; state-dict names and shapes equal ``model/PointRefer.py``'s ``PointRefer``.

    ``text_encoder`` is a ``transformers`` ``RobertaModel`` (its ``config.hidden_size`` sizes ``text_resizer``).
    """

    def __init__(self, text_encoder: PreTrainedModel, *, emb_dim: int = 512, num_heads: int = 4, n_groups: int = 40,
                 N_p: int = 64, normal_channel: bool = False):
        super().__init__()
        self.emb_dim, self.num_heads, self.n_groups = emb_dim, num_heads, n_groups
        self.normal_channel = normal_channel
        extra = 3 if normal_channel else 0
        self.text_encoder = text_encoder
        hidden = int(text_encoder.config.hidden_size)
        self.text_resizer = nn.Sequential(nn.Linear(hidden, emb_dim), nn.LayerNorm(emb_dim, eps=1e-12))
        self.point_encoder = PointNet2Encoder(n_p=N_p, normal_channel=normal_channel)
        self.pos1d = nn.Parameter(torch.zeros(1, n_groups, emb_dim))
        nn.init.trunc_normal_(self.pos1d, std=0.2)
        self.gpb = _GroupMixUngroup(emb_dim, n_groups, emb_dim)
        self.decoder = _Decoder(emb_dim, num_heads)
        self.fp3 = FeaturePropagation(512 + emb_dim, [768, 512])
        self.fp2 = FeaturePropagation(832, [768, 512])
        self.fp1 = FeaturePropagation(518 + extra, [512, 512])
        self.pool = nn.AdaptiveAvgPool1d(1)  # unused, as in the reference
        self.out_head = nn.Sequential(nn.Linear(emb_dim, emb_dim // 8), _SwapAxes(), nn.BatchNorm1d(emb_dim // 8),
                                      nn.ReLU(), _SwapAxes(), nn.Linear(emb_dim // 8, 1))  # unused, as there

    def forward_text(self, input_ids: Tensor, attention_mask: Tensor) -> tuple[Tensor, Tensor]:
        """Token ids and int mask (B, n_groups) -> resized RoBERTa features (B, n_groups, emb_dim), bool mask."""
        if input_ids.dim() != 2 or input_ids.shape[1] != self.n_groups:
            raise ValueError(f"PointRefer: token ids must be (B, {self.n_groups}) (padded/truncated to n_groups, "
                             f"the mixer's width), got {tuple(input_ids.shape)}")
        if attention_mask.shape != input_ids.shape:
            raise ValueError(f"PointRefer: attention_mask {tuple(attention_mask.shape)} does not match the ids "
                             f"{tuple(input_ids.shape)}")
        hidden = self.text_encoder(input_ids=input_ids, attention_mask=attention_mask).last_hidden_state
        return self.text_resizer(hidden), attention_mask.bool()

    def forward_fusion(self, t_feat: Tensor, keep: Tensor, xyz: Tensor, *,
                       start_index: StartIndex | list[StartIndex] = None,
                       generator: torch.Generator | None = None) -> Tensor:
        """Text features (B, L, emb_dim), bool mask (B, L), points (B, 3, N) -> probabilities (B, N)."""
        l0, l1, l2, l3 = self.point_encoder(xyz, start_index=start_index, generator=generator)

        def gpb(feats: Tensor) -> Tensor:  # channel-first in and out, as the reference's transposes
            return self.gpb(t_feat, feats.transpose(1, 2)).transpose(1, 2)

        up = self.fp3(l2.xyz, l3.xyz, l2.points, gpb(l3.points))
        up = self.fp2(l1.xyz, l2.xyz, l1.points, gpb(up))
        up = self.fp1(l0.xyz, l1.xyz, torch.cat([l0.xyz, l0.points], 1), gpb(up))  # (B, 512, N)
        tokens = self.decoder(t_feat, up.transpose(1, 2), keep, self.pos1d)
        tokens = tokens * keep.unsqueeze(-1).to(tokens.dtype)
        logits = torch.einsum("blc,bcn->bln", tokens, up).sum(1) / keep.to(tokens.dtype).sum(1, keepdim=True)
        return torch.sigmoid(logits)

    def forward(self, input_ids: Tensor, attention_mask: Tensor, xyz: Tensor, *,
                start_index: StartIndex | list[StartIndex] = None,
                generator: torch.Generator | None = None) -> Tensor:
        """Token ids (B, n_groups), mask (B, n_groups), normalised points (B, 3, N) -> probabilities (B, N).

        ``start_index``/``generator`` go to the point encoder's farthest point sampling (None and None: three
        draws from torch's global generator, as the reference)."""
        t_feat, keep = self.forward_text(input_ids, attention_mask)
        return self.forward_fusion(t_feat, keep, xyz, start_index=start_index, generator=generator)


# --------------------------------------------------------------------------------------------------------- model
class PointReferModel:
    """The ``pointrefer`` GroundingModel (``inputs = {"text"}``): a :class:`PointRefer` network and its tokenizer.

    The official test's 3 passes (seeds 0, 1, 2) are ``affviz eval``'s protocol; the text features of the last
    questions are kept, so the passes after the first run the fusion only (RoBERTa is deterministic in eval mode).
    """

    inputs = frozenset({"text"})

    def __init__(self, net: PointRefer, tokenizer, *, name: str = NAME, checkpoint: Path | None = None):
        self.name = name
        self.net = net.eval().requires_grad_(False)
        self.tokenizer = tokenizer
        self.checkpoint = checkpoint
        self._text_cache: OrderedDict[str, tuple[Tensor, Tensor]] = OrderedDict()
        self._lock = threading.Lock()  # one forward at a time: modules and the tokenizer are shared

    # -- construction
    @classmethod
    def from_checkpoint(cls, checkpoint: str | Path, *, text_encoder: str | Path | None = None) -> PointReferModel:
        """A reference checkpoint + a RoBERTa folder (``text_encoder``, else ``$AFFVIZ_ROBERTA``)."""
        from affviz.models.checkpoints import load_weights, read_checkpoint
        from affviz.models.roberta import ENV_VAR, load_roberta, resolve_roberta_folder

        path = Path(checkpoint)
        folder = resolve_roberta_folder(text_encoder)  # before the (large) read: fail fast on a missing folder
        state = read_checkpoint(path)
        pos = state.get("pos1d")
        if pos is None or pos.dim() != 3:
            raise ModelError("the checkpoint has no 'pos1d' (1, n_groups, emb_dim) parameter", file=path,
                             fix="is this a checkpoint of PointRefer (LASO)?")
        roberta, tokenizer = load_roberta(folder)
        net = PointRefer(roberta, emb_dim=int(pos.shape[2]), n_groups=int(pos.shape[1]))
        hint = ("is this a checkpoint of PointRefer (LASO), saved by its train.py? If only text_encoder.* keys "
                f"differ, the config.json in {folder} (or ${ENV_VAR}) does not describe the checkpoint's RoBERTa "
                "(roberta-base: hidden 768, 12 layers, vocabulary 50265)")
        load_weights(net, state, file=path, model="PointRefer", fix=hint)
        return cls(net, tokenizer, name=NAME, checkpoint=path)

    @classmethod
    def random(cls, text_encoder: str | Path, *, n_groups: int = 40, seed: int = 0) -> PointReferModel:
        """The port with random weights (for tests and benchmarks): RoBERTa from ``text_encoder``'s config.json,
        everything initialised from ``seed`` without touching torch's global generator."""
        from affviz.models.roberta import load_roberta

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            roberta, tokenizer = load_roberta(text_encoder)
            net = PointRefer(roberta, n_groups=n_groups)
        return cls(net, tokenizer, name=f"{NAME}[random]")

    # -- inference
    def tokenize(self, texts: list[str]) -> tuple[Tensor, Tensor]:
        """Questions -> ids and mask (B, n_groups), as ``forward_text``: pad to max_length, truncate."""
        enc = self.tokenizer(list(texts), padding="max_length", truncation=True, max_length=self.net.n_groups,
                             return_tensors="pt")
        return enc["input_ids"], enc["attention_mask"]

    @torch.no_grad()
    def predict(self, points: np.ndarray, *, text: str | None = None, image=None, boxes=None, knowledge=None,
                seed: int = 0) -> np.ndarray:
        """points (N, 3) as stored + a question -> (N,) float32 probabilities.

        Normalised as LASO's dataset, resampled to 2048 points when N differs, eval mode, no gradients; the
        farthest point sampling starts are drawn from ``torch.Generator().manual_seed(seed)``."""
        if text is None or not str(text).strip():
            raise AffvizError("pointrefer needs a question", fix="pass text='Where would you grasp this mug?'")
        p = np.asarray(points)
        dtype = np.float64 if p.dtype == np.float64 else np.float32  # pc_normalize in the stored array's dtype
        xyz, idx, n = reference_points(p, seed=seed, dtype=dtype)
        with self._lock:
            feats = self._text_features(str(text))
            out = self.net.forward_fusion(*feats, xyz, generator=fps_generator(seed))[0]
        return spread_scores(out.numpy().astype(np.float32), points, idx, n)

    def _text_features(self, text: str) -> tuple[Tensor, Tensor]:
        """RoBERTa features of one question (1, n_groups, emb_dim) and its mask, kept for the last questions. Each
        question is encoded alone (batch of one), so its features do not depend on what else is asked."""
        feats = self._text_cache.get(text)
        if feats is None:
            feats = self.net.forward_text(*self.tokenize([text]))
            self._text_cache[text] = feats
            if len(self._text_cache) > _TEXT_CACHE:
                self._text_cache.popitem(last=False)
        else:
            self._text_cache.move_to_end(text)
        return feats

    @torch.no_grad()
    def predict_batch(self, points: list[np.ndarray], queries: list[dict], seeds: list[int]) -> list[np.ndarray]:
        """``predict`` of each item: the fusion runs once on the stacked 2048-point clouds, each with the starts
        its own seed draws (:func:`affviz.models.reference.fps_starts`); questions are encoded one at a time."""
        texts = [q.get("text") for q in queries]
        if any(t is None or not str(t).strip() for t in texts):
            raise AffvizError("pointrefer needs a question", fix="pass text='Where would you grasp this mug?'")
        prepared = []
        for p, s in zip(points, seeds):
            p = np.asarray(p)
            prepared.append(reference_points(p, seed=s, dtype=np.float64 if p.dtype == np.float64 else np.float32))
        enc = self.net.point_encoder
        starts: list[StartIndex] = list(fps_starts(seeds, (N_POINTS, enc.sa1.npoint, enc.sa2.npoint)))
        with self._lock:
            feats = [self._text_features(str(t)) for t in texts]
            t_feat = torch.cat([f[0] for f in feats])
            keep = torch.cat([f[1] for f in feats])
            probs = self.net.forward_fusion(t_feat, keep, torch.cat([x for x, _, _ in prepared]),
                                            start_index=starts)
        scores = probs.numpy().astype(np.float32)
        return [spread_scores(scores[b], points[b], idx, n) for b, (_, idx, n) in enumerate(prepared)]


@register_model(NAME)
def create(checkpoint: str | Path | None = None, *, text_encoder: str | Path | None = None,
           **kw) -> PointReferModel:
    """PointRefer from a reference checkpoint (required: no weights ship with affviz) and a RoBERTa folder."""
    from affviz.models.roberta import ENV_VAR

    if kw:
        raise ModelError(f"pointrefer does not take {', '.join(sorted(kw))}", fix="options: checkpoint, text_encoder")
    if checkpoint is None:
        raise ModelError("pointrefer needs a checkpoint trained with the LASO code (none ships with affviz)",
                         fix="give it as --model pointrefer=PATH/TO/ckpt.pt (create_model('pointrefer', "
                             "checkpoint=...)), and the RoBERTa folder (config.json + tokenizer files) as "
                             f"--text-encoder FOLDER or ${ENV_VAR}")
    return PointReferModel.from_checkpoint(checkpoint, text_encoder=text_encoder)
