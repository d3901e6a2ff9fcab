"""Data-layer benchmarks: opening and writing back a LASO-sized dataset, journaled edits."""
from __future__ import annotations

import csv
import pickle
import shutil
import tempfile
from pathlib import Path

import numpy as np

from affviz.benchmarks import Result, benchmark, timed

AFFS = ["grasp", "contain", "open", "pour", "lift", "move", "support", "sit"]
CLASSES = ["mug", "bottle", "chair", "door", "knife", "bag", "bowl", "laptop"]


def make_laso(root: Path, *, train_entries: int, train_shapes: int, rng: np.random.Generator) -> None:
    """A LASO-layout folder written with plain pickle (the public release's sizes when asked)."""
    root.mkdir(parents=True, exist_ok=True)
    splits = {"train": (train_entries, train_shapes), "val": (60, 25), "test": (120, 50)}
    for split, (n_entries, n_shapes) in splits.items():
        ids = [f"{split[:2]}{i:030x}" for i in range(n_shapes)]
        objects = {sid: rng.standard_normal((2048, 3)).astype(np.float32) for sid in ids}
        anno = []
        for k in range(n_entries):
            sid = ids[k % n_shapes]
            anno.append({"shape_id": sid, "class": CLASSES[hash(sid) % len(CLASSES)],
                         "affordance": AFFS[(k // n_shapes) % len(AFFS)],
                         "mask": rng.random(2048).astype(np.float32)})
        with open(root / f"anno_{split}.pkl", "wb") as f:
            pickle.dump(anno, f, protocol=4)
        with open(root / f"objects_{split}.pkl", "wb") as f:
            pickle.dump(objects, f, protocol=4)
    with open(root / "Affordance-Question.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["Object", "Affordance"] + [f"Question{i}" for i in range(15)])
        for c in CLASSES:
            for a in AFFS:
                w.writerow([c.capitalize(), a] + [f"Where would you {a} the {c}? ({i})" for i in range(15)])


def _laso_fixture(quick: bool) -> tuple[Path, Path]:
    tmp = Path(tempfile.mkdtemp(prefix="affviz-bench-"))
    entries, shapes = (1612, 688) if quick else (16120, 6883)
    make_laso(tmp / "laso", train_entries=entries, train_shapes=shapes, rng=np.random.default_rng(0))
    return tmp, tmp / "laso"


@benchmark("laso-open")
def laso_open(*, quick: bool = False) -> list[Result]:
    """open_dataset on a LASO-sized folder vs a bare pickle.load of its six files (target: <= 2x)."""
    from affviz import open_dataset

    tmp, root = _laso_fixture(quick)
    try:
        files = sorted(root.glob("*.pkl"))

        def bare():
            for p in files:
                with open(p, "rb") as f:
                    pickle.load(f)

        repeat = 3 if quick else 5
        base, ours = [], []
        for _ in range(repeat):  # interleaved, so both see the same machine load
            base += timed(bare, repeat=1)
            ours += timed(lambda: open_dataset(root).close(), repeat=1)
        return [Result("laso-open/pickle.load", "ms", base),
                Result("laso-open/open_dataset", "ms", ours, baseline="laso-open/pickle.load", target="<= 2x")]
    finally:
        shutil.rmtree(tmp)


@benchmark("laso-write")
def laso_write(*, quick: bool = False) -> list[Result]:
    """Writing back anno_train.pkl after one edit vs a bare pickle.dump of the same list (target: <= 2x)."""
    from affviz import open_dataset

    tmp, root = _laso_fixture(quick)
    try:
        with open(root / "anno_train.pkl", "rb") as f:
            anno = pickle.load(f)
        ds = open_dataset(root)
        sid = next(i for i in ds.ids if ds.split_of(i) == "train")
        aff = next(iter(ds.sample(sid).labels))
        rng = np.random.default_rng(1)

        def bare():
            with open(root / "bare.pkl", "wb") as f:
                pickle.dump(anno, f, protocol=4)

        def ours():
            ds.save_labels(sid, aff, rng.random(2048), author="bench")

        ours()  # the first write also makes the one-time backup; time the steady state
        repeat = 3 if quick else 5
        base, mine = [], []
        for _ in range(repeat):
            base += timed(bare, repeat=1)
            mine += timed(ours, repeat=1)
        ds.close()
        return [Result("laso-write/pickle.dump", "ms", base),
                Result("laso-write/save_labels", "ms", mine, baseline="laso-write/pickle.dump", target="<= 2x",
                       extra={"includes": "journal append, atomic replace with fsync"})]
    finally:
        shutil.rmtree(tmp)


@benchmark("journal")
def journal(*, quick: bool = False) -> list[Result]:
    """One journaled edit (durable in SQLite/WAL, file write-back deferred) on a 2048-point sample (target p95 <
    20 ms)."""
    from affviz import open_dataset

    tmp = Path(tempfile.mkdtemp(prefix="affviz-bench-"))
    try:
        make_laso(tmp / "laso", train_entries=40, train_shapes=20, rng=np.random.default_rng(0))
        ds = open_dataset(tmp / "laso")
        sid = ds.ids[0]
        aff = next(iter(ds.sample(sid).labels))
        rng = np.random.default_rng(2)
        values = [rng.random(2048) for _ in range(8)]
        n = 50 if quick else 300
        k = iter(range(10 ** 9))
        journaled = timed(lambda: ds.save_labels(sid, aff, values[next(k) % 8], write=False), repeat=n, warmup=5)
        ds.flush()
        written = timed(lambda: ds.save_labels(sid, aff, values[next(k) % 8]), repeat=n // 5, warmup=2)
        ds.close()
        return [Result("journal/journaled-edit", "ms", journaled, target="p95 < 20 ms"),
                Result("journal/edit+write-back(small)", "ms", written)]
    finally:
        shutil.rmtree(tmp)
