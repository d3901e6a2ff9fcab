"""Evaluate a model

Run a grounding model over a dataset's test tasks with the dataset's official protocol (LASO: the mean of 3 passes
seeded 0, 1, 2; PIAD and PIADv2: one pass seeded 42; others: one pass seeded 0) and print the field's table — AUC
and aIoU x 100, SIM, MAE — overall and per affordance, then the worst task and its metrics computed by hand.
The recipe is docs/formats.md §6; ``affviz eval DATASET --model MODEL`` prints the same table.

    python examples/02_evaluate_a_model.py [DATASET] [--model MODEL]

MODEL is anything ``--model`` takes (docs/models.md): ``default-text`` (the default), ``default-image``,
``pointrefer=ckpt/PointRefer_Seen.pt``, ``module:factory``, a folder of saved predictions.
"""
from __future__ import annotations

import argparse
import math

import numpy as np

import affviz
from affviz.core.metrics import METRICS, PRINTED, format_metric, sample_metrics
from affviz.evaluation import evaluate, format_tables, protocol_seeds
from affviz.models.base import build_query
from affviz.models.registry import open_model
from affviz.paths import DEMO_DATASET


def figures(metrics: dict) -> str:
    """The four figures as the tables print them (AUC and aIoU x 100)."""
    return ", ".join(f"{PRINTED[name][0]} {format_metric(name, metrics[name])}" for name in METRICS)


def main(path: str, spec: str) -> None:
    ds = affviz.open_dataset(path)
    model = open_model(spec)
    seeds = protocol_seeds(ds.format)
    split = "test" if "test" in ds.splits else None
    result = evaluate(ds, model, split=split, seeds=seeds, progress=False)
    print(format_tables([result], by=("affordance",)))
    for skipped in result.skipped:
        print(f"skipped {skipped['task']}: {skipped['reason']}")

    # One row per task: the metrics of that task's prediction (AUC and aIoU are NaN without a positive point).
    scored = [row for row in result.rows if not math.isnan(row["auc"])]
    worst = min(scored, key=lambda row: row["auc"])
    print(f"worst task {worst['task']}: {figures(worst)}")

    # The same figures by hand: the task's query as the model reads it (its question, image, boxes, knowledge),
    # one pass per seed of the protocol, their mean, then the metrics against the soft labels.
    task = next(t for t in ds.tasks(split) if t.id == worst["task"])
    sample = ds.sample(task.sample_id)
    query = build_query(model.inputs, task=task.id, text=task.question, image=task.image, knowledge=task.knowledge)
    prediction = np.mean([model.predict(sample.points, seed=seed, **query) for seed in seeds], axis=0)
    by_hand = sample_metrics(prediction, sample.labels[task.affordance])
    print(f"by hand: {figures(by_hand)}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", nargs="?", default=str(DEMO_DATASET))
    parser.add_argument("--model", default="default-text")
    args = parser.parse_args()
    main(args.dataset, args.model)
