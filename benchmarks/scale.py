"""``affviz bench scale``: the published dataset sizes, in the real layouts, synthetic (issue 17's Acceptance).

**Datasets.** Built once into a cache folder (``$AFFVIZ_BENCH_CACHE``, else ``~/.cache/affviz-bench``), one folder
per layout + size + ``BUILDER_VERSION``, e.g. ``piad-full-v1``; a folder is written under a temporary name and
renamed when complete, so an interrupted build is never reused (``affviz bench scale`` deletes nothing: remove the
cache folder by hand to reclaim the disk, ~4 GB at full size). ``--quick`` builds 1/10 of every count.

==========  ==========================================================================================  =========
layout      full size (what the issue quotes)                                                           disk
==========  ==========================================================================================  =========
laso        8,434 objects / 19,751 tasks (train 16,120 / 6,883 shapes, val 1,215 / 517, test 2,416 /     ~0.35 GB
            1,034); ``benchmarks.store.make_laso``
piad        7,012 point txt (train 5,950, test 1,062) / 5,162 images (train 4,100, test 1,062) with       ~2.4 GB
            LabelMe boxes, Seen setting, the release's line layout (``shape_id class x y z s0..s16 \\n``)
piadv2      38,000 ``.npy`` clouds (train 31,800 / val 1,200 / test 5,000) / 15,200 images with hk / ok  ~1.3 GB
            lines (the published ~38k clouds; the image count is ours)
native-100k 40 scans of 100,000 points, 2 label columns each, ``affviz.json``                          ~80 MB
native-1m   8 scans of 1,000,000 points, 2 label columns each                                          ~160 MB
==========  ==========================================================================================  =========

The builders are vectorised numpy and deterministic (each file's values come from its own seeded generator: the
same bytes on every run; ``COMPLETE`` records the build's time). PIAD's
text is formatted as fixed-width digits in a byte matrix whose unused cells are then dropped, so the files have the
release's single spaces and ``0.0`` for zero scores, at ~10 ms per file (``np.savetxt`` takes ~100 ms).
``$AFFVIZ_BENCH_SCALE_ONLY=laso,piad`` measures only those layouts.

**Measurements**, each beside a baseline from the same run (``NAME/...`` rows):

- ``bare-read``: every data file read the plainest way (point txt / image / json bytes; ``np.load``; ``pickle.load``)
  — the baseline of ``info`` (``describe`` after ``open_dataset``: what ``affviz info`` does) and ``open``.
- ``serve-url`` / ``serve-port``: a real ``affviz serve`` subprocess, seconds until it prints its URL / until its port
  answers an HTTP GET, beside ``open``. ``serve-rss-first`` / ``-after``: its VmRSS when the first tab has drawn its
  first sample / after that tab browsed 200 samples with Next (20 on the native scans); ``serve-rss-peak``: its
  VmHWM then (the issue's memory criterion: <= 1 GB at LASO size); beside ``python-rss``, the peak of a bare
  interpreter that imported the app and the formats.
- ``switch``: the tab is a raw websocket client speaking viser's protocol (no browser on a shared 2-core machine):
  from sending the Next click to receiving the new sample's points, beside ``read-sample`` (``Dataset.sample`` in
  process). The model is ``affviz.benchmarks.scale:instant`` (a height ramp, no input needed, so it answers and is
  scored on every layout's tasks, questions or images) so the viewer is measured, not a network;
  ``$AFFVIZ_BENCH_SCALE_MODEL`` names another (e.g. ``default`` for the README's default models).
- ``metrics``: the dataset metrics over every task, computed (the app's ``DatasetTables.scoring``), and
  ``metrics-cached``, read back from the on-disk cache when ``affviz.metrics_cache`` offers one.
- ``sort`` / ``filter``: ordering every task by a metric (``sorted_pairs``) and narrowing the sample list to one
  split, class and labelled affordance (``filter_ids``) over the whole dataset, target <= 200 ms, beside ``argsort``
  (numpy's sort of the same scores) and ``mask`` (a numpy mask over the samples' splits and classes).
"""
from __future__ import annotations

import base64
import contextlib
import functools
import http.client
import io
import json
import os
import pickle
import re
import shutil
import subprocess
import sys
import threading
import time
import zipfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from affviz.benchmarks import Result, benchmark

BUILDER_VERSION = 1
CACHE_ENV = "AFFVIZ_BENCH_CACHE"
MODEL_ENV = "AFFVIZ_BENCH_SCALE_MODEL"
INSTANT_MODEL = "affviz.benchmarks.scale:instant"
LAYOUTS = ("laso", "piad", "piadv2", "native-100k", "native-1m")
ANSWER_WAIT_S = 10.0              # a model's answer after a switch, before the next click
BROWSE = 200                      # samples the tab browses before the memory criterion is read
N = 2048                          # points per shape in the official datasets

