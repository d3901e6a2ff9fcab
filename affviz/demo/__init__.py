"""The demo dataset: real furniture meshes from Debian's ``sweethome3d-furniture``, labelled from their part names.

``affviz build-demo --source SRC --out static/demo`` (:func:`build_demo`) rebuilds it; see docs/demo.md.
Modules: ``sh3d`` (catalogues and OBJ reading), ``labels`` (part rules to soft labels), ``specs`` (the
selection), ``questions`` (LASO-style questions), ``build`` (the builder) and, optional, ``render`` (a package:
interaction images, one planner per kind of action). Nothing here imports torch or viser.
"""
from __future__ import annotations

__all__ = ["build_demo"]


def __getattr__(name: str):
    # Lazily, so that ``python -m affviz.demo.build`` and ``import affviz.demo.render`` do not load the builder.
    if name == "build_demo":
        from affviz.demo.build import build_demo

        return build_demo
    raise AttributeError(f"module 'affviz.demo' has no attribute {name!r}")
