"""The Export folder of one tab: the panes as PLY files, the view as a PNG.

:class:`ExportPanel` owns the folder's widgets; it knows its tab only through :class:`ExportHost` (read-only
properties and callbacks, as :class:`~affviz.app.edit_host.EditHost` is for the edit panel).

Threads: both downloads run on viser's callback threads (their buttons); the PNG waits there for the page's render.
"""
from __future__ import annotations

import io
import zipfile
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

import numpy as np
import viser
from PIL import Image

from affviz.app.panes import pane_key
from affviz.formats.ply import ply_bytes

if TYPE_CHECKING:
    from affviz.app.panes import View
    from affviz.core.sample import Sample

__all__ = ["ExportHost", "ExportPanel"]


class ExportHost(Protocol):
    """What the Export folder may read and call on its tab."""

    @property
    def client(self) -> viser.ClientHandle:
        """The tab's browser: the folder's widgets, its camera and render, the downloads."""

    @property
    def sample(self) -> Sample | None:
        """The sample the panes show."""

    @property
    def affordance(self) -> str:
        """The affordance the panes show (in the files' names)."""

    def guarded(self, fn: Callable) -> Callable:
        """``fn`` as a widget callback: only the visitor's events reach it, an error becomes a message."""

    def views(self) -> list[View]:
        """The panes the tab shows now, in order."""

    def colors_of(self, view: View) -> np.ndarray:
        """(N, 3) uint8: the colours the panes draw ``view`` in, in the tab's style."""

    def pane_boxes(self) -> dict[str, tuple[float, float, float, float]]:
        """Each pane's cell on the canvas now, in pixels (x0, y0, x1, y1)."""


class ExportPanel:
    """The Export folder of one tab. Created by the tab (its host) where the folder goes in the page."""

    def __init__(self, host: ExportHost):
        self.host = host
        gui, g = host.client.gui, host.guarded
        with gui.add_folder("Export", expand_by_default=False):
            self.ply_btn = gui.add_button("Download panes (PLY)", icon=viser.Icon.DOWNLOAD)
            self.png_width = gui.add_dropdown("PNG width (px)", ("1280", "1920", "2560", "3840"), initial_value="1920")
            self.png_btn = gui.add_button("Download view (PNG)", icon=viser.Icon.PHOTO)
        self.ply_btn.on_click(g(lambda _: self.export_ply()))
        self.png_btn.on_click(g(lambda _: self.export_png()))

    def export_ply(self) -> None:
        """Runs on viser's callback threads (Download panes)."""
        sample = self.host.sample
        if sample is None:
            return
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
            for view in self.host.views():
                colors = self.host.colors_of(view)
                z.writestr(f"{view.key}.ply", ply_bytes(sample.points, colors=colors, quality=view.values))
        safe = pane_key(sample.id)
        self.host.client.send_file_download(f"{safe}_{self.host.affordance}_panes.zip", buf.getvalue())

    def export_png(self) -> None:
        """The view as shown, cropped to the panes, at the chosen width, on white; the affordance in the name.
        Runs on viser's callback threads (Download view): it waits for the page's render there."""
        client = self.host.client
        boxes = self.host.pane_boxes()
        cam = client.camera
        w, h = int(cam.image_width), int(cam.image_height)
        x0, y0, x1, y1 = ((min(b[0] for b in boxes.values()), min(b[1] for b in boxes.values()),
                           max(b[2] for b in boxes.values()), max(b[3] for b in boxes.values()))
                          if boxes else (0, 0, w, h))
        x0, y0, x1, y1 = max(0.0, x0), max(0.0, y0), min(float(w), x1), min(float(h), y1)
        want = int(self.png_width.value)
        scale = min(want / max(x1 - x0, 1.0), 8192 / max(w, h))   # the whole canvas is rendered, then cropped
        rw, rh = max(1, round(w * scale)), max(1, round(h * scale))
        img = client.get_render(height=rh, width=rw, transport_format="png", timeout=120)
        crop = img[round(y0 * scale):round(y1 * scale), round(x0 * scale):round(x1 * scale)]
        if crop.shape[-1] == 4 and crop[..., 3].any():   # tighter: to what is drawn (the background is transparent)
            ys, xs = np.nonzero(crop[..., 3])
            m = max(4, round(12 * scale))
            crop = crop[max(0, ys.min() - m):ys.max() + 1 + m, max(0, xs.min() - m):xs.max() + 1 + m]
        rgba = Image.fromarray(crop)
        out = Image.new("RGB", rgba.size, (255, 255, 255))
        out.paste(rgba, mask=rgba.getchannel("A") if rgba.mode == "RGBA" else None)
        if out.width != want:
            out = out.resize((want, max(1, round(out.height * want / out.width))), Image.Resampling.LANCZOS)
        buf = io.BytesIO()
        out.save(buf, format="PNG")
        sample = self.host.sample
        name = pane_key(sample.id if sample else "view")
        client.send_file_download(f"{name}_{pane_key(self.host.affordance)}_view.png", buf.getvalue(),
                                  save_immediately=True)   # asked for by a click: no second click to save
