"""Writing PLY files: the one writer behind the viewer's "Download panes (PLY)" and the demo builder's meshes.

Binary little-endian, as every PLY reader takes (trimesh, Open3D, MeshLab, CloudCompare): float32 ``x y z`` per
vertex, optionally ``red green blue`` (uchar) and a per-vertex ``quality`` (float: a score), and optionally triangle
faces as ``list uchar int vertex_indices``. Reading PLY is the native format's job (``formats/native.py``).
"""
from __future__ import annotations

import numpy as np

__all__ = ["ply_bytes"]

_KIND = {"<f4": "float", "u1": "uchar"}


def ply_bytes(vertices: np.ndarray, *, colors: np.ndarray | None = None, quality: np.ndarray | None = None,
              faces: np.ndarray | None = None, comment: str | None = None) -> bytes:
    """A binary little-endian PLY of ``vertices`` (N, 3), with optional ``colors`` (N, 3) uint8, ``quality`` (N,)
    (stored as float32: the viewer writes each point's score there) and triangle ``faces`` (M, 3) indices.
    ``comment``: one header comment line (ASCII, no newline)."""
    v = np.asarray(vertices)
    if v.ndim != 2 or v.shape[1] < 3:
        raise ValueError(f"vertices must be (N, 3), got shape {v.shape}")
    if comment is not None and ("\n" in comment or not comment.isascii()):
        raise ValueError("a PLY comment is one line of ASCII")
    props = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        props += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if quality is not None:
        props.append(("quality", "<f4"))
    rec = np.zeros(len(v), dtype=props)
    for i, name in enumerate("xyz"):
        rec[name] = v[:, i]
    if colors is not None:
        c = np.asarray(colors)
        for i, name in enumerate(("red", "green", "blue")):
            rec[name] = c[:, i]
    if quality is not None:
        rec["quality"] = np.asarray(quality).reshape(-1)
    header = ["ply", "format binary_little_endian 1.0", *([f"comment {comment}"] if comment is not None else []),
              f"element vertex {len(v)}", *(f"property {_KIND[t]} {name}" for name, t in props)]
    body = [rec.tobytes()]
    if faces is not None:
        f = np.asarray(faces).reshape(-1, 3)
        tri = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        tri["n"], tri["i"] = 3, f
        header += [f"element face {len(tri)}", "property list uchar int vertex_indices"]
        body.append(tri.tobytes())
    return ("\n".join([*header, "end_header"]) + "\n").encode("ascii") + b"".join(body)
