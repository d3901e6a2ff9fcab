"""Training of the default models: ``affviz train default-text`` / ``affviz train default-image``.

Shared here: the task set of a dataset split (one entry per object, with every affordance it has a point >= 0.5
for and a query source for), the point augmentations (rotation about the up axis z, anisotropic scale, jitter,
partial views), the loss (focal BCE, gamma 2 and alpha 0.25, + two-sided soft dice, as in docs/models.md §6), the
loop (AdamW, warm-up + cosine schedule, tqdm progress bar), the checkpoint (``{'model': state_dict, 'config':
{...}, 'epoch': int, 'meta': {...}}``, written atomically) and the model card with the test-split figures.

The model-specific parts (queries, cached encoder features, the forward pass) live in the model modules as a
``Recipe`` (``affviz.models.default_text.TextRecipe``, ``affviz.models.default_image.ImageRecipe``).

One step takes a batch of objects, augments each, runs the point encoder once per object and the fusion once per
(object, affordance) query, so an object's affordances share one encoder pass.

Command line: ``python -m affviz.models.training NAME [--dataset DIR] [--out DIR] [--epochs N] [--seed S]``;
``affviz train NAME ...`` is ``affviz.models.training.main([NAME, ...])``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from affviz.core.errors import AffvizError, FormatError
from affviz.core.metrics import PRINTED, format_metric
from affviz.models.checkpoints import load_torch_file
from affviz.models.grounding import normalise
from affviz.paths import DEMO_DATASET, MODEL_WEIGHTS
from affviz.store.atomic import replace_file

__all__ = ["TrainObject", "load_objects", "augment", "focal_dice_loss", "train", "main", "RECIPES",
           "save_checkpoint", "load_checkpoint"]

RECIPES = {"default-text": "affviz.models.default_text:TextRecipe",
           "default-image": "affviz.models.default_image:ImageRecipe"}
NUM_POINTS = 2048
POSITIVE = 0.5
FOCAL_WEIGHT = 10.0
SNAPSHOT_EVERY = 5  # epochs between resume snapshots


# ------------------------------------------------------------------------------------------------------ data
@dataclass
class TrainObject:
    """One training object: points as stored, soft labels of the affordances it is trained on, its class."""
    id: str
    object_class: str
    points: np.ndarray                   # (N, 3) float32
    labels: dict[str, np.ndarray]        # affordance -> (N,) float32
    affordances: list[str] = field(default_factory=list)   # the ones with queries


def load_objects(ds, split: str | None = "train") -> list[TrainObject]:
    """Every object of ``split`` with its affordances that have a point >= 0.5 (the tasks the field evaluates)."""
    by_sample: dict[str, list[str]] = {}
    for t in ds.tasks(split):
        by_sample.setdefault(t.sample_id, []).append(t.affordance)
    out = []
    for sid, affs in by_sample.items():
        s = ds.sample(sid)
        labels = {a: np.asarray(s.labels[a], dtype=np.float32) for a in affs if a in s.labels}
        if labels:
            out.append(TrainObject(sid, s.object_class, np.asarray(s.points, dtype=np.float32)[:, :3], labels,
                                   list(labels)))
    return out


def _rotation_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32)


def augment_view(points: np.ndarray, rng: np.random.Generator, *, num_points: int = NUM_POINTS, rotate: bool = True,
            scale: tuple[float, float] = (0.8, 1.25), jitter: float = 0.01, partial: float = 0.3,
            keep: tuple[float, float] = (0.6, 0.9)) -> tuple[np.ndarray, np.ndarray]:
    """A random training view of an object: (points (num_points, 3) float32 normalised, index (num_points,) of the
    original point each one is a copy of — take labels[index]).

    Normalised to the unit sphere, then: with probability ``partial`` a partial view (the points farthest along a
    random direction are cut off, ``keep`` of them stay); a rotation about z (the up axis) by a uniform angle;
    per-axis scale in ``scale``; renormalised; Gaussian jitter (sigma ``jitter``, clipped at 3 sigma). Missing points
    are filled by drawing kept ones again (their jitter differs)."""
    p = normalise(torch.from_numpy(np.array(points, dtype=np.float32))[None])[0].numpy()
    n = p.shape[0]
    idx = np.arange(n)
    if partial and rng.random() < partial:
        v = rng.normal(size=3)
        v[2] *= 0.5   # views come mostly from the side
        v /= np.linalg.norm(v) + 1e-12
        depth = p @ v
        cut = np.quantile(depth, rng.uniform(*keep))
        idx = idx[depth <= cut]
    if len(idx) >= num_points:
        idx = rng.choice(idx, num_points, replace=False)
    else:
        idx = np.concatenate([idx, rng.choice(idx, num_points - len(idx), replace=True)])
    q = p[idx]
    if rotate:
        q = q @ _rotation_z(rng.uniform(0, 2 * math.pi)).T
    if scale:
        q = q * rng.uniform(*scale, size=3).astype(np.float32)
    q = normalise(torch.from_numpy(np.ascontiguousarray(q, dtype=np.float32))[None])[0].numpy()
    if jitter:
        q = q + np.clip(rng.normal(scale=jitter, size=q.shape), -3 * jitter, 3 * jitter).astype(np.float32)
    return q.astype(np.float32), idx


augment = augment_view


# ------------------------------------------------------------------------------------------------------ loss
def focal_dice_loss(logits: Tensor, target: Tensor, *, gamma: float = 2.0, alpha: float = 0.25,
                    focal_weight: float = FOCAL_WEIGHT) -> Tensor:
    """``focal_weight`` x focal BCE (soft targets; gamma, alpha as RetinaNet / PointRefer) + two-sided soft dice,
    logits and targets (T, N). The weight puts the two on a similar scale (the mean focal term is ~0.01-0.1)."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    alpha_t = alpha * target + (1 - alpha) * (1 - target)
    focal = (alpha_t * (1 - p_t) ** gamma * ce).mean()
    eps = 1.0
    pos = 1 - (2 * (p * target).sum(1) + eps) / (p.sum(1) + target.sum(1) + eps)
    neg = 1 - (2 * ((1 - p) * (1 - target)).sum(1) + eps) / ((1 - p).sum(1) + (1 - target).sum(1) + eps)
    return focal_weight * focal + (pos + neg).mean()


