"""A folder of saved predictions is a model: results from any code base compare without porting it.

Layout (what ``affviz predict`` writes, and what any script can write):

- ``DIR/<task id>.npy`` — one float array (N,) in [0, 1] per task, the task id's ``/`` as sub-folders
  (``DIR/test/12.npy`` for task ``test/12``), **or** one ``DIR/predictions.npz`` whose keys are task ids;
- optionally ``DIR/affviz-predictions.json`` — who made them (model, seeds, dataset, split), shown in tables.

Task ids are those of ``affviz info --tasks`` / :meth:`Dataset.tasks` (e.g. LASO ``test/12``, PIAD ``val/7``).
Values are read lazily, one task at a time; a task without a saved array is skipped by ``affviz eval`` with the reason.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from affviz.core.arrays import read_npy, read_npz_member
from affviz.core.errors import AffvizError, FormatError
from affviz.models.base import check_scores
from affviz.store.atomic import replace_file

MANIFEST = "affviz-predictions.json"
NPZ = "predictions.npz"


def is_prediction_folder(path: str | os.PathLike) -> bool:
    p = Path(path)
    return p.is_dir() and ((p / MANIFEST).is_file() or (p / NPZ).is_file() or any(p.rglob("*.npy")))


def task_file(root: Path, task_id: str) -> Path:
    """Where the ``.npy`` of ``task_id`` lives; refuses ids that would leave the folder."""
    parts = task_id.split("/")
    if any(p in ("", ".", "..") or "\\" in p or "\0" in p for p in parts):
        raise AffvizError(f"task id {task_id!r} cannot name a file", entry=task_id)
    return root.joinpath(*parts[:-1], parts[-1] + ".npy")


class PredictionFolder:
    """The GroundingModel of a prediction folder (``inputs = {"task"}``: it answers by task id, not by query)."""

    inputs = frozenset({"task"})

    def __init__(self, path: str | os.PathLike, *, name: str | None = None):
        self.root = Path(path)
        if not self.root.is_dir():
            raise AffvizError("is not a folder of predictions", file=self.root,
                              fix="give the --out folder of `affviz predict`, or one .npy per task id")
        self.manifest: dict = {}
        mf = self.root / MANIFEST
        if mf.is_file():
            try:
                self.manifest = json.loads(mf.read_text(encoding="utf-8"))
            except (OSError, ValueError, RecursionError) as exc:
                raise AffvizError(f"unreadable manifest ({type(exc).__name__}: {exc})", file=mf,
                                  fix=f"fix or delete {MANIFEST} (it only says who made the predictions)") from None
            if not isinstance(self.manifest, dict):
                raise AffvizError(f"the manifest is a JSON {type(self.manifest).__name__}, expected an object "
                                  '({"model": ..., "seeds": [...], ...})', file=mf,
                                  fix=f"fix or delete {MANIFEST} (it only says who made the predictions)")
        self.name = name or self.root.name
        # The passes the predictions were made with (``affviz predict`` records them); tables show these.
        seeds = self.manifest.get("seeds") or ()
        if not isinstance(seeds, (list, tuple)) or not all(isinstance(x, int) and not isinstance(x, bool)
                                                           for x in seeds):
            raise AffvizError(f"'seeds' is {seeds!r}, expected a list of whole numbers", file=mf, entry="seeds",
                              fix=f"fix or delete {MANIFEST}")
        self.seeds = tuple(seeds)
        self._last: tuple[str, np.ndarray] | None = None
        self._npz = None
        if (self.root / NPZ).is_file():
            try:
                self._npz = np.load(self.root / NPZ, allow_pickle=False)
            except (OSError, ValueError) as exc:
                raise AffvizError(f"not a readable .npz ({exc})", file=self.root / NPZ) from None

    @property
    def task_ids(self) -> list[str]:
        if self._npz is not None:
            return sorted(self._npz.files)
        return sorted(p.relative_to(self.root).with_suffix("").as_posix() for p in self.root.rglob("*.npy"))

    def __contains__(self, task_id: str) -> bool:
        if self._npz is not None:
            return task_id in self._npz.files
        return task_file(self.root, task_id).is_file()

    def load(self, task_id: str, num_points: int | None = None) -> np.ndarray:
        """The saved scores (N,) float32 of a task, all in [0, 1]. With ``num_points``, an array of another length is
        refused from its header, before its data is read. AffvizError naming the file and the task otherwise."""
        where = self.root / NPZ if self._npz is not None else task_file(self.root, task_id)
        if task_id not in self:
            raise AffvizError("has no saved prediction for this task", file=where, entry=task_id,
                              fix=f"run `affviz predict DATASET --model M --out {self.root}` for this split")

        def expect(shape: tuple[int, ...], dtype: np.dtype) -> str | None:   # checked before the data is read
            if dtype.kind not in "fiub":
                return f"a prediction is (N,) real numbers in [0, 1], not {dtype}"
            if len(shape) > 2 or (len(shape) == 2 and 1 not in shape):
                return "a prediction is (N,) scores, one per point"
            count = int(np.prod(shape, dtype=np.float64))
            if num_points is not None and count != num_points:
                return f"{count} scores, but the sample has {num_points} points"
            return None

        try:
            arr = (read_npz_member(self._npz, task_id, name=where, expect=expect) if self._npz is not None
                   else read_npy(where, expect=expect))
        except FormatError as exc:
            raise AffvizError(exc.problem, file=where, entry=task_id, fix=exc.fix) from None
        try:   # (N, 1) as the reference models output, or (1, N): the rule of a model's scores
            return check_scores(arr, arr.size, who="holds", file=where, entry=task_id)
        except AffvizError as exc:
            raise AffvizError(exc.problem, file=where, entry=task_id, fix="save scores in [0, 1], one per point") \
                from None

    def predict(self, points: np.ndarray, *, task: str | None = None, seed: int = 0, **_query) -> np.ndarray:
        if task is None:
            raise AffvizError(f"the saved predictions of {self.name!r} answer dataset tasks only, not a new query",
                              file=self.root)
        if self._last is None or self._last[0] != task:  # eval asks once per seed: read the file once
            self._last = (task, self.load(task, len(points)))
        arr = self._last[1]
        if arr.shape[0] != len(points):
            raise AffvizError(f"holds {arr.shape[0]} scores but the sample has {len(points)} points",
                              file=self.root / NPZ if self._npz is not None else task_file(self.root, task),
                              entry=task)
        return arr


def write_prediction(root: Path, task_id: str, values: np.ndarray) -> None:
    """Save one task's prediction as ``root/<task id>.npy`` (replaced atomically: a killed run leaves no torn file)."""
    path = task_file(root, task_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    replace_file(path, lambda f: np.save(f, np.asarray(values, dtype=np.float32).reshape(-1)))
