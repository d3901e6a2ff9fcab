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
    "depth_model": "a transformers depth-estimation model folder: lifts interaction images that have no stored depth "
                   "map to 3D, for queryme",
}
_BUILTIN_MODULES = ("affviz.models.default_text", "affviz.models.default_image", "affviz.models.pointrefer",
                    "affviz.models.iagnet", "affviz.models.great", "affviz.models.default_2d",
                    "affviz.models.iagnet2d", "affviz.models.highlighter", "affviz.models.queryme_model")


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
    without one); ``predictions``: a folder of saved predictions (then ``name`` is its path); ``keywords``: the
    factory keywords of ``NAME[key=value,...]``, in the order given (how an ablation is named:
    ``queryme[use_hoi=false]=ckpt.pt``). ``label`` is how tables and panes name the model: the name with its keywords,
    then ``[checkpoint stem]``, or the folder's name.
    """

    name: str
    checkpoint: Path | None = None
    predictions: Path | None = None
    keywords: tuple[tuple[str, object], ...] = ()

    @classmethod
    def parse(cls, text: str) -> ModelSpec:
        """``NAME``, ``NAME=CHECKPOINT``, ``module:factory[=CHECKPOINT]``, any of those with ``[key=value,...]``
        after the name, or a prediction folder's path (a registered name wins over a folder of that name; a folder
        wins over ``=`` and brackets in its path). ModelError for an empty spec or bad keyword syntax."""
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
        name, keywords = parse_keywords(name, spec=text)
        return cls(name=name, checkpoint=Path(checkpoint) if checkpoint is not None else None, keywords=keywords)

    @staticmethod
    def split(text: str) -> tuple[str, str | None]:
        """``NAME=PATH`` as (``NAME``, ``PATH``), or (``text``, None) without ``=``; an ``=`` inside the brackets of
        ``NAME[key=value,...]`` is a keyword's, so ``NAME[...]`` stays whole. Pure: it reads neither the disk nor the
        registry, so the page's *Add a model* checks a typed path against the allowed folders first."""
        start, bracket, eq = 0, text.find("["), text.find("=")
        if bracket != -1 and (eq == -1 or bracket < eq) and (close := text.find("]", bracket)) != -1:
            start = close + 1
        name, sep, path = text[start:].partition("=")
        return text[:start] + name, (path if sep else None)

    @property
    def kwargs(self) -> dict[str, object]:
        """The keywords as the factory gets them."""
        return dict(self.keywords)

    @property
    def label(self) -> str:
        if self.predictions is not None:
            return self.predictions.name
        name = self.name
        if self.keywords:
            name += "[" + ",".join(f"{k}={_show_value(v)}" for k, v in self.keywords) + "]"
        return f"{name}[{self.checkpoint.stem}]" if self.checkpoint is not None else name


KEYWORD_SYNTAX = "NAME[key=value,...] or NAME[key=value,...]=CHECKPOINT, e.g. queryme[use_hoi=false]=ckpt.pt"


def parse_keywords(text: str, *, spec: str | None = None) -> tuple[str, tuple[tuple[str, object], ...]]:
    """``NAME[key=value,...]`` as (``NAME``, ((key, value), ...)); ``text`` without brackets as (``text``, ()).

    A value is read as a JSON scalar where it is one (``true``, ``false``, ``null``, ``3``, ``0.5``, ``"3"``), else
    kept as the string typed; values hold no ``,`` or ``]``. ``checkpoint`` is not a keyword: it goes after ``=``.
    ModelError, with the syntax as the fix, for anything else; its message quotes ``spec`` (the whole spec)."""
    if "[" not in text and "]" not in text:
        return text, ()
    whole = spec if spec is not None else text
    name, bracket, rest = text.partition("[")
    if not bracket or not rest.endswith("]") or "[" in rest or rest.count("]") != 1:
        raise ModelError(f"{whole!r}: keywords go in one pair of brackets right after the model's name",
                         fix=f"give {KEYWORD_SYNTAX}")
    if not name.strip():
        raise ModelError(f"{whole!r} names no model before '['", fix=f"give {KEYWORD_SYNTAX}")
    if not rest[:-1].strip():
        raise ModelError(f"{whole!r} names no keyword inside '[]'", fix=f"drop the brackets, or give {KEYWORD_SYNTAX}")
    text = whole
    keywords: dict[str, object] = {}
    for item in rest[:-1].split(","):
        key, eq, raw = (part.strip() for part in item.partition("="))
        if not eq:
            hint = (f"; {name}[{key}] is how tables label {name}=.../{key}.pt — give the checkpoint after '='"
                    if key else "")
            raise ModelError(f"{text!r}: {item.strip()!r} is not key=value{hint}", fix=f"give {KEYWORD_SYNTAX}")
        if not key.isidentifier():
            raise ModelError(f"{text!r}: {key!r} is not a keyword name", fix=f"give {KEYWORD_SYNTAX}")
        if key == "checkpoint":
            raise ModelError(f"{text!r}: the checkpoint is not a keyword", fix=f"give it after '=': {name}[...]=PATH")
        if key in keywords:
            raise ModelError(f"{text!r} gives {key!r} twice", fix="give each keyword once")
        if not raw:
            raise ModelError(f"{text!r}: {key}= has no value", fix=f"give {key}=VALUE (true, false, a number or text)")
        keywords[key] = _keyword_value(raw)
    return name, tuple(keywords.items())