# ------------------------------------------------------------------------------------------------ checkpoints
def save_checkpoint(path: Path, net: torch.nn.Module, config: dict, epoch: int, meta: dict) -> None:
    """``{'model': state_dict, 'config', 'epoch', 'meta'}``, replaced atomically (``store.atomic``: a crash leaves
    the old file or the new one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    replace_file(path, lambda f: torch.save({"model": state, "config": dict(config), "epoch": int(epoch),
                                             "meta": meta}, f))


def load_checkpoint(path: Path) -> dict:
    """A default-model checkpoint, the whole dict (its ``config`` builds the network; the weights then go in with
    :func:`affviz.models.checkpoints.load_weights`). Tensors and plain data only: ``weights_only``."""
    path = Path(path)
    if not path.is_file():
        raise AffvizError("the model weights are missing", file=path,
                          fix="reinstall affviz, or retrain them with 'affviz train NAME'")
    try:
        ckpt = load_torch_file(path, allow_pickles=False)
    except FormatError as exc:
        raise AffvizError(f"cannot read the checkpoint: {exc.problem}", file=path,
                          fix="retrain it with 'affviz train NAME'") from exc
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("model"), dict) or "config" not in ckpt:
        raise AffvizError("not an affviz default-model checkpoint (no 'model' / 'config')", file=path)
    return ckpt


def load_resume_snapshot(path: Path) -> dict:
    """A ``train(resume=True)`` snapshot, read like every checkpoint: ``weights_only`` (tensors and plain data).

    A snapshot holds only tensors, numbers, strings and containers (the state dicts, the optimizer's state, numpy's
    bit-generator state as a dict of ints, torch generator states as byte tensors), so nothing in it needs full
    unpickling; a file that does (planted, or not written by affviz) is refused and never run. Raises
    :class:`AffvizError` naming the file.
    """
    path = Path(path)
    fix = "delete it to train from the start (a new one is written as training goes)"
    try:
        state = load_torch_file(path, allow_pickles=False)   # a planted file is refused, never run
    except FormatError as exc:
        raise AffvizError(f"refusing the resume snapshot: {exc.problem}", file=path, fix=fix) from None
    if not isinstance(state, dict):
        raise AffvizError(f"refusing the resume snapshot: it holds a {type(state).__name__}, not a snapshot",
                          file=path, fix=fix)
    return state


def optimizer_step(opt: torch.optim.Optimizer, params, loss: Tensor) -> float:
    """One step of every affviz trainer: backward, gradients clipped at norm 1.0, the optimiser's step; the loss."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, 1.0)
    opt.step()
    return float(loss.detach())


