"""Batch-correct labels

Correct one affordance's labels over a whole dataset from Python, each change a journaled edit with an author and
a note — the same edits the browser's editor makes, listed by History and by ``affviz journal``, undoable one by one.
Here: the demo's soft labels carry a faint tail over the whole object (propagated over a neighbour graph, as
3D AffordanceNet's are); scores below a floor become 0.

The demo ships inside the package, so this works on a copy (OUT, or a temporary folder):

    python examples/04_batch_correct_labels.py [--out OUT] [--affordance grasp] [--floor 0.05]
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import numpy as np

import affviz
from affviz.paths import DEMO_DATASET


def main(out: Path, affordance: str, floor: float) -> None:
    if out.exists():
        raise SystemExit(f"{out} exists: name a new folder for the copy")
    shutil.copytree(DEMO_DATASET, out)
    ds = affviz.open_dataset(out)

    saved = []
    for sample in ds:
        scores = sample.labels.get(affordance)
        if scores is None:
            continue
        corrected = np.where(scores < floor, 0.0, scores)  # sample.labels are read-only: build a new array
        if np.array_equal(corrected, scores):
            continue
        edit = ds.save_labels(sample.id, affordance, corrected, author="example script", tool="floor",
                              note=f"scores below {floor} set to 0")
        saved.append(edit)
        print(f"{sample.id}: {int(np.sum(scores != corrected))} points set to 0 (version {edit.version}, "
              f"edit #{edit.id})")
    print(f"saved {len(saved)} {affordance} channels in {out}")
    if not saved:
        return

    # Every edit is in the journal; one can be undone (as a new edit: nothing is deleted).
    first = saved[0]
    undo = ds.revert(first.id, author="example script", note="keep this one's tail")
    print(f"edit #{first.id} undone by edit #{undo.id}; {first.sample_id} has {len(ds.history(first.sample_id))} "
          "edits in its history")
    ds.close()

    # Another process (here: a fresh open) reads the corrected files.
    again = affviz.open_dataset(out)
    left = [s.id for s in again if affordance in s.labels and s.id != first.sample_id
            and ((s.labels[affordance] > 0) & (s.labels[affordance] < floor)).any()]
    print(f"reopened: {len(left)} other samples still have {affordance} scores in (0, {floor})")
    again.close()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="where to copy the demo (default: a temporary folder)")
    parser.add_argument("--affordance", default="grasp")
    parser.add_argument("--floor", type=float, default=0.05)
    args = parser.parse_args()
    main(args.out or Path(tempfile.mkdtemp(prefix="affviz-example-")) / "demo", args.affordance, args.floor)
