"""Model registry: names → factories, like timm's ``create_model``.

A model is found, in this order, as: a name registered with ``@register_model`` (built-ins register on import of
``affviz.models``), an entry point in the group ``affviz.models``, or a ``module:factory`` string. ``open_model``
takes what the command line's ``--model`` takes: any of those, ``NAME=CHECKPOINT``, or a folder of saved predictions.
"""
from __future__ import annotations

import importlib
import inspect
import os
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path

from affviz.core.errors import AffvizError
from affviz.models.base import GroundingModel

_FACTORIES: dict[str, Callable[..., GroundingModel]] = {}
# The command line's model options (``--text-encoder DIR``, ``--clip PATH``, ``--prompts FILE``): the factory keyword
# each sets, and its help. ``open_model`` gives each only to the factories that name it.
MODEL_OPTIONS = {
    "text_encoder": "folder with RoBERTa's config.json and tokenizer files, for the reference ports (or set "
                    "AFFVIZ_ROBERTA)",
    "clip": "CLIP for the highlighter: a transformers CLIP folder or an OpenCLIP checkpoint file (or set AFFVIZ_CLIP)",
    "prompts": "the highlighter's prompt templates: a JSON or CSV file whose rows replace or add to the paper's",
}
_BUILTIN_MODULES = ("affviz.models.default_text", "affviz.models.default_image", "affviz.models.pointrefer",
                    "affviz.models.iagnet", "affviz.models.great", "affviz.models.default_2d",
                    "affviz.models.iagnet2d", "affviz.models.highlighter")


class ModelError(AffvizError):
    """A model cannot be found, built or loaded."""


def register_model(name: str):
    """Decorator: register ``factory(**kwargs) -> GroundingModel`` under ``name``."""
    def deco(factory):
        _FACTORIES[name] = factory
        return factory
    return deco


def _load_builtins() -> None:
    for module in _BUILTIN_MODULES:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise


def _entry_points() -> dict:
    return {ep.name: ep for ep in entry_points(group="affviz.models")}


def list_models() -> list[str]:
    """Names of every registered and entry-point model."""
    _load_builtins()
    return sorted(set(_FACTORIES) | set(_entry_points()))


def create_model(spec: str, **kwargs) -> GroundingModel:
    """Build a model from a registered name, an ``affviz.models`` entry point, or ``module:factory``.

    ``kwargs`` go to the factory (e.g. ``checkpoint=...``).
    """
    _load_builtins()
    if spec in _FACTORIES:
        factory = _FACTORIES[spec]
    elif spec in (eps := _entry_points()):
        factory = eps[spec].load()
    elif ":" in spec:
        module, _, attr = spec.partition(":")
        if os.getcwd() not in sys.path and "" not in sys.path:
            sys.path.append(os.getcwd())  # as `python -m` would: a model file next to where affviz runs
        try:
            factory = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as exc:
            raise ModelError(f"cannot load model factory {spec!r}: {exc}",
                             fix="give 'package.module:function' importable from here") from exc
    else:
        raise ModelError(f"unknown model {spec!r}", fix=f"choose one of {', '.join(list_models()) or '(none)'}, "
                                                         "or give module:factory")
    model = factory(**kwargs)
    if not isinstance(model, GroundingModel):
        raise ModelError(f"{spec!r} did not return a model with name, inputs and predict()")
    return model


