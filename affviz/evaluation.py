"""Run grounding models over a dataset's tasks and build the field's tables (docs/formats.md §6).

The official protocols: LASO averages the predictions of 3 passes seeded 0, 1, 2 (its farthest point sampling starts
at a random point); PIAD and PIADv2 make one pass seeded 42. ``--votes N`` averages passes seeded 0 … N-1 instead.
QueryMe's robustness protocol (:func:`noise_sweep`) moves a fraction rho of each object's points by a fixed offset
before inference and reports AUC as rho grows. QueryMe's Table 1 (:func:`evaluate_settings`) evaluates every model on
each setting of a PIAD / PIADv2 folder (Seen, Unseen_obj, Unseen_aff), a checkpoint per setting, in one table.
"""
from __future__ import annotations

import csv
import math
import sys
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from affviz.core.errors import AffvizError
from affviz.core.metrics import PRINTED, aggregate, format_metric, sample_metrics
from affviz.core.sample import InteractionImage, Task
from affviz.formats.dataset import Dataset
from affviz.models.base import build_query, check_scores

GROUPS = {"class": "object_class", "affordance": "affordance"}
PROTOCOLS = {"laso": (0, 1, 2), "piad": (42,), "piadv2": (42,)}
NOISE_RHOS = (0.0, 0.15, 0.3, 0.45, 0.6, 0.75, 0.85)


# (task, seed) passes per model call in ``affviz eval`` / ``predict`` (``--batch-size``); chosen by measuring
# (docs/models.md §1): no size was slower than 1, larger ones did not separate from 8, and 8 bounds the memory.
DEFAULT_BATCH_SIZE = 8


def cli_batch_size(args) -> int:
    """``--batch-size`` of parsed CLI arguments, :data:`DEFAULT_BATCH_SIZE` when not given; at least 1."""
    n = getattr(args, "batch_size", None)
    n = DEFAULT_BATCH_SIZE if n is None else int(n)
    if n < 1:
        raise AffvizError(f"--batch-size must be at least 1, got {n}")
    return n


def protocol_seeds(dataset_format: str, *, votes: int | None = None) -> tuple[int, ...]:
    """The seeds of a dataset's official protocol (one pass seeded 0 where it has none); ``votes`` overrides."""
    if votes is not None:
        if votes < 1:
            raise AffvizError(f"--votes must be at least 1, got {votes}")
        return tuple(range(votes))
    return PROTOCOLS.get(dataset_format, (0,))


@dataclass
class Evaluation:
    """Per-task metric rows of one model, the tables built from them, and the tasks it could not run."""

    model: str
    split: str | None
    rows: list[dict]
    tables: dict
    skipped: list[dict] = field(default_factory=list)
    seeds: tuple[int, ...] = (0,)
    seconds: float = 0.0

    def as_dict(self) -> dict:
        return {"model": self.model, "split": self.split, "seeds": list(self.seeds), "seconds": self.seconds,
                "tables": self.tables, "rows": self.rows, "skipped": self.skipped}


def load_image(image: InteractionImage) -> np.ndarray:
    """The image as (H, W, 3) uint8 RGB; a FormatError naming the file if it is not a readable image, is truncated,
    or has more pixels than ``affviz.core.images.MAX_PIXELS`` (refused before decoding)."""
    from affviz.core.images import read_image

    return read_image(image.path)


def query_of(task: Task, inputs: frozenset[str], object_class: str | None = None) -> dict:
    """The keyword arguments of ``predict`` for this task, restricted to what the model reads
    (:func:`affviz.models.base.build_query`: a missing question or image raises ``MissingInput``); ``object_class``
    is the sample's, for the models reading the ``target``."""
    return build_query(inputs, task=task.id, text=task.question, image=task.image, knowledge=task.knowledge,
                       target={"affordance": task.affordance, "shape": object_class}, entry=task.id)


# A runner (``affviz.cluster``'s Ray runner) answers tasks elsewhere: ``runner(tasks, seeds)`` yields ``(task id,
# prediction (the mean over the seeds) or None, reason or None)`` in any order; with ``points_of`` (the noise sweep)
# it is called as ``runner(tasks, seeds, points_of=points_of)``.
Runner = Callable[..., Iterator[tuple[str, "np.ndarray | None", "str | None"]]]


