"""CLIP from the user's disk for the Point Cloud Affordance Highlighter — never downloaded.

What the paper gives (*Point Cloud Affordance Highlighter*): renders of the point cloud and a text prompt go through a
pre-trained CLIP; the loss is the negative cosine similarity between the image embeddings and the text embedding.
It names no CLIP variant, checkpoint file or preprocessing beyond "CLIP embeddings".

What affviz does:

* **Where CLIP comes from.** ``--clip PATH`` (``clip=PATH`` for the model) or ``$AFFVIZ_CLIP``. ``PATH`` is either
  a ``transformers`` CLIP folder — ``config.json`` (a ``CLIPConfig``), the weights (``model.safetensors`` or
  ``pytorch_model.bin``) and the tokenizer files (``vocab.json`` + ``merges.txt``, or ``tokenizer.json``), i.e. a
  ``openai/clip-vit-base-patch32`` download — or a single OpenCLIP checkpoint file (``.pt`` / ``.bin`` /
  ``.safetensors``), used only when ``open_clip`` (package ``open_clip_torch``) is importable; its architecture is
  ``arch=`` (default ``ViT-B-32``). The Hugging Face libraries are put offline first; a missing or wrong file raises
  :class:`~affviz.models.registry.ModelError` naming the file and what to put where.
* **Random weights.** ``random_weights=True`` builds the architecture of ``config.json`` with random weights when
  the folder has no weights (tests, ``affviz bench``); it is never a silent fallback.
* **The score.** :func:`clip_scorer` encodes the prompt once (no gradient) and returns ``score(images)``: images
  ``(V, 3, H, W)`` in [0, 1] are resized (shortest side to CLIP's input size, bicubic with antialiasing), centre
  cropped and normalised with CLIP's mean/std — all in torch, so the gradient reaches the rendered pixels (CLIP's
  PIL preprocessing would cut it) — and the score is the mean over the images of the cosine similarity with the
  text embedding. The highlighter maximises it (loss = -score). CLIP's own weights are frozen.

``transformers`` / ``open_clip`` are imported inside the functions, so importing this module stays cheap.
"""
from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from affviz.models.registry import ModelError

__all__ = ["ENV_VAR", "CLIP_MEAN", "CLIP_STD", "ClipModel", "resolve_clip_path", "load_clip", "preprocess",
           "clip_scorer"]

ENV_VAR = "AFFVIZ_CLIP"
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
DEFAULT_OPEN_CLIP_ARCH = "ViT-B-32"
_WEIGHTS = ("model.safetensors", "pytorch_model.bin")
_TOKENIZER_SETS = (("vocab.json", "merges.txt"), ("tokenizer.json",))
_CHECKPOINT_SUFFIXES = (".pt", ".pth", ".bin", ".safetensors", ".ckpt")
_WHAT = ("a transformers CLIP folder (config.json, model.safetensors or pytorch_model.bin, and vocab.json + "
         "merges.txt or tokenizer.json — e.g. an 'openai/clip-vit-base-patch32' download), or an OpenCLIP checkpoint "
         "file (needs pip install open_clip_torch)")


def _fix() -> str:
    return f"put {_WHAT} on this machine and pass it with --clip PATH or {ENV_VAR}=PATH (clip=PATH in Python)"


@dataclass
class ClipModel:
    """A frozen CLIP with one interface for both sources.

    ``encode_image(pixels)`` takes already-normalised ``(B, 3, S, S)`` pixels (see :func:`preprocess`),
    ``encode_text(texts)`` a list of strings; both return unnormalised embeddings ``(B, D)``. ``image_size``,
    ``mean`` and ``std`` are the model's own preprocessing; ``source`` says where it was loaded from.
    """

    encode_image: Callable[[Tensor], Tensor]
    encode_text: Callable[[list[str]], Tensor]
    image_size: int
    mean: tuple[float, float, float] = CLIP_MEAN
    std: tuple[float, float, float] = CLIP_STD
    source: str = ""
    module: Any = field(default=None, repr=False)   # the torch module (for .to(device) / inspection)

    @property
    def device(self) -> torch.device:
        try:
            return next(self.module.parameters()).device
        except (AttributeError, StopIteration):
            return torch.device("cpu")


