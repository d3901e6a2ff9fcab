"""Reading ``.npy`` arrays (files and ``.npz`` members) whose header is checked before any data is read.

A ``.npy`` header states the shape and dtype; ``np.load`` believes it and allocates what it says, so a 100-byte file
claiming ``(10**10, 3)`` raises ``MemoryError`` (or, where memory overcommits, eats it) and a 2 GB file of the wrong
length is read whole before anyone looks at its length. Here the header is read first and checked against the size
of the file (a lie or a truncation), a byte limit and the shape the caller expects; only then is the data read.

Also the cheap "are these soft labels in [0, 1]?" check the readers run on every label array (one reduction).
"""
from __future__ import annotations

import io
import os
import zipfile
from collections.abc import Callable
from typing import IO, cast

import numpy as np

from affviz.core.errors import FormatError

__all__ = ["MAX_ARRAY_BYTES", "NpyHeader", "read_npy_header", "read_npy", "read_npz_member", "outside_unit",
           "unit_range_problem", "label_problem", "label_fault"]

#: The largest array read from one ``.npy`` file or ``.npz`` member: 1 GiB is ~45 million xyz points in float64.
MAX_ARRAY_BYTES = 1 << 30

# The header check: (shape, dtype) -> why the array is refused before its data is read, or None.
Expect = Callable[[tuple[int, ...], np.dtype], "str | None"]


class NpyHeader:
    """What a ``.npy`` header says: ``shape``, ``dtype``, ``fortran`` order, and where the data starts."""

    __slots__ = ("shape", "dtype", "fortran", "offset")

    def __init__(self, shape: tuple[int, ...], dtype: np.dtype, fortran: bool, offset: int):
        self.shape, self.dtype, self.fortran, self.offset = shape, dtype, fortran, offset

    @property
    def count(self) -> int:
        n = 1
        for d in self.shape:
            n *= int(d)
        return n

    @property
    def nbytes(self) -> int:
        return self.count * self.dtype.itemsize

    def describe(self) -> str:
        return f"shape {self.shape} of {self.dtype}"


def _gb(n: int) -> str:
    return f"{n / 1e9:.2f} GB" if n >= 1e8 else f"{n / 1e6:.1f} MB"


def read_npy_header(f: IO[bytes] | io.BufferedIOBase, *, name: str | os.PathLike) -> NpyHeader:
    """The header of the ``.npy`` stream ``f`` (positioned at its start); FormatError naming ``name`` if it is not
    a ``.npy`` header. Leaves ``f`` at the first data byte."""
    fmt = np.lib.format
    try:
        version = fmt.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, fortran, dtype = fmt.read_array_header_2_0(f)
        else:  # (3, 0): a utf-8 header; only numpy's private reader takes it
            impl = getattr(np.lib, "_format_impl", fmt)   # numpy 2 keeps it there, numpy 1 in np.lib.format
            shape, fortran, dtype = impl._read_array_header(f, version)
    except (ValueError, EOFError, OSError, SyntaxError, TypeError, AttributeError) as exc:
        raise FormatError(f"not a readable .npy array ({exc})", file=name,
                          fix="restore the file (it is truncated, or not written by numpy.save)") from None
    shape = tuple(int(d) for d in shape)
    if any(d < 0 for d in shape):
        raise FormatError(f"its .npy header states an impossible shape {shape}", file=name, fix="restore the file")
    return NpyHeader(shape, np.dtype(dtype), bool(fortran), f.tell())


def _check(h: NpyHeader, *, name, available: int | None, expect: Expect | None, max_bytes: int) -> None:
    if h.dtype.hasobject:
        raise FormatError(f"holds Python objects ({h.describe()}): affviz reads plain number arrays only, never "
                          "pickles", file=name, fix="save it with numpy.save of a float array")
    if expect is not None:
        why = expect(h.shape, h.dtype)
        if why:
            raise FormatError(f"its header says {h.describe()}: {why}", file=name)
    if h.nbytes > max_bytes:
        raise FormatError(f"its header says {h.describe()} ({_gb(h.nbytes)}); affviz reads arrays up to "
                          f"{_gb(max_bytes)}, so it was not read", file=name,
                          fix="is the header corrupt? Otherwise split the array or store fewer points")
    if available is not None and available < h.nbytes:
        raise FormatError(f"is truncated: its header says {h.describe()} ({h.nbytes} bytes of data), the file holds "
                          f"{max(available, 0)}", file=name, fix="restore the file")


