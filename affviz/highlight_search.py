"""The Point Cloud Affordance Highlighter's grid search on a validation split (its paper, Sections 4.1-4.4).

Every configuration of the grid (learning rate x network depth x augmentations x views x prompt strategy) runs the
highlighter on every task of the split for a fixed number of steps; each run is scored by IoU((p >= thr), g >= 0.5)
at the paper's thresholds 0, 0.01, ..., 0.99 (ground truth binarised as docs/formats.md §6). A configuration's row,
as the paper's Tables 2, 4 and 5, gives its **best threshold** (where the IoU averaged over its tasks peaks), the IoU
there and the **aIoU**, the mean IoU over the 100 thresholds (not the 20 of the field's aIoU). The best
configuration (highest aIoU) also gets a per-object table (as Table 3).

Resumable: each run's probabilities and IoU curve are written to ``OUT/runs/`` the moment it ends (one ``.npz`` per
run, replaced atomically), so a run that is killed goes on where it stopped and a finished one is not redone.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from affviz.core.errors import AffvizError
from affviz.core.metrics import POSITIVE, aiou
from affviz.formats.dataset import Dataset
from affviz.models.prompts import STRATEGIES

#: The paper's thresholds, 0 … 0.99 in steps of 0.01: its best threshold and its aIoU are over these.
THRESHOLDS = np.round(np.arange(100) * 0.01, 2)
#: The grid's parameters, in the order of the paper's table columns after the prompt strategy.
GRID_KEYS = ("lr", "depth", "augs", "views", "strategy")
#: The paper's grid (Sections 4.2-4.4: learning rates, depths, augmentations, views, prompt strategies).
PAPER_GRID: dict[str, tuple] = {"lr": (1e-3, 1e-4, 1e-5), "depth": (3, 4, 5), "augs": (1, 3),
                                "views": (2, 3, 4, 5, 7), "strategy": STRATEGIES}
MANIFEST = "search.json"
RUNS = "runs"
_TYPES = {"lr": float, "depth": int, "augs": int, "views": int, "strategy": str}


def grid_size(grid: Mapping[str, Sequence] | None = None) -> int:
    g = {**PAPER_GRID, **(grid or {})}
    return math.prod(len(g[k]) for k in GRID_KEYS)


@dataclass(frozen=True)
class SearchConfig:
    """One configuration of the grid; ``id`` is its 1-based place in the grid (the table's "Config")."""

    id: int
    lr: float
    depth: int
    augs: int
    views: int
    strategy: str

    @property
    def key(self) -> str:
        """What identifies its runs on disk (not ``id``: a changed grid still finds the runs it shares)."""
        return f"lr={self.lr!r},depth={self.depth},augs={self.augs},views={self.views},strategy={self.strategy}"

    def changes(self) -> dict:
        return {"lr": self.lr, "depth": self.depth, "augs": self.augs, "views": self.views}


def grid_configs(grid: Mapping[str, Sequence] | None = None) -> list[SearchConfig]:
    """The configurations of ``grid`` (missing parameters: the paper's values), in the order of the product
    learning rate x depth x augmentations x views x strategy; an AffvizError for an empty list, an unknown
    parameter or strategy, or a value the highlighter refuses."""
    grid = dict(grid or {})
    unknown = sorted(set(grid) - set(GRID_KEYS))
    if unknown:
        raise AffvizError(f"unknown grid parameter {unknown[0]!r}", fix=f"one of {', '.join(GRID_KEYS)}")
    values: dict[str, list] = {}
    for k in GRID_KEYS:
        raw = list(grid.get(k, PAPER_GRID[k]))
        try:
            vals = [_TYPES[k](v) for v in raw]
        except (TypeError, ValueError) as exc:
            raise AffvizError(f"bad --{k} value ({exc})", fix=f"a comma list, e.g. {_flag_value(k)}") from None
        if k == "strategy":
            vals = [v.strip().lower().replace("-", "_") for v in vals]
            for v in vals:
                if v not in STRATEGIES:
                    raise AffvizError(f"unknown prompt strategy {v!r}",
                                      fix=f"--strategy takes a comma list of {', '.join(STRATEGIES)}")
        vals = list(dict.fromkeys(vals))   # repeated values: once
        if not vals:
            raise AffvizError(f"empty grid: --{k} gives no value", fix=f"give at least one, e.g. --{k} "
                                                                       f"{_flag_value(k)}")
        bad = [v for v in vals if (k == "lr" and not v > 0) or (k in ("depth", "views") and v < 1)
               or (k == "augs" and v < 0)]
        if bad:
            raise AffvizError(f"bad --{k} value {bad[0]}", fix="lr > 0, depth >= 1, views >= 1, augs >= 0")
        values[k] = vals
    return [SearchConfig(i + 1, *combo)
            for i, combo in enumerate(itertools.product(*(values[k] for k in GRID_KEYS)))]


def _flag_value(key: str) -> str:
    return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in PAPER_GRID[key])