def resolve_clip_path(path: str | os.PathLike | None = None) -> Path:
    """The CLIP to use: ``path`` if given, else ``$AFFVIZ_CLIP``; it must exist (contents are checked on load)."""
    source = "the given CLIP path"
    if path is None or str(path) == "":
        env = os.environ.get(ENV_VAR, "")
        if not env:
            raise ModelError(f"no CLIP given (--clip not given and ${ENV_VAR} is not set); affviz downloads "
                             "nothing", fix=_fix())
        path, source = env, f"${ENV_VAR}"
    p = Path(path).expanduser()
    if not p.exists():
        raise ModelError(f"{source} does not exist", file=p, fix=_fix())
    return p


def _output_tensor(out: Any) -> Tensor:
    """``get_*_features`` return a tensor in transformers 4 and an output object (``pooler_output``) in 5."""
    if isinstance(out, Tensor):
        return out
    pooled = getattr(out, "pooler_output", None)
    if isinstance(pooled, Tensor):
        return pooled
    return out[0]


def _check_folder(folder: Path, random_weights: bool) -> None:
    missing = []
    if not (folder / "config.json").is_file():
        missing.append("config.json")
    if not random_weights and not any((folder / w).is_file() for w in _WEIGHTS):
        missing.append("the weights (model.safetensors or pytorch_model.bin)")
    if not any(all((folder / f).is_file() for f in group) for group in _TOKENIZER_SETS):
        missing.append("the tokenizer (vocab.json + merges.txt, or tokenizer.json)")
    known = ("config.json", *_WEIGHTS, *(f for group in _TOKENIZER_SETS for f in group))
    if not any((folder / f).is_file() for f in known):
        raise ModelError("this folder holds no CLIP: none of config.json, the weights or the tokenizer is there",
                         file=folder, fix=f"point --clip (or ${ENV_VAR}) at the folder of a transformers CLIP "
                                          "download such as 'openai/clip-vit-base-patch32' (config.json, "
                                          "model.safetensors or pytorch_model.bin, vocab.json + merges.txt or "
                                          "tokenizer.json), or at an OpenCLIP checkpoint file")
    if missing:
        what = ", ".join(missing[:-1]) + " and " + missing[-1] if len(missing) > 1 else missing[0]
        raise ModelError(f"the CLIP folder lacks {what}", file=folder,
                         fix=f"copy {what} of the same transformers CLIP download (e.g. "
                             f"'openai/clip-vit-base-patch32') into {folder}")


