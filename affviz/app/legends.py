"""The small pictures drawn in the canvas under each pane: the colour bar with its ends, the difference scale, the
argmax colours. They are scene images, so they are in the view and in its PNG export."""
from __future__ import annotations

import functools

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from affviz.core import colormaps as cm

HEIGHT = 40          # pixels of a legend picture (about a third of this on screen at zoom 1: crisp when zoomed)
BAR = 360            # width of the colour bar itself
INK = (40, 40, 40)


@functools.lru_cache(maxsize=4)
def _font(size: int):
    try:  # DejaVu (Debian's default) has the minus sign; Pillow's own font does not
        return ImageFont.truetype("DejaVuSans.ttf", size)
    except OSError:
        return ImageFont.load_default(size=size)


def _with_ends(bar: np.ndarray, left: str, right: str, middle: str | None = None) -> np.ndarray:
    font = _font(HEIGHT - 16)
    lw = int(font.getlength(left)) + 10
    rw = int(font.getlength(right)) + 10
    im = Image.new("RGBA", (lw + bar.shape[1] + rw, HEIGHT), (255, 255, 255, 0))
    im.paste(Image.fromarray(bar), (lw, 8))
    d = ImageDraw.Draw(im)
    d.rectangle([lw, 8, lw + bar.shape[1] - 1, 8 + bar.shape[0] - 1], outline=INK, width=1)
    d.text((lw - 6, HEIGHT / 2), left, fill=INK, font=font, anchor="rm")
    d.text((lw + bar.shape[1] + 6, HEIGHT / 2), right, fill=INK, font=font, anchor="lm")
    if middle is not None:
        d.line([lw + bar.shape[1] // 2, 4, lw + bar.shape[1] // 2, HEIGHT - 4], fill=INK, width=2)
    return np.asarray(im)


@functools.lru_cache(maxsize=32)
def legend_image(kind: str, colormap: str = "grey-red", binarize: bool = False, threshold: float = 0.5,
                 names: tuple = ()) -> np.ndarray:
    """(H, W, 4) uint8: the scale of a pane of this ``kind`` ("scores", "diff" or "colors")."""
    h = HEIGHT - 16
    if kind == "diff":
        return _with_ends(cm.colorbar("", width=BAR, height=h, diverging_map=True), "−1", "+1", middle="0")
    if kind == "colors":
        return _swatches(names)
    if binarize:
        t = np.linspace(0, 1, BAR)
        row = cm.binarized(t, threshold, colormap)
        return _with_ends(np.repeat(row[None], h, axis=0), "0", "1", middle=None)
    return _with_ends(cm.colorbar(colormap, width=BAR, height=h), "0", "1")


def _swatches(names: tuple) -> np.ndarray:
    """One coloured square and name per affordance of an argmax pane, on one line."""
    font = _font(HEIGHT - 14)
    items = [(str(n), tuple(int(c) for c in rgb)) for n, rgb in names] or [("(no labels)", (190, 190, 190))]
    widths = [HEIGHT - 14 + 6 + int(font.getlength(n)) + 14 for n, _ in items]
    im = Image.new("RGBA", (max(sum(widths), 1), HEIGHT), (255, 255, 255, 0))
    d = ImageDraw.Draw(im)
    x = 0
    for (name, rgb), w in zip(items, widths):
        s = HEIGHT - 14
        d.rectangle([x, 7, x + s, 7 + s], fill=rgb)
        d.text((x + s + 6, HEIGHT / 2), name, fill=INK, font=font, anchor="lm")
        x += w
    return np.asarray(im)


def thumbnail(image: np.ndarray, max_side: int = 160) -> np.ndarray:
    """The interaction image, small, for a pane's corner."""
    im = Image.fromarray(np.asarray(image)[..., :3])
    scale = max_side / max(im.size)
    if scale < 1:
        im = im.resize((max(1, int(im.width * scale)), max(1, int(im.height * scale))))
    return np.asarray(im)
