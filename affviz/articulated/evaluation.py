"""MAAL's evaluation of actionability models (§5, Tables 1-2): ``affviz eval --task actionability --dataset D
--model maal=PATH --primitive P``.

Two metrics per primitive, for the objects of the train and of the test categories (``split.json``) apart:

- **F-score (%)** of the success likelihood σ against the simulated outcome (Where2Act's metric, which MAAL keeps):
  each valid recorded trial of the split is scored by the model, a likelihood ``>= THRESHOLD`` (0.5, as Where2Act's
  critic: logit >= 0) counts as a predicted success, and the F1 of the successes (the positive class: precision and
  recall of "succeeds") is reported. Test categories: every valid recorded trial of their objects. Train categories:
  only the trials held out of training (``affviz.articulated.training.held_out``: trial k with k % 5 == 4), since
  the demo has no unseen shapes of its training categories. ``random-actions``' likelihood is a seeded coin
  (F-score 2p·0.5 / (p + 0.5) in expectation for a success rate p); the all-positive classifier (every trial
  predicted successful, what a constant 0.5 is) scores 2p / (1 + p), printed under each block as a second
  reference (``all_positive_f`` in the JSON): a model can beat the coin and not it where p is high.
- **Sample-success (%)**: for each object of the split and each repeat r, a joint state is drawn by the recording
  recipe (``affviz.articulated.record.sample_trial``, seeded ``SEED_BASE + seed``, trial r: closed half the time),
  the object's surface points at that state (seed r), the model's actionability map φ over them, ``points`` points
  drawn without replacement with probability ∝ φ (+1e-6; a constant map: uniform), one proposal each (the model's
  best, ``proposals(k=1)``: MAAL's ρ_o), each executed in SAPIEN (``ArticulationSim``, a fresh scene per execution,
  acting on the link the point lies on, as recorded trials) and judged by Where2Act's rule. The rate is the
  fraction that succeed, over all objects and repeats (each contributes the same number: the mean of the
  per-object, per-repeat rates). MAAL: 100 points, 10
  repeats per test object; fewer are allowed (``--points``, ``--repeats``) and the output says so. Every execution is
  in the JSON with its seeds, joint state, point and pose, so it can be run again.

Printed as MAAL's tables (Dataset, Method, F-score, Sample-Succ); ``--json`` gives every number and execution.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from affviz.articulated.dataset import ArticulatedDataset
from affviz.articulated.training import no_records_error, primitive_samples
from affviz.core.errors import AffvizError

__all__ = ["THRESHOLD", "PAPER_POINTS", "PAPER_REPEATS", "Row", "f_score", "likelihoods", "sample_success",
           "evaluate_actionability", "format_tables", "open_actionability_model", "build_eval_parser"]

THRESHOLD = 0.5
PAPER_POINTS = 100
PAPER_REPEATS = 10
SEED_BASE = 1000      # the joint states of sample-success: not the recorded trials' (seed 0 of affviz simulate)


@dataclass
class Row:
    """One line of the tables: a model on one primitive and split."""

    primitive: str
    split: str
    model: str
    objects: list[str]
    f_score: float | None = None          # percent; None: no recorded trial to score
    precision: float | None = None
    recall: float | None = None
    trials: int = 0                       # recorded trials scored for the F-score
    positives: int = 0
    all_positive_f: float | None = None   # percent: the F-score of predicting success on every trial, 2p / (1 + p)
    sample_success: float | None = None   # percent
    executed: int = 0
    succeeded: int = 0
    seconds: float = 0.0


@dataclass
class Report:
    rows: list[Row]
    executions: list[dict] = field(default_factory=list)
    protocol: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"threshold": THRESHOLD, "protocol": self.protocol, "results": [asdict(r) for r in self.rows],
                "executions": self.executions}


def f_score(likelihood: Sequence[float] | np.ndarray, success: Sequence[bool] | np.ndarray,
            threshold: float = THRESHOLD) -> tuple[float, float, float]:
    """(F1, precision, recall) of the positive class, in percent, with ``likelihood >= threshold`` predicted
    successful. No predicted or no real success: the undefined ratio counts 0."""
    pred = np.asarray(likelihood, dtype=np.float64) >= threshold
    y = np.asarray(success, dtype=bool)
    tp = float((pred & y).sum())
    precision = tp / pred.sum() if pred.sum() else 0.0
    recall = tp / y.sum() if y.sum() else 0.0
    f = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return 100 * f, 100 * precision, 100 * recall


def likelihoods(model, samples: Sequence[tuple]) -> np.ndarray:
    """The model's success likelihood of each sample ``(points, point, direction, up, success, ...)``."""
    from affviz.models.actionability import cloud_key

    groups: dict[str, list[int]] = {}    # trials at one joint state share their points: one encoding for them all
    for i, s in enumerate(samples):
        groups.setdefault(cloud_key(np.asarray(s[0])[:, :3]), []).append(i)
    out = np.zeros(len(samples), np.float64)
    for rows in groups.values():
        pts = samples[rows[0]][0]
        at = np.stack([np.asarray(samples[i][1], np.float64).reshape(3) for i in rows])
        dirs = np.stack([np.reshape(samples[i][2], 3) for i in rows])
        ups = np.stack([np.reshape(samples[i][3], 3) for i in rows])
        out[rows] = np.asarray(model.success_batch(pts, at, dirs, ups), np.float64)
    return out