def write_resume(snapshot: Path, run: dict, net: torch.nn.Module, opt: torch.optim.Optimizer,
                 rng: np.random.Generator, gen: torch.Generator, **progress) -> None:
    """Snapshot a training run (weights, optimizer, every random generator, ``progress``: step, epoch, losses …),
    replaced atomically; :func:`restore_resume` continues from it exactly."""
    snapshot.parent.mkdir(parents=True, exist_ok=True)
    state = {"run": run, "model": net.state_dict(), "optimizer": opt.state_dict(), **progress,
             "numpy_rng": rng.bit_generator.state, "generator": gen.get_state(), "torch_rng": torch.get_rng_state()}
    replace_file(snapshot, lambda f: torch.save(state, f))


def restore_resume(snapshot: Path, run: dict, net: torch.nn.Module, opt: torch.optim.Optimizer,
                   rng: np.random.Generator, gen: torch.Generator) -> dict | None:
    """Load a :func:`write_resume` snapshot of the same ``run`` (its key: command options, config, data) into
    ``net``, ``opt`` and the generators and return its progress; None (and a line saying why) when there is none or
    it belongs to another run."""
    if not snapshot.is_file():
        return None
    state = load_resume_snapshot(snapshot)
    if state.get("run") != run:
        print(f"ignoring {snapshot}: it belongs to another run", file=sys.stderr, flush=True)
        return None
    net.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    rng.bit_generator.state = state["numpy_rng"]
    gen.set_state(state["generator"])
    torch.set_rng_state(state["torch_rng"])
    print(f"resumed {run.get('name', 'training')} at step {state['step']} (epoch {state['epoch']})",
          file=sys.stderr, flush=True)
    return state


# ------------------------------------------------------------------------------------------------------ loop
def _recipe_class(name: str):
    import importlib

    if name not in RECIPES:
        raise AffvizError(f"no training recipe for {name!r}", fix=f"choose one of {', '.join(RECIPES)}")
    module, _, attr = RECIPES[name].partition(":")
    return getattr(importlib.import_module(module), attr)


def _lr_at(step: int, total: int, base: float, warmup: int) -> float:
    if step < warmup:
        return base * (step + 1) / warmup
    t = (step - warmup) / max(1, total - warmup)
    return base * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(1.0, t))))


