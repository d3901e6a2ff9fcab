"""``iagnet-2d``: IAG-Net for images (Qu et al., "Multimodal Attention-Based Instruction-Following Part-Level
Affordance Grounding", Appl. Sci. 14(11) 4696, 2024), re-implemented from the paper (§3, §4.2).

The authors' code is not public: ``github.com/WenQu-NEU/Affordance-Grounding-Dataset`` holds only a README. Every
layer below is one the paper names; where the paper is silent, the choice made here is marked **chosen**. No
reference checkpoint exists, so nothing here can be checked against the authors' outputs.

Inputs: an RGB image and an instruction ("Use the knife to cut"); output: a per-pixel probability mask at the
image's own size. The image is resized to ``input_size`` x ``input_size`` (the paper: 512 x 512, aspect not kept),
normalised with the ImageNet mean/std (**chosen**: the usual ResNet input), and the logits are resized back
(bilinear) to the image's size before the sigmoid.

Parts (paper -> here):

- **Visual encoder** (§3.3): ResNet-50, multi-level features Res_1..Res_4 = the outputs of ``layer1..layer4``
  (strides 4, 8, 16, 32; 256, 512, 1024, 2048 channels). :class:`ResNet50` has torchvision's state-dict names
  (``conv1, bn1, layer1..4`` of ``Bottleneck`` s with the stride on the 3x3 conv, ``downsample.{0,1}``, ``fc``),
  so torchvision's ImageNet ``resnet50`` file loads strictly (``backbone=PATH``; the paper does not say how the
  backbone is initialised: ImageNet is **chosen** when a file is given, torchvision's random init otherwise).
  ``base_width`` / ``blocks`` shrink it for tests only.
- **Language encoder** (§3.3): BERT's last hidden state F_w (t x d), a ``transformers.BertModel`` built from a
  folder the user names (``bert=FOLDER`` / ``--bert`` / ``$AFFVIZ_BERT``: ``config.json``, the tokenizer's
  ``vocab.txt`` or ``tokenizer.json``, and for a fresh training the weights ``model.safetensors`` or
  ``pytorch_model.bin``); nothing is downloaded. Fine-tuned with the rest (**chosen**; ``freeze_bert=True``
  freezes it), so a trained checkpoint holds BERT's weights and loading one needs only the config and tokenizer.
  Instructions are padded / truncated to ``n_tokens`` (**chosen**: 20) because Eq. (2) concatenates all words.
- **Sentence-level fusion** (§3.4, Eqs. 2-3): F_gt = [f_1, ..., f_t] (padding zeroed, flattened), F_m =
  [ReLU(Res_4 W_v), ReLU(F_gt W_t)] with W_v a 1x1 conv and W_t a Linear to ``dim`` (**chosen**: 512, which puts
  the parameters besides BERT at 44.3 M, without ResNet's unused ``fc``, nearest the paper's Table 5, 42.35 M — a
  count that evidently leaves BERT-base's 110 M out; 256 would give 31.1 M); the sentence vector is tiled over
  Res_4's grid and concatenated along channels.
- **MH-VSMA** (§3.4, Eqs. 4-6, 5 heads as §4.5): each head = MA(VSA(CA(F_m))), every head with its own weights
  and the same rates (**chosen**: the paper does not say how heads differ). CA: CBAM channel attention (shared
  MLP, reduction 16 as CBAM, on average- and max-pooled F_m, sigmoid of the sum). VSA: channel max and mean maps
  -> atrous 3x3 convs at rates ``rates`` (**chosen**: 1, 2, 4, 6 — ASPP's 6/12/18 exceed Res_4's 16 x 16 grid; 4
  channels each) concatenated -> 1x1 conv -> sigmoid (as CBAM) -> times F_m. MA (the paper gives no formula,
  **chosen**): a Linear on the pooled visual and sentence halves gives two logits, softmax over the two modalities,
  each half scaled by its weight. F_s = conv1x1 of the concatenated heads (+ BN + ReLU, **chosen**).
- **Task-specific context** (§3.5, Eqs. 7-8): word features [f_i, p_i] with a learned position embedding p_i
  (**chosen**: 64-d) -> an L-layer GNN over the instruction's dependency graph (**chosen**: GCN, D^-1/2 (A + I)
  D^-1/2, L = 2, ReLU) -> an MLP (dim -> dim/2 -> 3) -> softmax s_i over (action, object, unnecessary) ->
  f_c = sum_i (s_i1 + s_i2) h_i^L over real tokens; F_tc = conv1x1([Res_1, f_c tiled]) (+ BN + ReLU, **chosen**).
  The parser (the paper does not name one) comes from the user as with BERT: ``parser=FOLDER`` (a spaCy pipeline
  folder, needs the ``spacy`` package) or a callable ``text -> (words, heads)`` (head index per word, the root its
  own head). Sub-word tokens of one word are linked to each other and to the tokens of their head word. Without a
  parser the graph is the token chain (each token linked to its neighbours) — weaker than the paper.
- **Part-level grounding** (§3.6, Eq. 9): "upsample after fusion": F_s resized (bilinear) to F_tc's stride-4 grid,
  concatenated, conv3x3 + BN + ReLU, then deconvolutions (ConvTranspose 4x4 stride 2 + BN + ReLU, twice: stride 4
  -> 1) and a 1x1 conv to one logit per pixel (**chosen** widths dim/2, dim/4).
- **Loss** (§3.7): binary cross-entropy per pixel, here the mean over pixels (the paper writes a sum; the mean only
  rescales the learning rate) on the mask resized to ``input_size``.
- **Training** (§4.2.1): SGD, momentum 0.9, weight decay 1e-4, initial lr 1e-3 with polynomial decay (**chosen**:
  power 0.9, per step, as DeepLab [70, 74]). Batch size, epochs and augmentation are not given (**chosen**: 8,
  30, none). Images are read per batch (a dataset at 512 x 512 does not fit in memory).

Deterministic for a seed on one machine (``train_iagnet2d`` forks the global generators and restores them).
"""
from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from affviz.core.errors import AffvizError
from affviz.core.sample import Sample
from affviz.models.actionability import seeded
from affviz.models.picture import PictureModel, sample_picture
from affviz.models.resnet import ResNet50
from affviz.models.registry import ModelError, register_model

