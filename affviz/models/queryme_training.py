"""``affviz train queryme``: train QueryMe on a dataset's (interaction image, object) pairs.

A training example is a task of the train split (an object and an affordance, with its soft labels) and an
interaction image of that (class, affordance): the task's own image (PIAD / PIADv2 pair each object with images),
or, where the dataset lists several (the demo: every train instance's renders), one drawn at random each time — never
an image of a test instance. Each image is lifted to 3D once, before the loop (:mod:`affviz.models.lifting`: the depth
stored beside it, else ``--depth-model``); the knowledge text is encoded once per string by the frozen backbone.

Per step: ``batch`` examples, each object a fresh augmented view (:func:`affviz.models.training.augment_view`:
rotation about the up axis, anisotropic scale, jitter, partial views; 2048 points), its labels carried along; the
interaction cloud as lifted (the person and the object are seen from the image's camera: rotating them would invent
views no image has). Loss: :func:`affviz.models.queryme.loss` (focal + Dice, Eq. 8). The paper's hyper-parameters
are the defaults (Sec. 4.2: 50 epochs, batch 8, learning rate 1e-5; it names no optimiser or schedule: AdamW,
weight decay 1e-4, a short warm-up then cosine, gradient clip 1.0, as the other affviz trainers).

``--resume`` snapshots every epoch (weights, optimiser, every generator) and continues an interrupted run of the
same command exactly (:func:`affviz.models.training.write_resume`). The checkpoint is ``OUT/queryme.pt``; with the
test split present the model card ``OUT/queryme.md`` gets the held-out tables, beside those of ``--compare`` models
evaluated the same way.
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
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from affviz.core.errors import AffvizError
from affviz.core.sample import InteractionImage
from affviz.paths import DEMO_DATASET, MODEL_WEIGHTS

__all__ = ["Example", "training_examples", "train_queryme", "main", "PAPER"]

NAME = "queryme"
PAPER = {"epochs": 50, "batch": 8, "lr": 1e-5}   # Sec. 4.2


@dataclass
class Example:
    """One trainable task: the object, the affordance, its labels, the images it may be paired with."""
    sample_id: str
    affordance: str
    images: list[InteractionImage]
    knowledge: list[dict | None]     # per image: its (class, affordance)'s knowledge text


def _image_knowledge(im: InteractionImage, fallback: dict | None) -> dict | None:
    k = im.meta.get("knowledge") if isinstance(im.meta, dict) else None
    return k if isinstance(k, dict) else fallback


def training_examples(ds, split: str = "train") -> list[Example]:
    """The tasks of ``split`` that have labels and at least one interaction image of a ``split`` instance."""
    tasks = ds.tasks(split)
    in_split = {t.sample_id for t in tasks}
    out = []
    for t in tasks:
        sample = ds.sample(t.sample_id)
        if t.affordance not in sample.labels:
            continue
        images: list[InteractionImage] = [t.image] if t.image is not None else []
        for im in sample.images:   # the demo: every render of this (class, affordance) from a train instance
            inst = im.meta.get("instance") if isinstance(im.meta, dict) else None
            if im.affordance == t.affordance and inst in in_split and all(im.path != j.path for j in images):
                images.append(im)
        if images:
            out.append(Example(t.sample_id, t.affordance, images,
                               [_image_knowledge(im, t.knowledge) for im in images]))
    return out


def _progress(items, desc: str, progress: bool):
    if not progress:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=desc, unit="image", file=sys.stderr, leave=False)


def train_queryme(*, dataset: str | os.PathLike | object = DEMO_DATASET, setting: str | None = None,
                  out: str | os.PathLike = MODEL_WEIGHTS, epochs: int | None = None, batch: int | None = None,
                  lr: float | None = None, seed: int = 0, threads: int | None = None, config: dict | None = None,
                  text_encoder: str | os.PathLike | None = None, depth_model: str | os.PathLike | None = None,
                  progress: bool = True, evaluate: bool = True, compare: Sequence[str] = (),
                  max_steps: int | None = None, resume: bool = False, log_every: int = 0,
                  command: str | None = None) -> dict:
    """Train QueryMe on the train split of ``dataset`` (``setting`` for PIAD / PIADv2: Seen, Unseen_obj,
    Unseen_aff) and write ``out/queryme.pt`` (+ ``out/queryme.md`` with the test tables when ``evaluate``).

    ``config`` overrides :class:`affviz.models.queryme.QueryMeConfig` (width, ablation switches, ...);
    ``text_encoder`` selects the paper's RoBERTa encoders (a folder: config.json + tokenizer) instead of the bundled
    MiniLM; ``depth_model`` lifts images without a stored depth. Returns ``{"checkpoint", "losses", "seconds",
    "metrics", "epochs", "steps"}``. Deterministic for a seed on one machine.
    """
    from affviz.formats import open_dataset
    from affviz.models.lifting import DepthModel, lift
    from affviz.models.queryme import QueryMe, QueryMeConfig, loss, save
    from affviz.models.queryme_model import KnowledgeText, cloud_tensor, pad_clouds
    from affviz.models.training import augment_view, optimizer_step, restore_resume, write_resume

    ds: Any = (open_dataset(dataset, **({"setting": setting} if setting else {}))
               if isinstance(dataset, (str, os.PathLike)) else dataset)
    epochs = int(epochs if epochs is not None else PAPER["epochs"])
    batch = int(batch if batch is not None else PAPER["batch"])
    lr = float(lr if lr is not None else PAPER["lr"])
    old_threads = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        torch.manual_seed(seed)
        rng = np.random.default_rng(seed)
        gen = torch.Generator().manual_seed(seed)
        examples = training_examples(ds, "train")
        if not examples:
            raise AffvizError("no training examples for queryme in the train split", file=getattr(ds, "root", None),
                              fix="the train split needs labelled tasks with interaction images")
        t_prep = time.perf_counter()
        text = None
        backbone = "roberta" if text_encoder is not None else "minilm"
        cfg_over = dict(config or {})
        probe = QueryMeConfig(**{k: v for k, v in cfg_over.items() if k != "text_dim"})
        if probe.use_text:
            text = KnowledgeText(backbone, folder=Path(text_encoder) if text_encoder else None)
            cfg_over["text_dim"] = text.dim
        cfg = QueryMeConfig(**cfg_over)
        dm = DepthModel(Path(depth_model)) if depth_model is not None else None

        # Everything that does not train, once: lifted clouds, knowledge features, label arrays.
        clouds: dict[str, torch.Tensor] = {}
        images: dict[str, np.ndarray] = {}
        from affviz.core.images import read_image
        from affviz.models.iagnet import reference_image

        unique = sorted({str(im.path) for e in examples for im in e.images})
        for key in _progress(unique, "lift images", progress):
            rgb = read_image(Path(key))
            if cfg.use_hoi and cfg.hoi_source == "image":
                images[key] = reference_image(rgb).numpy()
            elif cfg.use_hoi:
                clouds[key] = cloud_tensor(lift(rgb, image_path=key, depth_model=dm, seed=0))
        feats: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        if text is not None:
            for e in examples:
                for k in e.knowledge:
                    key = json.dumps(k, sort_keys=True)
                    if key not in feats:
                        feats[key] = text.features(k)   # a clear error for a missing or malformed text
        prep_seconds = time.perf_counter() - t_prep
        points = {e.sample_id: np.asarray(ds.sample(e.sample_id).points, dtype=np.float32)[:, :3] for e in examples}
        labels = {(e.sample_id, e.affordance): np.asarray(ds.sample(e.sample_id).labels[e.affordance], np.float32)
                  for e in examples}

        net = QueryMe(cfg)
        net.train()
        params = [p for p in net.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
        steps_per_epoch = math.ceil(len(examples) / batch)
        total = epochs * steps_per_epoch if max_steps is None else min(max_steps, epochs * steps_per_epoch)
        warmup = min(100, max(1, total // 10))
        out = Path(out)
        snapshot = out / f".{NAME}.resume.pt"
        run_key = {"name": NAME, "epochs": epochs, "batch": batch, "lr": lr, "seed": seed, "total": total,
                   "config": asdict(cfg), "backbone": backbone, "examples": [[e.sample_id, e.affordance]
                                                                            for e in examples]}
        step, epoch, ema, losses, spent = 0, 0, None, [], 0.0
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=total, desc=f"train {NAME}", unit="step", file=sys.stderr, dynamic_ncols=True)
        if resume and (state := restore_resume(snapshot, run_key, net, opt, rng, gen)) is not None:
            step, epoch, ema, losses, spent = (state["step"], state["epoch"], state["ema"], state["losses"],
                                               state["seconds"])
            if bar is not None:
                bar.update(step)
        from affviz.models.training import _lr_at

        t0 = time.perf_counter() - spent
        while step < total:
            if resume and step > 0:
                write_resume(snapshot, run_key, net, opt, rng, gen, step=step, epoch=epoch, ema=ema, losses=losses,
                             seconds=time.perf_counter() - t0)
            order = rng.permutation(len(examples))
            for b0 in range(0, len(order), batch):
                if step >= total:
                    break
                xyz, targets, hoi, ims, t_i, t_g = [], [], [], [], [], []
                for i in order[b0:b0 + batch]:
                    e = examples[int(i)]
                    view, idx = augment_view(points[e.sample_id], rng)
                    xyz.append(view)
                    targets.append(labels[(e.sample_id, e.affordance)][idx])
                    j = int(rng.integers(len(e.images)))
                    key = str(e.images[j].path)
                    if key in clouds:
                        hoi.append(clouds[key])
                    if key in images:
                        ims.append(images[key])
                    if text is not None:
                        a, g = feats[json.dumps(e.knowledge[j], sort_keys=True)]
                        t_i.append(a)
                        t_g.append(g)
                kw: dict = {}
                if hoi:
                    kw["hoi"], kw["hoi_mask"] = pad_clouds(hoi)
                if ims:
                    kw["image"] = torch.from_numpy(np.stack(ims))
                if t_i:
                    kw["text"] = (torch.stack(t_i), torch.stack(t_g))
                for group in opt.param_groups:
                    group["lr"] = _lr_at(step, total, lr, warmup)
                result = net(torch.from_numpy(np.stack(xyz)), generator=gen, **kw)
                value = optimizer_step(opt, params, loss(result.logits, torch.from_numpy(np.stack(targets))))
                losses.append(value)
                ema = value if ema is None else 0.95 * ema + 0.05 * value
                step += 1
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{ema:.3f}", epoch=epoch + 1)
                if log_every and step % log_every == 0:
                    print(f"step {step}/{total} epoch {epoch + 1} loss {ema:.4f} {time.perf_counter() - t0:.0f}s",
                          file=sys.stderr, flush=True)
            epoch += 1
        if bar is not None:
            bar.close()
        seconds = time.perf_counter() - t0
        net.eval()
        root = Path(getattr(ds, "root", None) or str(dataset)).resolve()
        shown = root.relative_to(Path.cwd()) if root.is_relative_to(Path.cwd()) else root   # no machine's own paths
        meta: dict[str, Any] = {"dataset": str(shown), "setting": setting, "split": "train",
                "examples": len(examples), "images": len(unique), "epochs": epoch, "steps": step, "seed": seed,
                "batch": batch, "lr": lr, "seconds": round(seconds, 1), "prep_seconds": round(prep_seconds, 1),
                "final_loss": round(float(ema or 0), 4), "threads": torch.get_num_threads(),
                "machine": platform.machine(), "torch": str(torch.__version__), "text_backbone": backbone,
                "command": command}
        ckpt = out / f"{NAME}.pt"
        if text is not None and backbone == "roberta":   # the frozen RoBERTas' weights travel with the network
            meta["text_state"] = {k: v.detach().clone() for k, v in text.state_dict().items()}
        save(ckpt, net, meta=meta)
        meta.pop("text_state", None)
        if snapshot.is_file():
            snapshot.unlink()
        metrics = None
        if evaluate and "test" in getattr(ds, "splits", []):
            metrics = _held_out(ds, ckpt, compare, text_encoder=text_encoder, depth_model=depth_model,
                                progress=progress)
            write_card(out / f"{NAME}.md", meta=meta, config=asdict(cfg), metrics=metrics)
        return {"checkpoint": ckpt, "losses": losses, "seconds": seconds, "metrics": metrics, "epochs": epoch,
                "steps": step}
    finally:
        torch.set_num_threads(old_threads)


def _held_out(ds, ckpt: Path, compare: Sequence[str], *, text_encoder, depth_model, progress: bool) -> dict:
    """The test split's tables of the new checkpoint and of each ``compare`` model, one pass, seed 0."""
    from affviz.evaluation import evaluate
    from affviz.models.registry import open_model

    options = {"text_encoder": text_encoder, "depth_model": depth_model}
    models = [open_model(f"{NAME}={ckpt}", options=options)] + [open_model(s, options=options) for s in compare]
    out = {}
    for m in models:
        ev = evaluate(ds, m, split="test", progress=progress)
        out[NAME if m is models[0] else m.name] = {"tables": ev.tables, "skipped": len(ev.skipped)}
    return out