def sample_success(model, ds: ArticulatedDataset, primitive: str, object_id: str, *, points: int, repeats: int,
                   seed: int = 0, n: int = 10000, move_steps: int = 300, settle_steps: int = 100,
                   tick: Callable[[], None] | None = None) -> list[dict]:
    """Execute ``points`` proposals of ``model`` on ``object_id`` per repeat (module docstring); one dict per
    execution, in order."""
    from affviz.articulated.record import sample_trial
    from affviz.articulated.sim import ArticulationSim

    obj = ds.object(object_id)
    meshes = ds.link_meshes(object_id)
    out: list[dict] = []
    for r in range(repeats):
        state_seed = SEED_BASE + seed
        qpos = sample_trial(obj, meshes, primitive, r, seed=state_seed).qpos
        xyz, links = ds.surface(object_id, qpos, n=n, seed=r)
        phi = np.clip(np.nan_to_num(np.asarray(model.actionability(xyz, seed=r), np.float64)), 0.0, None) + 1e-6
        rng = np.random.default_rng([seed, r, zlib.crc32(object_id.encode()), zlib.crc32(primitive.encode())])
        chosen = rng.choice(len(xyz), size=min(points, len(xyz)), replace=False, p=phi / phi.sum())
        for i in chosen.tolist():
            d, u, s = model.proposals(xyz, int(i), k=1, seed=r)
            sim = ArticulationSim(obj, move_steps=move_steps, settle_steps=settle_steps)
            # the part is the link the point was sampled on, as recorded trials name it (a visual surface may lie
            # a little off the collision hulls the simulator would otherwise pick the part by)
            hit = sim.interact(xyz[i], d[0], u[0], primitive, qpos=qpos, target_link=str(links[i]))
            out.append({"model": model.name, "primitive": primitive, "object": object_id, "repeat": r,
                        "state_seed": state_seed, "state_trial": r, "surface_seed": r, "points": n,
                        "point_index": int(i), "qpos": qpos, "point": [float(v) for v in xyz[i]],
                        "direction": [float(v) for v in d[0]], "up": [float(v) for v in u[0]],
                        "likelihood": float(s[0]), "actionability": float(phi[i]), "target_link": hit.target_link,
                        "valid": hit.valid, "success": hit.success, "part_motion": hit.part_motion})
            if tick is not None:
                tick()
    return out


def open_actionability_model(spec: str, primitive: str):
    """``NAME=CHECKPOINT`` (``{primitive}`` in it is replaced), or ``NAME``: ``random-actions``, or the bundled
    ``static/models/NAME-PRIMITIVE.pt``. Unknown names raise the registry's ModelError."""
    from affviz.models.actionability import create_actionability_model, list_actionability_models
    from affviz.models.registry import ModelError
    from affviz.paths import MODEL_WEIGHTS

    name, _, path = spec.partition("=")
    if name not in list_actionability_models():
        raise ModelError(f"unknown actionability model {name!r}",
                         fix=f"choose one of {', '.join(list_actionability_models())}, as NAME or NAME=CHECKPOINT")
    if name == "random-actions":
        if path:
            raise ModelError("random-actions has no weights", file=path, fix="give it as --model random-actions")
        return create_actionability_model(name)
    if path:
        checkpoint = Path(path.replace("{primitive}", primitive))
    else:
        checkpoint = MODEL_WEIGHTS / f"{name}-{primitive}.pt"
        if not checkpoint.is_file():
            raise ModelError(f"no bundled {name} weights for {primitive}", file=checkpoint,
                             fix=f"train some (affviz train {name} --dataset D --primitive {primitive} --out PATH) "
                                 f"and give --model {name}=PATH")
    if not checkpoint.is_file():
        raise ModelError("no such checkpoint", file=checkpoint)
    model = create_actionability_model(name, checkpoint=checkpoint)
    model.name = name
    return model


