"""``queryme``: the QueryMe GroundingModel — what turns a task into the network's inputs, and back.

:mod:`affviz.models.queryme` is the network (Sec. 3 of the paper) and :mod:`affviz.models.queryme_training` trains
it; this module is the model affviz runs: the frozen text backbone and its cache (:class:`KnowledgeText`), the
interaction image lifted to 3D (:func:`affviz.models.lifting.lift`: the depth map stored beside the image, else a
depth model from the user's folder) and cached per image file, and ``predict`` on an object's points as stored
(normalised and resampled as the default models, scores carried back to every point). The demo weights
(``static/models/queryme.pt``, card ``queryme.md``) were trained on the demo's image tasks.
"""
from __future__ import annotations

import json
import threading
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from affviz.core.errors import AffvizError
from affviz.models.grounding import prepare_points, spread_scores
from affviz.models.queryme import QueryMe, QueryMeConfig, load
from affviz.models.registry import ModelError, register_model

__all__ = ["KnowledgeText", "QueryMeModel", "create", "parse_knowledge", "cloud_tensor", "pad_clouds", "NAME"]

NAME = "queryme"
# ------------------------------------------------------------------------------------- the text backbone
TEXT_BACKBONES = ("minilm", "roberta")


class KnowledgeText(nn.Module):
    """The frozen text backbone of both branches: the 3 interaction phrases (``hk``) and the geometry sentence
    (``ok``) -> pooled features ``(t_i (3, C), t_g (1, C))``, cached per string (the backbone never trains).

    ``"minilm"``: the bundled all-MiniLM-L6-v2 (pretrained, 384-d, mean-pooled as sentence-transformers does), one
    backbone read by both branches; their own projection heads in :class:`QueryMe` are the learned, independent part.
    ``"roberta"``: the paper's two RoBERTa encoders, built from a folder's ``config.json`` + tokenizer
    (:mod:`affviz.models.roberta`), ``pooler_output`` as GREAT; their weights live in the checkpoint (no pretrained
    RoBERTa can be installed offline, so affviz cannot train this variant to anything useful by itself).
    """

    def __init__(self, backbone: str = "minilm", *, folder: str | Path | None = None, cache_size: int = 4096):
        super().__init__()
        if backbone not in TEXT_BACKBONES:
            raise ModelError(f"unknown text backbone {backbone!r}", fix=f"choose one of {', '.join(TEXT_BACKBONES)}")
        self.backbone = backbone
        self._minilm = None
        if backbone == "minilm":
            from affviz.models.text_encoder import HIDDEN, TextEncoder

            self._minilm = TextEncoder()
            self.dim = HIDDEN
        else:
            from affviz.models.roberta import load_roberta, resolve_roberta_folder

            root = resolve_roberta_folder(folder)
            self.roberta_i, self.tokenizer = load_roberta(root)
            self.roberta_g, _ = load_roberta(root)
            self.dim = int(self.roberta_i.config.hidden_size)
        self.requires_grad_(False)
        self._cache: OrderedDict[tuple[str, str], Tensor] = OrderedDict()
        self._cache_size = cache_size
        self._lock = threading.Lock()

    def _encode(self, branch: str, text: str) -> Tensor:
        key = (branch, text)
        with self._lock:
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                return hit
        with torch.no_grad():
            if self._minilm is not None:
                feats, mask = self._minilm.encode(text)
                m = mask.float()[:, None]
                out = F.normalize((feats * m).sum(0) / m.sum().clamp_min(1.0), dim=0)
            else:
                net = self.roberta_i if branch == "i" else self.roberta_g
                enc = self.tokenizer([text], truncation=True, max_length=512, return_tensors="pt")
                out = net(input_ids=enc["input_ids"], attention_mask=enc["attention_mask"]).pooler_output[0]
        with self._lock:
            self._cache[key] = out
            if len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        return out

    def features(self, knowledge) -> tuple[Tensor, Tensor]:
        """``{"human": 3 phrases (a list, or one line split on ','), "object": sentence}`` -> (3, C), (1, C)."""
        human, obj = parse_knowledge(knowledge)
        t_i = torch.stack([self._encode("i", p) for p in human])
        return t_i, self._encode("g", obj)[None]