def _data(f: io.BufferedIOBase, h: NpyHeader, *, name) -> np.ndarray:
    buf = bytearray(h.nbytes)
    view, got = memoryview(buf), 0
    while got < h.nbytes:
        n = f.readinto(view[got:])
        if not n:
            raise FormatError(f"is truncated: {got} of the {h.nbytes} data bytes its header states", file=name,
                              fix="restore the file")
        got += n
    arr = np.frombuffer(buf, dtype=h.dtype, count=h.count)
    return arr.reshape(h.shape[::-1]).transpose() if h.fortran else arr.reshape(h.shape)


def read_npy(path: str | os.PathLike, *, name: str | os.PathLike | None = None, expect: Expect | None = None,
             max_bytes: int = MAX_ARRAY_BYTES) -> np.ndarray:
    """The array of a ``.npy`` file, its header checked first (see the module docstring).

    ``expect(shape, dtype)`` returns why an array of that header is refused (or None); ``max_bytes`` caps the data.
    Raises FormatError naming the file (``name``, default the path): not a .npy, objects, refused by ``expect``,
    larger than ``max_bytes``, or shorter than its header says. Never allocates more than the file holds.
    """
    label = name if name is not None else path
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            h = read_npy_header(f, name=label)
            _check(h, name=label, available=size - h.offset, expect=expect, max_bytes=max_bytes)
            return _data(f, h, name=label)
    except OSError as exc:
        raise FormatError(f"cannot read the file ({exc.strerror or exc})", file=label) from None


def read_npz_member(z: zipfile.ZipFile | np.lib.npyio.NpzFile, key: str, *, name: str | os.PathLike,
                    expect: Expect | None = None, max_bytes: int = MAX_ARRAY_BYTES) -> np.ndarray:
    """Array ``key`` of an ``.npz`` archive (a ``ZipFile``, or the ``NpzFile`` ``np.load`` returns), its header
    checked against the member's stated size before it is decompressed. FormatError naming ``name`` and the key."""
    zf = z.zip if isinstance(z, np.lib.npyio.NpzFile) else z
    label = f"{name}[{key!r}]"
    if zf is None:  # an NpzFile that was closed
        raise FormatError("is closed: its arrays cannot be read", file=name)
    names = set(zf.namelist())
    member = f"{key}.npy" if f"{key}.npy" in names else key   # np.savez names members "<key>.npy"
    if member not in names:
        raise FormatError(f"has no array {key!r}", file=name)
    info = zf.getinfo(member)
    try:
        with zf.open(info) as stream:
            f = cast(io.BufferedIOBase, stream)  # a zipfile.ZipExtFile, which is one (typeshed says IO[bytes])
            h = read_npy_header(f, name=label)
            _check(h, name=label, available=info.file_size - h.offset, expect=expect, max_bytes=max_bytes)
            return _data(f, h, name=label)
    except FormatError:
        raise
    except (OSError, zipfile.BadZipFile, EOFError, ValueError, NotImplementedError, RuntimeError) as exc:
        # a corrupt deflate stream, a bad CRC, an encrypted or unsupported member
        raise FormatError(f"cannot read it ({type(exc).__name__}: {exc})", file=label,
                          fix="restore the file (an .npz written by numpy.savez)") from None


# --- soft labels in [0, 1] ------------------------------------------------------------------------------------------
# As unsigned integers, the IEEE bit patterns of the floats in [+0, 1] are exactly [0, bits(1.0)]: negative numbers
# (sign bit), NaN, inf and everything above 1 lie above. So one max() over the bits finds all of them at once.
_ONE_BITS = {2: (np.uint16, 0x3C00), 4: (np.uint32, 0x3F800000), 8: (np.uint64, 0x3FF0000000000000)}


