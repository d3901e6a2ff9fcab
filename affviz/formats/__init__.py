"""Dataset formats: one module per on-disk layout, each with ``NAME``, ``detect(root)`` and ``open(root, **options)``.

``open_dataset`` sniffs the layout (like trimesh's forgiving ``load``) or takes ``format=``.
"""
from __future__ import annotations

import importlib
import importlib.util
import os
from pathlib import Path

from affviz.core.errors import UnknownFormatError
from affviz.formats.dataset import Dataset

# Sniffing order: the official layouts first, the native format (which also opens plain folders of meshes) last.
FORMATS: dict[str, str] = {
    "laso": "affviz.formats.laso",
    "affordancenet": "affviz.formats.affordancenet",
    "piad": "affviz.formats.piad",
    "piadv2": "affviz.formats.piadv2",
    "partnet": "affviz.formats.partnet",   # a folder of PartNet-Mobility objects (before affviz: they hold meshes)
    "umd": "affviz.formats.umd",           # 2D: images with per-pixel masks (before affviz: it opens image folders)
    "iitaff": "affviz.formats.iitaff",
    "affviz": "affviz.formats.native",
}


def _installed(name: str) -> bool:
    """Whether the format's module is there (one being written may not be yet: sniffing must not break on it)."""
    return importlib.util.find_spec(FORMATS[name]) is not None


def format_module(name: str):
    if name not in FORMATS:
        raise UnknownFormatError(f"unknown format {name!r}", fix=f"use one of {', '.join(FORMATS)}")
    if not _installed(name):
        raise UnknownFormatError(f"the {name} format is not installed (no module {FORMATS[name]})")
    return importlib.import_module(FORMATS[name])


def detect_format(path: str | Path) -> str:
    """The name of the format whose layout the folder has."""
    root = Path(path)
    if not root.exists():
        raise UnknownFormatError("no such file or folder", file=root)
    if not root.is_dir():
        raise UnknownFormatError("a dataset is a folder, not a file", file=root,
                                 fix=f"open its folder: {root.parent}")
    for name in FORMATS:
        if _installed(name) and format_module(name).detect(root):
            return name
    raise UnknownFormatError(
        "not a dataset folder of any known format (LASO, PIAD, PIADv2, 3D AffordanceNet, PartNet-Mobility, UMD, "
        "IIT-AFF, affviz)", file=root,
        fix="point at the folder holding anno_*.pkl, Data/ or *_data.pkl, object folders of *_label.mat, rgb/ "
            "with affordances_labels/, or a folder of meshes/point clouds")


def open_dataset(path: str | os.PathLike, *, format: str | None = None, **options) -> Dataset:  # noqa: A002 - API name
    """Open a dataset folder. ``format`` is one of ``FORMATS`` (sniffed when None); ``options`` go to the format
    (e.g. ``setting="unseen"`` for LASO, ``setting="Unseen"`` for PIAD)."""
    root = Path(path)
    module = format_module(format or detect_format(root))
    return Dataset.load(root, lambda: module.open(root, **options))


__all__ = ["open_dataset", "detect_format", "Dataset", "FORMATS"]