def _preprocessor_stats(folder: Path, default_size: int) -> tuple[int, tuple, tuple]:
    """Input size, mean and std from ``preprocessor_config.json`` if there is one, else CLIP's."""
    size, mean, std = default_size, tuple(CLIP_MEAN), tuple(CLIP_STD)
    f = folder / "preprocessor_config.json"
    if f.is_file():
        try:
            cfg = json.loads(f.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ModelError(f"preprocessor_config.json is not readable JSON ({exc})", file=f,
                             fix="use the preprocessor_config.json of the CLIP download, or delete it") from exc
        crop = cfg.get("crop_size")
        if isinstance(crop, dict):
            crop = crop.get("height") or crop.get("shortest_edge")
        if isinstance(crop, int) and crop > 0:
            size = crop
        m, s = cfg.get("image_mean"), cfg.get("image_std")
        if isinstance(m, list) and len(m) == 3 and isinstance(s, list) and len(s) == 3:
            mean, std = tuple(float(x) for x in m), tuple(float(x) for x in s)
    return size, mean, std


def _load_transformers(folder: Path, random_weights: bool) -> ClipModel:
    from affviz.models.text_encoder import offline

    offline()
    _check_folder(folder, random_weights)
    try:
        from transformers import AutoTokenizer, CLIPConfig, CLIPModel
    except ImportError as exc:
        raise ModelError("the 'transformers' package is not installed", fix="pip install transformers") from exc
    try:
        raw = json.loads((folder / "config.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ModelError(f"config.json is not readable JSON ({exc})", file=folder / "config.json",
                         fix="use the config.json of a transformers CLIP download") from exc
    if not isinstance(raw, dict) or raw.get("model_type") != "clip":
        kind = raw.get("model_type") if isinstance(raw, dict) else None
        raise ModelError(f"config.json is not a CLIP config (model_type {kind!r}, expected 'clip')",
                         file=folder / "config.json",
                         fix="use the folder of a transformers CLIP download such as 'openai/clip-vit-base-patch32'")
    try:
        config = CLIPConfig.from_pretrained(str(folder), local_files_only=True)
    except Exception as exc:  # transformers raises OSError/ValueError/TypeError
        raise ModelError(f"config.json is not a usable CLIP config ({exc})", file=folder / "config.json",
                         fix="use the config.json of a transformers CLIP download") from exc
    has_weights = any((folder / w).is_file() for w in _WEIGHTS)
    try:
        if has_weights:
            model = CLIPModel.from_pretrained(str(folder), local_files_only=True)
        else:
            model = CLIPModel(config)
    except Exception as exc:
        weights = next((folder / w for w in _WEIGHTS if (folder / w).is_file()), folder)
        raise ModelError(f"the CLIP weights cannot be loaded ({type(exc).__name__}: {str(exc)[:300]})",
                         file=weights, fix="use the weights that came with this config.json (a complete, "
                                           "uncorrupted transformers CLIP download)") from exc
    try:
        tokenizer = AutoTokenizer.from_pretrained(str(folder), local_files_only=True)
    except Exception as exc:
        raise ModelError(f"the CLIP tokenizer files cannot be loaded ({exc})", file=folder,
                         fix="use vocab.json + merges.txt (or tokenizer.json) of the same CLIP download") from exc
    model.eval()
    model.requires_grad_(False)
    text_config: Any = config.text_config
    vision_config: Any = config.vision_config
    max_len = int(text_config.max_position_embeddings)
    size, mean, std = _preprocessor_stats(folder, int(vision_config.image_size))

    def encode_text(texts: list[str]) -> Tensor:
        tok = tokenizer(list(texts), padding="max_length", truncation=True, max_length=max_len,
                        return_tensors="pt")
        dev = next(model.parameters()).device
        return _output_tensor(model.get_text_features(input_ids=tok["input_ids"].to(dev),
                                                      attention_mask=tok["attention_mask"].to(dev)))

    def encode_image(pixels: Tensor) -> Tensor:
        return _output_tensor(model.get_image_features(pixel_values=pixels))

    return ClipModel(encode_image, encode_text, size, mean, std, source=f"transformers:{folder}", module=model)


def _load_open_clip(file: Path, arch: str | None) -> ClipModel:
    try:
        import open_clip  # type: ignore[import-not-found]
    except ImportError as exc:
        raise ModelError("this is a single file, read as an OpenCLIP checkpoint, but 'open_clip' is not installed",
                         file=file, fix="pip install open_clip_torch, or give a transformers CLIP folder instead "
                                        f"({_WHAT})") from exc
    name = arch or DEFAULT_OPEN_CLIP_ARCH
    try:
        model, _, _ = open_clip.create_model_and_transforms(name, pretrained=str(file))
        tokenizer = open_clip.get_tokenizer(name)
    except Exception as exc:
        raise ModelError(f"the OpenCLIP checkpoint cannot be loaded as architecture {name!r} "
                         f"({type(exc).__name__}: {str(exc)[:300]})", file=file,
                         fix="give the architecture it was trained with (arch=, e.g. 'ViT-B-32', 'ViT-L-14') "
                             "or a transformers CLIP folder") from exc
    model.eval()
    model.requires_grad_(False)
    visual = getattr(model, "visual", None)
    size = getattr(visual, "image_size", 224)
    size = int(size[0] if isinstance(size, (tuple, list)) else size)
    mean = tuple(getattr(visual, "image_mean", None) or CLIP_MEAN)
    std = tuple(getattr(visual, "image_std", None) or CLIP_STD)

    def encode_text(texts: list[str]) -> Tensor:
        dev = next(model.parameters()).device
        return model.encode_text(tokenizer(list(texts)).to(dev))

    def encode_image(pixels: Tensor) -> Tensor:
        return model.encode_image(pixels)

    return ClipModel(encode_image, encode_text, size, mean, std,
                     source=f"open_clip:{name}:{file}", module=model)


def load_clip(path: str | os.PathLike | None = None, *, arch: str | None = None, random_weights: bool = False,
              device: str | torch.device | None = None) -> ClipModel:
    """The frozen CLIP at ``path`` (else ``$AFFVIZ_CLIP``): a transformers folder or an OpenCLIP checkpoint file.

    ``arch``: the OpenCLIP architecture of a checkpoint file (default ``ViT-B-32``; ignored for folders).
    ``random_weights``: allow a folder without weights (the config's architecture, random weights).
    Raises :class:`ModelError` naming what is missing or wrong and where to put what.
    """
    p = resolve_clip_path(path)
    if p.is_dir():
        clip = _load_transformers(p, random_weights)
    elif p.suffix.lower() in _CHECKPOINT_SUFFIXES:
        clip = _load_open_clip(p, arch)
    elif p.name == "config.json":
        raise ModelError("this is a config.json; give the folder that holds it", file=p,
                         fix=f"pass --clip {p.parent}")
    else:
        raise ModelError(f"not a CLIP: neither a folder nor a checkpoint file (a checkpoint ends in "
                         f"{', '.join(_CHECKPOINT_SUFFIXES)})", file=p, fix=_fix())
    if device is not None and clip.module is not None:
        clip.module.to(device)
    return clip


def preprocess(images: Tensor, size: int, mean=CLIP_MEAN, std=CLIP_STD) -> Tensor:
    """CLIP's image preprocessing in torch (differentiable): ``(V, 3, H, W)`` in [0, 1] -> ``(V, 3, size, size)``.

    Shortest side resized to ``size`` (bicubic, antialiased, as CLIP's PIL resize), centre crop, then
    ``(x - mean) / std``.
    """
    if images.ndim != 4 or images.shape[1] != 3:
        raise ModelError(f"images must be (V, 3, H, W), got {tuple(images.shape)}")
    h, w = images.shape[-2:]
    if (h, w) != (size, size):
        scale = size / min(h, w)
        nh, nw = max(size, round(h * scale)), max(size, round(w * scale))
        images = F.interpolate(images, size=(nh, nw), mode="bicubic", align_corners=False, antialias=True)
        top, left = (nh - size) // 2, (nw - size) // 2
        images = images[..., top:top + size, left:left + size]
    m = torch.tensor(mean, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
    return (images - m) / s


def clip_scorer(model: ClipModel, prompt: str) -> Callable[[Tensor], Tensor]:
    """``score(images (V, 3, H, W) in [0, 1]) -> scalar``: the mean over the images of the cosine similarity of
    their CLIP embeddings with ``prompt``'s (encoded once, here). Differentiable with respect to the images."""
    if not isinstance(prompt, str) or not prompt.strip():
        raise ModelError("the prompt is empty", fix="give a text prompt, e.g. 'A 3D render of a gray knife with "
                                                    "highlighted cut regions'")
    with torch.no_grad():
        text = F.normalize(model.encode_text([prompt.strip()]).float(), dim=-1)[0]

    def score(images: Tensor) -> Tensor:
        if images.ndim == 3:
            images = images.unsqueeze(0)
        if images.ndim != 4 or images.shape[1] != 3 or images.shape[0] == 0:
            raise ModelError(f"the scorer takes images (V, 3, H, W) with V >= 1, got {tuple(images.shape)}")
        dev = model.device
        pixels = preprocess(images.to(dev), model.image_size, model.mean, model.std)
        emb = F.normalize(model.encode_image(pixels).float(), dim=-1)
        return (emb @ text.to(emb.device)).mean()

    score.prompt = prompt.strip()  # type: ignore[attr-defined]
    return score