# --- sizes ---------------------------------------------------------------------------------------------------
# LASO: (entries, shapes) per split; 19,751 tasks over 8,434 objects.
LASO_SIZES = {"train": (16120, 6883), "val": (1215, 517), "test": (2416, 1034)}
# PIAD (Seen): point files and images per split; test lines pair image i with point file i.
PIAD_POINTS = {"Train": 5950, "Test": 1062}
PIAD_IMAGES = {"Train": 4100, "Test": 1062}
PIAD_COLUMNS = ("grasp", "contain", "lift", "open", "lay", "sit", "support", "wrapgrasp", "pour", "move", "display",
                "push", "listen", "wear", "press", "cut", "stab")
# (class, affordances its images show) — PIAD's Seen classes with plausible affordances.
PIAD_PAIRS = (("Earphone", ("grasp", "listen")), ("Bag", ("grasp", "lift", "contain")), ("Chair", ("sit", "move")),
              ("Refrigerator", ("contain", "open")), ("Knife", ("grasp", "cut", "stab")),
              ("Dishwasher", ("contain", "open")), ("Keyboard", ("press",)), ("Scissors", ("grasp", "cut", "stab")),
              ("Table", ("support", "move")), ("StorageFurniture", ("contain", "open")),
              ("Bottle", ("contain", "open", "pour", "wrapgrasp")), ("Bowl", ("contain", "pour", "wrapgrasp")),
              ("Microwave", ("contain", "open")), ("Display", ("display",)), ("TrashCan", ("contain", "pour", "open")),
              ("Hat", ("grasp", "wear")), ("Clock", ("display",)), ("Door", ("open", "push")),
              ("Mug", ("contain", "grasp", "pour", "wrapgrasp")), ("Faucet", ("grasp", "open")),
              ("Vase", ("contain", "pour", "wrapgrasp")), ("Laptop", ("display", "press")), ("Bed", ("lay", "sit")))
# PIADv2 (Seen): point clouds and images per split (val/test: line i of Img <-> Point).
PIADV2_POINTS = {"train": 31800, "val": 1200, "test": 5000}
PIADV2_IMAGES = {"train": 9000, "val": 1200, "test": 5000}
PIADV2_PAIRS = (("Kettle", "pour"), ("Kettle", "grasp"), ("Mug", "wrapgrasp"), ("Mug", "grasp"), ("Bicycle", "ride"),
                ("Guitar", "play"), ("Broom", "clean"), ("Microphone", "speak"), ("Hammer", "beat"),
                ("Suitcase", "carry"), ("Door", "pull"), ("Chair", "sit"), ("Bed", "lay"), ("Knife", "cut"),
                ("Bottle", "pour"), ("Laptop", "press"), ("Display", "display"), ("Bag", "lift"))
NATIVE_SCANS = {"native-100k": (40, 100_000), "native-1m": (8, 1_000_000)}
NATIVE_AFFS = ("grasp", "support")


class InstantRamp:
    """Scores points by their height: instant, and needing no question or image, so every task of every layout is
    answered and scored (the benchmark measures the viewer, not a network)."""

    name = "bench-instant"
    inputs: frozenset[str] = frozenset()

    def predict(self, points, *, text=None, image=None, boxes=None, knowledge=None, seed=0):
        z = np.asarray(points, dtype=np.float32)[:, 1]
        return (z - z.min()) / (float(np.ptp(z)) + 1e-12)


def instant(**kwargs) -> InstantRamp:
    return InstantRamp()


# --- the cache -------------------------------------------------------------------------------------------------
def cache_root() -> Path:
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "affviz-bench")


@dataclass
class Built:
    layout: str
    path: Path            # what open_dataset opens
    samples: int          # what the dataset must list
    tasks: int
    built: bool           # written now (False: found in the cache)


def size_name(fraction: float) -> str:
    return "full" if fraction == 1.0 else "quick" if fraction == 0.1 else f"f{fraction:g}"


def _n(count: int, fraction: float) -> int:
    return max(1, round(count * fraction))


def expected_counts(layout: str, fraction: float) -> tuple[int, int]:
    """(samples, tasks) the layout's dataset at ``fraction`` has."""
    if layout == "laso":
        sizes = {s: (_n(e, fraction), _n(k, fraction)) for s, (e, k) in LASO_SIZES.items()}
        return sum(k for _, k in sizes.values()), sum(e for e, _ in sizes.values())
    if layout == "piad":
        pts = {t: _n(n, fraction) for t, n in PIAD_POINTS.items()}
        imgs = {t: (_n(n, fraction) if t == "Train" else pts["Test"]) for t, n in PIAD_IMAGES.items()}
        return sum(pts.values()), sum(imgs.values())
    if layout == "piadv2":
        pts = {s: _n(n, fraction) for s, n in PIADV2_POINTS.items()}
        imgs = {s: (_n(n, fraction) if s == "train" else pts[s]) for s, n in PIADV2_IMAGES.items()}
        return sum(pts.values()), sum(imgs.values())
    scans, _ = NATIVE_SCANS[layout]
    n = max(2, round(scans * fraction))
    return n, n * len(NATIVE_AFFS)