def run_tasks(ds: Dataset, model, tasks: Sequence[Task], *, seeds: Sequence[int] = (0,), progress: bool = True,
              points_of: Callable[[Task, np.ndarray], np.ndarray] | None = None, desc: str | None = None,
              batch_size: int = 1, runner: Runner | None = None):
    """Yield ``(task, sample, prediction, None)`` per task, or ``(task, None, None, reason)`` for a task the model
    cannot answer (no question, no saved prediction, a broken image, a wrong-length output …).

    The prediction is the mean over ``seeds``; ``points_of(task, points)`` may replace the points (the noise sweep).
    ``batch_size`` (task, seed) passes go to the model at once (:func:`affviz.models.base.predict_many`: its
    ``predict_batch`` when it has one); the stream is the same as with 1, in task order — a batch that fails is run
    again pass by pass, so one bad task only skips itself. ``runner`` (see :data:`Runner`) runs the passes elsewhere;
    the samples are still read here, and the tuples come in the runner's order.
    """
    if batch_size < 1:
        raise AffvizError(f"--batch-size must be at least 1, got {batch_size}")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), desc=desc or model.name, unit="task", file=sys.stderr)
    stream = (_run_remote(ds, model, tasks, seeds, points_of, runner) if runner is not None else
              _run_local(ds, model, tasks, seeds, points_of, batch_size))
    try:
        for item in stream:
            if bar is not None:
                bar.update(1)
            yield item
    finally:
        if bar is not None:
            bar.close()


def _prepare(ds: Dataset, model, task: Task, points_of):
    """(sample, points, query) of a task; AffvizError when it cannot be run."""
    sample = ds.sample(task.sample_id)
    points = sample.points if points_of is None else points_of(task, sample.points)
    return sample, points, query_of(task, model.inputs, sample.object_class)


def _run_local(ds: Dataset, model, tasks: Sequence[Task], seeds: Sequence[int], points_of, batch_size: int):
    from affviz.models.base import predict_many

    seeds = [int(s) for s in seeds]
    batched = batch_size > 1 and getattr(model, "predict_batch", None) is not None
    for b0 in range(0, len(tasks), batch_size):
        chunk = tasks[b0:b0 + batch_size]
        ready: dict[int, tuple] = {}
        failed: dict[int, str] = {}
        for i, task in enumerate(chunk):
            try:
                ready[i] = _prepare(ds, model, task, points_of)
            except AffvizError as exc:
                failed[i] = str(exc)
        # The chunk's (task, seed) passes in task then seed order, batch_size per call.
        passes = [(i, s) for i in ready for s in seeds]
        outs: dict[tuple[int, int], np.ndarray] = {}
        for p0 in range(0, len(passes), batch_size):
            part = passes[p0:p0 + batch_size]
            got = None
            if batched:
                try:
                    got = predict_many(model, [ready[i][1] for i, _ in part], [ready[i][2] for i, _ in part],
                                       [s for _, s in part])
                except Exception:  # noqa: BLE001 — find the culprit: each pass alone, as with --batch-size 1
                    got = None
            for k, (i, s) in enumerate(part):
                if i in failed:
                    continue
                try:
                    out = got[k] if got is not None else model.predict(ready[i][1], seed=s, **ready[i][2])
                    outs[(i, s)] = checked_scores(model.name, out, len(ready[i][1]), entry=chunk[i].id)
                except AffvizError as exc:
                    failed[i] = str(exc)
        for i, task in enumerate(chunk):
            if i in failed:
                yield task, None, None, failed[i]
            else:
                yield task, ready[i][0], np.mean([outs[(i, s)] for s in seeds], axis=0).astype(np.float32), None


def _run_remote(ds: Dataset, model, tasks: Sequence[Task], seeds: Sequence[int], points_of, runner: Runner):
    by_id = {t.id: t for t in tasks}
    answers = runner(list(tasks), tuple(int(s) for s in seeds), **({"points_of": points_of} if points_of else {}))
    for task_id, pred, reason in answers:
        task = by_id[task_id]
        if reason is not None:
            yield task, None, None, reason
            continue
        try:
            sample = ds.sample(task.sample_id)
            yield task, sample, checked_scores(model.name, pred, len(sample.points), entry=task.id), None
        except AffvizError as exc:
            yield task, None, None, str(exc)