def parse_knowledge(knowledge) -> tuple[list[str], str]:
    """The task's knowledge text as (3 interaction phrases, one geometry sentence), or a clear AffvizError."""
    from affviz.models.great import split_human_knowledge

    if not isinstance(knowledge, Mapping) or knowledge.get("human") is None or knowledge.get("object") is None:
        raise AffvizError("queryme needs the task's knowledge text: 3 interaction phrases and a geometry sentence "
                          "(PIADv2's hk/ok lines; the demo's knowledge.csv)",
                          fix="pass knowledge={'human': [3 phrases], 'object': 'sentence'}, or use a checkpoint "
                              "trained without text (queryme[use_text=false])")
    human = [p.strip() for p in split_human_knowledge(knowledge["human"], who="queryme")]
    if not all(human):
        raise AffvizError(f"queryme's interaction text has an empty phrase: {knowledge['human']!r}",
                          fix="give 3 non-empty comma-separated phrases")
    obj = str(knowledge["object"]).strip()
    if not obj:
        raise AffvizError("queryme's geometry sentence (ok) is empty", fix="give one sentence about the object")
    return human, obj


def cloud_tensor(cloud: np.ndarray) -> Tensor:
    """A lifted (N', 6) cloud as a float32 tensor (the network normalises its xyz over the real points itself)."""
    return torch.from_numpy(np.ascontiguousarray(np.asarray(cloud)[:, :6], dtype=np.float32))


def pad_clouds(clouds: Sequence[Tensor]) -> tuple[Tensor, Tensor]:
    """(N'_b, 6) tensors -> padded (B, max N', 6) and the mask (B, max N') of real points."""
    n = max(int(c.shape[0]) for c in clouds)
    out = torch.zeros(len(clouds), n, 6)
    mask = torch.zeros(len(clouds), n, dtype=torch.bool)
    for b, c in enumerate(clouds):
        out[b, :len(c)] = c
        mask[b, :len(c)] = True
    return out, mask

