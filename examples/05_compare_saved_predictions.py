"""Compare saved predictions

Results from any code base compare without porting the model: write one ``.npy`` of scores per task into a folder
(the task id's ``/`` as sub-folders: ``DIR/test/12.npy`` for task ``test/12``) and name the folder as a model
(docs/models.md §2). Here a stand-in for "your model" — distance from the object's centre — writes such a folder,
which is then evaluated next to a built-in model, in one table.

    python examples/05_compare_saved_predictions.py [DATASET] [--out OUT]

``affviz eval DATASET --model OUT --model default-text`` prints the same table.
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

import affviz
from affviz.evaluation import evaluate, format_tables
from affviz.models.registry import open_model
from affviz.paths import DEMO_DATASET


def write_predictions(ds, split: str | None, out: Path) -> int:
    """What another code base would do: one array (N,) in [0, 1] per task id."""
    for task in ds.tasks(split):
        points = ds.sample(task.sample_id).points.astype(np.float64)
        distance = np.linalg.norm(points - points.mean(axis=0), axis=1)
        scores = 1.0 - distance / (distance.max() + 1e-12)
        path = out / f"{task.id}.npy"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, scores.astype(np.float32))
    return len(ds.tasks(split))


def main(out: Path, dataset: str) -> None:
    ds = affviz.open_dataset(dataset)
    split = "test" if "test" in ds.splits else None
    print(f"wrote {write_predictions(ds, split, out)} predictions to {out}")
    saved = open_model(str(out))  # a folder of saved predictions is a model named after the folder
    results = [evaluate(ds, model, split=split, progress=False) for model in (saved, open_model("default-text"))]
    print(format_tables(results))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", nargs="?", default=str(DEMO_DATASET))
    parser.add_argument("--out", type=Path, help="the prediction folder to write (default: a temporary folder)")
    args = parser.parse_args()
    main(args.out or Path(tempfile.mkdtemp(prefix="affviz-example-")) / "centre-distance", args.dataset)