def evaluate(ds: Dataset, model, *, split: str | None = None, seeds: Sequence[int] = (0,),
             progress: bool = True, points_of: Callable[[Task, np.ndarray], np.ndarray] | None = None,
             desc: str | None = None, batch_size: int = 1, runner: Runner | None = None) -> Evaluation:
    """Metrics of ``model`` on every task of ``split``; the prediction of a task is the mean over ``seeds``.

    Tasks a model cannot answer, or whose sample has no labels for the affordance, are listed in ``skipped``.
    ``batch_size`` and ``runner``: as :func:`run_tasks`; rows and skipped tasks are in task order whatever the
    runner's order, so the tables are the same.
    """
    import time

    rows, skipped = [], []
    t0 = time.perf_counter()
    tasks = ds.tasks(split)
    for task, sample, pred, reason in run_tasks(ds, model, tasks, seeds=seeds, progress=progress,
                                                points_of=points_of, batch_size=batch_size, runner=runner,
                                                desc=desc or f"{model.name} on {split or 'all'}"):
        gt = sample.labels.get(task.affordance) if sample is not None else None
        if reason is None and gt is None:
            reason = f"the sample has no {task.affordance!r} labels"
        if reason is not None:
            skipped.append({"task": task.id, "reason": reason})
            continue
        rows.append({"task": task.id, "sample_id": task.sample_id, "object_class": sample.object_class,
                     "affordance": task.affordance, **sample_metrics(pred, gt)})
    if runner is not None:
        order = {t.id: k for k, t in enumerate(tasks)}
        rows.sort(key=lambda r: order[r["task"]])
        skipped.sort(key=lambda r: order[r["task"]])
    tables = aggregate(rows) if rows else {}
    # A prediction folder answers the same whatever the seed: report the passes its predictions were made with.
    made_with = tuple(getattr(model, "seeds", seeds)) if "task" in model.inputs else tuple(seeds)
    return Evaluation(model.name, split, rows, tables, skipped, made_with, time.perf_counter() - t0)


def save_predictions(ds: Dataset, model, out: Path, *, spec: str | None = None, split: str | None = None,
                     seeds: Sequence[int] = (0,), overwrite: bool = False, progress: bool = True,
                     batch_size: int = 1, runner: Runner | None = None) -> dict:
    """Write ``model``'s prediction of every task of ``split`` to the prediction folder ``out`` (one ``.npy`` per task
    id, replaced atomically, and ``affviz-predictions.json``). A stopped run continues where it stopped when run again
    with the same model and seeds. ``batch_size`` and ``runner``: as :func:`run_tasks`. Returns the manifest."""
    import datetime
    import json

    from affviz import __version__
    from affviz.models.predictions import MANIFEST, PredictionFolder, write_prediction
    from affviz.store.atomic import write_bytes

    out = Path(out)
    want = {"model": model.name, "spec": spec or model.name, "dataset": str(Path(ds.root).resolve()),
            "format": ds.format, "split": split, "seeds": list(seeds)}
    done: set[str] = set()
    if out.exists() and any(out.iterdir()):
        old = PredictionFolder(out).manifest if (out / MANIFEST).is_file() else None
        same = old is not None and all(old.get(k) == v for k, v in want.items())
        if overwrite:
            if old is None:
                raise AffvizError("is not empty and holds no affviz predictions: not overwriting it", file=out,
                                  fix="choose an empty or new --out folder")
            for p in out.rglob("*.npy"):
                p.unlink()
        elif same:
            done = set(PredictionFolder(out).task_ids)
        else:
            what = f"predictions of {old.get('spec')!r} (seeds {old.get('seeds')})" if old else "other files"
            raise AffvizError(f"already holds {what}", file=out,
                              fix="choose another --out folder, or pass --overwrite to replace its predictions")
    out.mkdir(parents=True, exist_ok=True)
    manifest = {**want, "affviz": __version__, "status": "running",
                "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
    write_bytes(out / MANIFEST, json.dumps(manifest, indent=2).encode())
    tasks = [t for t in ds.tasks(split) if t.id not in done]
    skipped, written = [], len(done)
    for task, _sample, pred, reason in run_tasks(ds, model, tasks, seeds=seeds, progress=progress,
                                                 batch_size=batch_size, runner=runner,
                                                 desc=f"{model.name} -> {out.name}"):
        if reason is not None:
            skipped.append({"task": task.id, "reason": reason})
            continue
        write_prediction(out, task.id, pred)
        written += 1
    manifest.update(status="complete", tasks=written, skipped=skipped,
                    finished=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))
    write_bytes(out / MANIFEST, json.dumps(manifest, indent=2).encode())
    return manifest