DESCRIPTION = """\
QueryMe (query-driven 3D affordance grounding from multimodal evidence), re-implemented from Sec. 3 of the paper
(no code or weights are public; every choice the paper leaves open is in `affviz/models/queryme.py`'s docstring).
Inputs: the object's points, an interaction image lifted to 3D with the depth stored beside it (person + object,
xyz + rgb), and the knowledge text (3 interaction phrases, one geometry sentence). Adaptive Spatial Attention picks
anchors in the lifted cloud for a 2-layer PointNet++; the text branches cross-attend; learnable queries at farthest
point samples of the object attend to text, interaction and object memories (Algorithm 1); the query-attention decoder
gives one score per point."""


def write_card(path: Path, *, meta: dict, config: dict, metrics: dict | None) -> None:
    """The model card: what it is, how it was trained, the held-out tables beside the compared models'."""
    from affviz.models.training import _table

    lines = [f"# {NAME}", "", DESCRIPTION, "", "## Training", "",
             f"- Command: `{meta.get('command') or 'affviz train queryme'}`",
             (f"- Data: `{meta['dataset']}`" + (f", setting {meta['setting']}" if meta.get("setting") else "")
              + f", split `train`: {meta['examples']} (object, affordance) tasks, {meta['images']} interaction "
              "images (an object is paired with any image of its (class, affordance) from a train instance)."),
             (f"- {meta['epochs']} epochs ({meta['steps']} steps, batch {meta['batch']}), AdamW lr {meta['lr']:g} "
              f"(warm-up, cosine), weight decay 1e-4, gradient clip 1.0, seed {meta['seed']}; loss focal + Dice "
              f"(Eq. 8); text backbone {meta['text_backbone']} (frozen)."),
             (f"- Took {meta['seconds'] / 60:.1f} min (+ {meta['prep_seconds']:.0f} s lifting images and encoding "
              f"text) on {meta['threads']} CPU threads ({meta['machine']}, torch {meta['torch']}); final loss (EMA) "
              f"{meta['final_loss']}."),
             f"- Config: `{json.dumps(config, sort_keys=True)}`", ""]
    if metrics:
        lines += ["## Held-out test split (AUC and aIoU x100, one pass, seed 0; `affviz eval` gives the same)", ""]
        lines += _table({name: m["tables"]["overall"] for name, m in metrics.items() if m["tables"]}, "model")
        if not any(name.startswith("great") for name in metrics):
            lines += ["", ("GREAT is not in the table: no GREAT checkpoint was given (`--compare great=CKPT`; "
                           "none is public for this dataset).")]
        ours = metrics[NAME]["tables"]
        if ours:
            lines += ["", f"`{NAME}` per affordance:", ""] + _table(ours["affordance"], "affordance")
            lines += ["", f"`{NAME}` per class:", ""] + _table(ours["object_class"], "class")
        lines.append("")
    path.write_text("\n".join(lines), encoding="utf-8")