def build(layout: str, *, fraction: float = 1.0, cache: Path | None = None, progress: bool = True) -> Built:
    """The ``layout`` dataset at ``fraction`` of the published size, from the cache or written into it now."""
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; one of {', '.join(LAYOUTS)}")
    cache = Path(cache) if cache is not None else cache_root()
    folder = cache / f"{layout}-{size_name(fraction)}-v{BUILDER_VERSION}"
    samples, tasks = expected_counts(layout, fraction)
    if (folder / "COMPLETE").is_file():
        return Built(layout, folder, samples, tasks, built=False)
    part = cache / f".{folder.name}.partial-{os.getpid()}"
    shutil.rmtree(part, ignore_errors=True)
    part.mkdir(parents=True)
    t = time.perf_counter()
    write = {"laso": _write_laso, "piad": _write_piad, "piadv2": _write_piadv2}.get(layout, _write_native)
    try:
        write(part, layout, fraction, _bar(progress, layout))
    except BaseException:   # interrupted or failed: leave no half-written gigabytes behind
        shutil.rmtree(part, ignore_errors=True)
        raise
    (part / "COMPLETE").write_text(json.dumps({"layout": layout, "fraction": fraction, "version": BUILDER_VERSION,
                                               "samples": samples, "tasks": tasks,
                                               "seconds": round(time.perf_counter() - t, 1)}) + "\n")
    if folder.is_dir() and not (folder / "COMPLETE").is_file():
        shutil.rmtree(folder)   # its marker is gone (removed by hand): not a dataset to trust
    try:
        part.rename(folder)
    except OSError:   # another run finished the same folder first: keep that one
        shutil.rmtree(part, ignore_errors=True)
    return Built(layout, folder, samples, tasks, built=True)


def _bar(on: bool, layout: str) -> Callable[[Iterable, int], Iterable]:
    def wrap(it: Iterable, total: int) -> Iterable:
        if not on:
            return it
        from tqdm import tqdm

        return tqdm(it, total=total, desc=f"building {layout}", unit="file", file=sys.stderr, mininterval=1.0)
    return wrap


# --- LASO ------------------------------------------------------------------------------------------------------
def _write_laso(root: Path, layout: str, fraction: float, bar) -> None:
    from affviz.benchmarks.store import make_laso

    sizes = {s: (_n(e, fraction), _n(k, fraction)) for s, (e, k) in LASO_SIZES.items()}
    for _ in bar(range(1), 1):   # one pickle per split: no finer progress to show
        make_laso(root, train_entries=sizes["train"][0], train_shapes=sizes["train"][1],
                  rng=np.random.default_rng(17), eval_sizes={"val": sizes["val"], "test": sizes["test"]})


# --- PIAD: text point files, formatted in bulk -----------------------------------------------------------------
# "000".."999" as bytes: the digits of a number are looked up three at a time.
_TRIPLES = np.frombuffer("".join(f"{i:03d}" for i in range(1000)).encode(), dtype=np.uint8).reshape(1000, 3)


