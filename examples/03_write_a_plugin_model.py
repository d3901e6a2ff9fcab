"""Write a plugin model

A model is any object with a ``name``, the set of ``inputs`` it reads and ``predict(points, *, text, image, boxes,
knowledge, seed)`` returning one score in [0, 1] per point (docs/models.md §1). This one knows nothing about the
query: it scores points by how close they are to the object's top — a baseline a learned model should beat.
Registered under a name, it works wherever a model is named (``affviz eval``, ``affviz serve``, ``open_model``).

    python examples/03_write_a_plugin_model.py [DATASET]

To use it from the command line, put it in an importable module and name its factory
(``affviz eval DATASET --model my_models:create_height``), or expose the factory in your package's entry-point
group ``affviz.models`` so that ``--model height`` works everywhere.
"""
from __future__ import annotations

import argparse

import numpy as np

import affviz
from affviz.evaluation import evaluate, format_tables
from affviz.models.base import GroundingModel
from affviz.models.registry import create_model, register_model
from affviz.paths import DEMO_DATASET


class HeightModel:
    """Scores rise with height along ``axis`` (the demo's up axis is z)."""

    inputs = frozenset({"text"})  # what predict receives: any of "text", "image", "boxes", "knowledge", "task"

    def __init__(self, axis: int = 2):
        self.name = "height"
        self.axis = axis

    def predict(self, points, *, text=None, image=None, boxes=None, knowledge=None, seed=0):
        # Points arrive as stored (never normalised): normalise here, and leave the caller's array alone.
        up = np.asarray(points, dtype=np.float64)[:, self.axis]
        return ((up - up.min()) / (np.ptp(up) + 1e-12)).astype(np.float32)


@register_model("height")
def create_height(checkpoint=None, axis: int = 2) -> HeightModel:
    """Height above the object's lowest point, as a score (a query-blind baseline)."""
    return HeightModel(axis)


def main(path: str) -> None:
    model = create_model("height")  # found by its registered name, as --model height would be
    assert isinstance(model, GroundingModel)  # the protocol every model follows
    ds = affviz.open_dataset(path)
    result = evaluate(ds, model, split="test" if "test" in ds.splits else None, progress=False)
    print(format_tables([result], by=("affordance",)))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", nargs="?", default=str(DEMO_DATASET))
    main(parser.parse_args().dataset)
