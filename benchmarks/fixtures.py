"""Fixtures shared by tests and benchmarks (installed as ``affviz.benchmarks.fixtures``).

:func:`write_roberta_folder` writes what :func:`affviz.models.roberta.load_roberta` needs from a ``roberta-base``
download — ``config.json`` and a byte-level BPE tokenizer (``vocab.json`` + ``merges.txt``) — without any network:
the config has roberta-base's sizes unless overridden, the tokenizer is real but tiny (the 256 byte-level symbols,
RoBERTa's five special tokens and a few merges), so random-weight ports can be built and timed offline.
:func:`write_clip_folder` does the same for a ``transformers`` CLIP folder (the highlighter's): tiny for tests, or
ViT-B/32's sizes for ``affviz bench``.
"""
from __future__ import annotations

import json
from pathlib import Path

__all__ = ["ROBERTA_BASE_CONFIG", "CLIP_SIZES", "byte_level_alphabet", "write_clip_folder", "write_roberta_folder"]

# roberta-base's config.json (hub revision of 2019), minus fields that do not change the architecture.
ROBERTA_BASE_CONFIG = {
    "architectures": ["RobertaForMaskedLM"],
    "model_type": "roberta",
    "attention_probs_dropout_prob": 0.1,
    "bos_token_id": 0,
    "eos_token_id": 2,
    "pad_token_id": 1,
    "hidden_act": "gelu",
    "hidden_dropout_prob": 0.1,
    "hidden_size": 768,
    "initializer_range": 0.02,
    "intermediate_size": 3072,
    "layer_norm_eps": 1e-05,
    "max_position_embeddings": 514,
    "num_attention_heads": 12,
    "num_hidden_layers": 12,
    "type_vocab_size": 1,
    "vocab_size": 50265,
}

_SPECIALS = ("<s>", "<pad>", "</s>", "<unk>")  # ids 0-3 as in roberta-base; <mask> comes last, as there
_MERGES = ("Ġ t", "h e", "Ġt he", "Ġ w", "Ġ a", "Ġ s", "i n", "o u", "e r", "Ġ o", "Ġw h", "r e", "Ġ g", "a s",
           "Ġg r", "Ġgr as", "Ġgras p", "Ġ c", "i t", "Ġs it", "Ġo n")


def byte_level_alphabet() -> list[str]:
    """The 256 printable stand-ins GPT-2/RoBERTa byte-level BPE uses for the bytes 0-255, in byte order."""
    keep = list(range(ord("!"), ord("~") + 1)) + list(range(0xA1, 0xAC + 1)) + list(range(0xAE, 0xFF + 1))
    table, extra = {}, 0
    for b in range(256):
        if b in keep:
            table[b] = chr(b)
        else:  # unprintable bytes map to code points from 256 up, in byte order
            table[b] = chr(256 + extra)
            extra += 1
    return [table[b] for b in range(256)]


def write_roberta_folder(dst: str | Path, **config_overrides) -> Path:
    """Write ``config.json``, ``vocab.json`` and ``merges.txt`` into ``dst`` (created) and return it.

    ``config_overrides`` replace entries of :data:`ROBERTA_BASE_CONFIG` (e.g. ``num_hidden_layers=1,
    hidden_size=64, num_attention_heads=2, intermediate_size=128``); ``vocab_size`` defaults to the tokenizer's
    vocabulary length. No weights are written: a port's RoBERTa weights come from its checkpoint.
    """
    dst = Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    vocab: dict[str, int] = {}
    for token in list(_SPECIALS) + byte_level_alphabet():
        vocab.setdefault(token, len(vocab))
    for merge in _MERGES:
        vocab.setdefault(merge.replace(" ", ""), len(vocab))
    vocab["<mask>"] = len(vocab)
    config = dict(ROBERTA_BASE_CONFIG, vocab_size=len(vocab))
    config.update(config_overrides)
    (dst / "config.json").write_text(json.dumps(config, indent=2) + "\n", encoding="utf-8")
    (dst / "vocab.json").write_text(json.dumps(vocab, ensure_ascii=False), encoding="utf-8")
    (dst / "merges.txt").write_text("#version: 0.2\n" + "\n".join(_MERGES) + "\n", encoding="utf-8")
    return dst


_CLIP_MERGES = ("r e", "n d", "re nd", "e r</w>", "rend er</w>", "g r", "a y</w>", "gr ay</w>", "k n", "i f",
                "kn if", "f e</w>")
# (text tower, vision tower, projection) sizes: "tiny" for tests, "vit-b-32" as openai/clip-vit-base-patch32
CLIP_SIZES = {
    "tiny": (dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2),
             dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2, image_size=32,
                  patch_size=8), 16),
    "vit-b-32": (dict(hidden_size=512, intermediate_size=2048, num_hidden_layers=12, num_attention_heads=8),
                 dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
                      image_size=224, patch_size=32), 512),
}


def write_clip_folder(dst: str | Path, *, weights: bool = True, seed: int = 0, size: str = "tiny") -> Path:
    """A random-weight CLIP of ``size`` (:data:`CLIP_SIZES`) with a tiny byte-level BPE vocabulary, saved as a
    transformers CLIP folder: config.json, model.safetensors (if ``weights``; else the config only, which
    ``load_clip(..., random_weights=True)`` builds), vocab.json, merges.txt. The vocabulary is small (CLIP's has
    49,408 tokens): it changes the embedding table's size, not the time of a forward pass."""
    import torch
    from transformers import CLIPConfig, CLIPModel

    dst = Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    alphabet = byte_level_alphabet()
    vocab: dict[str, int] = {}
    for tok in alphabet + [c + "</w>" for c in alphabet]:
        vocab.setdefault(tok, len(vocab))
    for merge in _CLIP_MERGES:
        vocab.setdefault(merge.replace(" ", ""), len(vocab))
    for special in ("<|startoftext|>", "<|endoftext|>"):
        vocab[special] = len(vocab)
    (dst / "vocab.json").write_text(json.dumps(vocab, ensure_ascii=False), encoding="utf-8")
    (dst / "merges.txt").write_text("#version: 0.2\n" + "\n".join(_CLIP_MERGES) + "\n", encoding="utf-8")
    text, vision, projection = CLIP_SIZES[size]
    config = CLIPConfig(
        text_config=dict(text, vocab_size=len(vocab), max_position_embeddings=77,
                         bos_token_id=vocab["<|startoftext|>"], eos_token_id=vocab["<|endoftext|>"],
                         pad_token_id=vocab["<|endoftext|>"]),
        vision_config=dict(vision), projection_dim=projection)
    if weights:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            CLIPModel(config).save_pretrained(str(dst))
    else:
        config.save_pretrained(str(dst))
    return dst
