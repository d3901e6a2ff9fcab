"""``great``: a faithful CPU port of GREAT (Shao et al., CVPR 2025; PIADv2) that loads the reference checkpoints.

Read from ``yawen-shao/GREAT_code``: ``model/GREAT.py`` (network), ``model/pointnet2_utils.py`` (the classic
PointNet++, here :mod:`affviz.models.pointnet2`), ``data_utils/dataset_PIAD_GREAT.py`` (test-time image and point
preprocessing, hk/ok lines), ``evalization.py`` / ``train.py`` (eval mode, no grad, ``seed_torch(42)``, a
DDP-wrapped model saved as ``{'model', 'optimizer', 'Epoch'}``). ``model/MHACoT.py`` is not part of the network: it
is the InternVL chain-of-thought script that wrote the hk/ok knowledge text. Our own code; state-dict names and
shapes equal the reference's, so ``torch.load(ckpt)['model']`` loads strictly once ``module.`` is stripped and
``*position_ids`` dropped (:func:`affviz.models.checkpoints.read_checkpoint`).

Network (``GREAT``): ``img_encoder.model`` ResNet-18 -> (B, 512, 7, 7) = 49 image tokens; ``point_encoder`` sa1..sa3;
``text_encoder`` (RoBERTa ``text_encoder.text_encoder`` + ``text_resizer`` Linear hidden -> 512, LayerNorm eps
1e-12) on the **human knowledge**: the hk line split on ``,``, the phrases of one sample tokenised together
(padding to the longest phrase), ``pooler_output`` -> (B, 3, 512); ``text_encoder2`` (a second RoBERTa + resizer)
on the **object knowledge** sentences of the batch (padding to the longest, truncation at 512) -> (B, 1, 512);
``affordance_dictionary_fusion`` (cross-attention between hk and ok, then ``h_atten`` / ``o_atten`` self-attention);
``img_text_fusion`` (hk tokens mapped 3 -> 24 -> 49 along the token axis by ``reshape``, concatenated with the 49
image tokens on channels, Conv1d 1024 -> 512 + BN + ReLU); ``decoder``: ``cmff`` fuses the ok token with the 64 sa3
point features, fp3 / fp2 / fp1, the 49 fused image tokens mapped 49 -> 392 -> **2048** by ``decoder.reshape`` and
concatenated with the 2048 point features, ``fusion`` Conv1d 1024 -> 512, ``out_head`` (512 -> 64, BN, ReLU,
64 -> 1), sigmoid.

Traps reproduced:

- GREAT's ``Cross_Attention``: each side's keys **and values** are the other side's projections with the query
  side's own projected queries prepended (``cat(hk_q, proj_ok(ok))``); logits x proj_dim^-0.5; one LayerNorm shared
  by both outputs; self-attention logits / sqrt(hidden) (not head_dim).
- ``cmff.fc`` ends in a BatchNorm1d without ReLU and is added as a residual; ``cmff.norm1`` / ``norm2`` are in the
  state dict but unused; ``cmff.fusion`` is assigned twice in the reference (only the second one exists).
- ``decoder.reshape`` is a Linear over the **point index** (49 -> 392 -> 2048): the image side of every point depends
  on the point's position in the array, not on its coordinates, so the network only runs on exactly 2048 points
  and their order matters. ``predict`` keeps the stored order (a seeded subset, in order, for larger clouds; smaller
  ones are tiled).
- ``img_text_fusion.reshape`` is a Linear over the phrase axis: exactly 3 hk phrases per image.
- RoBERTa is frozen in training but saved in the checkpoint, pooler included (``from_pretrained('roberta-base')``
  initialises the pooler randomly, and the two encoders got different ones): only ``config.json`` and the tokenizer
  are needed here (:mod:`affviz.models.roberta`); the weights come from the checkpoint.
- ``pc_normalize`` runs in the .npy's dtype (then ``.float()``): ``predict`` normalises in the given array's dtype
  (float64 stays float64, anything else float32). Image: PIL ``resize((224, 224))`` (bicubic), ``ToTensor``,
  ImageNet mean/std — as PIAD.
- Farthest point sampling draws ``torch.randint(0, N, (B,))`` per SA layer (sa1, sa2, sa3) — the only random draws:
  ``predict(..., seed=s)`` draws them from ``torch.Generator().manual_seed(s)``, equal to the reference after
  ``torch.manual_seed(s)`` at batch size 1 (``evalization.py`` seeds 42, but its DataLoader
  draws a worker seed from the same generator before the first batch, and it runs DDP-sharded batches of 16).

Not reproduced: the global ``device = cuda if available`` (tensors follow the module's device); hk phrases are
truncated at 512 tokens (the reference would crash on longer ones).
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from affviz.core.errors import AffvizError
from affviz.models.iagnet import InherentRelation, _SwapAxes, reference_image
from affviz.models.reference import N_POINTS, fps_generator, randomise_batchnorm, reference_points
from affviz.models.pointnet2 import FeaturePropagation, PointNet2Encoder, StartIndex
from affviz.models.registry import ModelError, register_model
from affviz.models.resnet import ImgEncoder

if TYPE_CHECKING:
    from transformers import PreTrainedModel

__all__ = ["GREAT", "GREATModel", "create", "N_PHRASES"]

NAME = "great"
N_PHRASES = 3
N_IMAGE_TOKENS = 49
_TEXT_CACHE = 256  # knowledge pairs whose (frozen) text features are kept


class GREATCrossAttention(nn.Module):
    """GREAT's ``Cross_Attention``: ``proj_{hq,oq,hk,hv,ok,ov}`` + one shared ``layernorm``."""

    def __init__(self, emb_dim: int = 512, proj_dim: int = 512):
        super().__init__()
        self.proj_hq = nn.Linear(emb_dim, proj_dim)
        self.proj_oq = nn.Linear(emb_dim, proj_dim)
        self.proj_hk = nn.Linear(emb_dim, proj_dim)
        self.proj_hv = nn.Linear(emb_dim, proj_dim)
        self.proj_ok = nn.Linear(emb_dim, proj_dim)
        self.proj_ov = nn.Linear(emb_dim, proj_dim)
        self.scale = proj_dim ** -0.5
        self.layernorm = nn.LayerNorm(emb_dim)

    def forward(self, hk: Tensor, ok: Tensor) -> tuple[Tensor, Tensor]:
        """hk (B, L_h, C), ok (B, L_o, C) -> (B, L_h, C), (B, L_o, C)."""
        hk_q, ok_q = self.proj_hq(hk), self.proj_oq(ok)
        # Keys and values of each side start with the other side's own queries (the reference's cat order).
        ok_k = torch.cat([hk_q, self.proj_ok(ok)], 1)
        ok_v = torch.cat([hk_q, self.proj_ov(ok)], 1)
        hk_k = torch.cat([ok_q, self.proj_hk(hk)], 1)
        hk_v = torch.cat([ok_q, self.proj_hv(hk)], 1)
        i1 = torch.bmm(torch.softmax(torch.bmm(hk_q, ok_k.transpose(1, 2)) * self.scale, dim=-1), ok_v)
        i2 = torch.bmm(torch.softmax(torch.bmm(ok_q, hk_k.transpose(1, 2)) * self.scale, dim=-1), hk_v)
        return self.layernorm(hk + i1), self.layernorm(ok + i2)


