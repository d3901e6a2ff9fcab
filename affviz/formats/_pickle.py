"""Reading and rewriting the pickles of the LASO and 3D AffordanceNet releases.

Both releases are plain pickles of lists/dicts of numpy arrays. Loading goes through an unpickler that only builds
numpy arrays, numpy scalars and builtin containers, so opening a downloaded dataset cannot run code hidden in it
(``trusted=True`` lifts that for pickles that need other classes).
"""
from __future__ import annotations

import contextlib
import pickle
import threading
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from affviz.core.errors import FormatError
from affviz.formats.base import narrowing

# What numpy (1.x and 2.x) and CPython emit for arrays, scalars, dtypes and bytes in protocols 0..5.
_SAFE_GLOBALS = {
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
    ("_codecs", "encode"), ("copyreg", "_reconstructor"),
    ("collections", "OrderedDict"), ("collections", "defaultdict"),
    ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "bytearray"), ("builtins", "complex"),
    ("builtins", "object"), ("builtins", "list"), ("builtins", "dict"), ("builtins", "tuple"),
}


class _SafeUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _SAFE_GLOBALS:
            with warnings.catch_warnings():   # numpy 2 warns on numpy.core.numeric, which numpy 1.x pickles name
                warnings.simplefilter("ignore", DeprecationWarning)
                return super().find_class(module, name)
        if module in ("numpy", "numpy.dtypes"):  # scalar and dtype classes (numpy.float32, numpy.dtypes.Float32DType)
            obj = super().find_class(module, name)
            if isinstance(obj, type) and issubclass(obj, (np.generic, np.dtype)):
                return obj
        raise pickle.UnpicklingError(f"it refers to {module}.{name}, which is not a numpy array or builtin type")


@dataclass(frozen=True)
class PickleStyle:
    """How a pickle file was written, so that a rewrite reads the same everywhere the original did.

    ``protocol``: protocols 2+ start with b"\\x80" and the protocol byte; protocol 1 output starts with a binary
    opcode (EMPTY_LIST/EMPTY_DICT), protocol 0 with a text one. ``numpy_core``: the file was written by numpy 1.x
    (arrays refer to ``numpy.core.multiarray._reconstruct``). numpy < 1.26.1 cannot load the ``numpy._core`` names
    numpy 2 writes, and the reference code pins older numpy (3D AffordanceNet: 1.19.4; LASO: a 2021 build), so a
    rewrite keeps the old names.
    """

    protocol: int
    numpy_core: bool = False


def pickle_style(path: Path) -> PickleStyle:
    with open(path, "rb") as f:
        head = f.read(1 << 20)   # the first array is in the first entry
    if len(head) >= 2 and head[0] == 0x80:
        protocol = head[1]
    else:
        protocol = 1 if head[:1] in (b"]", b"}") else 0
    return PickleStyle(protocol, b"numpy.core." in head and b"numpy._core." not in head)


_NUMPY_2 = int(np.__version__.split(".")[0]) >= 2
_NUMPY_CORE_LOCK = threading.Lock()


@contextlib.contextmanager
def _numpy_1_names() -> Iterator[None]:
    """Make numpy 2 pickle arrays under their numpy 1.x names (``numpy.core.*``, which numpy 2 still loads).

    The pickler names a function by its ``__module__``; numpy itself sets that attribute to the location it wants
    pickles to use, so this sets it back for the duration of one dump. Another thread pickling meanwhile would
    write the numpy 1.x names too, which every numpy loads.
    """
    from numpy._core import multiarray, numeric  # numpy 2 only: the caller checks

    funcs = [(multiarray._reconstruct, "numpy.core.multiarray"), (multiarray.scalar, "numpy.core.multiarray"),
             (numeric._frombuffer, "numpy.core.numeric")]  # type: ignore[attr-defined]  # private: not in the stubs
    with _NUMPY_CORE_LOCK, warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)   # the pickler looks the names up in numpy.core
        old = [fn.__module__ for fn, _ in funcs]
        try:
            for fn, module in funcs:
                fn.__module__ = module
            yield
        finally:
            for (fn, _), module in zip(funcs, old):
                fn.__module__ = module


def load_pickle(path: Path, expected: type, what: str, *, trusted: bool = False) -> Any:
    """Unpickle ``path`` and check its top-level type; anything unreadable raises FormatError naming the file."""
    fix = "the file is corrupt or truncated: download it again (or restore it from .affviz/originals/)"
    try:
        with open(path, "rb") as f:
            obj = pickle.load(f) if trusted else _SafeUnpickler(f).load()
    except UnicodeDecodeError:
        # Python 2 pickles of numpy arrays hold their bytes as str: latin1 reads them back unchanged.
        try:
            with open(path, "rb") as f:
                obj = pickle.load(f, encoding="latin1") if trusted else _SafeUnpickler(f, encoding="latin1").load()
        except Exception as exc:  # noqa: BLE001 - any failure of a foreign file is reported as its problem
            raise FormatError(f"cannot unpickle it ({type(exc).__name__}: {exc})", file=path, fix=fix) from None
    except pickle.UnpicklingError as exc:
        if "not a numpy array or builtin type" in str(exc):
            raise FormatError(f"refusing to unpickle it: {exc}", file=path,
                              fix="if you trust this file, open the dataset with trusted=True") from None
        raise FormatError(f"cannot unpickle it ({exc})", file=path, fix=fix) from None
    except MemoryError:
        raise FormatError("cannot unpickle it: out of memory (corrupt length field?)", file=path, fix=fix) from None
    except Exception as exc:  # noqa: BLE001 - corrupt bytes surface as EOFError, ValueError, KeyError, IndexError...
        raise FormatError(f"cannot unpickle it ({type(exc).__name__}: {exc})", file=path, fix=fix) from None
    if not isinstance(obj, expected):
        raise FormatError(f"holds a {type(obj).__name__}, expected a {expected.__name__} of {what}", file=path,
                          fix="is this the right file? It does not have the layout of the official release")
    return obj


def dump_pickle(obj: Any, f: BinaryIO, style: PickleStyle) -> None:
    """Pickle ``obj`` the way the original file was written (protocol, numpy module names)."""
    if style.numpy_core and _NUMPY_2:
        with _numpy_1_names():
            pickle.Pickler(f, protocol=style.protocol).dump(obj)
    else:
        pickle.Pickler(f, protocol=style.protocol).dump(obj)


def sumsq(a: np.ndarray) -> float:
    """Sum of squares by BLAS: NaN or inf anywhere makes it non-finite (squares cannot cancel). A false alarm
    (float32 overflow, |values| > 1e19) is settled by the exact check the caller then runs."""
    flat = a if a.ndim == 1 else a.reshape(-1)
    return float(flat.dot(flat))


def like_stored(values: np.ndarray, original: Any) -> Any:
    """``values`` in the dtype and shape of the stored array (a list stays a list of floats). Never narrowing: an
    int or bool array that cannot hold them exactly becomes float32 (see ``narrowing``)."""
    if isinstance(original, np.ndarray):
        dtype = np.float32 if narrowing(original, np.asarray(values, np.float32)) else original.dtype
        return np.asarray(values).astype(dtype).reshape(original.shape)
    return [float(v) for v in values]