def _keyword_value(raw: str) -> object:
    import json

    try:
        value = json.loads(raw)
    except ValueError:
        return raw
    return value if value is None or isinstance(value, (bool, int, float, str)) else raw


def _show_value(value: object) -> str:
    """A keyword's value as typed back: a string that would read as itself bare, else its JSON."""
    import json

    return value if isinstance(value, str) and _keyword_value(value) == value else json.dumps(value)


def _factory_takes(name: str, option: str) -> bool:
    """Whether the factory of ``name`` names ``option`` among its parameters (not just ``**kwargs``)."""
    factory = _FACTORIES.get(name)
    if factory is None:
        return False
    try:
        return option in inspect.signature(factory).parameters
    except (TypeError, ValueError):
        return False


def _check_keywords(parsed: ModelSpec) -> None:
    """A ModelError naming the first keyword a registered factory without ``**kwargs`` does not take."""
    factory = _FACTORIES.get(parsed.name)
    if factory is None or not parsed.keywords:
        return
    try:
        params = inspect.signature(factory).parameters
    except (TypeError, ValueError):
        return
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return
    for key, _ in parsed.keywords:
        if key not in params:
            takes = [k for k in params if k != "checkpoint"]
            raise ModelError(f"{parsed.name} does not take the keyword {key!r}",
                             fix=f"its keywords: {', '.join(takes)}" if takes else f"{parsed.name} takes no keywords")


def open_model(spec: str | ModelSpec, *, options: Mapping[str, object] | None = None,
               **kwargs) -> GroundingModel:
    """A model from a command-line spec (:class:`ModelSpec`): ``NAME``, ``NAME=CHECKPOINT``, ``module:factory`` or
    a prediction folder. ``options`` are the command line's model options (:data:`MODEL_OPTIONS`: ``--text-encoder``,
    ``--clip``, ``--prompts``): each goes to the factories that name it and is ignored by the others, so one set of
    options serves a mixed ``--model`` list. ``kwargs`` go to the factory as they are, and the spec's keywords
    (``NAME[key=value,...]``) with them; a keyword the factory does not take is a ModelError naming it. The model's
    ``name`` becomes its label in tables and panes (``ModelSpec.label``)."""
    from affviz.models.predictions import PredictionFolder

    parsed = spec if isinstance(spec, ModelSpec) else ModelSpec.parse(spec)
    if parsed.predictions is not None:
        return PredictionFolder(parsed.predictions)
    if parsed.checkpoint is not None:
        kwargs["checkpoint"] = parsed.checkpoint
    for key, value in parsed.keywords:   # what the spec says wins over the command line's model options
        kwargs.setdefault(key, value)
    for option, value in (options or {}).items():
        if value is not None and _factory_takes(parsed.name, option):
            kwargs.setdefault(option, value)
    _check_keywords(parsed)
    try:
        model = create_model(parsed.name, **kwargs)
    except TypeError as exc:
        # A factory that passes **kwargs on (to a config, a constructor) learns of a stray keyword only there.
        if not parsed.keywords:
            raise
        named = [k for k, _ in parsed.keywords if f"'{k}'" in str(exc)]
        what = f"the keyword {named[0]!r}" if named else f"the keywords of {parsed.label!r}"
        raise ModelError(f"{parsed.name} does not take {what}: {exc}",
                         fix="drop or rename it (the factory's docstring lists what it takes)") from exc
    if parsed.checkpoint is not None or parsed.keywords:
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