def format_decimals(values: np.ndarray, decimals: int) -> np.ndarray:
    """(n, m) floats with |v| < 10 -> (n, m, decimals + 3) uint8 of their text (``-0.12345678``; exact zeros as
    ``0.0``, as numpy prints a float32 zero), 0 in the cells a shorter token leaves unused (dropped later)."""
    v = np.asarray(values, dtype=np.float64)
    scaled = np.rint(np.abs(v) * 10 ** decimals).astype(np.int64)
    width = -(-(decimals + 1) // 3) * 3                   # integer digit + decimals, padded to whole triples
    digits = np.empty(v.shape + (width,), dtype=np.uint8)
    rest = scaled
    for k in range(width // 3 - 1, -1, -1):
        digits[..., 3 * k:3 * k + 3] = _TRIPLES[rest % 1000]
        rest = rest // 1000
    digits = digits[..., width - decimals - 1:]          # drop the padding's leading zeros
    out = np.empty(v.shape + (decimals + 3,), dtype=np.uint8)
    out[..., 0] = np.where((v < 0) & (scaled > 0), ord("-"), 0)
    out[..., 1] = digits[..., 0]
    out[..., 2] = ord(".")
    out[..., 3:] = digits[..., 1:]
    out[..., 4:] *= (scaled > 0)[..., None]              # "0.0"
    return out


def piad_point_text(shape_id: str, cls: str, values: np.ndarray) -> bytes:
    """A PIAD point file's bytes: per row ``shape_id cls x y z s0 .. s16 \\n`` (single spaces, a trailing one)."""
    n = len(values)
    xyz = format_decimals(values[:, :3], 8)
    scores = format_decimals(values[:, 3:], 6)
    tokens = [np.concatenate([t, np.full(t.shape[:2] + (1,), ord(" "), np.uint8)], axis=2).reshape(n, -1)
              for t in (xyz, scores)]
    head = np.frombuffer(f"{shape_id} {cls} ".encode(), dtype=np.uint8)
    rows = np.concatenate([np.broadcast_to(head, (n, len(head))), *tokens, np.full((n, 1), ord("\n"), np.uint8)],
                          axis=1).ravel()
    return rows[rows != 0].tobytes()


def piad_values(rng: np.random.Generator, n: int = N) -> np.ndarray:
    xyz = np.clip(rng.normal(scale=0.3, size=(n, 3)), -0.99, 0.99)
    scores = np.where(rng.random((n, len(PIAD_COLUMNS))) < 0.6, 0.0, rng.random((n, len(PIAD_COLUMNS))))
    return np.concatenate([xyz, scores], axis=1)


def _jpeg(rng: np.random.Generator, size: tuple[int, int] = (64, 48)) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    pixels = np.repeat(rng.integers(0, 255, (size[1] // 8, size[0] // 8, 3), dtype=np.uint8), 8, axis=0)
    Image.fromarray(np.repeat(pixels, 8, axis=1)).save(buf, format="JPEG", quality=80)
    return buf.getvalue()


def _labelme(image: bytes, size: tuple[int, int] = (64, 48)) -> str:
    rect = lambda label, a, b: {"label": label, "line_color": None, "fill_color": None, "points": [a, b],  # noqa: E731
                                "shape_type": "rectangle", "flags": {}}
    return json.dumps({"version": "3.16.7", "flags": {},
                       "shapes": [rect("subject", [2.0, 1.0], [40.0, 46.0]),
                                  rect("object", [30.0, 10.0], [60.0, 40.0])],
                       "lineColor": [0, 255, 0, 128], "fillColor": [255, 0, 0, 128], "imagePath": "../stale.jpg",
                       "imageData": base64.b64encode(image).decode("ascii"), "imageHeight": size[1],
                       "imageWidth": size[0]})


def _write_piad(root: Path, layout: str, fraction: float, bar) -> None:
    setting = root / "Data" / "Seen"
    setting.mkdir(parents=True)
    points = {t: _n(n, fraction) for t, n in PIAD_POINTS.items()}
    images = {t: (_n(n, fraction) if t == "Train" else points["Test"]) for t, n in PIAD_IMAGES.items()}
    total = sum(points.values()) + sum(images.values())
    jobs: list[tuple[str, str, int]] = [("point", t, k) for t in points for k in range(points[t])]
    jobs += [("image", t, k) for t in images for k in range(images[t])]
    lists: dict[str, list[str]] = {f"{kind}_{t}": [] for kind in ("Point", "Img", "Box") for t in points}
    for kind, tag, k in bar(jobs, total):
        rng = np.random.default_rng([17, 0 if kind == "point" else 1, 0 if tag == "Train" else 1, k])
        if kind == "point":
            # Test point file k pairs with test image k: the same class.
            cls = PIAD_PAIRS[k % len(PIAD_PAIRS)][0]
            rel = f"Data/Seen/Point/{tag}/{cls}/Point_{tag}_{cls}_{k + 1}.txt"
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            (root / rel).write_bytes(piad_point_text(rng.bytes(16).hex(), cls, piad_values(rng)))
            lists[f"Point_{tag}"].append(rel)
            continue
        cls, affs = PIAD_PAIRS[k % len(PIAD_PAIRS)]
        aff = affs[(k // len(PIAD_PAIRS)) % len(affs)]
        name = f"Img_{tag}_{cls}_{aff}_{k + 1}"
        img_rel, box_rel = f"Data/Seen/Img/{tag}/{cls}/{aff}/{name}.jpg", f"Data/Seen/Box/{tag}/{cls}/{aff}/{name}.json"
        data = _jpeg(rng)
        for rel in (img_rel, box_rel):
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / img_rel).write_bytes(data)
        (root / box_rel).write_text(_labelme(data))
        lists[f"Img_{tag}"].append(img_rel)
        lists[f"Box_{tag}"].append(box_rel)
    for name, lines in lists.items():
        (setting / f"{name}.txt").write_text("".join(line + "\n" for line in lines))


# --- PIADv2: .npy clouds -----------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=8)
def _npy_header(shape: tuple[int, ...], dtype: str) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def write_npy(path: Path, array: np.ndarray) -> None:
    """``np.save`` of a C-ordered little-endian array, without its per-call overhead (the header is numpy's)."""
    a = np.ascontiguousarray(array)
    header = _npy_header(a.shape, a.dtype.str)
    with open(path, "wb") as f:
        f.write(header)
        f.write(a.tobytes())


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez`` with a fixed member time, so that the same arrays give the same bytes (numpy stamps the time
    of writing)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        for name, a in arrays.items():
            with z.open(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asarray(a), allow_pickle=False)


def _write_piadv2(root: Path, layout: str, fraction: float, bar) -> None:
    setting = root / "Data" / "Seen"
    setting.mkdir(parents=True)
    points = {s: _n(n, fraction) for s, n in PIADV2_POINTS.items()}
    images = {s: (_n(n, fraction) if s == "train" else points[s]) for s, n in PIADV2_IMAGES.items()}
    total = sum(points.values()) + sum(images.values())
    jobs = [("point", s, k) for s in points for k in range(points[s])] + \
        [("image", s, k) for s in images for k in range(images[s])]
    lists: dict[str, list[str]] = {f"{kind}_{s}": [] for kind in ("Point", "Img", "hk", "ok") for s in points}
    for kind, split, k in bar(jobs, total):
        rng = np.random.default_rng([18, 0 if kind == "point" else 1, list(points).index(split), k])
        obj, aff = PIADV2_PAIRS[k % len(PIADV2_PAIRS)]
        if kind == "point":
            rel = f"Data/Seen/Point/{split}/{obj}/3D_Aff/{aff}/{obj.lower()}_{aff}_{k + 1}.npy"
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            label = np.where(rng.random(N) < 0.5, 0.0, rng.random(N))
            write_npy(root / rel, np.concatenate([rng.normal(scale=0.3, size=(N, 3)), label[:, None]], axis=1)
                      .astype("<f4"))
            lists[f"Point_{split}"].append(rel)
            continue
        rel = f"Data/Seen/Img/{split}/{obj}/Internet/{aff}/{obj.lower()}_{aff}_{k + 1}.jpg"
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(_jpeg(rng))
        lists[f"Img_{split}"].append(rel)
        lists[f"hk_{split}"].append(f"reach the {obj.lower()}, {aff} it, let go")
        lists[f"ok_{split}"].append(f"A {obj.lower()} has a part one can {aff}.")
    for name, lines in lists.items():
        (setting / f"{name}.txt").write_text("".join(line + "\n" for line in lines))


# --- native scans --------------------------------------------------------------------------------------------------
def _write_native(root: Path, layout: str, fraction: float, bar) -> None:
    scans, n = NATIVE_SCANS[layout]
    count = max(2, round(scans * fraction))
    (root / "points").mkdir()
    (root / "labels").mkdir()
    samples = []
    for i in bar(range(count), count):
        rng = np.random.default_rng([19, n, i])
        sid = f"scan_{i:03d}"
        pts = (rng.normal(size=(n, 3)) * 0.3 + np.array([1.5, -0.25, 4.0])).astype(np.float32)
        write_npy(root / "points" / f"{sid}.npy", pts)
        labels = {a: np.clip((pts[:, j] - pts[:, j].mean()) / 0.6 + 0.5, 0.0, 1.0).astype(np.float32)
                  for j, a in enumerate(NATIVE_AFFS)}
        write_npz(root / "labels" / f"{sid}.npz", labels)
        samples.append({"id": sid, "class": ("mug", "chair")[i % 2], "split": ("train", "test")[i % 2],
                        "points": f"points/{sid}.npy", "labels": f"labels/{sid}.npz"})
    manifest = {"format": "affviz", "version": 1, "name": f"synthetic scans ({n} points)",
                "affordances": list(NATIVE_AFFS), "samples": samples}
    (root / "affviz.json").write_text(json.dumps(manifest, indent=1) + "\n")


# --- measurements ------------------------------------------------------------------------------------------------
def data_files(root: Path) -> list[Path]:
    """Every data file of a built dataset (not its list files, manifest or csv): what the bare read reads."""
    keep = {".pkl", ".npy", ".npz", ".jpg", ".json"}
    out = []
    for folder, dirs, names in os.walk(root):
        dirs[:] = [d for d in dirs if d != ".affviz"]   # the journal and the metrics cache are not data
        for name in names:
            p = Path(folder) / name
            if p.suffix in keep and name != "affviz.json" or (p.suffix == ".txt" and "Point" in p.parent.parts):
                out.append(p)
    return sorted(out)


def bare_read(files: list[Path]) -> None:
    """The plainest read of each file: ``pickle.load``, ``np.load`` (every array of an ``.npz``), or its bytes."""
    for p in files:
        if p.suffix == ".pkl":
            with open(p, "rb") as f:
                pickle.load(f)
        elif p.suffix == ".npy":
            np.load(p)
        elif p.suffix == ".npz":
            with np.load(p) as z:
                [z[k] for k in z.files]
        else:
            p.read_bytes()


def rss_mb(pid: int) -> tuple[float, float]:
    """(VmRSS, VmHWM) of a process, in MB."""
    fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines() if ":" in line)
    return int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024


class RawTab:
    """A tab without a browser: a websocket to the server speaking viser's protocol (it reports a camera, so the
    server builds the tab; decodes the server's frames: 16-byte header, zstd-compressed msgpack, binary buffers;
    presses buttons). A browser would also render; what it receives, and when, is the same."""

    def __init__(self, port: int, timeout: float = 120.0):
        import viser
        from websockets.sync.client import connect
        from websockets.typing import Subprotocol

        self.timeout = timeout
        self.ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[Subprotocol(f"viser-v{viser.__version__}")],
                          max_size=None, compression=None, open_timeout=timeout)
        self.widgets: dict[tuple[str, str], str] = {}
        self.facts = ""   # the last "Sample **k of n**" text the tab was sent
        self.answers = 0  # model answers drawn so far ("**name**: 12 ms")
        self.send({"type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.0, 0.0, 3.0],
                   "fov": 0.8, "near": 0.01, "far": 100.0, "image_height": 640, "image_width": 1280,
                   "look_at": [0.0, 0.0, 0.0], "up_direction": [0.0, 1.0, 0.0]})

    def send(self, message: dict) -> None:
        import msgspec

        self.ws.send(msgspec.msgpack.encode(message))

    def receive(self, timeout: float | None = None) -> list[dict]:
        import msgspec
        import zstandard

        frame = self.ws.recv(timeout=max(0.001, timeout if timeout is not None else self.timeout))
        if not isinstance(frame, bytes):
            return []
        size, csize = int.from_bytes(frame[:8], "little"), int.from_bytes(frame[8:16], "little")
        inner = zstandard.ZstdDecompressor().decompress(frame[16:16 + csize], max_output_size=size)
        messages = list(msgspec.msgpack.decode(inner)["messages"])
        self.answers += sum(bool(_ANSWERED.search(_markdown(m))) for m in messages)
        for m in messages:
            label = (m.get("props") or {}).get("label") if isinstance(m.get("props"), dict) else None
            if label is not None and "uuid" in m:
                self.widgets.setdefault((m.get("type", ""), label), m["uuid"])
        return messages

    def until(self, pred: Callable[[dict], bool], *, timeout: float | None = None) -> None:
        """Read frames until one holds a message for which ``pred`` holds."""
        deadline = time.monotonic() + (timeout or self.timeout)
        while time.monotonic() < deadline:
            try:
                frame = self.receive(deadline - time.monotonic())
            except TimeoutError:
                break
            if any(pred(m) for m in frame):
                return
        raise RuntimeError(f"the server sent no such message within {timeout or self.timeout:.0f} s")

    def click(self, label: str) -> None:
        self.send({"type": "GuiUpdateMessage", "uuid": self.widgets[("GuiButtonMessage", label)],
                   "updates": {"value": True}})

    def close(self) -> None:
        self.ws.close()


def _markdown(m: dict) -> str:
    if m.get("type") == "GuiMarkdownMessage":
        return str((m.get("props") or {}).get("_markdown", ""))
    if m.get("type") == "GuiUpdateMessage":
        return str((m.get("updates") or {}).get("_markdown", ""))
    return ""


_ANSWERED = re.compile(r"\*\*: \d[\d.,]* m?s")   # a model pane's "**name**: 12 ms" once its answer is drawn


@dataclass
class Served:
    url_s: float
    port_s: float
    rss_first_mb: float
    rss_after_mb: float
    peak_mb: float
    switch_ms: list[float]


def _more_answers(tab: RawTab, before: int, message: dict) -> bool:
    return tab.answers > before


def _first_facts(tab: RawTab) -> Callable[[dict], bool]:
    def done(m: dict) -> bool:
        text = _markdown(m)
        if text.startswith("Sample **"):
            tab.facts = text
        return "labelled:" in text
    return done


def _switched(tab: RawTab) -> Callable[[dict], bool]:
    """A predicate over the messages after a Next click: true at the first point cloud after new facts (``Sample
    **k of n**``): the new sample's points have arrived."""
    before = tab.facts

    def done(m: dict) -> bool:
        text = _markdown(m)
        if text.startswith("Sample **"):
            tab.facts = text
        return tab.facts != before and m.get("type") == "PointCloudMessage"
    return done


def serve_and_browse(root: Path, *, browse: int, model: str) -> Served:
    """A real ``affviz serve ROOT`` subprocess and one raw tab that presses Next ``browse`` times: each switch from
    the click to the new sample's points arriving (then the model's answer is awaited, as a user would look at it)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "affviz", "serve", str(root), "--port", "0"]
    if model != "default":
        cmd += ["--model", model]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    tab = None
    try:
        port, seen = 0, []
        assert proc.stdout is not None
        for line in proc.stdout:
            seen.append(line)
            m = re.search(r"affviz: serving .* at http://[^:]+:(\d+)", line)
            if m:
                port = int(m.group(1))
                break
        if not port:
            raise RuntimeError("`affviz serve` printed no URL:\n" + "".join(seen[-20:]))
        url_s = time.perf_counter() - t0
        out, lines = proc.stdout, seen

        def drain() -> None:   # keep the server's pipe drained, and its last lines for an error message
            for line in out:
                lines.append(line)
        threading.Thread(target=drain, daemon=True).start()
        while True:
            with contextlib.suppress(OSError):
                conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
                conn.request("GET", "/")
                if conn.getresponse().status == 200:
                    break
            time.sleep(0.01)
        port_s = time.perf_counter() - t0
        tab = RawTab(port)
        tab.until(_first_facts(tab))
        rss_first, _ = rss_mb(proc.pid)
        switches, answers = [], True
        for k in range(browse):
            answered = tab.answers
            t = time.perf_counter()
            tab.click("Next sample")
            try:
                tab.until(_switched(tab))
            except RuntimeError as exc:
                raise RuntimeError(f"switch {k + 1} of {browse}: {exc}; the server's last output:\n"
                                   + "".join(lines[-15:])) from None
            switches.append((time.perf_counter() - t) * 1e3)
            if answers and tab.answers == answered:   # let the model's answer arrive, as a user would look at it
                try:
                    tab.until(functools.partial(_more_answers, tab, answered), timeout=ANSWER_WAIT_S)
                except RuntimeError:   # this model does not answer here: stop waiting for it
                    answers = False
        rss_after, peak = rss_mb(proc.pid)
        return Served(url_s, port_s, rss_first, rss_after, peak, switches)
    finally:
        if tab is not None:
            with contextlib.suppress(Exception):
                tab.close()
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def python_rss_mb() -> float:
    """Peak RSS of a bare interpreter that imported the app and the formats: the floor of any server's memory."""
    code = ("import affviz.app.server, affviz.formats, pathlib; s = pathlib.Path('/proc/self/status').read_text();"
            "print([l for l in s.splitlines() if l.startswith('VmHWM')][0].split()[1])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return int(out.strip()) / 1024


def tables_work(root: Path, model: str, *, repeat: int) -> dict[str, list[float]]:
    """In process, as the server's tables run it: the dataset metrics over every task (computed, then — on a
    freshly opened dataset, as after a restart — again, which the on-disk metrics cache answers when there is one),
    sorting every task's pair worst first by a metric, and filtering the sample list; numpy's argsort of the same
    scores is the floor of the sort."""
    from affviz.app.server import App
    from affviz.app.tables import ALL
    from affviz.formats import open_dataset

    def scored_app() -> tuple[App, str, float]:
        app = App(open_dataset(root), [] if model == "default" else [model])
        app.wait_for_models()
        names = list(app.models)
        t = time.perf_counter()
        work = app.tables.scoring(names, ALL)
        while not work.finished:
            work.step(60.0)
        return app, names[0], time.perf_counter() - t

    _clear_metrics_cache(root)
    app, name, computed = scored_app()
    _, _, cached = scored_app()   # a new App on a new Dataset: only what is on disk carries over
    ds = app.dataset
    pairs = [(t.sample_id, t.affordance) for t in ds.tasks()]
    options = app.tables.sort_options()   # the dataset order only, when the model scored no task
    option = next((o for o in options if o.startswith(f"{name} · ") and "AUC" in o), options[0])
    scores = np.array([app.tables.pair_scores(name, "auc").get(p, np.nan) for p in pairs])
    split, cls = ds.splits[0], ds.classes[0]
    aff = ds.affordances[0] if ds.affordances else None
    sort = _times(lambda: app.tables.sorted_pairs(pairs, option), repeat)
    argsort = _times(lambda: np.argsort(-np.nan_to_num(scores, nan=-np.inf), kind="stable"), repeat)
    filt = _times(lambda: app.filter_ids(split=split, cls=cls, affordance=aff), repeat)
    ids = np.array(ds.ids, dtype=object)
    splits = np.array([ds.split_of(i) for i in ds.ids], dtype=object)
    classes = np.array([ds.class_of(i) for i in ds.ids], dtype=object)
    mask = _times(lambda: ids[(splits == split) & (classes == cls)], repeat)
    return {"metrics": [computed], "metrics-cached": [cached], "sort": sort, "argsort": argsort, "filter": filt,
            "mask": mask, "tasks": [float(len(pairs))]}


def _clear_metrics_cache(root: Path) -> None:
    """The metrics cache starts empty, so that ``metrics`` is a computation."""
    try:
        from affviz.metrics_cache import default_path
    except ImportError:   # no on-disk cache in this checkout
        return
    from affviz.formats import open_dataset

    ds = open_dataset(root)
    db = default_path(Path(ds.root))
    ds.close()
    for p in (db, db.with_name(db.name + "-wal"), db.with_name(db.name + "-shm")):
        p.unlink(missing_ok=True)


def _times(fn: Callable[[], object], repeat: int) -> list[float]:
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1e3)
    return out


def _info(root: Path) -> None:
    from affviz.formats import open_dataset
    from affviz.formats.summary import describe

    ds = open_dataset(root)
    describe(ds)
    ds.close()


def _open(root: Path) -> None:
    from affviz.formats import open_dataset

    open_dataset(root).close()


def _read_samples(root: Path, count: int) -> list[float]:
    from affviz.formats import open_dataset

    ds = open_dataset(root)
    ids = ds.ids[:count]
    it = iter(ids)
    out = _times(lambda: ds.sample(next(it)), len(ids))
    ds.close()
    return out


TARGETS = {("piad", "info"): "<= 3x", ("piadv2", "info"): "<= 1.5x", ("laso", "open"): "<= 2x",
           ("laso", "serve-rss-peak"): "<= 1024 MB"}


def measure(layout: str, built: Built, *, quick: bool, model: str) -> list[Result]:
    root = built.path
    files = data_files(root)
    heavy = layout in ("piad", "piadv2")
    repeat = 2 if (quick or not heavy) else 1
    name = lambda what: f"scale/{layout}/{what}"  # noqa: E731
    target = lambda what: TARGETS.get((layout, what))  # noqa: E731
    out: list[Result] = []
    bare, info, opened = [], [], []
    print(f"scale: {layout}: info / open ({len(files)} data files)", file=sys.stderr, flush=True)
    for _ in range(repeat):   # interleaved, so that each sees the same machine load (and page cache)
        t = time.perf_counter()
        bare_read(files)
        bare.append(time.perf_counter() - t)
        t = time.perf_counter()
        _info(root)
        info.append(time.perf_counter() - t)
        t = time.perf_counter()
        _open(root)
        opened.append(time.perf_counter() - t)
    extra = {"samples": built.samples, "tasks": built.tasks, "files": len(files)}
    out += [Result(name("bare-read"), "s", bare, extra=extra),
            Result(name("info"), "s", info, baseline=name("bare-read"), target=target("info")),
            Result(name("open"), "s", opened, baseline=name("bare-read"), target=target("open"))]
    browse = BROWSE if not layout.startswith("native") else (5 if quick else 20)
    print(f"scale: {layout}: serve, browse {browse} samples", file=sys.stderr, flush=True)
    floor = python_rss_mb()
    try:
        served = serve_and_browse(root, browse=browse, model=model)
    except RuntimeError as exc:   # reported, and the other measurements still run
        print(f"scale: {layout}: serving failed: {exc}", file=sys.stderr, flush=True)
        served = None
    if served is not None:
        out += [Result(name("serve-url"), "s", [served.url_s], baseline=name("open")),
                Result(name("serve-port"), "s", [served.port_s], baseline=name("open")),
                Result(name("python-rss"), "MB", [floor]),
                Result(name("serve-rss-first"), "MB", [served.rss_first_mb], baseline=name("python-rss")),
                Result(name("serve-rss-after"), "MB", [served.rss_after_mb], baseline=name("python-rss"),
                       extra={"browsed": browse, "model": model}),
                Result(name("serve-rss-peak"), "MB", [served.peak_mb], baseline=name("python-rss"),
                       target=target("serve-rss-peak")),
                Result(name("read-sample"), "ms", _read_samples(root, min(browse, 50))),
                Result(name("switch"), "ms", served.switch_ms, baseline=name("read-sample"),
                       extra={"measured": "Next click sent -> the new sample's points received (raw websocket tab)"})]
    print(f"scale: {layout}: metrics, sort, filter over every task", file=sys.stderr, flush=True)
    work = tables_work(root, model, repeat=5)
    has_cache = _metrics_cache_module()
    out += [Result(name("metrics"), "s", work["metrics"], extra={"tasks": int(work["tasks"][0])}),
            Result(name("metrics-cached"), "s", work["metrics-cached"], baseline=name("metrics"),
                   extra={"cache": "affviz.metrics_cache" if has_cache else "none (recomputed: no on-disk cache)"}),
            Result(name("argsort"), "ms", work["argsort"]),
            Result(name("sort"), "ms", work["sort"], baseline=name("argsort"), target="<= 200 ms"),
            Result(name("mask"), "ms", work["mask"]),
            Result(name("filter"), "ms", work["filter"], baseline=name("mask"), target="<= 200 ms")]
    return out


def _metrics_cache_module() -> bool:
    try:
        import affviz.metrics_cache  # noqa: F401
    except ImportError:
        return False
    return True


@benchmark("scale")
def scale(*, quick: bool = False) -> list[Result]:
    """Every layout at full size (``--quick``: 1/10), built into the cache once, then measured."""
    fraction = 0.1 if quick else 1.0
    model = os.environ.get(MODEL_ENV, INSTANT_MODEL)
    only = [s for s in os.environ.get("AFFVIZ_BENCH_SCALE_ONLY", "").split(",") if s] or list(LAYOUTS)
    out: list[Result] = []
    for layout in only:
        built = build(layout, fraction=fraction)
        print(f"scale: {layout}: {built.samples} samples / {built.tasks} tasks at {built.path}"
              f"{' (built now)' if built.built else ' (cached)'}", file=sys.stderr, flush=True)
        out += measure(layout, built, quick=quick, model=model)
    return out
