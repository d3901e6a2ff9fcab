"""Open a dataset

Open a dataset folder — the bundled demo unless you name one — and read what affviz sees in it: the format it
sniffed, the splits, one sample's points and soft labels, the tasks the field evaluates on, and any problems found.
Any layout of docs/formats.md opens the same way.

    python examples/01_open_a_dataset.py [DATASET]
"""
from __future__ import annotations

import argparse

import numpy as np

import affviz
from affviz.paths import DEMO_DATASET


def main(path: str) -> None:
    ds = affviz.open_dataset(path)  # the format is sniffed from the layout; or pass format="laso", ...
    print(f"format {ds.format}: {len(ds)} samples, splits {', '.join(ds.splits)}")
    print(f"{len(ds.classes)} classes, {len(ds.affordances)} affordances: {', '.join(ds.affordances)}")

    sample = ds[0]  # or ds["<sample id>"]
    print(f"sample {sample.id} ({sample.object_class}, {sample.split}): points {sample.points.shape}")
    for affordance, scores in sample.labels.items():
        # Labels are soft scores in [0, 1]; the field counts a point as positive at >= 0.5.
        print(f"  {affordance:<12} {np.mean(scores >= 0.5):6.1%} of points >= 0.5, max {scores.max():.2f}")

    split = "test" if "test" in ds.splits else None  # None: every split
    tasks = ds.tasks(split)
    print(f"{len(tasks)} tasks in split {split or 'all'}; the first is {tasks[0].id}:")
    print(f"  affordance {tasks[0].affordance!r}, question {tasks[0].question!r}, "
          f"image {tasks[0].image.path.name if tasks[0].image else None}")

    print(f"{len(ds.problems)} problems found while opening")
    for problem in ds.problems[:10]:
        print(" ", problem)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", nargs="?", default=str(DEMO_DATASET))
    main(parser.parse_args().dataset)