__all__ = ["NAME", "DEFAULTS", "VSMAHead", "TaskContext", "IAGNet2D", "IAGNet2DModel",
           "resolve_bert_folder", "load_bert", "load_parser", "token_graph", "dataset_items", "train_iagnet2d",
           "train_iagnet2d_dataset", "create", "main", "ENV_VAR"]

NAME = "iagnet-2d"
ENV_VAR = "AFFVIZ_BERT"
DEFAULTS: dict = {"base_width": 64, "blocks": [3, 4, 6, 3], "dim": 512, "n_tokens": 20, "heads": 5,
                  "rates": [1, 2, 4, 6], "reduction": 16, "gnn_layers": 2, "pos_dim": 64, "input_size": 512}
_MEAN = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1)
_STD = torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)
Parser = Callable[[str], tuple[Sequence[str], Sequence[int]]]


def _conv_bn_relu(in_ch: int, out_ch: int, k: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, k, padding=k // 2, bias=False), nn.BatchNorm2d(out_ch), nn.ReLU())


# --------------------------------------------------------------------------------------------- MH-VSMA
class VSMAHead(nn.Module):
    """One varied-scale multimodal attention head: MA(VSA(CA(F_m))) on F_m = [visual (dim), sentence (dim)]."""

    def __init__(self, dim: int, rates: Sequence[int], reduction: int = 16):
        super().__init__()
        ch = 2 * dim
        hidden = max(ch // reduction, 1)
        self.channel_mlp = nn.Sequential(nn.Conv2d(ch, hidden, 1, bias=False), nn.ReLU(),
                                         nn.Conv2d(hidden, ch, 1, bias=False))
        self.atrous = nn.ModuleList(nn.Conv2d(2, 4, 3, padding=int(r), dilation=int(r)) for r in rates)
        self.spatial = nn.Conv2d(4 * len(rates), 1, 1)
        self.modality = nn.Linear(ch, 2)
        self.dim = dim

    def forward(self, fm: Tensor) -> Tensor:
        # CA (CBAM): shared MLP on average- and max-pooled features
        mlp = self.channel_mlp
        ca = torch.sigmoid(mlp(F.adaptive_avg_pool2d(fm, 1)) + mlp(F.adaptive_max_pool2d(fm, 1)))
        x = fm * ca
        # VSA: atrous convs at several rates on [max, mean] over channels
        pooled = torch.cat([x.amax(1, keepdim=True), x.mean(1, keepdim=True)], 1)
        sa = torch.sigmoid(self.spatial(torch.cat([conv(pooled) for conv in self.atrous], 1)))
        x = x * sa
        # MA: one weight per modality (softmax over the two halves)
        wm = torch.softmax(self.modality(x.mean((2, 3))), -1)  # (B, 2)
        vis, txt = x[:, :self.dim], x[:, self.dim:]
        return torch.cat([vis * wm[:, 0, None, None, None], txt * wm[:, 1, None, None, None]], 1)


# --------------------------------------------------------------------------------------- task context
class TaskContext(nn.Module):
    """§3.5: [f_i, p_i] -> GCN (L layers) -> MLP -> soft (action, object, unnecessary) -> f_c (B, dim)."""

    def __init__(self, text_dim: int, dim: int, n_tokens: int, pos_dim: int, layers: int):
        super().__init__()
        self.position = nn.Embedding(n_tokens, pos_dim)
        dims = [text_dim + pos_dim] + [dim] * max(int(layers), 1)
        self.gnn = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.classifier = nn.Sequential(nn.Linear(dim, dim // 2), nn.ReLU(), nn.Linear(dim // 2, 3))

    def forward(self, words: Tensor, mask: Tensor, adj: Tensor) -> tuple[Tensor, Tensor]:
        """words (B, L, d), mask (B, L) bool, adj (B, L, L) normalised -> f_c (B, dim), s (B, L, 3)."""
        L = words.shape[1]
        h = torch.cat([words, self.position.weight[:L].expand(words.shape[0], -1, -1)], -1)
        for layer in self.gnn:
            h = F.relu(torch.bmm(adj, layer(h)))
        s = torch.softmax(self.classifier(h), -1)
        weight = (s[..., 0] + s[..., 1]) * mask.to(h.dtype)  # action + object probability, real tokens only
        return (weight.unsqueeze(-1) * h).sum(1), s


# ------------------------------------------------------------------------------------------------ network
class IAGNet2D(nn.Module):
    """IAG-Net (2D) as in the module docstring: ``backbone`` (ResNet-50), ``bert`` (BertModel), ``visual_proj`` /
    ``text_proj`` (Eq. 3), ``vsma`` (the heads) + ``vsma_fuse`` (Eq. 6), ``context`` + ``context_fuse`` (Eqs. 7-8),
    ``fuse`` / ``deconv`` / ``head`` (Eq. 9). ``forward(img, ids, mask, adj)`` -> logits (B, 1, H, W)."""

    def __init__(self, bert: nn.Module, *, base_width: int = 64, blocks: Sequence[int] = (3, 4, 6, 3),
                 dim: int = 512, n_tokens: int = 20, heads: int = 5, rates: Sequence[int] = (1, 2, 4, 6),
                 reduction: int = 16, gnn_layers: int = 2, pos_dim: int = 64, input_size: int = 512):
        super().__init__()
        bert_config: Any = bert.config
        text_dim = int(bert_config.hidden_size)
        self.n_tokens, self.dim, self.input_size = int(n_tokens), int(dim), int(input_size)
        self.backbone = ResNet50(base_width, blocks)
        self.bert = bert
        c1, c4 = self.backbone.channels[0], self.backbone.channels[3]
        self.visual_proj = nn.Conv2d(c4, dim, 1)
        self.text_proj = nn.Linear(self.n_tokens * text_dim, dim)
        self.vsma = nn.ModuleList(VSMAHead(dim, rates, reduction) for _ in range(int(heads)))
        self.vsma_fuse = _conv_bn_relu(2 * dim * int(heads), dim)
        self.context = TaskContext(text_dim, dim, self.n_tokens, pos_dim, gnn_layers)
        self.context_fuse = _conv_bn_relu(c1 + dim, dim)
        self.fuse = _conv_bn_relu(2 * dim, dim, 3)
        half, quarter = max(dim // 2, 1), max(dim // 4, 1)
        self.deconv = nn.Sequential(nn.ConvTranspose2d(dim, half, 4, stride=2, padding=1, bias=False),
                                    nn.BatchNorm2d(half), nn.ReLU(),
                                    nn.ConvTranspose2d(half, quarter, 4, stride=2, padding=1, bias=False),
                                    nn.BatchNorm2d(quarter), nn.ReLU())
        self.head = nn.Conv2d(quarter, 1, 1)

    def forward(self, img: Tensor, ids: Tensor, mask: Tensor, adj: Tensor) -> Tensor:
        """img (B, 3, H, W) normalised, ids / mask (B, n_tokens), adj (B, n_tokens, n_tokens) -> (B, 1, H, W)."""
        res1, _, _, res4 = self.backbone.levels(img)
        words = self.bert(input_ids=ids, attention_mask=mask.long()).last_hidden_state  # F_w (B, t, d)
        words = words * mask.unsqueeze(-1).to(words.dtype)
        B, _, h4, w4 = res4.shape
        sentence = F.relu(self.text_proj(words.flatten(1)))  # Eq. 2-3: all words concatenated
        fm = torch.cat([F.relu(self.visual_proj(res4)), sentence[:, :, None, None].expand(-1, -1, h4, w4)], 1)
        fs = self.vsma_fuse(torch.cat([head(fm) for head in self.vsma], 1))
        fc, _ = self.context(words, mask, adj)
        ftc = self.context_fuse(torch.cat([res1, fc[:, :, None, None].expand(-1, -1, *res1.shape[2:])], 1))
        fs = F.interpolate(fs, size=ftc.shape[2:], mode="bilinear", align_corners=False)
        out = self.head(self.deconv(self.fuse(torch.cat([fs, ftc], 1))))
        if out.shape[2:] != img.shape[2:]:
            out = F.interpolate(out, size=img.shape[2:], mode="bilinear", align_corners=False)
        return out


# ----------------------------------------------------------------------------------------- BERT / parser
_TOKENIZER_FILES = ("vocab.txt", "tokenizer.json")
_WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")


def _bert_fix() -> str:
    return (f"give a folder with config.json, vocab.txt (or tokenizer.json) and the weights (model.safetensors or "
            f"pytorch_model.bin) of a 'bert-base-uncased' download as --bert FOLDER or ${ENV_VAR}=FOLDER")


def resolve_bert_folder(path: str | os.PathLike | None = None, *, weights: bool = True) -> Path:
    """The BERT folder: ``path`` or ``$AFFVIZ_BERT``, checked for config.json, the tokenizer and (``weights``) the
    weights. ModelError naming the folder and what it lacks."""
    source = "the BERT folder"
    if path is None or str(path) == "":
        env = os.environ.get(ENV_VAR, "")
        if not env:
            raise ModelError(f"no BERT folder given (and ${ENV_VAR} is not set)", fix=_bert_fix())
        path, source = env, f"${ENV_VAR}"
    folder = Path(path).expanduser()
    if not folder.is_dir():
        raise ModelError(f"{source} is not a folder" + ("" if folder.exists() else " (it does not exist)"),
                         file=folder, fix=_bert_fix())
    missing = []
    if not (folder / "config.json").is_file():
        missing.append("config.json")
    if not any((folder / f).is_file() for f in _TOKENIZER_FILES):
        missing.append("vocab.txt (or tokenizer.json)")
    if weights and not any((folder / f).is_file() for f in _WEIGHT_FILES):
        missing.append("the weights (model.safetensors or pytorch_model.bin)")
    if missing:
        raise ModelError(f"{source} lacks {' and '.join(missing)}", file=folder, fix=_bert_fix())
    return folder


def load_bert(path: str | os.PathLike | None, *, weights: bool = True):
    """``(BertModel, tokenizer)`` from a local folder (nothing downloaded). ``weights=False``: the architecture of
    ``config.json`` with random weights, to be overwritten by an iagnet-2d checkpoint."""
    from affviz.models.text_encoder import offline

    offline()
    folder = resolve_bert_folder(path, weights=weights)
    try:
        from transformers import BertConfig, BertModel, BertTokenizerFast  # type: ignore[attr-defined]
    except ImportError as exc:
        raise ModelError("the 'transformers' package is not installed", fix="pip install transformers") from exc
    try:
        config = BertConfig.from_pretrained(str(folder), local_files_only=True)
    except Exception as exc:  # transformers raises OSError / ValueError / JSONDecodeError
        raise ModelError(f"config.json is not a readable BERT config ({exc})", file=folder / "config.json",
                         fix=_bert_fix()) from exc
    try:
        tokenizer = BertTokenizerFast.from_pretrained(str(folder), local_files_only=True)
    except Exception as exc:
        raise ModelError(f"the BERT tokenizer files cannot be loaded ({exc})", file=folder, fix=_bert_fix()) from exc
    if not weights:
        return BertModel(config), tokenizer
    try:
        model = BertModel.from_pretrained(str(folder), config=config, local_files_only=True)
    except Exception as exc:
        raise ModelError(f"the BERT weights cannot be loaded ({exc})", file=folder, fix=_bert_fix()) from exc
    return model, tokenizer


def load_parser(parser: str | os.PathLike | Parser | None) -> Parser | None:
    """None, a callable ``text -> (words, heads)``, or a spaCy pipeline folder (loaded with ``spacy.load``)."""
    if parser is None or callable(parser):
        return parser
    folder = Path(parser).expanduser()
    if not folder.is_dir():
        raise ModelError("the dependency parser is not a folder", file=folder,
                         fix="give a spaCy pipeline folder (e.g. en_core_web_sm's), or leave the parser out")
    try:
        import spacy  # type: ignore[import-not-found]
    except ImportError as exc:
        raise ModelError("a spaCy parser folder needs the 'spacy' package", file=folder,
                         fix="pip install spacy, or leave the parser out (a token-chain graph is used)") from exc
    try:
        nlp = spacy.load(str(folder))
    except Exception as exc:
        raise ModelError(f"the spaCy pipeline cannot be loaded ({exc})", file=folder) from exc

    def parse(text: str) -> tuple[list[str], list[int]]:
        doc = nlp(text)
        return [t.text for t in doc], [t.head.i for t in doc]
    return parse


def token_graph(text: str, tokenizer, n_tokens: int, parser: Parser | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """One instruction -> (ids (L,), mask (L,) bool, normalised adjacency (L, L)), L = ``n_tokens``."""
    if not isinstance(text, str) or not text.strip():
        raise AffvizError(f"{NAME} needs an instruction", fix="pass the instruction, e.g. 'Use the knife to cut'")
    L = int(n_tokens)
    kw = dict(padding="max_length", truncation=True, max_length=L)
    adj = torch.zeros(L, L)
    if parser is None:
        enc = tokenizer(text, **kw)
        n = int(sum(enc["attention_mask"]))
        idx = torch.arange(n - 1)
        adj[idx, idx + 1] = 1.0
        adj[idx + 1, idx] = 1.0
    else:
        words, heads = parser(text)
        words = list(words)
        if not words or len(heads) != len(words):
            raise AffvizError(f"the parser gave {len(words)} words and {len(heads)} heads for {text!r}")
        enc = tokenizer(words, is_split_into_words=True, **kw)
        word_of = enc.word_ids()
        for a, wa in enumerate(word_of):
            for b, wb in enumerate(word_of):
                if wa is not None and wb is not None and (wa == wb or int(heads[wb]) == wa or int(heads[wa]) == wb):
                    adj[a, b] = 1.0
    mask = torch.tensor(enc["attention_mask"], dtype=torch.bool)
    adj = adj * (mask[:, None] & mask[None, :]).float()
    adj = adj + torch.eye(L)  # self-loops (padding keeps only its own, and is masked out of f_c)
    d = adj.sum(1).rsqrt()
    return torch.tensor(enc["input_ids"], dtype=torch.long), mask, d[:, None] * adj * d[None, :]


def _prepare(rgb: np.ndarray, size: int) -> Tensor:
    x = torch.from_numpy(np.array(rgb, dtype=np.uint8)).permute(2, 0, 1).float().div(255)[None]
    x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)[0]
    return (x - _MEAN) / _STD


# ------------------------------------------------------------------------------------------------ the model
class IAGNet2DModel(PictureModel):
    """``iagnet-2d``: ``predict(sample, question)`` -> (H*W,) float32 in [0, 1] (row-major, as the sample's pixels);
    ``predict_mask(rgb, question)`` -> (H, W). Eval mode; one forward at a time."""

    name = NAME

    def __init__(self, net: IAGNet2D, tokenizer, *, config: dict, parser: Parser | None = None,
                 checkpoint: str | os.PathLike | None = None):
        self.net = net.eval()
        self.tokenizer = tokenizer
        self.config = dict(config)
        self.parser = parser
        self.checkpoint = Path(checkpoint) if checkpoint is not None else None
        self._lock = threading.Lock()

    @classmethod
    def build(cls, bert: str | os.PathLike | None, *, config: dict | None = None, seed: int = 0,
              parser: str | os.PathLike | Parser | None = None, weights: bool = True) -> IAGNet2DModel:
        """A fresh network (BERT's weights from the folder when ``weights``; the rest seeded random)."""
        cfg = {**DEFAULTS, **(config or {})}
        bert_model, tokenizer = load_bert(bert, weights=weights)
        with seeded(seed):
            net = IAGNet2D(bert_model, **cfg)
        return cls(net, tokenizer, config=cfg, parser=load_parser(parser))

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, *, bert: str | os.PathLike | None = None,
                        parser: str | os.PathLike | Parser | None = None) -> IAGNet2DModel:
        """A checkpoint written by :func:`train_iagnet2d` (``{'model', 'config', ...}``), loaded strictly; the BERT
        folder gives the architecture and tokenizer only (its weights are in the checkpoint)."""
        from affviz.models.checkpoints import load_weights
        from affviz.models.training import load_checkpoint

        ckpt = load_checkpoint(Path(path))
        cfg = {**DEFAULTS, **ckpt["config"]}
        bert_model, tokenizer = load_bert(bert, weights=False)
        net = load_weights(IAGNet2D(bert_model, **cfg), ckpt["model"], file=Path(path), model=f"the {NAME} network",
                           fix=f"is this an {NAME} checkpoint, and the BERT folder the one it was trained with?")
        return cls(net, tokenizer, config=cfg, parser=load_parser(parser), checkpoint=path)

    def encode(self, texts: Sequence[str]) -> tuple[Tensor, Tensor, Tensor]:
        parts = [token_graph(t, self.tokenizer, self.config["n_tokens"], self.parser) for t in texts]
        return tuple(torch.stack([p[i] for p in parts]) for i in range(3))  # type: ignore[return-value]

    @torch.no_grad()
    def predict_mask(self, image: np.ndarray, question: str) -> np.ndarray:
        from affviz.models.image_encoder import as_rgb

        rgb = as_rgb(image)
        x = _prepare(rgb, self.config["input_size"])[None]
        ids, mask, adj = self.encode([question])
        with self._lock:
            logits = self.net.eval()(x, ids, mask, adj)
        up = F.interpolate(logits, size=rgb.shape[:2], mode="bilinear", align_corners=False)
        return torch.sigmoid(up[0, 0]).numpy().astype(np.float32)


@register_model(NAME)
def create(checkpoint: str | os.PathLike | None = None, *, bert: str | os.PathLike | None = None,
           parser: str | os.PathLike | None = None, text_encoder: str | os.PathLike | None = None) -> IAGNet2DModel:
    """IAG-Net 2D (image + instruction -> pixel mask), re-implemented from the paper; needs a trained checkpoint and
    the BERT folder it was trained with (``bert``, or ``--text-encoder`` / ``$AFFVIZ_BERT``)."""
    bert = bert if bert is not None else text_encoder
    if checkpoint is None:
        raise ModelError(f"{NAME} has no shipped weights", fix=f"train one: affviz train {NAME} --dataset D --bert "
                                                              f"FOLDER, then --model {NAME}=PATH")
    return IAGNet2DModel.from_checkpoint(checkpoint, bert=bert, parser=parser)


# ------------------------------------------------------------------------------------------------- training
def dataset_items(ds, split: str = "train") -> list[tuple[Sample, str, str]]:
    """(sample, affordance, instruction) of every 2D task of ``split`` with an instruction and a label channel."""
    out = []
    for t in ds.tasks(split):
        if t.question and t.question.strip():
            s = ds.sample(t.sample_id)
            if s.grid is not None and t.affordance in s.labels:
                out.append((s, t.affordance, t.question))
    return out


def train_iagnet2d(items: Sequence[tuple[Sample, str, str]], *, bert: str | os.PathLike | None,
                   parser: str | os.PathLike | Parser | None = None, config: dict | None = None, epochs: int = 30,
                   batch: int = 8, lr: float = 1e-3, momentum: float = 0.9, weight_decay: float = 1e-4,
                   power: float = 0.9, seed: int = 0, threads: int | None = 1, max_steps: int | None = None,
                   backbone: str | os.PathLike | None = None, freeze_bert: bool = False,
                   out: str | os.PathLike | None = None, progress: bool = True) -> dict:
    """Train IAG-Net 2D on (sample, affordance, instruction) items (:func:`dataset_items`): SGD (momentum 0.9,
    weight decay 1e-4), lr 1e-3 with polynomial decay, mean per-pixel BCE (§3.7, §4.2.1). ``backbone``: an ImageNet
    ResNet-50 state dict (torchvision's names). ``out``: the checkpoint file to write (None: nothing written).

    Returns ``{"model" (IAGNet2DModel, eval), "losses" (one per step), "steps", "items", "checkpoint"}``.
    Deterministic for ``seed``; torch's threads and global generators are restored afterwards."""
    items = list(items)
    if not items:
        raise AffvizError(f"no 2D task with an instruction to train {NAME} on",
                          fix="give a UMD / IIT-AFF dataset with instructions.csv (see docs/formats.md)")
    for s, aff, _q in items:
        if not isinstance(s, Sample) or s.grid is None:
            raise AffvizError(f"{NAME} trains on 2D samples; {getattr(s, 'id', s)!r} is not an image")
        if aff not in s.labels:
            raise AffvizError(f"sample {s.id!r} has no {aff!r} channel", entry=s.id)
        if np.asarray(s.labels[aff]).size != s.grid.num_pixels:
            raise AffvizError(f"the {aff!r} mask of sample {s.id!r} has {np.asarray(s.labels[aff]).size} values, "
                              f"its image {s.grid.num_pixels} pixels", file=s.grid.path, entry=s.id)
    old_threads = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        with seeded(seed):
            model = IAGNet2DModel.build(bert, config=config, seed=seed, parser=parser)
            if backbone is not None:
                from affviz.models.checkpoints import load_weights, read_checkpoint

                load_weights(model.net.backbone, read_checkpoint(Path(backbone)), file=Path(backbone),
                             model="ResNet-50",
                             fix="give torchvision's resnet50 ImageNet state dict").requires_grad_(True)
            return _train(model, items, epochs=epochs, batch=batch, lr=lr, momentum=momentum,
                          weight_decay=weight_decay, power=power, seed=seed, max_steps=max_steps,
                          freeze_bert=freeze_bert, out=out, progress=progress)
    finally:
        torch.set_num_threads(old_threads)


def _train(model: IAGNet2DModel, items, *, epochs, batch, lr, momentum, weight_decay, power, seed, max_steps,
           freeze_bert, out, progress) -> dict:
    size = model.config["input_size"]
    net = model.net.train()
    net.bert.requires_grad_(not freeze_bert)
    graphs = model.encode([q for _s, _a, q in items])

    def load(i: int) -> tuple[Tensor, Tensor]:
        # read per batch: a dataset's images at 512 x 512 float would not fit in memory
        s, aff, _q = items[i]
        m = torch.from_numpy(np.array(s.grid.as_mask(s.labels[aff]), dtype=np.float32))[None, None]
        return _prepare(sample_picture(s, NAME), size), F.interpolate(m, size=(size, size), mode="bilinear",
                                                             align_corners=False)[0]
    params = [p for p in net.parameters() if p.requires_grad]
    opt = torch.optim.SGD(params, lr=lr, momentum=momentum, weight_decay=weight_decay)
    per_epoch = (len(items) + batch - 1) // batch
    total = per_epoch * int(epochs) if max_steps is None else min(int(max_steps), per_epoch * int(epochs))
    rng = np.random.default_rng(seed)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc=f"train {NAME}", unit="step", file=sys.stderr, dynamic_ncols=True)
    losses: list[float] = []
    step = 0
    try:
        while step < total:
            order = rng.permutation(len(items))
            for start in range(0, len(order), batch):
                if step >= total:
                    break
                idx = order[start:start + batch].tolist()
                for g in opt.param_groups:
                    g["lr"] = lr * (1 - step / total) ** power
                pairs = [load(i) for i in idx]
                x = torch.stack([p[0] for p in pairs])
                y = torch.stack([p[1] for p in pairs])
                logits = net(x, graphs[0][idx], graphs[1][idx], graphs[2][idx])
                loss = F.binary_cross_entropy_with_logits(logits, y)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                losses.append(float(loss.detach()))
                step += 1
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{losses[-1]:.4f}")
    finally:
        if bar is not None:
            bar.close()
    net.eval().requires_grad_(False)
    path = None
    if out is not None:
        from affviz.models.training import save_checkpoint

        path = Path(out)
        save_checkpoint(path, net, model.config, epochs, {"steps": step, "items": len(items), "seed": seed,
                                                          "final_loss": losses[-1] if losses else None})
        model.checkpoint = path
    return {"model": model, "losses": losses, "steps": step, "items": len(items), "checkpoint": path}


def train_iagnet2d_dataset(dataset: str | os.PathLike | object, *, split: str = "train", **kwargs) -> dict:
    """:func:`train_iagnet2d` on the tasks of ``split`` of a 2D dataset (a folder or an opened dataset): what
    ``affviz train iagnet-2d --dataset D --bert FOLDER`` runs."""
    ds = dataset
    if isinstance(dataset, (str, os.PathLike)):
        from affviz.formats import open_dataset

        ds = open_dataset(dataset)
    return train_iagnet2d(dataset_items(ds, split), **kwargs)


def main(argv: Sequence[str] | None = None) -> int:
    """``affviz train iagnet-2d --dataset D --bert FOLDER [--out FILE] ...`` (also ``python -m
    affviz.models.iagnet2d``). Prints the checkpoint written and the last loss; AffvizError for bad input."""
    import argparse
    import json

    p = argparse.ArgumentParser(prog=f"affviz train {NAME}", description=train_iagnet2d.__doc__.splitlines()[0]
                                if train_iagnet2d.__doc__ else None)
    p.add_argument("--dataset", required=True, help="a 2D dataset folder (UMD or IIT-AFF, with instructions.csv)")
    p.add_argument("--bert", default=None, help=f"BERT folder (config.json, vocab.txt, weights); default ${ENV_VAR}")
    p.add_argument("--parser", default=None, help="a spaCy pipeline folder for the dependency graph (optional)")
    p.add_argument("--backbone", default=None, help="torchvision's ImageNet resnet50 state dict (optional)")
    p.add_argument("--out", default=f"{NAME}.pt", help="checkpoint file to write (default: %(default)s)")
    p.add_argument("--split", default="train")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--freeze-bert", action="store_true")
    p.add_argument("--config", default=None, help=f"JSON overriding the network config {json.dumps(DEFAULTS)}")
    args = p.parse_args(list(argv) if argv is not None else None)
    config = None
    if args.config:
        try:
            config = json.loads(args.config)
        except json.JSONDecodeError as exc:
            raise AffvizError(f"--config is not JSON ({exc})") from None
        unknown = sorted(set(config) - set(DEFAULTS)) if isinstance(config, dict) else ["(not an object)"]
        if unknown:
            raise AffvizError(f"--config has unknown keys {unknown}", fix=f"keys: {', '.join(DEFAULTS)}")
    run = train_iagnet2d_dataset(args.dataset, split=args.split, bert=args.bert, parser=args.parser,
                                 backbone=args.backbone, out=args.out, epochs=args.epochs, batch=args.batch,
                                 lr=args.lr, seed=args.seed, threads=args.threads, max_steps=args.max_steps,
                                 freeze_bert=args.freeze_bert, config=config)
    last = f"{run['losses'][-1]:.4f}" if run["losses"] else "-"
    print(f"{NAME}: {run['steps']} steps on {run['items']} tasks, last loss {last}; wrote {run['checkpoint']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
