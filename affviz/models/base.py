"""The grounding-model protocol every model in affviz follows (built-in defaults, reference ports, plugins).

Batches: a model MAY define ``predict_batch(points, queries, seeds)`` (lists of equal length: (N_i, 3) arrays,
:func:`build_query` dicts, ints) returning one (N_i,) array per item, each the very output ``predict(points[i],
seed=seeds[i], **queries[i])`` gives. :func:`predict_many` uses it when present and loops ``predict`` otherwise, so
callers (``affviz eval`` / ``predict``) never care which. Seeding per item is the model's promise: an item's output
must not depend on what else is in its batch.
"""
from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from affviz.core.arrays import label_fault
from affviz.core.errors import AffvizError
from affviz.core.sample import Box, InteractionImage

INPUTS = frozenset({"text", "image", "boxes", "knowledge", "target", "image_path"})


_SCORES_LEAD = {"type": "something that is not real numbers", "shape": "scores of the wrong shape",
                "length": "scores of the wrong length", "range": "scores that are not in [0, 1]"}


def check_scores(out: object, n: int, *, who: str, entry: object = None,
                 file: str | os.PathLike | None = None) -> np.ndarray:
    """A model's output (or saved prediction) as float32 (n,), or an AffvizError saying ``who`` ("pointrefer
    returned", "holds") produced what: not real numbers (complex, objects), the wrong shape or length, NaN / inf,
    or scores outside [0, 1] (no metric of the field is defined on them; never clipped silently). The rule of a
    label channel (:func:`affviz.core.arrays.label_fault`); (n, 1) and (1, n) are accepted, as the references
    output."""
    try:
        arr = np.asarray(out)
    except Exception as exc:  # noqa: BLE001 — whatever a model returned
        raise AffvizError(f"{who} {type(out).__name__}, not an array of scores ({exc})", entry=entry,
                          file=file) from None
    fault = label_fault(arr, n)
    if fault is not None:
        kind, detail = fault
        raise AffvizError(f"{who} {_SCORES_LEAD[kind]} ({detail})" if kind != "range" else
                          f"{who} {_SCORES_LEAD[kind]}: {detail}", entry=entry, file=file,
                          fix="return one score in [0, 1] per point (e.g. a sigmoid)")
    return arr.reshape(-1).astype(np.float32)


class MissingInput(AffvizError):
    """The query lacks an input the model reads (``input``: "text", "image" or "task"): the model is not run."""

    def __init__(self, problem: str, *, input: str, **where):  # noqa: A002 - the attribute's public name
        super().__init__(problem, **where)
        self.input = input


def build_query(inputs: frozenset[str], *, task: str | None = None, text: str | None = None,
                image: np.ndarray | InteractionImage | None = None, boxes: Mapping[str, Box | None] | None = None,
                knowledge: dict | None = None, target: Mapping[str, str | None] | None = None,
                image_path: str | os.PathLike | None = None, entry: object = None) -> dict:
    """The keyword arguments of ``predict`` for a model reading ``inputs``: what it reads, nothing else.

    One policy for ``affviz eval``, training's check and the viewer: a model whose question, image or task is
    missing is not run — :class:`MissingInput` says which (eval lists the task as skipped, the viewer says it in the
    model's pane). ``task`` is a task id (saved predictions answer by it); ``image`` an (H, W, 3) array or a
    dataset's :class:`InteractionImage`, read only when the model reads images, its boxes then the default
    ``boxes``; ``boxes`` drops unknown (None) boxes; ``knowledge`` is passed when given. ``target`` is what the task
    asks about, ``{"affordance": ..., "shape": object class or None}`` (the highlighter makes its prompt of it);
    a model reading it is not run without one. ``image_path`` is the image's file (a dataset image's own path when
    ``image`` is an :class:`InteractionImage`), for models that read what is stored beside it (QueryMe: its depth
    map); it is optional: None for an uploaded image. ``entry`` names the task in the error.
    """
    q: dict = {}
    if "text" in inputs:
        if not text or not text.strip():
            raise MissingInput("needs a question", input="text", entry=entry)
        q["text"] = text
    if "image" in inputs:
        if image is None:
            raise MissingInput("needs an image", input="image", entry=entry)
        if isinstance(image, InteractionImage):
            from affviz.core.images import read_image

            image_path = image_path if image_path is not None else image.path
            if boxes is None:
                boxes = {"subject": image.subject_box, "object": image.object_box}
            image = read_image(image.path)   # pixel count checked before decoding
        q["image"] = image
        if "boxes" in inputs:
            q["boxes"] = {k: v for k, v in (boxes or {}).items() if v is not None}
        if "image_path" in inputs:
            q["image_path"] = image_path
    if "task" in inputs:
        if task is None:
            raise MissingInput("no saved prediction for this task: the query is not one of the dataset's tasks",
                               input="task", entry=entry)
        q["task"] = task
    if "knowledge" in inputs and knowledge is not None:
        q["knowledge"] = knowledge
    if "target" in inputs:
        if not target or not target.get("affordance"):
            raise MissingInput("needs the affordance asked about", input="target", entry=entry)
        q["target"] = dict(target)
    return q


@runtime_checkable
class GroundingModel(Protocol):
    """Maps an object's points and a query to per-point affordance scores.

    ``inputs`` is the subset of {"text", "image", "boxes", "knowledge", "target", "image_path"} the model reads.
    ``predict`` takes the points as stored, (N, 3), and returns (N,) float32 scores in [0, 1]; the model normalises
    internally. Outputs are deterministic for a given ``seed`` (models with random sampling, e.g. farthest point
    sampling, seed it). A model may add ``predict_batch`` (see the module docstring and :func:`predict_many`); it is
    not part of the runtime check, so plain models stay valid.
    """

    name: str
    inputs: frozenset[str]

    def predict(self, points: np.ndarray, *, text: str | None = None, image: np.ndarray | None = None,
                boxes: dict[str, Box] | None = None, knowledge: dict | None = None,
                seed: int = 0) -> np.ndarray: ...


def predict_many(model, points: Sequence[np.ndarray], queries: Sequence[dict], seeds: Sequence[int]) -> list:
    """One output per item: ``model.predict_batch`` when the model has one (and there is more than one item), else
    ``model.predict`` item by item. Outputs are returned as the model gave them (callers check them with
    :func:`check_scores`); an AffvizError if a batch path returns the wrong number of outputs."""
    points, queries, seeds = list(points), list(queries), [int(s) for s in seeds]
    if not len(points) == len(queries) == len(seeds):
        raise ValueError(f"predict_many: {len(points)} clouds, {len(queries)} queries and {len(seeds)} seeds; give "
                         "one of each per item")
    batch = getattr(model, "predict_batch", None)
    if batch is None or len(points) < 2:
        return [model.predict(p, seed=s, **q) for p, q, s in zip(points, queries, seeds)]
    out = list(batch(points, queries, seeds))
    if len(out) != len(points):
        raise AffvizError(f"{getattr(model, 'name', type(model).__name__)}.predict_batch returned {len(out)} "
                          f"outputs for {len(points)} items", fix="return one (N,) array of scores per item")
    return out


def same_size_groups(sizes: Sequence[int]) -> list[list[int]]:
    """Positions of the items grouped by size (first-seen order): the items a batch path can stack."""
    groups: dict[int, list[int]] = {}
    for i, n in enumerate(sizes):
        groups.setdefault(int(n), []).append(i)
    return list(groups.values())