def train(name: str, *, dataset: str | os.PathLike | object = DEMO_DATASET, out: str | os.PathLike = MODEL_WEIGHTS,
          epochs: int | None = None, seed: int = 0, batch: int | None = None, lr: float | None = None,
          threads: int | None = None, config: dict | None = None, progress: bool = True, evaluate: bool = True,
          card: bool = True, command: str | None = None, max_steps: int | None = None,
          augment: dict | None = None, log_every: int = 0, resume: bool = False) -> dict:
    """Train default model ``name`` on the train split of ``dataset`` and write ``out/<name>.pt`` (+ the model card
    ``out/<name>.md`` with the test-split figures when ``evaluate`` and ``card``).

    Returns ``{"checkpoint", "losses" (one per step), "seconds", "metrics" (or None), "epochs", "steps"}``.
    ``threads`` sets ``torch.set_num_threads`` for the run (restored after); ``augment`` overrides options of
    :func:`augment` (e.g. ``{"partial": 0}``); ``config`` overrides the network's (``d``, ``width``, ...).
    ``resume``: keep a snapshot ``out/.<name>.resume.pt`` every few epochs and continue from it when it belongs
    to the same run (the result is the same as without the interruption); it is removed at the end.
    Deterministic for a seed on one machine.
    """
    from affviz.formats import open_dataset

    ds = open_dataset(dataset) if isinstance(dataset, (str, os.PathLike)) else dataset
    recipe_cls = _recipe_class(name)
    cfg = dict(recipe_cls.DEFAULTS)
    cfg.update(config or {})
    epochs = int(epochs if epochs is not None else recipe_cls.EPOCHS)
    batch = int(batch if batch is not None else recipe_cls.BATCH)
    lr = float(lr if lr is not None else recipe_cls.LR)
    old_threads = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        torch.manual_seed(seed)
        rng = np.random.default_rng(seed)
        gen = torch.Generator().manual_seed(seed)
        objects = load_objects(ds, "train")
        t_prep = time.perf_counter()
        recipe = recipe_cls(ds, objects, cfg, progress=progress)
        prep_seconds = time.perf_counter() - t_prep
        objects = [o for o in objects if o.affordances]
        if augment:
            recipe.augment_options = {**recipe.augment_options, **augment}
        if not objects:
            raise AffvizError(f"no training tasks for {name} in the train split", file=getattr(ds, "root", None),
                              fix="the dataset needs a 'train' split with labelled affordances and "
                                  + recipe_cls.NEEDS)
        net = recipe.net
        net.train()
        params = [p for p in net.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
        steps_per_epoch = math.ceil(len(objects) / batch)
        total = epochs * steps_per_epoch if max_steps is None else min(max_steps, epochs * steps_per_epoch)
        warmup = min(100, max(1, total // 10))
        losses: list[float] = []
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=total, desc=f"train {name}", unit="step", file=sys.stderr, dynamic_ncols=True)
        step, epoch, ema, spent, cpu_spent = 0, 0, None, 0.0, 0.0
        out = Path(out)
        snapshot = out / f".{name}.resume.pt"
        run_key = {"name": name, "epochs": epochs, "batch": batch, "lr": lr, "seed": seed, "total": total,
                   "config": recipe.checkpoint_config(), "objects": [o.id for o in objects]}
        if resume and (state := restore_resume(snapshot, run_key, net, opt, rng, gen)) is not None:
            step, epoch, ema, losses, spent = (state["step"], state["epoch"], state["ema"], state["losses"],
                                               state["seconds"])
            cpu_spent = state.get("cpu_seconds", 0.0)
            if bar is not None:
                bar.update(step)
        t0 = time.perf_counter() - spent
        c0 = time.process_time() - cpu_spent
        while step < total:
            if resume and epoch and epoch % SNAPSHOT_EVERY == 0 and step > 0:
                write_resume(snapshot, run_key, net, opt, rng, gen, step=step, epoch=epoch, ema=ema, losses=losses,
                             seconds=time.perf_counter() - t0, cpu_seconds=time.process_time() - c0)
            order = rng.permutation(len(objects))
            for b0 in range(0, len(order), batch):
                if step >= total:
                    break
                group = [objects[i] for i in order[b0:b0 + batch]]
                views, owner, targets, queries = [], [], [], []
                for j, o in enumerate(group):
                    pts, idx = augment_view(o.points, rng, **recipe.augment_options)
                    views.append(pts)
                    for aff in o.affordances:
                        owner.append(j)
                        targets.append(o.labels[aff][idx])
                        queries.append(recipe.query(o, aff, rng))
                xyz = torch.from_numpy(np.stack(views))
                owner_t = torch.tensor(owner, dtype=torch.long)
                target = torch.from_numpy(np.stack(targets))
                for g in opt.param_groups:
                    g["lr"] = _lr_at(step, total, lr, warmup)
                levels = net.points_encoder(xyz, start=None, generator=gen)
                logits, aux = recipe.forward(levels, queries, owner_t)
                loss = focal_dice_loss(logits, target)
                value = optimizer_step(opt, params, loss + aux if aux is not None else loss)
                losses.append(value)
                ema = value if ema is None else 0.95 * ema + 0.05 * value
                step += 1
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{ema:.3f}", epoch=epoch + 1)
                if log_every and step % log_every == 0:
                    print(f"step {step}/{total} epoch {epoch + 1} loss {ema:.4f} "
                          f"{time.perf_counter() - t0:.0f}s", file=sys.stderr, flush=True)
            epoch += 1
        if bar is not None:
            bar.close()
        seconds = time.perf_counter() - t0
        cpu_seconds = time.process_time() - c0
        net.eval()
        ckpt_path = out / f"{name}.pt"
        meta = {"dataset": str(getattr(ds, "root", dataset)), "split": "train", "objects": len(objects),
                "tasks": sum(len(o.affordances) for o in objects), "epochs": epoch, "steps": step, "seed": seed,
                "batch": batch, "lr": lr, "seconds": round(seconds, 1),
                "prep_seconds": round(prep_seconds, 1), "cpu_seconds": round(cpu_seconds, 1),
                "final_loss": round(float(ema or 0), 4),
                "threads": torch.get_num_threads(), "machine": platform.machine(), "torch": str(torch.__version__),
                "augment": dict(recipe.augment_options),
                **recipe.meta()}
        save_checkpoint(ckpt_path, net, recipe.checkpoint_config(), epoch, meta)
        if snapshot.is_file():
            snapshot.unlink()
        metrics = None
        if evaluate and "test" in getattr(ds, "splits", []):
            metrics = evaluate_checkpoint(name, ckpt_path, ds, split="test", progress=progress)
        if card:
            write_card(name, out / f"{name}.md", meta=meta, metrics=metrics, command=command,
                       description=recipe.DESCRIPTION, config=recipe.checkpoint_config())
        return {"checkpoint": ckpt_path, "losses": losses, "seconds": seconds, "metrics": metrics,
                "epochs": epoch, "steps": step}
    finally:
        torch.set_num_threads(old_threads)


# ------------------------------------------------------------------------------------------ evaluation + card
def evaluate_checkpoint(name: str, checkpoint: Path, ds, *, split: str = "test", progress: bool = False) -> dict:
    """The field's tables of a freshly trained checkpoint on ``split`` (Question0 / the task's image, seed 0),
    plus the p50 latency of ``predict`` (ms) on this machine."""
    from affviz.evaluation import evaluate, query_of
    from affviz.models.registry import create_model

    model = create_model(name, checkpoint=checkpoint)
    ev = evaluate(ds, model, split=split, progress=progress)
    tables = ev.tables
    lat = None
    tasks = ds.tasks(split)
    if tasks:
        t = tasks[0]
        query = query_of(t, model.inputs)
        pts = ds.sample(t.sample_id).points
        times = []
        for _ in range(12):
            t1 = time.perf_counter()
            model.predict(pts, **query)
            times.append((time.perf_counter() - t1) * 1e3)
        lat = float(np.median(times[2:]))
    return {"split": split, "tables": tables, "skipped": ev.skipped, "latency_ms_p50_cached_query": lat}


def _describe_augment(options: dict) -> str:
    import inspect

    o = {k: v.default for k, v in inspect.signature(augment_view).parameters.items()
         if v.default is not inspect.Parameter.empty}
    o.update(options)
    parts = []
    if o["rotate"]:
        parts.append("rotation about the up axis (z, uniform angle)")
    if o["scale"]:
        parts.append(f"per-axis scale {o['scale'][0]:g}-{o['scale'][1]:g}")
    if o["jitter"]:
        parts.append(f"Gaussian jitter (sigma {o['jitter']:g} of the unit sphere, clipped at 3 sigma)")
    if o["partial"]:
        lo, hi = o["keep"]
        parts.append(f"partial views ({o['partial']:.0%} of the views: {1 - hi:.0%}-{1 - lo:.0%} of the points cut "
                     "off along a random, mostly horizontal direction)")
    parts.append("random FPS start")
    return ", ".join(parts) + f"; points resampled to {o['num_points']}."


def _table(rows: dict[str, dict], title: str) -> list[str]:
    lines = [f"| {title} | AUC | aIoU | SIM | MAE | n |", "|---|---:|---:|---:|---:|---:|"]
    for k, t in rows.items():
        def f(v, s, d):
            return "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v * s:.{d}f}"
        lines.append(f"| {k} | {f(t['auc'], 100, 2)} | {f(t['aiou'], 100, 2)} | {f(t['sim'], 1, 3)} | "
                     f"{f(t['mae'], 1, 3)} | {t['n']} |")
    return lines


def write_card(name: str, path: Path, *, meta: dict, metrics: dict | None, command: str | None,
               description: str, config: dict) -> None:
    """The model card: what it is, data, how to reproduce it, and the test-split tables."""
    cmd = command or f"affviz train {name} --dataset {meta['dataset']} --epochs {meta['epochs']} --seed {meta['seed']}"
    lines = [f"# {name}", "", description.strip(), "",
             "## Data", "",
             (f"- Dataset: `{meta['dataset']}`, split `train`: {meta['objects']} objects, {meta['tasks']} (object, "
              "affordance) tasks; evaluated on the held-out instances of split `test`."),
             *[f"- {line}" for line in meta.get("data_notes", [])],
             "- Augmentation: " + _describe_augment(meta.get("augment", {}))
             + (" " + meta["augment_notes"] if meta.get("augment_notes") else ""),
             "",
             "## Training", "",
             f"- Command: `{cmd}`",
             (f"- {meta['epochs']} epochs ({meta['steps']} steps, {meta['batch']} objects per step, every "
              f"affordance of an object in the same step), AdamW lr {meta['lr']:g} (warm-up, cosine), weight decay "
              f"1e-4, gradient clip 1.0, seed {meta['seed']}; loss {FOCAL_WEIGHT:g} x focal BCE (gamma 2, alpha "
              "0.25) + two-sided soft dice") + (" + " + meta["aux_loss"] if meta.get("aux_loss") else "") + ".",
             (f"- Took {meta['seconds'] / 60:.1f} min wall, {meta.get('cpu_seconds', 0) / 60:.1f} min CPU (+ "
              f"{meta.get('prep_seconds', 0):.0f} s of encoder features) on {meta['threads']} CPU threads "
              f"({meta['machine']}, torch {meta['torch']}); final loss (EMA) {meta['final_loss']}."),
             f"- Config: `{json.dumps(config, sort_keys=True)}`",
             ""]
    if metrics:
        tables = metrics["tables"]
        lines += [f"## Test split ({metrics['split']}, held-out instances; AUC and aIoU x100, one pass, seed 0)", ""]
        lines += _table({"overall": tables["overall"]}, "")
        lines += [""] + _table(tables["affordance"], "affordance")
        lines += [""] + _table(tables["object_class"], "class")
        if metrics.get("latency_ms_p50_cached_query"):
            lines += ["", (f"Latency of `predict` on the machine that trained it (2048 points, query features "
                           f"cached): p50 {metrics['latency_ms_p50_cached_query']:.1f} ms; see `affviz bench "
                           "models` for the full figures (new questions, images, load time).")]
        lines.append("")
    path.write_text("\n".join(lines), encoding="utf-8")


# ------------------------------------------------------------------------------------------------------ CLI
def main(argv: Sequence[str] | None = None) -> int:
    """``affviz train NAME [options]``: returns the exit status."""
    p = argparse.ArgumentParser(prog="affviz train", description="Train a default grounding model on a dataset's "
                                "train split; writes OUT/NAME.pt and the model card OUT/NAME.md.")
    p.add_argument("name", choices=sorted(RECIPES), help="which default model")
    p.add_argument("--dataset", type=Path, default=DEMO_DATASET, help="dataset folder (default: the demo)")
    p.add_argument("--out", type=Path, default=MODEL_WEIGHTS, help="where the weights and card go")
    p.add_argument("--epochs", type=int, default=None, help="epochs over the training objects")
    p.add_argument("--batch", type=int, default=None, help="objects per step")
    p.add_argument("--lr", type=float, default=None, help="peak learning rate")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--config", type=json.loads, default=None, metavar="JSON",
                   help='network options over the defaults, e.g. \'{"d": 96, "nsample": 0.5}\'')
    p.add_argument("--no-eval", action="store_true", help="skip the test-split evaluation in the card")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--log-every", type=int, default=0, help="print the loss every N steps")
    p.add_argument("--resume", action="store_true",
                   help=f"snapshot every {SNAPSHOT_EVERY} epochs and continue an interrupted run of the same command")
    args = p.parse_args(argv)
    argv_list = list(sys.argv[1:] if argv is None else argv)
    command = "affviz train " + " ".join(shlex.quote(a) for a in argv_list)
    try:
        result = train(args.name, dataset=args.dataset, out=args.out, epochs=args.epochs, seed=args.seed,
                       batch=args.batch, lr=args.lr, threads=args.threads, config=args.config,
                       progress=not args.quiet,
                       evaluate=not args.no_eval, command=command, log_every=args.log_every, resume=args.resume)
    except AffvizError as exc:
        print(f"affviz train: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {result['checkpoint']} ({result['steps']} steps, {result['seconds'] / 60:.1f} min)")
    if result["metrics"]:
        o = result["metrics"]["tables"]["overall"]
        print("test: " + "  ".join(f"{name} {format_metric(key, o[key], missing='nan')}"
                                   for key, (name, _, _) in PRINTED.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