def iou_curve(pred: np.ndarray, positive: np.ndarray, thresholds: np.ndarray = THRESHOLDS) -> np.ndarray:
    """IoU((pred >= thr), positive) at each threshold; all NaN without a positive point."""
    p = np.asarray(pred, dtype=np.float64).reshape(-1)
    t = np.asarray(positive, dtype=bool).reshape(-1)
    if not t.any():
        return np.full(len(thresholds), np.nan)
    masks = p[None, :] >= np.asarray(thresholds)[:, None]
    return (masks & t).sum(axis=1) / (masks | t).sum(axis=1)


@dataclass
class Run:
    """One configuration on one task: the probabilities (mean over the seeds), the IoU curve over
    :data:`THRESHOLDS` and its mean (the aIoU), and what it was run with."""

    config_key: str
    task: str
    prompt: str
    probabilities: np.ndarray
    iou: np.ndarray
    aiou: float
    seconds: float
    steps_done: int

    def save(self, folder: Path) -> Path:
        from affviz.store.atomic import replace_file

        meta = {"config": self.config_key, "task": self.task, "prompt": self.prompt, "aiou": self.aiou,
                "seconds": self.seconds, "steps_done": self.steps_done}
        path = folder / run_file_name(self.config_key, self.task)
        replace_file(path, lambda f: np.savez(f, probabilities=self.probabilities.astype(np.float32),
                                              iou=self.iou.astype(np.float64), meta=np.array(json.dumps(meta))))
        return path

    @classmethod
    def load(cls, path: Path) -> Run:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            return cls(meta["config"], meta["task"], meta["prompt"], z["probabilities"], z["iou"],
                       float(meta["aiou"]), float(meta["seconds"]), int(meta["steps_done"]))


def run_file_name(config_key: str, task_id: str) -> str:
    return hashlib.sha1(f"{config_key}\n{task_id}".encode()).hexdigest()[:24] + ".npz"


@dataclass
class TaskInfo:
    id: str
    sample_id: str
    object_class: str
    affordance: str


@dataclass
class ConfigSummary:
    config: SearchConfig
    threshold: float | None      # the best threshold (None: no scored task)
    iou: float                   # the tasks' mean IoU at that threshold
    aiou: float                  # the tasks' mean IoU over the 100 thresholds
    curve: np.ndarray            # the tasks' mean IoU at each threshold
    done: int                    # tasks run
    scored: int                  # tasks with a positive point (counted in IoU / aIoU)
    total: int


