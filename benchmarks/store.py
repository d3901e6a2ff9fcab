"""Data-layer benchmarks: opening and writing back a LASO-sized dataset, journaled edits."""
from __future__ import annotations

import csv
import pickle
import shutil
import tempfile
import zlib
from pathlib import Path

import numpy as np

from affviz.benchmarks import Result, benchmark, timed

AFFS = ["grasp", "contain", "open", "pour", "lift", "move", "support", "sit"]
CLASSES = ["mug", "bottle", "chair", "door", "knife", "bag", "bowl", "laptop"]


def make_laso(root: Path, *, train_entries: int, train_shapes: int, rng: np.random.Generator,
              eval_sizes: dict[str, tuple[int, int]] | None = None) -> None:
    """A LASO-layout folder written with plain pickle (the public release's sizes when asked). ``eval_sizes``:
    (entries, shapes) of val and test (default small)."""
    root.mkdir(parents=True, exist_ok=True)
    splits = {"train": (train_entries, train_shapes), **(eval_sizes or {"val": (60, 25), "test": (120, 50)})}
    for split, (n_entries, n_shapes) in splits.items():
        ids = [f"{split[:2]}{i:030x}" for i in range(n_shapes)]
        objects = {sid: rng.standard_normal((2048, 3)).astype(np.float32) for sid in ids}
        anno = []
        for k in range(n_entries):
            sid = ids[k % n_shapes]   # the class by crc32, not hash(): hash() is salted per process
            anno.append({"shape_id": sid, "class": CLASSES[zlib.crc32(sid.encode()) % len(CLASSES)],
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
    """A save as ``affviz serve`` does it (journal, file rewrite deferred and coalesced), the coalesced rewrite of
    anno_train.pkl that follows a burst of saves, and the library's default save (rewrite at once), each beside a
    bare pickle.dump of the same list (target for the rewrite: <= 2x)."""
    from affviz import open_dataset

    tmp, root = _laso_fixture(quick)
    try:
        with open(root / "anno_train.pkl", "rb") as f:
            anno = pickle.load(f)
        ds = open_dataset(root)
        train = [i for i in ds.ids if ds.split_of(i) == "train"][:8]
        channels = [(sid, next(iter(ds.sample(sid).labels))) for sid in train]
        rng = np.random.default_rng(1)
        k = iter(range(10 ** 9))

        def bare():
            with open(root / "bare.pkl", "wb") as f:
                pickle.dump(anno, f, protocol=4)

        def save():   # one of a burst of saves on different samples, as the page makes them
            sid, aff = channels[next(k) % len(channels)]
            ds.save_labels(sid, aff, rng.random(2048), author="bench")

        def burst_then_rewrite() -> float:
            for _ in range(len(channels)):
                save()
            return timed(ds.flush, repeat=1)[0]

        ds.save_labels(*channels[0], rng.random(2048), author="bench")   # the one-time backup: not steady state
        repeat = 3 if quick else 5
        base, at_once = [], []
        for _ in range(repeat):   # interleaved, so both see the same machine load
            base += timed(bare, repeat=1)
            at_once += timed(save, repeat=1)
        ds.coalesce_writes(3600.0)   # (the delay never expires here: the benchmark asks for each rewrite)
        saves = timed(save, repeat=20 if quick else 100, warmup=2)
        ds.flush()
        rewrites = []
        for _ in range(repeat):
            base += timed(bare, repeat=1)
            rewrites.append(burst_then_rewrite())
        writes = ds.file_writes
        ds.close()
        size = (root / "anno_train.pkl").stat().st_size
        return [Result("laso-write/pickle.dump", "ms", base, extra={"bytes": size}),
                Result("laso-write/save (page: journal, rewrite deferred)", "ms", saves,
                       extra={"includes": "journal append (SQLite WAL, synchronous) + scheduling the rewrite"}),
                Result("laso-write/coalesced rewrite", "ms", rewrites, baseline="laso-write/pickle.dump",
                       target="<= 2x", extra={"includes": f"{len(channels)} saves' edits, atomic replace with fsync",
                                              "anno_train.pkl rewrites": writes.get(root / "anno_train.pkl", 0)}),
                Result("laso-write/save_labels (library default: rewrite at once)", "ms", at_once,
                       baseline="laso-write/pickle.dump",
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