class AffordanceDictionaryFusion(nn.Module):
    """``affordance_dictionary_fusion``: cross-attention hk <-> ok, then self-attention on each side."""

    def __init__(self, emb_dim: int = 512, proj_dim: int = 512, heads: int = 4):
        super().__init__()
        self.cross_atten = GREATCrossAttention(emb_dim, proj_dim)
        self.h_atten = InherentRelation(emb_dim, heads)  # the reference's Self_Attention: the same layer
        self.o_atten = InherentRelation(emb_dim, heads)

    def forward(self, f_hk: Tensor, f_ok: Tensor) -> tuple[Tensor, Tensor]:
        h, o = self.cross_atten(f_hk, f_ok)
        return self.h_atten(h), self.o_atten(o)


class ImgTextFusion(nn.Module):
    """``img_text_fusion``: hk tokens 3 -> 24 -> 49 (``reshape``), concat with the image tokens, Conv1d fusion."""

    def __init__(self, emb_dim: int = 512):
        super().__init__()
        self.fusion = nn.Sequential(nn.Conv1d(2 * emb_dim, emb_dim, 1), nn.BatchNorm1d(emb_dim), nn.ReLU())
        self.reshape = nn.Sequential(nn.Linear(N_PHRASES, N_PHRASES * 8), _SwapAxes(), nn.BatchNorm1d(N_PHRASES * 8),
                                     nn.ReLU(), _SwapAxes(), nn.Linear(N_PHRASES * 8, N_IMAGE_TOKENS))

    def forward(self, f_i: Tensor, t_h: Tensor) -> Tensor:
        """f_i (B, C, 49), t_h (B, 3, C) -> (B, C, 49)."""
        return self.fusion(torch.cat([f_i, self.reshape(t_h.transpose(1, 2))], 1))