# --------------------------------------------------------------------------------------- the GroundingModel
class QueryMeModel:
    """The ``queryme`` GroundingModel: the object's points + an interaction image (+ the depth stored beside it, or a
    depth model) + the task's knowledge text -> per-point scores. ``inputs = {"image", "knowledge", "image_path"}``
    (``image_path`` finds the stored depth; without one, ``depth_model`` lifts the image)."""

    inputs = frozenset({"image", "knowledge", "image_path"})
    # Lifted clouds kept per image file: lifting a 224 px image is cheap, but the page asks again on every redraw.
    _CLOUDS = 64

    def __init__(self, net: QueryMe, text: KnowledgeText | None, *, name: str = NAME,
                 checkpoint: str | Path | None = None, depth_model=None, max_points: int = 4096):
        self.name = name
        self.net = net.eval().requires_grad_(False)
        self.text = text
        self.checkpoint = Path(checkpoint) if checkpoint is not None else None
        self.depth_model = depth_model
        self.max_points = max_points
        self._lock = threading.Lock()
        self._clouds: OrderedDict[tuple, np.ndarray] = OrderedDict()

    @property
    def config(self) -> QueryMeConfig:
        return self.net.config

    def interaction_cloud(self, image: np.ndarray, image_path=None, *, seed: int = 0) -> np.ndarray:
        """The (N', 6) lifted interaction (xyz as lifted, rgb in [0, 1]) the model reads; cached per image file."""
        from affviz.models.lifting import lift

        key = None
        if image_path is not None:
            p = Path(image_path)
            try:
                key = (str(p.resolve()), p.stat().st_mtime_ns, seed)
            except OSError:
                key = None
        with self._lock:
            if key is not None and key in self._clouds:
                self._clouds.move_to_end(key)
                return self._clouds[key]
        cloud = lift(image, image_path=image_path, depth_model=self.depth_model, max_points=self.max_points,
                     seed=seed)
        if key is not None:
            with self._lock:
                self._clouds[key] = cloud
                if len(self._clouds) > self._CLOUDS:
                    self._clouds.popitem(last=False)
        return cloud

    def _inputs(self, image, knowledge, image_path, seed: int) -> dict:
        """The network's keyword arguments for one sample (batch of 1), except the points."""
        cfg = self.config
        kw: dict = {}
        if cfg.use_hoi:
            if image is None:
                raise AffvizError("queryme needs an interaction image", fix="pass image=(H, W, 3) uint8 RGB")
            if cfg.hoi_source == "image":
                from affviz.models.iagnet import reference_image

                kw["image"] = reference_image(image)[None]
            else:
                hoi, mask = pad_clouds([cloud_tensor(self.interaction_cloud(image, image_path, seed=seed))])
                kw["hoi"], kw["hoi_mask"] = hoi, mask
        if cfg.use_text:
            assert self.text is not None  # built with the network
            t_i, t_g = self.text.features(knowledge)
            kw["text"] = (t_i[None], t_g[None])
        return kw

    @torch.no_grad()
    def predict(self, points: np.ndarray, *, text=None, image=None, boxes=None, knowledge=None, image_path=None,
                seed: int = 0) -> np.ndarray:
        """points (N, 3) as stored + image (H, W, 3) (+ its file, whose stored depth lifts it) + knowledge
        {"human": [3 phrases], "object": sentence} -> (N,) float32 in [0, 1]. Deterministic for a seed."""
        xyz, idx, n = prepare_points(points, seed=seed)
        kw = self._inputs(image, knowledge, image_path, seed)
        out = self.net(xyz, generator=torch.Generator().manual_seed(seed), **kw)
        probs = torch.sigmoid(out.logits[0]).numpy().astype(np.float32)
        return spread_scores(probs, points, idx, n)

    @torch.no_grad()
    def interaction(self, *, image: np.ndarray, image_path=None, seed: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
        """What the viewer shows: the lifted cloud (N', 6) and the indices of the anchors the Adaptive Spatial
        Attention selects in it (None when this checkpoint reads no 3D interaction or has no ASA)."""
        cloud = self.interaction_cloud(image, image_path, seed=seed)
        cfg = self.config
        if not cfg.use_hoi or cfg.hoi_source != "3d" or not cfg.adaptive:
            return cloud, None
        hoi, mask = pad_clouds([cloud_tensor(cloud)])
        _, anchors = self.net.anchor_scores(hoi, mask, generator=torch.Generator().manual_seed(seed))
        return cloud, anchors[0].numpy().astype(np.int64)


ABLATIONS = ("use_text", "use_hoi", "use_object", "cross_attention", "adaptive", "hoi_source")


@register_model(NAME)
def create(checkpoint: str | Path | None = None, *, text_encoder: str | Path | None = None,
           depth_model: str | Path | None = None, **ablations) -> QueryMeModel:
    """QueryMe (image lifted to 3D + knowledge text + points; re-implemented from the paper); demo weights ship."""
    from affviz.paths import MODEL_WEIGHTS

    unknown = sorted(set(ablations) - set(ABLATIONS))
    if unknown:
        raise ModelError(f"queryme does not take {', '.join(unknown)}",
                         fix=f"options: checkpoint, text_encoder, depth_model, {', '.join(ABLATIONS)} (an ablation "
                             "must match how the checkpoint was trained)")
    path = Path(checkpoint) if checkpoint is not None else MODEL_WEIGHTS / f"{NAME}.pt"
    net, meta = load(path)
    for key, value in ablations.items():   # an ablation is a trained network: check, never switch silently
        if getattr(net.config, key) != value:
            raise ModelError(f"this checkpoint was trained with {key}={getattr(net.config, key)!r}, not {value!r}",
                             file=path, fix=f"train one with {key}={value!r}: affviz train queryme --config "
                                            f"'{{\"{key}\": {json.dumps(value)}}}'")
    text = None
    if net.config.use_text:
        backbone = str(meta.get("text_backbone", "minilm"))
        text = KnowledgeText(backbone, folder=text_encoder)
        if text.dim != net.config.text_dim:
            raise ModelError(f"the text backbone gives {text.dim}-d features; this checkpoint expects "
                             f"{net.config.text_dim}", file=path, fix="give the text encoder it was trained with")
        if backbone == "roberta":
            from affviz.models.checkpoints import load_weights

            load_weights(text, meta["text_state"], file=path, model="QueryMe's RoBERTa encoders")
    dm = None
    if depth_model is not None:
        from affviz.models.lifting import DepthModel

        dm = DepthModel(depth_model)
    name = NAME if checkpoint is None else f"{NAME}[{path.stem}]"
    return QueryMeModel(net, text, name=name, checkpoint=path, depth_model=dm)