def checked_scores(name: str, out, n: int, *, entry: object = None) -> np.ndarray:
    """A model's output as float32 (n,), or an AffvizError naming the model and ``entry`` (the task):
    :func:`affviz.models.base.check_scores`, the check the viewer runs too."""
    return check_scores(out, n, who=f"{name} returned", entry=entry)


# ------------------------------------------------------------------------------------------------- tables
# (column name, metric, scale, decimals) of the printed tables: core.metrics.PRINTED, in its order.
COLUMNS = tuple((name, key, scale, digits) for key, (name, scale, digits) in PRINTED.items())


def _cells(t: dict) -> list[str]:
    return [format_metric(key, t[key], missing="nan") for _, key, _, _ in COLUMNS] + [str(t["n"])]


def _render(header: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    def line(r: list[str]) -> str:
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
    return [line(header), *(line(r) for r in rows)]


def _protocol_line(evs: Sequence[Evaluation]) -> str:
    seeds = sorted({tuple(e.seeds) for e in evs})
    what = "; ".join(f"mean of {len(s)} pass{'es' if len(s) > 1 else ''} seeded {', '.join(map(str, s))}"
                     if s else "saved predictions (passes not recorded)" for s in seeds)
    return f"split {evs[0].split or 'all'} · {what} · AUC and aIoU x 100"


def format_tables(evs: Evaluation | Sequence[Evaluation], *, by: Sequence[str] = ()) -> str:
    """The papers' layout: AUC and aIoU x 100, SIM and MAE as fractions, n tasks; several models in one table.

    Overall: one row per model. ``by`` ("class", "affordance"): one row per group, each model's four columns side by
    side (a group a model has no task of shows nan).
    """
    evs = [evs] if isinstance(evs, Evaluation) else list(evs)
    out = [_protocol_line(evs)]
    head = ["model", *(c[0] for c in COLUMNS), "n"]
    out += _render(head, [[e.model, *(_cells(e.tables["overall"]) if e.rows else ["nan"] * 4 + ["0"])]
                          for e in evs])
    for key in by:
        groups = sorted({g for e in evs if e.rows for g in e.tables[GROUPS[key]]})
        empty = {"auc": math.nan, "aiou": math.nan, "sim": math.nan, "mae": math.nan, "n": 0}
        if len(evs) == 1:
            header = [key, *(c[0] for c in COLUMNS), "n"]
        else:
            header = [key] + [f"{e.model} {c[0]}" for e in evs for c in COLUMNS]
        rows = []
        for g in groups:
            cells = []
            for e in evs:
                c = _cells(e.tables.get(GROUPS[key], {}).get(g, empty) if e.rows else empty)
                cells += c if len(evs) == 1 else c[:-1]
            rows.append([g, *cells])
        out += ["", f"per {key}:", *_render(header, rows)]
    for e in evs:
        if e.skipped:
            out += ["", (f"{e.model}: skipped {len(e.skipped)} tasks, e.g. {e.skipped[0]['task']}: "
                         f"{e.skipped[0]['reason']}")]
    return "\n".join(out)


def table_records(evs: Sequence[Evaluation], *, by: Sequence[str] = ()) -> list[dict]:
    """The printed tables as records (model, table, group, AUC, aIoU, SIM, MAE, n) — AUC and aIoU x 100."""
    recs = []
    for e in evs:
        if not e.rows:
            continue
        parts = [("overall", {"overall": e.tables["overall"]})] + [(k, e.tables[GROUPS[k]]) for k in by]
        for table, groups in parts:
            for g, t in groups.items():
                recs.append({"model": e.model, "split": e.split or "all", "seeds": " ".join(map(str, e.seeds)),
                             "table": table, "group": g,
                             **{name: t[key] * scale for name, key, scale, _ in COLUMNS}, "n": t["n"]})
    return recs


def write_csv(path: Path, records: Sequence[dict]) -> None:
    """Records as CSV (written atomically); a missing metric is an empty cell (NaN)."""
    import io

    from affviz.store.atomic import write_bytes

    if not records:
        raise AffvizError("nothing to write: no model scored any task", file=path)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(records[0]), lineterminator="\n")
    w.writeheader()
    for r in records:
        w.writerow({k: ("" if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()})
    write_bytes(Path(path), buf.getvalue().encode())


# ------------------------------------------------------------------------------------------------- noise sweep
def perturb_points(points: np.ndarray, rho: float, offset: float, *, key: str) -> np.ndarray:
    """A copy of ``points`` with a fraction ``rho`` of them moved by ``offset`` x the object's radius.

    Each moved point goes the fixed distance along its own random direction; which points and which directions depend
    only on ``key`` (the task id) and ``rho``, so every model sees the very same perturbed cloud.
    """
    pts = np.array(points, dtype=np.float32, copy=True)
    n = len(pts)
    k = int(round(rho * n))
    if k == 0 or offset == 0:
        return pts
    rng = np.random.default_rng([zlib.crc32(key.encode()), int(round(rho * 1000))])
    idx = rng.choice(n, size=k, replace=False)
    d = rng.normal(size=(k, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    radius = float(np.linalg.norm(pts - pts.mean(0), axis=1).max()) or 1.0
    pts[idx] += (d * offset * radius).astype(np.float32)
    return pts


@dataclass
class NoiseSweep:
    rhos: tuple[float, ...]
    offset: float
    results: dict[str, list[Evaluation]]   # model -> one Evaluation per rho

    def records(self) -> list[dict]:
        return [{"model": m, "rho": rho, "offset": self.offset, **{name: e.tables["overall"][key] * scale
                                                                  if e.rows else math.nan
                                                                  for name, key, scale, _ in COLUMNS},
                 "n": len(e.rows)}
                for m, evs in self.results.items() for rho, e in zip(self.rhos, evs)]

    def format(self) -> str:
        head = ["rho", *(f"{m} AUC" for m in self.results)]
        rows = [[f"{rho:.2f}", *(format_metric("auc", evs[i].tables["overall"]["auc"] if evs[i].rows else None,
                                               missing="nan")
                                 for evs in self.results.values())] for i, rho in enumerate(self.rhos)]
        return "\n".join([(f"noise sweep: a fraction rho of each object's points moved by {self.offset:g} x its "
                           "radius (QueryMe protocol); AUC x 100"), *_render(head, rows)])

    def plot(self, path: Path) -> Path:
        """AUC against rho, one line per model, as a PNG."""
        import io

        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from affviz.store.atomic import write_bytes

        fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
        for m, evs in self.results.items():
            ax.plot(self.rhos, [e.tables["overall"]["auc"] * 100 if e.rows else math.nan for e in evs],
                    marker="o", label=m)
        ax.set_xlabel("fraction of points perturbed (rho)")
        ax.set_ylabel("AUC (x 100)")
        ax.set_title(f"Robustness to point noise (offset {self.offset:g} x radius)")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png")
        plt.close(fig)
        write_bytes(Path(path), buf.getvalue())
        return Path(path)


def noise_sweep(ds: Dataset, models: Sequence, *, split: str | None, seeds: Sequence[int] = (0,),
                rhos: Sequence[float] = NOISE_RHOS, offset: float = 0.1, progress: bool = True,
                batch_size: int = 1, runner: Runner | None = None) -> NoiseSweep:
    """QueryMe's robustness protocol: evaluate every model at each rho on the same perturbed clouds."""
    for rho in rhos:
        if not 0.0 <= rho <= 1.0:
            raise AffvizError(f"rho must lie in [0, 1], got {rho}")
    results: dict[str, list[Evaluation]] = {}
    for model in models:
        if "task" in model.inputs:
            raise AffvizError(f"{model.name!r} is a folder of saved predictions: it cannot answer perturbed points",
                              fix="give the model itself to --noise-sweep")
        results[model.name] = [
            evaluate(ds, model, split=split, seeds=seeds, progress=progress, desc=f"{model.name} rho={rho:.2f}",
                     batch_size=batch_size, runner=runner,
                     points_of=lambda task, pts, rho=rho: perturb_points(pts, rho, offset, key=task.id))  # type: ignore[misc]  # mypy#15459
            for rho in rhos]
    return NoiseSweep(tuple(rhos), offset, results)


# ------------------------------------------------------------------------------------------------- settings (Table 1)
# A PIAD / PIADv2 folder holds one dataset per setting (``Data/<setting>/``): the same kind of task, other objects or
# affordances held out of training. QueryMe's Table 1 (and GREAT's) puts them side by side: a row per model, a column
# group per setting, each AUC, aIoU, SIM, MAE. Each setting is opened as its own dataset, with its own checkpoint per
# model (``{setting}`` in a spec), and evaluated on its test split.
SETTING_ORDER = {"piad": ("Seen", "Unseen"), "piadv2": ("Seen", "Unseen_obj", "Unseen_aff")}   # the papers' order
SETTING_TITLES = {"Seen": "Seen", "Unseen": "Unseen", "Unseen_obj": "Unseen Object",
                  "Unseen_aff": "Unseen Affordance"}
BETTER = {"auc": "↑", "aiou": "↑", "sim": "↑", "mae": "↓"}   # MAE is an error: lower is better
# ``{setting}`` in a --model spec is the setting in lower case (``best_unseen_obj.pt``, as GREAT names its files);
# ``{Setting}`` as the dataset spells its folder (``IAG_Unseen.pt``, as IAG-Net's release does).
PLACEHOLDERS = ("{setting}", "{Setting}")


def dataset_settings(root: str | Path, *, format: str | None = None) -> tuple[str, tuple[str, ...]]:  # noqa: A002
    """``(format, settings found on disk, in the papers' order)``: the setting folders (``Data/<setting>/`` with
    list files) of a PIAD or PIADv2 folder. AffvizError naming the folder and its format for a dataset without
    settings, or a setting folder given itself."""
    from affviz.formats import detect_format, format_module
    from affviz.formats.piad import find_setting_dir

    root = Path(root)
    fmt = format or detect_format(root)
    if fmt not in SETTING_ORDER:
        why = ("LASO's seen and unseen settings differ only in their train split: its test is one table"
               if fmt == "laso" else "it has no settings")
        raise AffvizError(f"is a {fmt} dataset and --settings evaluates the settings of a PIAD (Seen, Unseen) or "
                          f"PIADv2 (Seen, Unseen_obj, Unseen_aff) folder: {why}", file=root,
                          fix="drop --settings to evaluate its tasks as one table (e.g. --split test)")
    module = format_module(fmt)
    found = tuple(s for s in SETTING_ORDER[fmt] if find_setting_dir(root, (s,), module.POINT_LISTS) is not None)
    if not found:
        raise AffvizError(f"holds the lists of one {fmt} setting itself ({root.name}), not the settings' folders",
                          file=root, fix=f"give the folder holding Data/ (Data/{', Data/'.join(SETTING_ORDER[fmt])})")
    return fmt, found


def choose_settings(found: Sequence[str], wanted: Sequence[str] | None, *, root: Path) -> tuple[str, ...]:
    """The settings to evaluate: ``wanted`` (any case, in the order given) or, for None or empty, all ``found``."""
    if not wanted:
        return tuple(found)
    chosen = []
    for w in wanted:
        match = [s for s in found if s.lower() == str(w).strip().lower()]
        if not match:
            raise AffvizError(f"has no setting {w!r}", file=root, fix=f"its settings: {', '.join(found)}")
        if match[0] not in chosen:
            chosen.append(match[0])
    return tuple(chosen)


def setting_spec(spec: str, setting: str) -> str:
    """A ``--model`` spec for one setting: ``{setting}`` becomes the setting in lower case, ``{Setting}`` as the
    dataset spells it (``great=ckpts/best_{setting}.pt`` -> ``great=ckpts/best_unseen_obj.pt``)."""
    return str(spec).replace("{setting}", setting.lower()).replace("{Setting}", setting)


def has_placeholder(spec: str) -> bool:
    return any(p in str(spec) for p in PLACEHOLDERS)


def setting_label(spec: str) -> str | None:
    """The table row of a spec with a placeholder: its label with the placeholder kept (``great[best_{setting}]``);
    None for a spec without one (its model's own name is the row)."""
    from affviz.models.registry import ModelSpec

    if not has_placeholder(spec):
        return None
    parsed = ModelSpec.parse(spec)          # the placeholder names no file: never a prediction folder here
    if parsed.checkpoint is None and not parsed.keywords and ("/" in spec or "\\" in spec):
        return spec                         # a prediction folder per setting: the path says which
    return parsed.label


def check_setting_specs(specs: Sequence[str], settings: Sequence[str]) -> None:
    """Before anything runs: each placeholder spec's file exists for every setting (a missing ``best_unseen_aff.pt``
    would otherwise stop the run after the other settings)."""
    from affviz.models.registry import ModelSpec, parse_keywords

    for spec in specs:
        if not has_placeholder(spec):
            continue
        folder_per_setting = has_placeholder(parse_keywords(ModelSpec.split(spec)[0])[0])
        for s in settings:
            text = setting_spec(spec, s)
            parsed = ModelSpec.parse(text)
            if parsed.checkpoint is not None and not parsed.checkpoint.exists():
                missing: Path = parsed.checkpoint
            elif parsed.checkpoint is None and parsed.predictions is None and folder_per_setting:
                missing = Path(parsed.name)     # the placeholder is in the path of a prediction folder
            else:
                continue
            raise AffvizError(f"--model {spec}: no such {'file' if parsed.checkpoint else 'prediction folder'} for "
                              f"setting {s} ({text})", file=missing,
                              fix="{setting} is the setting in lower case (seen, unseen_obj ...), {Setting} as "
                                  "the folder spells it (Seen, Unseen_obj ...)")


@dataclass
class SettingsTable:
    """Every model on every setting (QueryMe's Table 1): ``results[model][setting]`` is an :class:`Evaluation`."""

    root: Path
    dataset_format: str
    split: str
    settings: tuple[str, ...]
    results: dict[str, dict[str, Evaluation]]

    def cell(self, model: str, setting: str, key: str) -> float:
        """One figure as printed (AUC and aIoU x 100); NaN where the model scored no task of the setting."""
        e = self.results.get(model, {}).get(setting)
        if e is None or not e.rows:
            return math.nan
        return float(e.tables["overall"][key]) * PRINTED[key][1]

    def records(self) -> list[dict]:
        """A record per (model, setting): AUC and aIoU x 100, SIM, MAE, n tasks scored, skipped tasks."""
        recs = []
        for m, by_setting in self.results.items():
            for s in self.settings:
                e = by_setting.get(s)
                recs.append({"model": m, "setting": s, "split": self.split,
                             "seeds": " ".join(map(str, e.seeds)) if e is not None else "",
                             **{name: self.cell(m, s, key) for name, key, _, _ in COLUMNS},
                             "n": len(e.rows) if e is not None else 0,
                             "skipped": len(e.skipped) if e is not None else 0})
        return recs

    def best(self) -> set[tuple[str, str, str]]:
        """(model, setting, metric) of the best figure of each column, ties (at the printed precision) included;
        a column with fewer than two figures has none."""
        out = set()
        for s in self.settings:
            for _, key, _, digits in COLUMNS:
                vals = {m: round(v, digits) for m in self.results if math.isfinite(v := self.cell(m, s, key))}
                if len(vals) < 2:
                    continue
                top = (max if BETTER[key] == "↑" else min)(vals.values())
                out |= {(m, s, key) for m, v in vals.items() if v == top}
        return out

    def format(self, *, markdown: bool = False) -> str:
        """The paper's layout: a row per model, a column group per setting (AUC ↑, aIoU ↑, SIM ↑, MAE ↓). The best
        figure of each column is starred (``**bold**`` with ``markdown``)."""
        best = self.best()
        evs = [e for by in self.results.values() for e in by.values()]
        head = f"{self.format_name} settings · " + (_protocol_line(evs) if evs else f"split {self.split}")
        mark = "**bold**" if markdown else "*"

        def fig(m: str, s: str, key: str, digits: int) -> str:
            v = self.cell(m, s, key)
            text = f"{v:.{digits}f}" if math.isfinite(v) else "nan"
            if markdown:
                return f"**{text}**" if (m, s, key) in best else text
            return text + ("*" if (m, s, key) in best else " ")   # the space keeps the decimals aligned

        metric_heads = [f"{name} {BETTER[key]}" for name, key, _, _ in COLUMNS]
        rows = [[m, *(fig(m, s, key, d) for s in self.settings for _, key, _, d in COLUMNS)] for m in self.results]
        if markdown:
            header = ["model", *(f"{SETTING_TITLES.get(s, s)} {h}" for s in self.settings for h in metric_heads)]
            lines = ["| " + " | ".join(header) + " |", "| --- |" + " ---: |" * (len(header) - 1),
                     *("| " + " | ".join(r) + " |" for r in rows)]
        else:
            header = ["model", *((h + " ") for _ in self.settings for h in metric_heads)]
            table = _render(header, rows)
            widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
            groups, at = [" " * widths[0]], 1
            for s in self.settings:   # each setting's title over its four columns
                span = sum(widths[at:at + len(COLUMNS)]) + 2 * (len(COLUMNS) - 1)
                groups.append(SETTING_TITLES.get(s, s).center(span))
                at += len(COLUMNS)
            lines = [line.rstrip() for line in ["  ".join(groups), *table]]
        notes = [f"{m} on {s}: skipped {len(e.skipped)} tasks, e.g. {e.skipped[0]['task']}: {e.skipped[0]['reason']}"
                 for m, by in self.results.items() for s, e in by.items() if e.skipped]
        tail = [f"best of each column: {mark}"] if best else []
        return "\n".join([head, *lines, *tail, *([""] + notes if notes else [])])

    @property
    def format_name(self) -> str:
        return {"piad": "PIAD", "piadv2": "PIADv2"}.get(self.dataset_format, self.dataset_format)

    def as_dict(self) -> dict:
        """The records, and every evaluation (its per-task rows, raw fractions) by setting and row."""
        return {"dataset": str(self.root), "format": self.dataset_format, "split": self.split,
                "settings": list(self.settings), "records": self.records(),
                "evaluations": {s: {m: by[s].as_dict() for m, by in self.results.items() if s in by}
                                for s in self.settings}}


ModelsOf = Callable[[str], Mapping[str, object]]


def evaluate_settings(root: str | Path, models_by_setting: Mapping[str, Mapping[str, object]] | ModelsOf, *,
                      settings: Sequence[str] | None = None, split: str = "test", votes: int | None = None,
                      format: str | None = None, progress: bool = True) -> SettingsTable:  # noqa: A002
    """Every model on each setting of the PIAD / PIADv2 folder ``root``, on ``split`` with the official seeds.

    ``models_by_setting``: setting -> {row label: model}, as a mapping or as a function called once per setting just
    before it runs (so a setting's checkpoints are loaded only then, and let go after). ``settings``: which (any case;
    default the mapping's keys, or every setting on disk). AffvizError for a dataset without settings, a setting it
    has not, or a setting without ``split``.
    """
    root = Path(root)
    fmt, found = dataset_settings(root, format=format)
    if settings is None and isinstance(models_by_setting, Mapping):
        settings = list(models_by_setting)
    chosen = choose_settings(found, settings, root=root)
    models_of: ModelsOf
    if isinstance(models_by_setting, Mapping):
        by_lower = {k.lower(): v for k, v in models_by_setting.items()}
        models_of = lambda s: by_lower.get(s.lower(), {})  # noqa: E731
    else:
        models_of = models_by_setting
    from affviz.formats import open_dataset

    results: dict[str, dict[str, Evaluation]] = {}
    for s in chosen:
        ds = open_dataset(root, format=fmt, setting=s)
        if split not in ds.splits:
            raise AffvizError(f"setting {s} has no {split!r} split", file=root,
                              fix=f"its splits: {', '.join(ds.splits)}; choose one with --split")
        seeds = protocol_seeds(ds.format, votes=votes)
        for label, model in models_of(s).items():
            results.setdefault(label, {})[s] = evaluate(ds, model, split=split, seeds=seeds, progress=progress,
                                                        desc=f"{label} on {s}/{split}")
    return SettingsTable(root, fmt, split, chosen, results)