@dataclass(frozen=True)
class ModelSpec:
    """What ``--model`` (and the page's *Add a model*) names, parsed once by :meth:`parse`.

    ``name``: a registered name, an entry point or ``module:factory``; ``checkpoint``: the path after ``=`` (None
    without one); ``predictions``: a folder of saved predictions (then ``name`` is its path). ``label`` is how tables
    and panes name the model: the name, ``NAME[checkpoint stem]``, or the folder's name.
    """

    name: str
    checkpoint: Path | None = None
    predictions: Path | None = None

    @classmethod
    def parse(cls, text: str) -> ModelSpec:
        """``NAME``, ``NAME=CHECKPOINT``, ``module:factory[=CHECKPOINT]`` or a prediction folder's path (a registered
        name wins over a folder of that name; a folder wins over ``=`` in its path). ModelError for an empty spec."""
        from affviz.models.predictions import is_prediction_folder

        text = str(text)
        if not text.strip():
            raise ModelError("an empty model spec", fix="give NAME, NAME=CHECKPOINT, module:factory or a folder of "
                                                       "saved predictions")
        _load_builtins()
        if text not in _FACTORIES and is_prediction_folder(text):
            return cls(name=text, predictions=Path(text))
        name, checkpoint = cls.split(text)
        if checkpoint == "":
            raise ModelError(f"{text!r} names no checkpoint after '='", fix=f"give {name}=PATH/TO/checkpoint.pt")
        return cls(name=name, checkpoint=Path(checkpoint) if checkpoint is not None else None)

    @staticmethod
    def split(text: str) -> tuple[str, str | None]:
        """``NAME=PATH`` as (``NAME``, ``PATH``), or (``text``, None) without ``=``. Pure: it reads neither the disk
        nor the registry, so the page's *Add a model* checks a typed path against the allowed folders first."""
        name, sep, path = text.partition("=")
        return name, (path if sep else None)

    @property
    def label(self) -> str:
        if self.predictions is not None:
            return self.predictions.name
        return f"{self.name}[{self.checkpoint.stem}]" if self.checkpoint is not None else self.name


def _factory_takes(name: str, option: str) -> bool:
    """Whether the factory of ``name`` names ``option`` among its parameters (not just ``**kwargs``)."""
    factory = _FACTORIES.get(name)
    if factory is None:
        return False
    try:
        return option in inspect.signature(factory).parameters
    except (TypeError, ValueError):
        return False


def open_model(spec: str | ModelSpec, *, options: Mapping[str, object] | None = None,
               **kwargs) -> GroundingModel:
    """A model from a command-line spec (:class:`ModelSpec`): ``NAME``, ``NAME=CHECKPOINT``, ``module:factory`` or
    a prediction folder. ``options`` are the command line's model options (:data:`MODEL_OPTIONS`: ``--text-encoder``,
    ``--clip``, ``--prompts``): each goes to the factories that name it and is ignored by the others, so one set of
    options serves a mixed ``--model`` list. ``kwargs`` go to the factory as they are. The model's ``name`` becomes
    its label in tables and panes (``ModelSpec.label``)."""
    from affviz.models.predictions import PredictionFolder

    parsed = spec if isinstance(spec, ModelSpec) else ModelSpec.parse(spec)
    if parsed.predictions is not None:
        return PredictionFolder(parsed.predictions)
    if parsed.checkpoint is not None:
        kwargs["checkpoint"] = parsed.checkpoint
    for option, value in (options or {}).items():
        if value is not None and _factory_takes(parsed.name, option):
            kwargs.setdefault(option, value)
    model = create_model(parsed.name, **kwargs)
    if parsed.checkpoint is not None:
        try:
            model.name = parsed.label
        except AttributeError:
            pass
    return model


def unique_label(name: str, taken) -> str:
    """``name``, or ``name#2``, ``name#3`` … — the first not in ``taken``: how a second model of the same name is
    labelled in tables and panes (two ``--model pointrefer=...`` with the same checkpoint stem, say)."""
    label, k = name, 1
    while label in taken:
        k += 1
        label = f"{name}#{k}"
    return label


def describe_models() -> list[tuple[str, str]]:
    """(name, first line of the factory's docstring) of every registered and entry-point model."""
    _load_builtins()
    out = []
    for name in list_models():
        factory = _FACTORIES.get(name)
        doc = (factory.__doc__ or "").strip().splitlines()[0] if factory is not None and factory.__doc__ else \
            "(entry point)"
        out.append((name, doc))
    return out