def evaluate_actionability(ds: ArticulatedDataset, specs: Sequence[str], primitives: Sequence[str], *,
                           points: int = PAPER_POINTS, repeats: int = PAPER_REPEATS, seed: int = 0,
                           n: int = 10000, move_steps: int = 300, settle_steps: int = 100,
                           splits: Sequence[str] = ("train", "test"), progress: bool = True) -> Report:
    """Every model of ``specs`` on every primitive and split (module docstring)."""
    from affviz.articulated.record import check_primitive

    for p in primitives:
        check_primitive(p)
    if points < 0 or repeats < 0:
        raise AffvizError(f"--points {points} --repeats {repeats}: give numbers >= 0")
    models = {p: [open_actionability_model(s, p) for s in specs] for p in primitives}   # all load before any runs
    for opened in models.values():     # one label per row: a second maal=PATH is "maal#2"
        seen: set[str] = set()
        for m in opened:
            base, k = m.name, 2
            while m.name in seen:
                m.name, k = f"{base}#{k}", k + 1
            seen.add(m.name)
    report = Report([], protocol={
        "threshold": THRESHOLD, "points_per_object": points, "repeats": repeats, "paper_points": PAPER_POINTS,
        "paper_repeats": PAPER_REPEATS, "reduced": points < PAPER_POINTS or repeats < PAPER_REPEATS,
        "seed": seed, "state_seed": SEED_BASE + seed, "surface_points": n, "move_steps": move_steps,
        "settle_steps": settle_steps, "dataset": str(ds.folder), "models": list(specs),
        "train_trials": "held-out trials (trial % 5 == 4) of the train objects",
        "test_trials": "every valid recorded trial of the test objects"})
    for primitive in primitives:
        data: dict[str, list[tuple]] = {}
        for split in splits:
            ids = ds.splits[split]
            data[split] = primitive_samples(ds, primitive, ids, held=True if split == "train" else None, n=n)
        if not any(data.values()):
            all_ids = [i for s in splits for i in ds.splits[s]]
            raise no_records_error(ds, primitive, all_ids, "evaluated")
        for split in splits:
            ids = ds.splits[split]
            if not ids:
                continue
            for model in models[primitive]:
                t0 = time.perf_counter()
                row = Row(primitive, split, model.name, list(ids))
                if data[split]:
                    y = np.array([bool(s[4]) for s in data[split]])
                    row.f_score, row.precision, row.recall = f_score(likelihoods(model, data[split]), y)
                    row.trials, row.positives = len(y), int(y.sum())
                    row.all_positive_f = f_score(np.ones(len(y)), y)[0]
                bar = None
                if progress and points and repeats:
                    from tqdm import tqdm

                    bar = tqdm(total=len(ids) * points * repeats, desc=f"{model.name} {primitive} {split}",
                               unit="exec", file=sys.stderr, dynamic_ncols=True)
                try:
                    for object_id in ids:
                        runs = sample_success(model, ds, primitive, object_id, points=points, repeats=repeats,
                                              seed=seed, n=n, move_steps=move_steps, settle_steps=settle_steps,
                                              tick=bar.update if bar is not None else None)
                        for e in runs:
                            e["split"] = split
                        report.executions.extend(runs)
                        row.executed += len(runs)
                        row.succeeded += sum(bool(e["success"]) for e in runs)
                finally:
                    if bar is not None:
                        bar.close()
                if row.executed:
                    row.sample_success = 100 * row.succeeded / row.executed
                row.seconds = time.perf_counter() - t0
                report.rows.append(row)
    return report


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.2f}"