@dataclass
class SearchResult:
    """The runs of a search, and its tables (:meth:`format`)."""

    dataset: str
    split: str
    configs: list[SearchConfig]
    tasks: list[TaskInfo]
    runs: dict[tuple[str, str], Run]
    ran: int = 0
    reused: int = 0
    skipped: list[dict] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def total(self) -> int:
        return len(self.configs) * len(self.tasks)

    @property
    def complete(self) -> bool:
        return all((c.key, t.id) in self.runs for c in self.configs for t in self.tasks)

    def summary(self, config: SearchConfig, tasks: Sequence[TaskInfo] | None = None) -> ConfigSummary:
        tasks = self.tasks if tasks is None else tasks
        runs = [self.runs[(config.key, t.id)] for t in tasks if (config.key, t.id) in self.runs]
        scored = [r for r in runs if np.isfinite(r.aiou)]
        if not scored:
            return ConfigSummary(config, None, math.nan, math.nan, np.full(len(THRESHOLDS), np.nan), len(runs), 0,
                                 len(tasks))
        curve = np.mean([r.iou for r in scored], axis=0)
        best = int(np.argmax(curve))   # the lowest of equal peaks
        return ConfigSummary(config, float(THRESHOLDS[best]), float(curve[best]),
                             float(np.mean([r.aiou for r in scored])), curve, len(runs), len(scored), len(tasks))

    def best(self, tasks: Sequence[TaskInfo] | None = None) -> ConfigSummary | None:
        """The configuration with the highest aIoU (then IoU, then the lower id), or None if none is scored."""
        rows = [s for s in (self.summary(c, tasks) for c in self.configs) if s.scored]
        return max(rows, key=lambda s: (s.aiou, s.iou, -s.config.id)) if rows else None

    def per_object(self, summary: ConfigSummary) -> list[dict]:
        """The best configuration's tasks: IoU at its best threshold and aIoU (Table 3)."""
        out = []
        k = int(np.argmin(np.abs(THRESHOLDS - summary.threshold))) if summary.threshold is not None else None
        for t in self.tasks:
            r = self.runs.get((summary.config.key, t.id))
            if r is None:
                continue
            out.append({"task": t.id, "sample_id": t.sample_id, "object_class": t.object_class,
                        "affordance": t.affordance, "iou": float(r.iou[k]) if k is not None else math.nan,
                        "aiou": r.aiou, "prompt": r.prompt})
        return out

    def groups(self, key: str) -> dict[str, list[TaskInfo]]:
        out: dict[str, list[TaskInfo]] = {}
        for t in self.tasks:
            out.setdefault(getattr(t, key), []).append(t)
        return dict(sorted(out.items()))

    # ------------------------------------------------------------------------------------------------ output
    def format(self) -> str:
        n_aff = len(self.groups("affordance"))
        what = ", ".join(sorted({t.affordance for t in self.tasks})) if n_aff <= 3 else f"{n_aff} affordances"
        lines = [(f"highlight-search on {self.dataset} ({self.split}): {len(self.tasks)} tasks ({what}), "
                 f"{len(self.configs)} configurations, {len(self.runs)}/{self.total} runs done"),
                 ("IoU at the configuration's best threshold; aIoU = mean IoU over thresholds 0 … 0.99 (step 0.01); "
                 "ground truth >= 0.5"), ""]
        head = ["Config", "Prompt Strategy", "Threshold", "Learning Rate", "Depth", "Num. Aug", "Views", "IoU", "aIoU",
                "Tasks"]
        lines += _render(head, [self._row(self.summary(c)) for c in self.configs])
        best = self.best()
        for key, title, label in (("affordance", "affordance", "Affordance"),
                                  ("object_class", "object class", "Shape Class")):
            groups = self.groups(key)
            if len(groups) < 2:
                continue
            rows = []
            for name, tasks in groups.items():
                b = self.best(tasks)
                if b is not None:
                    rows.append([name, *self._row(b)])
            lines += ["", f"Best configuration per {title} (highest aIoU):"]
            lines += _render([label, *head], rows)
        if best is not None:
            objects = self.per_object(best)
            c = best.config
            lines += ["", (f"Best configuration (highest aIoU): Config {c.id} ({_strategy(c.strategy)}, lr "
                          f"{_lr(c.lr)}, depth {c.depth}, {c.augs} aug, {c.views} views) per object, IoU at "
                          f"threshold {best.threshold:.2f}:")]
            rows = [[o["sample_id"], o["object_class"], o["affordance"], _fig(o["iou"]), _fig(o["aiou"])]
                    for o in objects]
            rows.append(["Mean", "", "", _fig(_nanmean([o["iou"] for o in objects])),
                         _fig(_nanmean([o["aiou"] for o in objects]))])
            lines += _render(["Object", "Class", "Affordance", "IoU", "aIoU"], rows)
        if self.skipped:
            first = self.skipped[0]
            lines += ["", (f"{len(self.skipped)} run(s) skipped, e.g. Config {first['config']} on {first['task']}: "
                           f"{first['reason']}")]
        return "\n".join(lines)

    @staticmethod
    def _row(s: ConfigSummary) -> list[str]:
        c = s.config
        return [f"Config {c.id}", _strategy(c.strategy), "–" if s.threshold is None else f"{s.threshold:.2f}",
                _lr(c.lr), str(c.depth), str(c.augs), str(c.views), _fig(s.iou), _fig(s.aiou),
                f"{s.done}/{s.total}" if s.done < s.total else str(s.total)]

    def as_dict(self) -> dict:
        best = self.best()

        def summ(s: ConfigSummary) -> dict:
            return {**asdict(s.config), "threshold": s.threshold, "iou": s.iou, "aiou": s.aiou, "done": s.done,
                    "scored": s.scored, "tasks": s.total, "curve": [float(x) for x in s.curve]}

        return {"dataset": self.dataset, "split": self.split, "thresholds": [float(x) for x in THRESHOLDS],
                "runs_done": len(self.runs), "runs_total": self.total, "ran": self.ran, "reused": self.reused,
                "seconds": self.seconds, "configs": [summ(self.summary(c)) for c in self.configs],
                "best": None if best is None else {**summ(best), "objects": self.per_object(best)},
                "tasks": [asdict(t) for t in self.tasks], "skipped": self.skipped}


