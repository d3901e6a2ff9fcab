"""Reading an image safely: the pixel count is checked before anything is decoded, and decodes are few at a time.

One reader for every image affviz decodes — an upload in the browser app, a dataset's interaction image (PIAD,
PIADv2, the native format), an image a model is given — so a "decompression bomb" (a tiny file that declares
12000 x 12000 pixels and decodes to gigabytes) is refused the same way everywhere, with a message naming the file.

PIL is imported when an image is read, not when ``affviz.core`` is (``core`` stays numpy-only to import).
"""
from __future__ import annotations

import io
import os
import struct
import threading
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from affviz.core.errors import FormatError

__all__ = ["MAX_PIXELS", "MAX_BYTES", "MAX_DECODES", "read_image", "image_size", "check_image"]

#: The largest image read, in pixels: 50 Mpixel covers a 48-Mpixel phone photo (8000 x 6000) and every dataset
#: image of the field (PIAD's and PIADv2's are ~1 Mpixel). Decoding it takes ~150 MB as RGB.
MAX_PIXELS = 50_000_000
#: The largest encoded image accepted from memory (an upload), in bytes.
MAX_BYTES = 20 * 1024 * 1024
#: How many images are decoded at once in this process (others wait): bounds the memory a burst of uploads takes.
MAX_DECODES = 2
_DECODES = threading.BoundedSemaphore(MAX_DECODES)


def _mb(n: int) -> str:
    return f"{n / 2**20:.1f} MB"


def _label(source, name) -> str:
    if name is not None:
        return str(name)
    return "image" if isinstance(source, (bytes, bytearray, memoryview)) else str(source)


@contextmanager
def _opened(source: str | os.PathLike | bytes | bytearray | memoryview, label: str, max_pixels: int | None):
    """The PIL image of ``source`` with only its header read and its pixel count checked; every failure of PIL
    (while opening, or decoding inside the ``with``) becomes a FormatError naming ``label``."""
    from PIL import Image, UnidentifiedImageError

    if isinstance(source, (bytes, bytearray, memoryview)):
        stream: io.BytesIO | Path = io.BytesIO(bytes(source))
    else:
        stream = Path(source)
        if not stream.is_file():
            raise FormatError("the image file does not exist" if not stream.exists() else "not a file", file=label)
    fix = "is the file complete? save it again as JPEG or PNG"
    try:
        with warnings.catch_warnings():  # PIL warns of bombs above its own limit: ours is checked just below
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(stream)  # reads the header only
        with im:
            w, h = im.size
            if max_pixels is not None and w * h > max_pixels:
                raise FormatError(f"the image is {w} x {h} pixels ({w * h / 1e6:.1f} Mpixel); affviz reads images "
                                  f"up to {max_pixels / 1e6:g} Mpixel, so it was not decoded", file=label,
                                  fix="scale it down (e.g. to 4000 pixels on the long side) and try again")
            yield im
    except FormatError:
        raise
    except Image.DecompressionBombError as exc:  # PIL's own limit (only when max_pixels is set above it)
        raise FormatError(f"the image is too large to decode ({exc})", file=label,
                          fix="scale it down (e.g. to 4000 pixels on the long side)") from None
    except UnidentifiedImageError:
        raise FormatError("is not an image affviz can read (JPEG, PNG, …)", file=label, fix=fix) from None
    except (OSError, ValueError, SyntaxError, EOFError, struct.error) as exc:
        raise FormatError(f"the image cannot be decoded ({type(exc).__name__}: {exc})", file=label,
                          fix=fix) from None


def read_image(source: str | os.PathLike | bytes | bytearray | memoryview, *, name: str | os.PathLike | None = None,
               max_pixels: int = MAX_PIXELS, max_bytes: int = MAX_BYTES) -> np.ndarray:
    """An image file (a path) or an encoded image (bytes) -> (H, W, 3) uint8 RGB.

    ``name``: how the image is named in errors (default: the path; ``"image"`` for bytes) — e.g. the uploaded
    file's name. ``max_pixels``: width x height above which the image is refused before it is decoded (the header
    is read lazily); ``max_bytes``: the largest encoded size accepted for bytes. At most :data:`MAX_DECODES`
    images decode at the same time.

    Raises :class:`~affviz.core.errors.FormatError` naming the file: too many pixels (with the size and the
    limit), too many bytes, missing, or not an image PIL can read.
    """
    label = _label(source, name)
    if isinstance(source, (bytes, bytearray, memoryview)) and len(source) > max_bytes:
        raise FormatError(f"the image is {_mb(len(source))}; the limit is {_mb(max_bytes)}", file=label,
                          fix="send a smaller image (JPEG, or fewer pixels)")
    with _opened(source, label, max_pixels) as im, _DECODES:
        im.load()
        if im.mode == "RGB":
            out = np.asarray(im)
        else:
            rgb = im.convert("RGB")
            im.close()            # the decoded original goes before the array copy is made
            out = np.asarray(rgb)
            rgb.close()
    if out.ndim != 3 or out.shape[2] != 3:
        raise FormatError(f"the image decoded to shape {out.shape}, expected (H, W, 3)", file=label)
    return out


def image_size(path: str | os.PathLike) -> tuple[int, int] | None:
    """(width, height) from an image file's header, or None if it cannot be read (:func:`check_image` says why)."""
    try:
        with _opened(path, str(path), None) as im:
            return im.size
    except FormatError:
        return None


def check_image(path: str | os.PathLike, *, max_pixels: int = MAX_PIXELS) -> tuple[int, int]:
    """(width, height) of an image file that decodes in full (a JPEG at 1/8 scale: the whole file is still read),
    keeping no pixels: what ``affviz info`` and a dataset's ``verify`` run on every interaction image.

    Raises FormatError naming the file, as :func:`read_image`: missing, not an image, more than ``max_pixels``
    (refused from the header, before decoding), or truncated.
    """
    with _opened(path, str(path), max_pixels) as im, _DECODES:
        w, h = im.size
        if im.format == "JPEG":
            im.draft("RGB", (max(1, w // 8), max(1, h // 8)))
        im.load()
        return w, h
