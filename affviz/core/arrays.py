"""Reading ``.npy`` arrays (files and ``.npz`` members) whose header is checked before any data is read.

A ``.npy`` header states the shape and dtype; ``np.load`` believes it and allocates what it says, so a 100-byte file
claiming ``(10**10, 3)`` raises ``MemoryError`` (or, where memory overcommits, eats it) and a 2 GB file of the wrong
length is read whole before anyone looks at its length. Here the header is read first and checked against the size
of the file (a lie or a truncation), a byte limit and the shape the caller expects; only then is the data read.

Also the cheap "are these soft labels in [0, 1]?" check the readers run on every label array (one reduction).
"""
from __future__ import annotations

import os
import zipfile
from collections.abc import Callable
from typing import BinaryIO

import numpy as np

from affviz.core.errors import FormatError

__all__ = ["MAX_ARRAY_BYTES", "NpyHeader", "read_npy_header", "read_npy", "read_npz_member", "outside_unit",
           "unit_range_problem"]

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


def read_npy_header(f: BinaryIO, *, name: str | os.PathLike) -> NpyHeader:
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
            shape, fortran, dtype = impl._read_array_header(f, version)  # noqa: SLF001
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


def _data(f: BinaryIO, h: NpyHeader, *, name) -> np.ndarray:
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


def read_npz_member(z: "zipfile.ZipFile | np.lib.npyio.NpzFile", key: str, *, name: str | os.PathLike,
                    expect: Expect | None = None, max_bytes: int = MAX_ARRAY_BYTES) -> np.ndarray:
    """Array ``key`` of an ``.npz`` archive (a ``ZipFile``, or the ``NpzFile`` ``np.load`` returns), its header
    checked against the member's stated size before it is decompressed. FormatError naming ``name`` and the key."""
    zf = z.zip if isinstance(z, np.lib.npyio.NpzFile) else z
    label = f"{name}[{key!r}]"
    names = set(zf.namelist())
    member = f"{key}.npy" if f"{key}.npy" in names else key   # np.savez names members "<key>.npy"
    if member not in names:
        raise FormatError(f"has no array {key!r}", file=name)
    info = zf.getinfo(member)
    try:
        with zf.open(info) as f:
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


def unit_range_problem(a: np.ndarray) -> str | None:
    """Why ``a`` is not soft labels (NaN / inf, or values outside [0, 1]), or None. Exact; numbers only."""
    if a.size == 0:
        return None
    v = a.astype(np.float64, copy=False) if a.dtype.kind != "f" else a
    finite = np.isfinite(v)
    if not finite.all():
        bad = ~finite
        return f"{int(bad.sum())} values are NaN or infinite (first at {int(np.argmax(bad.reshape(-1)))})"
    lo, hi = float(v.min()), float(v.max())
    if lo < 0 or hi > 1:
        out = (v < 0) | (v > 1)
        return (f"{int(out.sum())} of {v.size} values lie outside [0, 1] (range [{lo:g}, {hi:g}], first at "
                f"{int(np.argmax(out.reshape(-1)))})")
    return None