def format_tables(report: Report) -> str:
    """MAAL's Table 1 layout: one block per primitive and split."""
    pr = report.protocol
    lines = [f"{'Dataset':<28} {'Method':<20} {'F-score (%)':>11} {'Sample-Succ (%)':>15}   trials (+)  executed"]
    last = None
    reference: Row | None = None

    def close_block() -> None:
        if reference is not None and reference.all_positive_f is not None:
            lines.append(f"{'':<28} {'(all positive)':<20} {_pct(reference.all_positive_f):>11} {'':>15}   "
                         f"{reference.trials:>6} ({reference.positives})")

    for r in report.rows:
        label = f"{r.primitive.capitalize()} ({r.split} cat.)"
        if last is not None and last != label:
            close_block()
            lines.append("")
        lines.append(f"{label if label != last else '':<28} {r.model:<20} {_pct(r.f_score):>11} "
                     f"{_pct(r.sample_success):>15}   {r.trials:>6} ({r.positives})  {r.executed:>8}")
        if label != last:
            reference = r
        last = label
    close_block()
    lines.append("")
    lines.append(f"F-score: success likelihood >= {THRESHOLD} counts as a predicted success; F1 of the successes over "
                 f"valid recorded trials ({pr.get('train_trials')}; {pr.get('test_trials')}). (all positive): "
                 "every trial predicted successful, F = 2p / (1 + p); random-actions' likelihood is a seeded coin.")
    note = (f"Sample-success: {pr.get('points_per_object')} points by actionability x {pr.get('repeats')} repeats "
            f"per object, one proposal each, executed in SAPIEN (move {pr.get('move_steps')} / settle "
            f"{pr.get('settle_steps')} steps; joint states seeded {pr.get('state_seed')}).")
    if pr.get("reduced"):
        note += (f" FEWER than MAAL's {PAPER_POINTS} points x {PAPER_REPEATS} repeats (--points / --repeats): "
                 "noisier rates.")
    lines.append(note)
    return "\n".join(lines)


def build_eval_parser() -> argparse.ArgumentParser:
    from affviz.articulated.sim import PRIMITIVES

    e = argparse.ArgumentParser(prog="affviz eval --task actionability", description=(
        "MAAL's evaluation (§5): F-score of the success likelihood against recorded outcomes and sample-success of "
        "proposals executed in SAPIEN, per primitive, train vs test categories (split.json)."))
    e.add_argument("--task", choices=("actionability",), required=True)
    e.add_argument("--dataset", type=Path, required=True, help="articulated dataset folder (affviz simulate's)")
    e.add_argument("--model", action="append", required=True, metavar="MODEL",
                   help="maal=CHECKPOINT, where2act-critic=CHECKPOINT ({primitive} in it is replaced), "
                        "random-actions, or maal / where2act-critic for the bundled weights (repeatable)")
    e.add_argument("--primitive", action="append", required=True, metavar="P",
                   help=f"{', '.join(PRIMITIVES)} (repeatable)")
    e.add_argument("--split", choices=("train", "test"), action="append", default=None,
                   help="only this split (repeatable; default both)")
    e.add_argument("--points", type=int, default=PAPER_POINTS,
                   help=f"points chosen by actionability per object and repeat (default {PAPER_POINTS}, MAAL's)")
    e.add_argument("--repeats", type=int, default=PAPER_REPEATS,
                   help=f"repeats per object (default {PAPER_REPEATS}, MAAL's)")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--surface-points", type=int, default=10000, help="points per object (default 10000)")
    e.add_argument("--move-steps", type=int, default=300, help="physics steps per gripper move (as simulate)")
    e.add_argument("--settle-steps", type=int, default=100, help="physics steps to settle (as simulate)")
    e.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE",
                   help="every number and execution as JSON, to FILE or stdout")
    e.add_argument("--quiet", action="store_true", help="no progress bars")
    e.set_defaults(func=run_eval)
    return e


def run_eval(args: argparse.Namespace) -> int:
    ds = ArticulatedDataset(args.dataset)
    report = evaluate_actionability(ds, args.model, list(dict.fromkeys(args.primitive)), points=args.points,
                                    repeats=args.repeats, seed=args.seed, n=args.surface_points,
                                    move_steps=args.move_steps, settle_steps=args.settle_steps,
                                    splits=tuple(dict.fromkeys(args.split or ("train", "test"))),
                                    progress=not args.quiet)
    if args.json != "-":
        print(format_tables(report))
    if args.json:
        text = json.dumps(report.as_dict(), indent=1, default=float)
        if args.json == "-":
            print(text)
        else:
            from affviz.store.atomic import write_bytes

            write_bytes(Path(args.json), text.encode())
            print(f"affviz: wrote {args.json}", file=sys.stderr)
    return 0