def main(argv: Sequence[str] | None = None) -> int:
    """``affviz train queryme [options]``: returns the exit status."""
    p = argparse.ArgumentParser(prog="affviz train queryme",
                                description="Train QueryMe on a dataset's (interaction image, object) pairs; writes "
                                            "OUT/queryme.pt and the model card OUT/queryme.md.")
    p.add_argument("--dataset", type=Path, default=DEMO_DATASET, help="dataset folder (default: the demo)")
    p.add_argument("--setting", default=None, help="PIAD / PIADv2 setting: Seen, Unseen_obj or Unseen_aff")
    p.add_argument("--out", type=Path, default=MODEL_WEIGHTS, help="where the weights and card go")
    p.add_argument("--epochs", type=int, default=None, help=f"epochs (paper: {PAPER['epochs']})")
    p.add_argument("--batch", type=int, default=None, help=f"examples per step (paper: {PAPER['batch']})")
    p.add_argument("--lr", type=float, default=None, help=f"peak learning rate (paper: {PAPER['lr']:g})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--config", type=json.loads, default=None, metavar="JSON",
                   help='network options, e.g. \'{"d": 128, "use_hoi": false}\' (see QueryMeConfig)')
    p.add_argument("--text-encoder", type=Path, default=None,
                   help="a RoBERTa folder (config.json + tokenizer) for the paper's encoders; default: bundled MiniLM")
    p.add_argument("--depth-model", type=Path, default=None,
                   help="a transformers depth-estimation folder, for images without a stored depth map")
    p.add_argument("--compare", action="append", default=[], metavar="MODEL",
                   help="also evaluate MODEL on the test split for the card (repeatable), e.g. default-image")
    p.add_argument("--max-steps", type=int, default=None, help="stop after N steps")
    p.add_argument("--no-eval", action="store_true", help="skip the test-split evaluation and the card")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--log-every", type=int, default=0, help="print the loss every N steps")
    p.add_argument("--resume", action="store_true", help="snapshot every epoch; continue an interrupted run")
    args = p.parse_args(argv)
    command = "affviz train queryme " + " ".join(shlex.quote(a) for a in (sys.argv[2:] if argv is None else argv))
    try:
        result = train_queryme(dataset=args.dataset, setting=args.setting, out=args.out, epochs=args.epochs,
                               batch=args.batch, lr=args.lr, seed=args.seed, threads=args.threads, config=args.config,
                               text_encoder=args.text_encoder, depth_model=args.depth_model,
                               progress=not args.quiet, evaluate=not args.no_eval, compare=args.compare,
                               max_steps=args.max_steps, resume=args.resume, log_every=args.log_every,
                               command=command)
    except AffvizError as exc:
        print(f"affviz train: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {result['checkpoint']} ({result['steps']} steps, {result['seconds'] / 60:.1f} min)")
    for name, m in (result["metrics"] or {}).items():
        o = m["tables"].get("overall") if m["tables"] else None
        if o:
            print(f"test {name}: AUC {o['auc'] * 100:.2f}  aIoU {o['aiou'] * 100:.2f}  SIM {o['sim']:.3f}  "
                  f"MAE {o['mae']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