class CrossModalFeatureFusion(nn.Module):
    """``Cross_Modal_Feature_Fusion`` (``decoder.cmff``): the ok token and the sa3 point features."""

    def __init__(self, emb_dim: int = 512, proj_dim: int = 512):
        super().__init__()
        self.cross_atten1 = GREATCrossAttention(emb_dim, proj_dim)
        self.fusion = nn.Sequential(nn.Conv1d(2 * emb_dim, emb_dim, 1), nn.BatchNorm1d(emb_dim), nn.ReLU())
        self.fc = nn.Sequential(nn.Linear(emb_dim, emb_dim // 2), _SwapAxes(), nn.BatchNorm1d(emb_dim // 2), nn.ReLU(),
                                _SwapAxes(), nn.Linear(emb_dim // 2, emb_dim), _SwapAxes(), nn.BatchNorm1d(emb_dim),
                                _SwapAxes())
        self.norm1 = nn.LayerNorm(emb_dim)  # in the state dict, never used (as the reference)
        self.norm2 = nn.LayerNorm(emb_dim)

    def forward(self, f_t: Tensor, f_p: Tensor) -> Tensor:
        """f_t (B, 1, C) object knowledge, f_p (B, N_p, C) -> (B, C, N_p)."""
        n_p = f_p.shape[1]
        f_to, f_po = self.cross_atten1(f_t, f_p)
        f_to = f_to + self.fc(f_to)
        f_po = f_po + self.fc(f_po)
        pooled = F.adaptive_avg_pool1d(f_to.transpose(1, 2), 1)  # (B, C, 1)
        return self.fusion(torch.cat([f_po.transpose(1, 2), pooled.repeat(1, 1, n_p)], 1))


class GREATDecoder(nn.Module):
    """GREAT's ``Decoder`` (``decoder.{fp3,fp2,fp1,cmff,out_head,reshape,fusion}``)."""

    def __init__(self, *, emb_dim: int = 512, proj_dim: int = 512, extra_channels: int = 0):
        super().__init__()
        self.fp3 = FeaturePropagation(512 + emb_dim, [768, 512])
        self.fp2 = FeaturePropagation(832, [768, 512])
        self.fp1 = FeaturePropagation(518 + extra_channels, [512, 512])
        self.cmff = CrossModalFeatureFusion(emb_dim, proj_dim)
        self.out_head = nn.Sequential(nn.Linear(emb_dim, emb_dim // 8), _SwapAxes(), nn.BatchNorm1d(emb_dim // 8),
                                      nn.ReLU(), _SwapAxes(), nn.Linear(emb_dim // 8, 1))
        self.reshape = nn.Sequential(nn.Linear(N_IMAGE_TOKENS, N_IMAGE_TOKENS * 8), _SwapAxes(),
                                     nn.BatchNorm1d(N_IMAGE_TOKENS * 8), nn.ReLU(), _SwapAxes(),
                                     nn.Linear(N_IMAGE_TOKENS * 8, N_POINTS))
        self.fusion = nn.Sequential(nn.Conv1d(2 * emb_dim, emb_dim, 1), nn.BatchNorm1d(emb_dim), nn.ReLU())

    def forward(self, t_o: Tensor, i_h: Tensor, levels) -> Tensor:
        """t_o (B, 1, C), i_h (B, C, 49) fused image tokens -> probabilities (B, 2048)."""
        l0, l1, l2, l3 = levels
        top = self.cmff(t_o, l3.points.transpose(1, 2))
        up = self.fp3(l2.xyz, l3.xyz, l2.points, top)
        up = self.fp2(l1.xyz, l2.xyz, l1.points, up)
        up = self.fp1(l0.xyz, l1.xyz, torch.cat([l0.xyz, l0.points], 1), up)  # (B, 512, N)
        if up.shape[2] != N_POINTS:
            raise ValueError(f"GREAT runs on exactly {N_POINTS} points (decoder.reshape maps the 49 image tokens "
                             f"to {N_POINTS} point slots), got {up.shape[2]}")
        f_img = self.reshape(i_h)  # (B, C, 2048): a Linear over the point index
        fused = self.fusion(torch.cat([f_img, up], 1))
        return torch.sigmoid(self.out_head(fused.transpose(1, 2))).squeeze(-1)


class TextEncoder(nn.Module):
    """``Text_Encoder`` / ``Text_Encoder2``: ``text_encoder`` (a transformers RobertaModel) + ``text_resizer``
    (Linear hidden -> emb_dim, LayerNorm eps 1e-12) on ``pooler_output``. The tokenizer is kept outside the
    state dict, as in the reference."""

    def __init__(self, roberta: PreTrainedModel, tokenizer, emb_dim: int = 512):
        super().__init__()
        self.text_encoder = roberta
        self.text_resizer = nn.Sequential(nn.Linear(int(roberta.config.hidden_size), emb_dim),
                                          nn.LayerNorm(emb_dim, eps=1e-12))
        self.tokenizer = tokenizer

    def pooled(self, texts: list[str], *, truncation_length: int = 512) -> Tensor:
        """Strings -> resized ``pooler_output`` (len(texts), emb_dim), padded to the longest, truncated."""
        device = self.text_resizer[0].weight.device
        enc = self.tokenizer(list(texts), padding="longest", truncation=True, max_length=truncation_length,
                             return_tensors="pt")
        out = self.text_encoder(input_ids=enc["input_ids"].to(device),
                                attention_mask=enc["attention_mask"].to(device))
        return self.text_resizer(out.pooler_output)


def split_human_knowledge(hk, *, who: str = "GREAT") -> list[str]:
    """An hk line (str) or its phrases -> exactly 3 phrases, split on ``,`` as GREAT's ``Text_Encoder``; ``who``
    names the model in the error."""
    line = hk if isinstance(hk, str) else ",".join(str(p) for p in hk)
    phrases = line.split(",")
    if len(phrases) != N_PHRASES:
        raise AffvizError(f"{who} needs exactly {N_PHRASES} comma-separated human-knowledge phrases, got "
                          f"{len(phrases)}: {line!r}",
                          fix="give knowledge={'human': [3 phrases without commas], 'object': sentence}")
    return phrases


class GREAT(nn.Module):
    """GREAT with the reference's state-dict names. ``forward(img, xyz, text_human, text_object)`` -> (B, 2048)."""

    def __init__(self, roberta_hk: PreTrainedModel, roberta_ok: PreTrainedModel, tokenizer, *, n_p: int = 64,
                 emb_dim: int = 512, proj_dim: int = 512, num_heads: int = 4, normal_channel: bool = False):
        super().__init__()
        if emb_dim != 512:
            raise ValueError("GREAT's emb_dim must be 512 (the ResNet-18 and PointNet++ widths)")
        self.emb_dim = emb_dim
        self.normal_channel = normal_channel
        self.img_encoder = ImgEncoder()
        self.point_encoder = PointNet2Encoder(n_p=n_p, normal_channel=normal_channel)
        self.text_encoder = TextEncoder(roberta_hk, tokenizer, emb_dim)
        self.text_encoder2 = TextEncoder(roberta_ok, tokenizer, emb_dim)
        self.affordance_dictionary_fusion = AffordanceDictionaryFusion(emb_dim, proj_dim, num_heads)
        self.img_text_fusion = ImgTextFusion(emb_dim)
        self.decoder = GREATDecoder(emb_dim=emb_dim, proj_dim=proj_dim, extra_channels=3 if normal_channel else 0)

    def encode_knowledge(self, text_human: Sequence[str], text_object: Sequence[str]) -> tuple[Tensor, Tensor]:
        """hk lines (B,) and ok sentences (B,) -> T_h (B, 3, C), T_o (B, 1, C)."""
        # Each sample's phrases are tokenised together (padding to the longest of its 3), as the reference.
        t_h = torch.stack([self.text_encoder.pooled(split_human_knowledge(h)) for h in text_human])
        t_o = self.text_encoder2.pooled([str(o) for o in text_object]).unsqueeze(1)
        return t_h, t_o

    def forward(self, img: Tensor, xyz: Tensor, text_human: Sequence[str] | None = None,
                text_object: Sequence[str] | None = None, *, encoded: tuple[Tensor, Tensor] | None = None,
                start_index: StartIndex | Sequence[StartIndex] = None,
                generator: torch.Generator | None = None) -> Tensor:
        """img (B, 3, 224, 224) normalised, xyz (B, 3, 2048) normalised, B hk lines and B ok sentences (or
        ``encoded`` = :meth:`encode_knowledge` of them) -> (B, 2048) probabilities. FPS starts: ``start_index`` or
        drawn from ``generator`` (None: the global generator, as the reference)."""
        B = img.shape[0]
        if encoded is None and (text_human is None or text_object is None or len(text_human) != B
                                or len(text_object) != B):
            raise ValueError(f"GREAT: {B} images; give one hk line and one ok sentence per sample")
        f_i = self.img_encoder(img).reshape(B, self.emb_dim, -1)  # (B, 512, 49)
        levels = self.point_encoder(xyz, start_index=start_index, generator=generator)
        if encoded is None:
            assert text_human is not None and text_object is not None  # checked above
            encoded = self.encode_knowledge(text_human, text_object)
        t_h, t_o = encoded
        t_h_, t_o_ = self.affordance_dictionary_fusion(t_h, t_o)
        i_h = self.img_text_fusion(f_i, t_h_)
        return self.decoder(t_o_, i_h, levels)


# --------------------------------------------------------------------------------------- the GroundingModel
def _knowledge(knowledge) -> tuple[str, str]:
    if not isinstance(knowledge, Mapping) or knowledge.get("human") is None or knowledge.get("object") is None:
        raise AffvizError("GREAT needs the task's knowledge text (PIADv2's hk/ok lines)",
                          fix="pass knowledge={'human': [3 phrases], 'object': 'object knowledge sentence'}")
    human = knowledge["human"]
    return ",".join(split_human_knowledge(human)), str(knowledge["object"])


class GREATModel:
    """The ``great`` GroundingModel (``inputs = {"image", "knowledge"}``; GREAT reads no boxes)."""

    inputs = frozenset({"image", "knowledge"})

    def __init__(self, net: GREAT, *, name: str = NAME, checkpoint: str | Path | None = None):
        if net.normal_channel:
            raise ModelError("this GREAT checkpoint expects normals (normal_channel=True); affviz points are xyz "
                             "only", file=checkpoint)
        self.name = name
        self.net = net.eval().requires_grad_(False)
        self.checkpoint = Path(checkpoint) if checkpoint is not None else None
        self._lock = threading.Lock()  # one forward at a time: modules and the tokenizer are shared
        # Both RoBERTas are frozen: the knowledge features of a task are the same for every seed and call.
        self._text_cache: OrderedDict[tuple[str, str, str], tuple[Tensor, Tensor]] = OrderedDict()

    @classmethod
    def from_checkpoint(cls, checkpoint: str | Path, *, text_encoder: str | Path | None = None,
                        **config) -> GREATModel:
        """A reference checkpoint (DDP keys; ``module.`` stripped) + a RoBERTa folder (``text_encoder``, else
        ``$AFFVIZ_ROBERTA``: config.json + tokenizer files; the weights come from the checkpoint)."""
        from affviz.models.checkpoints import load_weights, read_checkpoint
        from affviz.models.roberta import ENV_VAR, load_roberta, resolve_roberta_folder

        path = Path(checkpoint)
        folder = resolve_roberta_folder(text_encoder)  # fail fast, before the (large) read
        state = read_checkpoint(path)
        w = state.get("point_encoder.sa1.conv_blocks.0.0.weight")
        if isinstance(w, Tensor) and w.dim() == 4 and "normal_channel" not in config:
            config["normal_channel"] = int(w.shape[1]) == 9
        roberta_hk, tokenizer = load_roberta(folder)
        roberta_ok, _ = load_roberta(folder)
        net = GREAT(roberta_hk, roberta_ok, tokenizer, **config)
        hint = ("is this a checkpoint of GREAT (PIADv2), saved by its train.py? If only text_encoder*.text_encoder.* "
                f"keys differ, the config.json in {folder} (or ${ENV_VAR}) does not describe the checkpoint's "
                "RoBERTa (roberta-base: hidden 768, 12 layers, vocabulary 50265)")
        load_weights(net, state, file=path, model="GREAT", fix=hint)
        return cls(net, checkpoint=path)

    @classmethod
    def random(cls, text_encoder: str | Path, *, seed: int = 0, **config) -> GREATModel:
        """The port with random weights (tests, benchmarks): RoBERTa from ``text_encoder``'s config.json, every
        weight drawn from ``seed`` without touching torch's global generator."""
        from affviz.models.roberta import load_roberta

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            roberta_hk, tokenizer = load_roberta(text_encoder)
            roberta_ok, _ = load_roberta(text_encoder)
            net = GREAT(roberta_hk, roberta_ok, tokenizer, **config)
        randomise_batchnorm(net, torch.Generator().manual_seed(seed + 1))
        return cls(net, name=f"{NAME}[random]")

    @torch.no_grad()
    def predict(self, points: np.ndarray, *, text=None, image=None, boxes=None, knowledge=None,
                seed: int = 0) -> np.ndarray:
        """points (N, 3) as stored + image (H, W, 3) + knowledge {"human": [3 phrases], "object": sentence}
        -> (N,) float32 probabilities (boxes are not used by GREAT)."""
        from affviz.models.grounding import spread_scores

        if image is None:
            raise AffvizError("GREAT needs an interaction image", fix="pass image=(H, W, 3) uint8 RGB")
        hk, ok = _knowledge(knowledge)
        p = np.asarray(points)
        dtype = np.float64 if p.dtype == np.float64 else np.float32  # pc_normalize in the .npy's own dtype
        xyz, idx, n = reference_points(p, seed=seed, dtype=dtype)
        img = reference_image(image)[None]
        device = next(self.net.decoder.parameters()).device  # wherever the caller moved the network
        with self._lock:
            key = (hk, ok, str(device))
            encoded = self._text_cache.get(key)
            if encoded is None:
                encoded = self.net.encode_knowledge([hk], [ok])
                self._text_cache[key] = encoded
                if len(self._text_cache) > _TEXT_CACHE:
                    self._text_cache.popitem(last=False)
            else:
                self._text_cache.move_to_end(key)
            probs = self.net(img.to(device), xyz.to(device), encoded=encoded, generator=fps_generator(seed))
        return spread_scores(probs[0].cpu().numpy().astype(np.float32), points, idx, n)


_OPTIONS = ("n_p", "proj_dim", "num_heads")


@register_model(NAME)
def create(checkpoint: str | Path | None = None, *, text_encoder: str | Path | None = None, **kw) -> GREATModel:
    """GREAT (PIADv2; image + human/object knowledge), a port of yawen-shao/GREAT_code; needs its checkpoint."""
    from affviz.models.roberta import ENV_VAR

    unknown = sorted(set(kw) - set(_OPTIONS))
    if unknown:
        raise ModelError(f"great does not take {', '.join(unknown)}",
                         fix=f"options: checkpoint, text_encoder, {', '.join(_OPTIONS)} (the reference's constructor "
                             "arguments)")
    if checkpoint is None:
        raise ModelError("great is a port of the reference GREAT and needs its trained weights (none ship with "
                         "affviz)", fix="give the checkpoint saved by GREAT's train.py: --model great=PATH/TO/"
                                        "best_seen.pt (create_model('great', checkpoint=...)), and the RoBERTa "
                                        f"folder (config.json + tokenizer files) as --text-encoder FOLDER or "
                                        f"${ENV_VAR}")
    return GREATModel.from_checkpoint(checkpoint, text_encoder=text_encoder, **kw)
