"""Training actionability models on an articulated dataset: ``affviz train maal|where2act-critic --dataset D
--primitive P``.

The samples are the recorded trials (``D/<id>/interactions/<primitive>.jsonl``) of the objects of the ``train``
split (MAAL §5: train categories), as the team's contract gives them (``ArticulatedDataset.samples``: the object's
surface points at the trial's joint state, the point, direction, up, success), plus MAAL's motion x_h of each trial
(``motion_of``). Only *valid* trials (Where2Act discards those whose gripper started inside the object).

**Held-out trials**: every trial whose index ``k`` has ``k % HOLDOUT == HOLDOUT - 1`` is kept out of training, so
that ``affviz eval --task actionability`` can score the training categories on trials no model saw (MAAL's "train
cat." rows are unseen shapes of the training categories; a demo of 7 training objects has none to spare, so unseen
trials of seen shapes stand in). MAAL's KNN is fitted on a seeded 20 % of the remaining trials (the validation
split of ``train_actionability``), also held out of the network's training.
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

from affviz.articulated.dataset import ArticulatedDataset
from affviz.core.errors import AffvizError

__all__ = ["HOLDOUT", "MODELS", "held_out", "primitive_samples", "main"]

HOLDOUT = 5
MODELS = ("maal", "where2act-critic")
SURFACE_POINTS = 10000


def held_out(record: dict) -> bool:
    """Whether a recorded trial is one kept out of training (module docstring)."""
    k = record.get("trial")
    return isinstance(k, int) and k % HOLDOUT == HOLDOUT - 1


def primitive_samples(ds: ArticulatedDataset, primitive: str, ids: Iterable[str], *, held: bool | None,
                      n: int = SURFACE_POINTS, seed: int = 0) -> list[tuple]:
    """Training samples ``(points, point, direction, up, success, motion)`` of the valid recorded trials of
    ``primitive`` on the objects ``ids``: ``held`` True only the held-out trials, False only the others, None all."""
    from affviz.models.actionability import motion_of

    out: list[tuple] = []
    for object_id in ids:
        records = [r for r in ds.records(object_id, primitive) if r.get("valid")]
        samples = ds.samples(object_id, primitive, n=n, seed=seed)   # the valid records, in the same order
        for r, s in zip(records, samples):
            if held is None or held_out(r) == held:
                out.append((*s, motion_of(r)))
    return out


def no_records_error(ds: ArticulatedDataset, primitive: str, ids: Sequence[str], what: str) -> AffvizError:
    return AffvizError(f"holds no valid recorded {primitive} interaction on its {what} objects "
                       f"({', '.join(ids[:6])}{' ...' if len(ids) > 6 else ''})", file=ds.folder,
                       fix=f"record some first: affviz simulate {ds.folder} --primitive {primitive}")


def main(argv: Sequence[str] | None = None) -> int:
    """``affviz train maal|where2act-critic --dataset D --primitive P [--epochs E] [--out PATH]``."""
    from affviz.articulated.record import check_primitive
    from affviz.articulated.sim import PRIMITIVES

    p = argparse.ArgumentParser(prog="affviz train", description=(
        "Train an actionability model (MAAL or the Where2Act-style critic) on the recorded interactions of an "
        "articulated dataset's train split. Every trial k with k % 5 == 4 is held out for `affviz eval --task "
        "actionability`."))
    p.add_argument("name", choices=MODELS, help="which actionability model")
    p.add_argument("--dataset", type=Path, required=True, help="articulated dataset folder (affviz simulate's)")
    p.add_argument("--primitive", required=True, help=", ".join(PRIMITIVES))
    p.add_argument("--epochs", type=int, default=None, help="epochs (default: 40 for maal, 8 for the critic)")
    p.add_argument("--out", type=Path, default=None,
                   help="checkpoint to write (default: NAME-PRIMITIVE.pt in the current folder)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=None, help="samples per step (default 32)")
    p.add_argument("--points", type=int, default=SURFACE_POINTS,
                   help=f"surface points per object (default {SURFACE_POINTS})")
    p.add_argument("--config", type=json.loads, default=None, metavar="JSON",
                   help='network options over the defaults, e.g. \'{"feat": 64, "width": 0.25}\'')
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    command = "affviz train " + " ".join(shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
    check_primitive(args.primitive)
    if args.epochs is not None and args.epochs < 1:
        raise AffvizError(f"--epochs {args.epochs}: give at least 1")
    ds = ArticulatedDataset(args.dataset)
    ids = ds.splits["train"]
    if not ids:
        raise AffvizError("has no train split (split.json's \"train\" list)", file=ds.folder / "split.json",
                          fix='write split.json as {"train": [ids], "test": [ids]}')
    samples = primitive_samples(ds, args.primitive, ids, held=False, n=args.points, seed=args.seed)
    if not samples:
        raise no_records_error(ds, args.primitive, ids, "train")
    import torch

    from affviz.models.actionability import train_actionability

    if args.threads:
        torch.set_num_threads(args.threads)
    epochs = args.epochs or (40 if args.name == "maal" else 8)
    out = args.out or Path(f"{args.name}-{args.primitive}.pt")
    n_pos = sum(bool(s[4]) for s in samples)
    print(f"affviz: training {args.name} on {len(samples)} {args.primitive} trials ({n_pos} succeeded) of "
          f"{len(ids)} train objects, {epochs} epochs", file=sys.stderr)
    result = train_actionability(args.name, samples, epochs=epochs, seed=args.seed, progress=not args.quiet,
                                 config=args.config, batch=args.batch, out=out)
    meta = {"command": command, "model": args.name, "primitive": args.primitive, "dataset": str(args.dataset),
            "objects": list(ids), "trials": len(samples), "successes": n_pos, "epochs": epochs,
            "train": result["train"], "validation": result["validation"], "seconds": result["seconds"],
            "final_loss": result["epoch_losses"][-1] if result["epoch_losses"] else None,
            "validation_loss": result.get("validation_loss"), "threads": torch.get_num_threads()}
    side = Path(str(out) + ".json")
    side.write_text(json.dumps(meta, indent=1, default=float) + "\n")
    loss = meta["final_loss"]
    print(f"affviz: wrote {out} ({result['train']} training samples, {result['validation']} validation, "
          f"{result['seconds']:.0f} s, final loss {float(loss) if loss is not None else float('nan'):.4f}); "
          f"training log {side}", file=sys.stderr)
    return 0
