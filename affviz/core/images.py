"""Reading an image safely: the pixel count is checked before anything is decoded, and decodes are few at a time.

One reader for every image affviz decodes — an upload in the browser app, a dataset's interaction image (PIAD,
PIADv2, the native format), an image a model is given — so a "decompression bomb" (a tiny file that declares
12000 x 12000 pixels and decodes to gigabytes) is refused the same way everywhere, with a message naming the file.

PIL is imported when an image is read, not when ``affviz.core`` is (``core`` stays numpy-only to import).
"""
from __future__ import annotations

import io
import os
import threading
import warnings
from pathlib import Path

import numpy as np

from affviz.core.errors import FormatError

__all__ = ["MAX_PIXELS", "MAX_BYTES", "MAX_DECODES", "read_image"]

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
    from PIL import Image, UnidentifiedImageError

    from_bytes = isinstance(source, (bytes, bytearray, memoryview))
    label = str(name) if name is not None else ("image" if from_bytes else str(source))
    if from_bytes:
        if len(source) > max_bytes:
            raise FormatError(f"the image is {_mb(len(source))}; the limit is {_mb(max_bytes)}", file=label,
                              fix="send a smaller image (JPEG, or fewer pixels)")
        stream = io.BytesIO(bytes(source))
    else:
        path = Path(source)
        if not path.is_file():
            raise FormatError("the image file does not exist" if not path.exists() else "not a file", file=label)
        stream = path
    try:
        with warnings.catch_warnings():  # PIL warns of bombs above its own limit: ours is checked just below
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(stream)  # reads the header only
        with im:
            w, h = im.size
            if w * h > max_pixels:
                raise FormatError(f"the image is {w} x {h} pixels ({w * h / 1e6:.1f} Mpixel); affviz reads images "
                                  f"up to {max_pixels / 1e6:g} Mpixel, so it was not decoded", file=label,
                                  fix="scale it down (e.g. to 4000 pixels on the long side) and try again")
            with _DECODES:
                im.load()
                if im.mode == "RGB":
                    out = np.asarray(im)
                else:
                    rgb = im.convert("RGB")
                    im.close()            # the decoded original goes before the array copy is made
                    out = np.asarray(rgb)
                    rgb.close()
    except FormatError:
        raise
    except Image.DecompressionBombError as exc:  # PIL's own limit (only when max_pixels is set above it)
        raise FormatError(f"the image is too large to decode ({exc})", file=label) from None
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError) as exc:
        kind = "is not an image affviz can read (JPEG, PNG, …)" if isinstance(exc, UnidentifiedImageError) else \
            f"the image cannot be decoded ({type(exc).__name__}: {exc})"
        raise FormatError(kind, file=label, fix="is the file complete? save it again as JPEG or PNG") from None
    if out.ndim != 3 or out.shape[2] != 3:
        raise FormatError(f"the image decoded to shape {out.shape}, expected (H, W, 3)", file=label)
    return out