def _strategy(s: str) -> str:
    return {"affordance_specific": "Affordance-Specific"}.get(s, s.capitalize())


def _lr(v: float) -> str:
    return f"{v:g}"


def _fig(v: float) -> str:
    return "nan" if not math.isfinite(v) else f"{v:.4f}"


def _nanmean(values: Sequence[float]) -> float:
    a = np.asarray(values, dtype=np.float64)
    return float(np.nanmean(a)) if np.isfinite(a).any() else math.nan


def _render(header: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def line(r: list[str]) -> str:
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))).rstrip()

    return [line(header), *(line(r) for r in rows)]


# ---------------------------------------------------------------------------------------------------- running
def search_tasks(ds: Dataset, split: str, *, affordance: str | None = None,
                 object_class: str | None = None) -> list[TaskInfo]:
    """The tasks of ``split`` (optionally one affordance and / or one object class, case-insensitive); an
    AffvizError naming the splits there are when none is left."""
    tasks = ds.tasks(split) if split in ds.splits else []
    aff = ds.resolve_affordance(affordance) if affordance else None
    out = []
    for t in tasks:
        cls = ds.class_of(t.sample_id)
        if aff is not None and t.affordance != aff:
            continue
        if object_class is not None and cls.lower() != object_class.lower():
            continue
        out.append(TaskInfo(t.id, t.sample_id, cls, t.affordance))
    if not out:
        only = "".join(f" with {w} {v!r}" for w, v in (("affordance", affordance), ("class", object_class)) if v)
        raise AffvizError(f"split {split!r} has no tasks{only}", file=ds.root,
                          fix=f"the dataset's splits: {', '.join(ds.splits) or 'none'} (--split NAME)")
    return out


def _manifest(ds: Dataset, model, split: str, seeds: Sequence[int], spec: str | None,
              options: Mapping[str, object] | None) -> dict:
    base = {k: v for k, v in asdict(model.config).items() if k not in GRID_KEYS and k != "threshold"}
    # Not the prompt table: each run keeps its prompt, and a run whose prompt changed is run again.
    opts = {k: str(v) for k, v in sorted((options or {}).items()) if v is not None and k != "prompts"}
    if "clip" not in opts and os.environ.get("AFFVIZ_CLIP"):   # the CLIP the factory falls back to
        opts["clip"] = os.environ["AFFVIZ_CLIP"]
    want = {"kind": "affviz highlight-search", "dataset": str(Path(ds.root).resolve()), "format": ds.format,
            "split": split, "model": spec or model.name, "options": opts,
            "config": base, "seeds": [int(s) for s in seeds]}
    return json.loads(json.dumps(want))


def _open_out(out: Path, want: dict) -> dict[tuple[str, str], Run]:
    """The runs already in ``out`` (after checking it holds a search with the same settings); creates it."""
    from affviz.store.atomic import remove_stale_temps, write_bytes

    out = Path(out)
    runs_dir = out / RUNS
    found: dict[tuple[str, str], Run] = {}
    if out.exists() and any(out.iterdir()):
        if not (out / MANIFEST).is_file():
            raise AffvizError("is not empty and holds no highlight-search results", file=out,
                              fix="choose an empty or new --out folder")
        try:
            old = json.loads((out / MANIFEST).read_text())
        except (OSError, ValueError) as exc:
            raise AffvizError(f"cannot read it ({exc})", file=out / MANIFEST,
                              fix="choose another --out folder") from None
        diff = [k for k in want if old.get(k) != want[k]]
        if diff:
            k = diff[0]
            was, now = old.get(k), want[k]
            if isinstance(was, dict) and isinstance(now, dict):   # name the parameters that differ
                keys = [f for f in sorted(set(was) | set(now)) if was.get(f) != now.get(f)]
                what = "; ".join(f"{f} {json.dumps(was.get(f))}, now {json.dumps(now.get(f))}" for f in keys)
            else:
                what = f"{json.dumps(was)}, now {json.dumps(now)}"
            raise AffvizError(f"holds a search with another {k} ({what[:300]})", file=out,
                              fix="run it with the same dataset, split, model, --steps and seeds to resume it, "
                                  "or choose another --out folder")
        if runs_dir.is_dir():
            remove_stale_temps(runs_dir)   # a killed writer's temp file; the runs themselves are never torn
            for p in sorted(runs_dir.glob("*.npz")):
                try:
                    r = Run.load(p)
                except (OSError, ValueError, KeyError) as exc:
                    print(f"affviz: warning: {p}: unreadable ({exc}); running it again", file=sys.stderr)
                    continue
                found[(r.config_key, r.task)] = r
    runs_dir.mkdir(parents=True, exist_ok=True)
    if not (out / MANIFEST).is_file():
        write_bytes(out / MANIFEST, json.dumps(want, indent=2).encode())
    return found


