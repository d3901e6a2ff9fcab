"""Write ``affviz/core/_colormap_tables.py``: matplotlib's 256-entry colour maps as uint8 RGB tables.

Run once by hand when a map is added (``python scripts/make_colormap_tables.py``); affviz reads the written tables
and never imports matplotlib to colour points. ``tests/test_colormaps.py`` checks every entry against matplotlib.
"""
from __future__ import annotations

import pathlib

import matplotlib
import numpy as np
from matplotlib import colormaps

# The perceptually ordered maps the viewer offers (names as in matplotlib).
MAPS = ("viridis", "inferno")
# The difference map (prediction − GT): blue-white-red, white at 0. Not RdBu_r: its ends are dark enough to read as
# text in a pane (max channel < 110) and they hide the points' shading.
DIVERGING = "bwr"
TABLED = (*MAPS, DIVERGING)
N = 256
PER_LINE = 12  # hex entries per source line
OUT = pathlib.Path(__file__).resolve().parent.parent / "affviz" / "core" / "_colormap_tables.py"


def table(name: str) -> np.ndarray:
    """(256, 3) uint8: matplotlib's float table x 255, rounded (its own ``bytes=True`` truncates instead)."""
    lut = colormaps[name].resampled(N)(np.arange(N))[:, :3]
    return np.rint(lut * 255).astype(np.uint8)


def source() -> str:
    lines = [
        f'"""matplotlib {matplotlib.__version__}\'s {", ".join(TABLED)} as {N}-entry RGB tables, 0..255 (6-digit hex).',
        "",
        "Written by scripts/make_colormap_tables.py: do not edit by hand.",
        '"""',
        "",
        "TABLES: dict[str, str] = {",
    ]
    for name in TABLED:
        entries = [bytes(rgb).hex() for rgb in table(name)]
        lines.append(f'    "{name}": (')
        for i in range(0, N, PER_LINE):
            lines.append(f'        "{" ".join(entries[i:i + PER_LINE])} "')
        lines.append("    ),")
    lines.append("}")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    OUT.write_text(source())
    print(f"wrote {OUT}")
