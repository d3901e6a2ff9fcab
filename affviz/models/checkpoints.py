"""Checkpoint files into networks: the reference training scripts' files (LASO, IAG-Net, GREAT), and the one strict
loader that every network's weights go through.

The reference scripts save ``torch.save({'model': state_dict, 'optimizer': ..., 'Epoch': int}, path)``; GREAT's
comes from a DDP-wrapped model (keys start with ``module.``) and checkpoints written with older ``transformers``
carry ``*.embeddings.position_ids`` buffers that current RoBERTa no longer saves. :func:`read_checkpoint` applies
exactly these fixes and nothing else. :func:`load_weights` is the one place a state dict goes into a network
(reference ports, default models, the image and text encoders): strict, and on any mismatch it says which keys and
shapes differ. (Training's resume snapshot restores its own network, still training, with ``load_state_dict``.)

Files are read with ``weights_only=True`` (no arbitrary code from pickles). A file that needs more than tensors and
plain containers is refused with a message; set ``AFFVIZ_TRUST_CHECKPOINTS=1`` (or pass ``trusted=True``) to read
it with full unpickling when you trust where it came from.
"""
from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import TypeVar

import torch
from torch import Tensor, nn

from affviz.core.errors import FormatError
from affviz.models.registry import ModelError

__all__ = ["load_torch_file", "read_checkpoint", "fix_reference_keys", "load_weights", "TRUST_ENV_VAR"]

Net = TypeVar("Net", bound=nn.Module)

TRUST_ENV_VAR = "AFFVIZ_TRUST_CHECKPOINTS"
_SHOW = 10  # keys listed per kind of mismatch


def fix_reference_keys(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """A new dict: a leading ``module.`` stripped from every key, keys ending in ``position_ids`` dropped."""
    out: dict[str, Tensor] = {}
    for key, value in state.items():
        if key.endswith("position_ids"):
            continue
        out[key[len("module."):] if key.startswith("module.") else key] = value
    return out


def load_torch_file(path: str | Path, *, allow_pickles: bool | None = None):
    """What a ``torch.save`` file holds, on the CPU: the one place affviz reads a checkpoint file (reference ports,
    default models, resume snapshots, the image encoder's weights).

    Read with ``weights_only=True`` (tensors and plain containers; no code runs). A file that needs full unpickling
    is read that way only with ``allow_pickles=True``, or with None when ``$AFFVIZ_TRUST_CHECKPOINTS=1``; False
    never unpickles. FormatError naming the file: missing, a folder, unreadable, not a checkpoint, or refused.
    """
    path = Path(path)
    try:
        return torch.load(str(path), map_location="cpu", weights_only=True)
    except FileNotFoundError as exc:
        raise FormatError("the checkpoint file does not exist", file=path,
                          fix="give the path of a .pt/.pth file saved by the reference training script") from exc
    except IsADirectoryError as exc:
        raise FormatError("the checkpoint path is a folder, not a file", file=path,
                          fix="give the .pt/.pth file inside it") from exc
    except PermissionError as exc:
        raise FormatError("the checkpoint file cannot be read (permission denied)", file=path) from exc
    except Exception as exc:  # torch raises many kinds for corrupt or non-torch files
        blocked = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
        if blocked is None:
            detail = re.search(r"WeightsUnpickler error:\s*(.+)", str(exc))
            reason = detail.group(1).strip() if detail else _first_line(exc)
            raise FormatError(f"not a readable PyTorch checkpoint ({reason})", file=path,
                              fix="is the file complete? re-download or re-save it") from exc
        if allow_pickles is False:
            raise FormatError(f"it holds a pickled Python object ({blocked.group(1)}) beyond tensors and plain "
                              "data, which affviz never unpickles here", file=path) from None
        if not (allow_pickles or os.environ.get(TRUST_ENV_VAR) == "1"):
            raise FormatError(f"the checkpoint holds a pickled Python object ({blocked.group(1)}) beyond tensors "
                              "and plain containers, which is not unpickled by default", file=path,
                              fix=f"if you trust this file, set {TRUST_ENV_VAR}=1 to unpickle it fully") from exc
    try:
        return torch.load(str(path), map_location="cpu", weights_only=False)
    except Exception as exc:  # re-raised as the file's problem
        raise FormatError(f"not a readable PyTorch checkpoint ({type(exc).__name__}: {_first_line(exc)})",
                          file=path) from exc


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def _is_state_dict(obj) -> bool:
    return isinstance(obj, Mapping) and len(obj) > 0 and all(
        isinstance(k, str) and isinstance(v, Tensor) for k, v in obj.items())


def read_checkpoint(path: str | Path, *, trusted: bool = False) -> dict[str, Tensor]:
    """A reference checkpoint file -> its state dict (CPU tensors), keys fixed by :func:`fix_reference_keys`.

    Takes ``ckpt['model']``, else ``ckpt['state_dict']``, else the file itself when it is already a state dict
    (a whole pickled ``nn.Module`` is accepted only with ``trusted``). Raises :class:`FormatError` naming the file
    when it is missing, unreadable or holds no state dict.
    """
    path = Path(path)
    obj = load_torch_file(path, allow_pickles=True if trusted else None)
    state = None
    if isinstance(obj, Mapping):
        for key in ("model", "state_dict"):
            if key in obj:
                state = obj[key]
                break
        else:
            state = obj
    else:
        state = obj
    if isinstance(state, nn.Module):
        state = state.state_dict()
    if not _is_state_dict(state):
        top = ", ".join(map(str, list(obj)[:10])) if isinstance(obj, Mapping) else type(obj).__name__
        raise FormatError(f"no state dict found in the checkpoint (top level: {top or 'empty'})", file=path,
                          fix="expected {'model': state_dict, ...}, {'state_dict': ...} or a state dict")
    return fix_reference_keys(state)


def _listing(title: str, items: list[str]) -> str:
    shown = ", ".join(items[:_SHOW])
    more = f", ... ({len(items) - _SHOW} more)" if len(items) > _SHOW else ""
    return f"{len(items)} {title}: {shown}{more}"


def load_weights(net: Net, state: Mapping[str, Tensor], *, file: str | Path | None, model: str,
                 fix: str | None = None) -> Net:
    """Load ``state`` into ``net`` strictly and return ``net`` in eval mode without gradients (every caller wants
    a frozen network for inference; training builds its own and never comes here).

    Any mismatch raises :class:`ModelError` listing the missing keys, the unexpected keys and the shape mismatches
    (the first few of each, with counts), naming ``file`` and ``model``; ``fix`` replaces the default hint (which
    speaks of reference checkpoints). The caller's dict is not changed."""
    own = net.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k} {tuple(state[k].shape)} in the file, {tuple(own[k].shape)} in {model}"
              for k in own if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
    if missing or unexpected or shapes:
        parts = [_listing(t, items) for t, items in (("missing keys", missing), ("unexpected keys", unexpected),
                                                     ("shape mismatches", shapes)) if items]
        raise ModelError(f"the checkpoint does not fit {model}: " + "; ".join(parts), file=file,
                         fix=fix or f"is this a checkpoint of {model}, saved by its reference training script? "
                                    "(keys are matched after stripping 'module.' and dropping '*position_ids')")
    try:
        net.load_state_dict(dict(state), strict=True)
    except RuntimeError as exc:  # e.g. a non-float tensor where a parameter is expected
        raise ModelError(f"the checkpoint does not load into {model}: {_first_line(exc)}", file=file,
                         fix=fix or f"is this a checkpoint of {model}?") from exc
    return net.eval().requires_grad_(False)