def highlight_search(dataset: Dataset, model, grid: Mapping[str, Sequence] | None = None, *, split: str = "val",
                     seeds: Sequence[int] = (0,), out: Path | str, progress: bool = True,
                     steps: int | None = None, affordance: str | None = None, object_class: str | None = None,
                     spec: str | None = None, options: Mapping[str, object] | None = None,
                     stop_after: int | None = None) -> SearchResult:
    """Run every configuration of ``grid`` (:func:`grid_configs`) on every task of ``split`` with ``model`` (a
    :class:`~affviz.models.highlighter.HighlighterModel`; ``steps`` overrides its steps), the probabilities of a task
    being the mean over ``seeds``; store each run in ``out`` as it ends and skip the runs already there.

    ``spec`` / ``options``: how the model was opened, kept in ``out`` so a resume with another model is refused.
    ``stop_after``: stop after this many new runs (an interrupted search, for tests). Returns the
    :class:`SearchResult` (its ``format()`` is the paper's tables)."""
    if not hasattr(model, "with_config"):
        raise AffvizError(f"model {getattr(model, 'name', model)!r} is not the highlighter",
                          fix="highlight-search runs the highlighter (--model highlighter, or a factory of it)")
    seeds = tuple(int(s) for s in seeds)
    if not seeds:
        raise AffvizError("no seeds given", fix="give at least one seed, e.g. --seeds 0")
    configs = grid_configs(grid)
    base = model.with_config(threshold=None, **({"steps": int(steps)} if steps is not None else {}))
    models = {c.key: base.with_config(strategy=c.strategy, **c.changes()) for c in configs}   # checks each config
    tasks = search_tasks(dataset, split, affordance=affordance, object_class=object_class)
    t0 = time.perf_counter()
    found = _open_out(Path(out), _manifest(dataset, base, split, seeds, spec, options))
    result = SearchResult(str(dataset.root), split, configs, tasks, {})
    pending: list[tuple[SearchConfig, TaskInfo, str]] = []
    for c in configs:
        for t in tasks:
            try:
                prompt = models[c.key].prompt_for(target={"affordance": t.affordance, "shape": t.object_class})
            except AffvizError as exc:   # e.g. no affordance-specific template for this affordance
                result.skipped.append({"task": t.id, "config": c.id, "reason": str(exc)})
                continue
            r = found.get((c.key, t.id))
            if r is not None and r.prompt == prompt:    # a changed prompt table runs it again
                result.runs[(c.key, t.id)] = r
            else:
                pending.append((c, t, prompt))
    result.reused = len(result.runs)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=result.reused + len(pending), initial=result.reused, desc="highlight-search", unit="run",
                   file=sys.stderr)
    runs_dir = Path(out) / RUNS
    try:
        sample = None
        for c, t, prompt in pending:
            if stop_after is not None and result.ran >= stop_after:
                break
            if bar is not None:
                bar.set_postfix_str(f"Config {c.id} · {t.id}", refresh=False)
            try:
                if sample is None or sample.id != t.sample_id:   # keep the last one: a sample's tasks follow
                    sample = dataset.sample(t.sample_id)
                gt = sample.labels.get(t.affordance)
                if gt is None:
                    raise AffvizError(f"the sample has no {t.affordance!r} labels")
                r0 = time.perf_counter()
                target = {"affordance": t.affordance, "shape": t.object_class}
                outs = [models[c.key].run(sample.points, target=target, seed=s) for s in seeds]
            except AffvizError as exc:
                result.skipped.append({"task": t.id, "config": c.id, "reason": str(exc)})
                if bar is not None:
                    bar.update(1)
                continue
            probs = np.mean([o.probabilities for o in outs], axis=0).astype(np.float32)
            positive = np.asarray(gt).reshape(-1) >= POSITIVE
            run = Run(c.key, t.id, prompt, probs, iou_curve(probs, positive), aiou(probs, positive, THRESHOLDS),
                      time.perf_counter() - r0, min(o.steps_done for o in outs))
            run.save(runs_dir)
            result.runs[(c.key, t.id)] = run
            result.ran += 1
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    result.seconds = time.perf_counter() - t0
    return result
