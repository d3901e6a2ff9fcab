"""Drive the real ``affviz serve`` process from Debian Chromium and look at the pixels it draws.

``AffvizServer`` starts ``python -m affviz serve`` and reads its URL; ``AffvizPage`` opens a tab, closes the software
WebGL toast, waits for the first sample, and gives screenshots of the 3D canvas as arrays. Panes are found in the
pixels: each object is a connected group of drawn pixels (not text, not a colour bar, not a picture), the panes in
grid order (row by row, left to right).
"""
from __future__ import annotations

import io
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from tests.hang import BROWSER_HANG_S, HANG_S

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = Path(os.environ.get("AFFVIZ_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
URL_LINE = re.compile(r"affviz: serving .* at (http://localhost:\d+)")
VIEWPORT = {"width": 1280, "height": 640}
FAILURE_PNG = Path(tempfile.gettempdir()) / "affviz-e2e-failure.png"  # the last view a failed wait saw
BG_TOL = 12        # a pixel further than this from the background colour (any channel) is "drawn"
CHANGE_TOL = 24    # a pixel whose colour moved further than this (any channel) has "changed"


# --- the server process ------------------------------------------------------------------------------------
class AffvizServer:
    """``python -m affviz serve PATH --port 0 --model ...`` in a subprocess; its output is kept for messages.
    ``module``: the module run instead of ``affviz`` (one that wraps affviz's command line)."""

    def __init__(self, dataset: Path, models: list[str], *, start_timeout: float = HANG_S,
                 extra_args: tuple[str, ...] = (), module: str = "affviz"):
        cmd = [sys.executable, "-m", module, "serve", str(dataset), "--port", "0", *extra_args]
        for m in models:
            cmd += ["--model", m]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
        self.proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, bufsize=1)
        self.lines: list[str] = []
        found = threading.Event()
        self.url = ""

        def pump() -> None:  # keep reading, so a chatty server never blocks on a full pipe
            for line in self.proc.stdout:
                self.lines.append(line)
                m = URL_LINE.search(line)
                if m and not found.is_set():
                    self.url = m.group(1)
                    found.set()
            found.set()

        self._pump = threading.Thread(target=pump, daemon=True)
        self._pump.start()
        if not found.wait(start_timeout) or not self.url:
            self.stop()
            raise RuntimeError(f"`affviz serve` printed no URL within {start_timeout:.0f} s:\n{self.output}")

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tracebacks(self) -> list[str]:
        return re.findall(r"Traceback \(most recent call last\):\n(?:[ \t].*\n)*.*", self.output)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._pump.join(timeout=5)


# --- pixels ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Box:
    x0: int
    y0: int
    x1: int   # exclusive
    y1: int

    def of(self, img: np.ndarray) -> np.ndarray:
        return img[self.y0:self.y1, self.x0:self.x1]


def _runs(mask: np.ndarray, *, gap: int) -> list[tuple[int, int]]:
    """[start, end) runs of True in a 1-D mask, merging runs separated by fewer than ``gap`` False entries."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return []
    runs, start, prev = [], idx[0], idx[0]
    for i in idx[1:]:
        if i - prev > gap:
            runs.append((int(start), int(prev) + 1))
            start = i
        prev = i
    runs.append((int(start), int(prev) + 1))
    return runs


def drawn(img: np.ndarray) -> np.ndarray:
    """Pixels that differ from the background (the most common colour of the image's border)."""
    border = np.concatenate([img[0], img[-1], img[:, 0], img[:, -1]])
    colours, counts = np.unique(border.reshape(-1, 3), axis=0, return_counts=True)
    bg = colours[np.argmax(counts)].astype(np.int16)
    return (np.abs(img.astype(np.int16) - bg).max(axis=2) > BG_TOL)


def _pane_blobs(img: np.ndarray) -> list[tuple[int, int, int, int, int]]:
    """Connected groups of drawn pixels that are objects: (x0, y0, x1, y1, pixel count), x1 / y1 exclusive.

    Left out: text (titles, captions: mostly near-black pixels), legends (colour bars: wide and short) and pictures
    (an interaction image: a filled rectangle). Sparse points are joined by a small dilation; stray bits beside a
    large object are joined to it."""
    from scipy import ndimage

    mask = drawn(img)
    dark = img.astype(np.int16).max(axis=2) < 110
    lab, _ = ndimage.label(ndimage.binary_dilation(mask, iterations=3))
    found = []
    for i, sl in enumerate(ndimage.find_objects(lab), 1):
        own = (lab[sl] == i) & mask[sl]
        count = int(own.sum())
        ys, xs = np.nonzero(own)
        if count == 0:
            continue
        x0, x1 = sl[1].start + xs.min(), sl[1].start + xs.max() + 1
        y0, y1 = sl[0].start + ys.min(), sl[0].start + ys.max() + 1
        w, h = x1 - x0, y1 - y0
        if dark[sl][own].mean() > 0.25:                      # text
            continue
        if h <= 24 and w >= 4 * h:                            # a colour bar
            continue
        if count >= 0.995 * w * h and w * h >= 100:           # a picture (round points never fill their box)
            continue
        found.append((int(x0), int(y0), int(x1), int(y1), count))
    if not found:
        return []
    biggest = max(f[4] for f in found)
    big = [f for f in found if f[4] >= 0.04 * biggest]
    joined = [list(f) for f in big]
    for f in found:
        if f in big:
            continue
        def gap(b, f=f):
            return max(b[0] - f[2], f[0] - b[2], b[1] - f[3], f[1] - b[3], 0)
        j = min(range(len(joined)), key=lambda k: gap(joined[k]))
        b = joined[j]
        if gap(b) < 0.25 * max(b[2] - b[0], b[3] - b[1]):
            joined[j] = [min(b[0], f[0]), min(b[1], f[1]), max(b[2], f[2]), max(b[3], f[3]), b[4] + f[4]]
    return [tuple(b) for b in joined]


def find_panes(img: np.ndarray, *, pad: int = 4) -> list[Box]:
    """Boxes around each pane's object, in pane order: row by row (top to bottom), left to right in a row — for
    a single row, left to right as before. Titles, legends and pictures are not objects."""
    blobs = _pane_blobs(img)
    if not blobs:
        return []
    # Rows: objects whose vertical extents overlap by more than half the smaller one are in one row.
    blobs.sort(key=lambda b: (b[1] + b[3]) / 2)
    rows: list[list] = []
    for b in blobs:
        for row in rows:
            r0, r1 = min(x[1] for x in row), max(x[3] for x in row)
            if min(r1, b[3]) - max(r0, b[1]) > 0.5 * min(r1 - r0, b[3] - b[1]):
                row.append(b)
                break
        else:
            rows.append([b])
    h, w = img.shape[:2]
    out = []
    for row in rows:
        for x0, y0, x1, y1, _ in sorted(row):
            out.append(Box(max(0, x0 - pad), max(0, y0 - pad), min(w, x1 + pad), min(h, y1 + 2)))
    return out


def changed(a: np.ndarray, b: np.ndarray, box: Box | None = None) -> int:
    """How many pixels changed colour between two screenshots (inside ``box`` when given)."""
    if box is not None:
        a, b = box.of(a), box.of(b)
    return int((np.abs(a.astype(np.int16) - b.astype(np.int16)).max(axis=2) > CHANGE_TOL).sum())


def drawn_count(img: np.ndarray, box: Box) -> int:
    return int(drawn(img)[box.y0:box.y1, box.x0:box.x1].sum())


def reddish(img: np.ndarray, box: Box) -> int:
    """Pixels that are clearly red (the top of the grey-red map), inside ``box``."""
    p = box.of(img).astype(np.int16)
    return int(((p[..., 0] - (p[..., 1] + p[..., 2]) // 2) > 80).sum())


def bluish(img: np.ndarray, box: Box) -> int:
    """Pixels that are clearly blue (the negative end of the difference map), inside ``box``."""
    p = box.of(img).astype(np.int16)
    return int(((p[..., 2] - (p[..., 0] + p[..., 1]) // 2) > 40).sum())


# --- one browser tab ---------------------------------------------------------------------------------------
class AffvizPage:
    """One tab on the app: a separate browser context, so a separate viser client and app session."""

    def __init__(self, browser, server: AffvizServer, *, viewport: dict | None = None, panes: int | None = None,
                 timeout: float = BROWSER_HANG_S):
        self.server = server
        self._files = tempfile.TemporaryDirectory(prefix="affviz-e2e-")
        self.context = browser.new_context(viewport=viewport or VIEWPORT)
        self.page = self.context.new_page()
        self.page.set_default_timeout(timeout * 1000)
        self.page.goto(server.url + "/?fixedDpr=1")
        self.page.wait_for_selector("canvas")
        self.close_toast()
        self.wait_sample_text(r"Sample 1 of \d+")
        self._panel_left: int | None = None
        if panes is not None:
            self.wait_panes(panes)

    def close(self) -> None:
        self.context.close()
        self._files.cleanup()

    # --- page furniture ---
    def close_toast(self) -> None:
        """Close viser's sticky "Software WebGL rendering detected" toast (it swallows clicks at the top left)."""
        toast = self.page.locator("#webgl-software-rendering")
        try:
            toast.wait_for(state="visible", timeout=5000)  # short: a probe, no toast is a pass
        except Exception:  # noqa: BLE001 — hardware GL: no toast
            return
        toast.locator("button").click()
        toast.wait_for(state="detached", timeout=BROWSER_HANG_S * 1000)

    def wait_sample_text(self, pattern: str) -> None:
        self.page.get_by_text(re.compile(pattern)).first.wait_for(state="visible")

    def sample_text(self) -> str:
        """The "Sample k of n / id / class ..." facts shown for the current sample."""
        return self.page.locator("p", has_text=re.compile(r"Sample \d+ of \d+")).first.inner_text()

    def button(self, name: str):
        return self.page.get_by_role("button", name=name, exact=True)

    def click(self, name: str) -> None:
        self.button(name).click()

    def field(self, label: str):
        """The input that belongs to a viser GUI label (text inputs are not reachable with get_by_label)."""
        return self.page.locator(f"xpath=//label[normalize-space()='{label}']/following::input[1]")

    def type_into(self, label: str, text: str) -> None:
        f = self.field(label)
        f.fill(text)
        self.page.wait_for_function("([el, v]) => el.value === v", arg=[f.element_handle(), text])
        self.let_gui_send()

    def let_gui_send(self) -> None:
        """Wait until the page has sent its pending GUI update.

        viser's panel sends every widget's updates through one sender throttled to 50 ms that keeps only the latest
        message: a button pressed within 50 ms of typing replaces the text's last update, and the server never sees
        it. A page timer set now fires after the throttle's, whatever the machine's load."""
        self.page.evaluate("() => new Promise(r => setTimeout(r, 120))")

    def options(self, label: str) -> list[str]:
        """The choices of a viser dropdown (a Mantine Select). Leaves it open: ``choose`` one, or press Escape."""
        self.field(label).click()
        opts = self.page.get_by_role("option")
        opts.first.wait_for()
        return opts.all_inner_texts()

    def choose(self, label: str, option: str) -> None:
        """Pick ``option`` from a viser dropdown."""
        item = self.page.get_by_role("option", name=option, exact=True)
        if not item.is_visible():
            self.field(label).click()
        item.click()

    def set_checkbox(self, label: str, value: bool) -> None:
        box = self.page.locator(f"xpath=//label[normalize-space()='{label}']/following::input[@type='checkbox'][1]")
        if box.is_checked() != value:
            box.click()

    def slider(self, label: str):
        return self.page.locator(f"xpath=//label[normalize-space()='{label}']/following::*[@role='slider'][1]")

    def drag_slider(self, label: str, fraction: float) -> float:
        """Click a slider's track at ``fraction`` of its length; returns the value the slider then shows."""
        thumb = self.slider(label)
        track = self.page.locator(f"xpath=//label[normalize-space()='{label}']/following::*"
                                  "[contains(@class,'mantine-Slider-track')][1]")
        old = thumb.get_attribute("aria-valuenow")
        track.scroll_into_view_if_needed()   # a folder low in the panel: a click off the viewport is lost
        box = track.bounding_box()
        self.page.mouse.click(box["x"] + fraction * box["width"], box["y"] + box["height"] / 2)
        self.page.wait_for_function("([el, old]) => el.getAttribute('aria-valuenow') !== old",
                                    arg=[thumb.element_handle(), old], timeout=BROWSER_HANG_S * 1000)
        return float(thumb.get_attribute("aria-valuenow"))

    def upload(self, label: str, *, name: str, content: bytes) -> None:
        """Send a file through a viser upload button, as a user picking it in the file dialog would.

        The file goes through disk: Playwright hands a local browser the path, where a buffer would travel through
        the DevTools protocol as base64 (20 s for 20 MB here, against 0.1 s)."""
        path = Path(self._files.name) / name  # kept until the tab closes: the browser reads it as it sends
        path.write_bytes(content)
        with self.page.expect_file_chooser() as fc:
            self.click(label)
        fc.value.set_files(path)

    def notification(self, title: str):
        return self.page.locator(".mantine-Notification-root", has_text=title)

    def dismiss_notifications(self) -> None:
        """Close every message in the page (they stack at the top left and would cover the panes)."""
        notes = self.page.locator(".mantine-Notification-root")
        deadline = time.monotonic() + BROWSER_HANG_S  # a hang guard
        while notes.count():
            if time.monotonic() > deadline:
                raise AssertionError(f"messages stay open: {notes.all_inner_texts()}")
            try:  # it may close by itself meanwhile; an upload's progress message has no button until done
                notes.first.locator("button").click(timeout=1000)
            except Exception:  # noqa: BLE001
                pass
            time.sleep(0.3)  # the closing animation

    # --- pixels ---
    def panel_left(self) -> int:
        """Where the control panel starts: the canvas left of it is what the tests look at."""
        if self._panel_left is None:
            box = self.button("Next sample").bounding_box()
            self._panel_left = int(box["x"]) - 30
        return self._panel_left

    def shot(self) -> np.ndarray:
        """The visible 3D view (left of the control panel, above the axes gizmo row) as (H, W, 3) uint8."""
        png = self.page.screenshot(clip={"x": 0, "y": 0, "width": self.panel_left(),
                                         "height": self.page.viewport_size["height"] - 70})
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))

    def wait_stable(self, *, timeout: float = BROWSER_HANG_S, settle: float = 0.25) -> np.ndarray:
        """A screenshot once two in a row, ``settle`` seconds apart, are identical."""
        deadline = time.monotonic() + timeout
        prev = self.shot()
        while True:
            time.sleep(settle)
            cur = self.shot()
            if changed(prev, cur) == 0:
                return cur
            if time.monotonic() > deadline:
                raise AssertionError(f"the view kept changing for {timeout:.0f} s")
            prev = cur

    def wait_panes(self, n: int, *, timeout: float = BROWSER_HANG_S,
                   red_in: tuple[int, ...] = ()) -> tuple[np.ndarray, list[Box]]:
        """Wait until the view is still and shows ``n`` panes (and red pixels in the panes ``red_in``, i.e. an
        answer has been drawn there). Returns the screenshot and the pane boxes."""
        deadline = time.monotonic() + timeout
        while True:
            img = self.wait_stable(timeout=timeout)
            boxes = find_panes(img)
            if len(boxes) == n and all(reddish(img, boxes[i]) > 20 for i in red_in):
                return img, boxes
            if time.monotonic() > deadline:
                Image.fromarray(img).save(FAILURE_PNG)
                raise AssertionError(f"expected {n} panes (red in {red_in}), found {len(boxes)}: {boxes} "
                                     f"(screenshot: {FAILURE_PNG})\nserver output:\n{self.server.output[-3000:]}")
            time.sleep(0.3)

    def wait_change(self, before: np.ndarray, box: Box, *, min_pixels: int,
                    timeout: float = BROWSER_HANG_S) -> np.ndarray:
        """Poll screenshots until at least ``min_pixels`` pixels in ``box`` differ from ``before``; then the still
        view."""
        deadline = time.monotonic() + timeout
        while True:
            cur = self.shot()
            if changed(before, cur, box) >= min_pixels:
                return self.wait_stable()
            if time.monotonic() > deadline:
                Image.fromarray(cur).save(FAILURE_PNG)
                raise AssertionError(f"{box} did not change within {timeout:.0f} s (only {changed(before, cur, box)} "
                                     f"pixels, wanted {min_pixels}; screenshot: {FAILURE_PNG})\n"
                                     f"server output:\n{self.server.output[-3000:]}")
            time.sleep(0.1)


def image_bytes(color: tuple[int, int, int], *, fmt: str = "PNG", size: tuple[int, int] = (40, 30)) -> bytes:
    """A plain one-colour picture, encoded."""
    buf = io.BytesIO()
    Image.new("RGB", size, color).save(buf, format=fmt)
    return buf.getvalue()


def load_rgb(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def element_pixels(locator) -> np.ndarray:
    """A screenshot of one element of the page as (H, W, 3) uint8."""
    return np.asarray(Image.open(io.BytesIO(locator.screenshot())).convert("RGB"))