def outside_unit(a: np.ndarray) -> bool:
    """True if a float array may hold values outside [0, 1] (or NaN / inf): one reduction over its bits. A True is
    settled by :func:`unit_range_problem` (``-0.0`` raises a false alarm). Non-float arrays take the exact check."""
    bits = _ONE_BITS.get(a.dtype.itemsize) if a.dtype.kind == "f" else None
    if bits is None or a.size == 0:
        return a.size > 0
    try:
        view = a.view(bits[0])
    except ValueError:  # a layout view() refuses (not contiguous in its last axis)
        return True
    return int(np.maximum.reduce(view, axis=None)) > bits[1]


def unit_range_problem(a: np.ndarray, *, at: np.ndarray | None = None) -> str | None:
    """Why ``a`` is not soft labels (NaN / inf, or values outside [0, 1]), or None. Exact; numbers only.

    The message names the first bad value's position, or ``at[position]`` when ``at`` maps positions to point
    indices (an edit that changes only some points)."""
    if a.size == 0:
        return None
    v = a.astype(np.float64, copy=False) if a.dtype.kind != "f" else a
    finite = np.isfinite(v)
    if not finite.all():
        bad = ~finite
        return (f"{int(bad.sum())} values are NaN or infinite (first at point "
                f"{_point(int(np.argmax(bad.reshape(-1))), at)}: {float(v.reshape(-1)[np.argmax(bad.reshape(-1))])!r})")
    lo, hi = float(v.min()), float(v.max())
    if lo < 0 or hi > 1:
        out = ((v < 0) | (v > 1)).reshape(-1)
        j = int(np.argmax(out))
        return (f"{int(out.sum())} of {v.size} values lie outside [0, 1]: they span [{lo:g}, {hi:g}], expected "
                f"[0, 1] (first at point {_point(j, at)}: {float(v.reshape(-1)[j])!r})")
    return None


def _point(j: int, at: np.ndarray | None) -> int:
    return int(at[j]) if at is not None else j


def label_fault(values: object, n: int) -> tuple[str, str] | None:
    """The rule behind :func:`label_problem`, as ``(kind, detail)``: kind "type", "shape", "length" or "range" —
    for callers whose message leads with the kind (a model's scores, ``affviz.models.base.check_scores``)."""
    if isinstance(values, np.ndarray):
        a = values
    else:
        try:
            a = np.asarray(values)
        except (TypeError, ValueError) as exc:   # ragged lists, objects numpy cannot hold
            return "type", str(exc)
    if a.dtype.kind not in "fiub":
        return "type", f"dtype {a.dtype}"
    if a.ndim not in (1, 2) or (a.ndim == 2 and 1 not in a.shape):
        return "shape", f"shape {a.shape}, expected ({n},)"
    if a.size != n:
        return "length", f"{a.size} values, expected {n}"
    if outside_unit(a) and (why := unit_range_problem(a)):
        return "range", why
    return None


_LABEL_PHRASE = {"type": "is not numbers ({})", "shape": "has {}: one value per point",
                 "length": "has {} (one per point)", "range": "is not soft labels: {}"}


def label_problem(values: object, n: int) -> str | None:
    """Why ``values`` cannot be one label channel of an object of ``n`` points, or None: the one rule every reader
    (native, LASO, 3D AffordanceNet), every writer (``Dataset.save_labels``) and the check of a model's scores
    apply.

    A channel is ``n`` real numbers (bool and integers count) of shape (n,), (n, 1) or (1, n), all finite and in
    [0, 1]. The answer completes a sentence about the channel: ``f"label 'grasp' {why}"``. A float array in range
    costs one reduction (:func:`outside_unit`).
    """
    fault = label_fault(values, n)
    return None if fault is None else _LABEL_PHRASE[fault[0]].format(fault[1])
