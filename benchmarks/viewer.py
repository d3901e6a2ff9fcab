"""The viewer: switching sample on the server, and question → recoloured pane in the browser.

``viewer/switch-2048`` and ``viewer/switch-100k``: server-side wall time of ``Session.show_sample`` (what
"Next sample" runs: read the sample, re-add the points of 3 panes — ground truth, model, difference — with labels,
fill the query widgets, frame the camera, submit the question) with a real headless Chromium tab connected, on a
LASO-layout folder. The model's answer follows on the tab's worker thread and is not counted; each switch starts once
the previous answer is drawn. Targets (the issue): p50 <= 30 ms at 2048 points, <= 150 ms at 100k.

``viewer/orbit-to-frames``: orbiting a 4-pane view (GT, two models, difference) by dragging in the browser, the
server-side time from each camera message's arrival to the pane frames' new poses being queued to the tab (the
panes are laid out in the camera's image plane on every camera update; only frame poses travel, never points).
No target; the hop back to the browser and its next frame (~16 ms) are not in it.

``viewer/question-roundtrip``: in the browser, on ``affviz serve`` of a 2048-point LASO folder with a
question-dependent model, type a question, click Ground, and watch the tab's frames until the model pane's pixels
change: from the click (as the page receives it) to the browser's swap time of the first frame with the new colours.
Frames come from the DevTools screencast, stamped by the browser; polling screenshots instead would over-count by up
to one screenshot (50-200 ms on a busy 2-core machine). No target: measured in the browser, as the issue asks.

Needs Debian Chromium (``/usr/bin/chromium`` or ``$AFFVIZ_CHROMIUM``) and the playwright package; without them the
benchmark says so and reports nothing. Chromium renders in software (SwiftShader) on the same cores as the server,
which is part of what is measured.
"""
from __future__ import annotations

import contextlib
import csv
import io
import os
import pickle
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from pathlib import Path

import numpy as np

from affviz.benchmarks import Result, benchmark

CHROMIUM = Path(os.environ.get("AFFVIZ_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
MODEL = "affviz.benchmarks.viewer:question"
VIEWPORT = {"width": 1024, "height": 520}


# --- a question-dependent model, reachable as module:factory -----------------------------------------------
class QuestionRamp:
    """Scores points by a ramp along one axis, the axis picked by a CRC of the question: another question, other
    colours. Instant, so the round trip measures the app and the browser, not a network."""

    name = "bench-question"
    inputs = frozenset({"text"})

    def predict(self, points, *, text=None, image=None, boxes=None, knowledge=None, seed=0):
        axis = ramp_axis(text or "")
        v = np.asarray(points, dtype=np.float64)[:, axis]
        return ((v - v.min()) / (np.ptp(v) + 1e-12)).astype(np.float32)


def ramp_axis(text: str) -> int:
    return zlib.crc32(" ".join(text.lower().split()).encode()) % 3


def question(**kwargs):
    return QuestionRamp()


class HeightRamp(QuestionRamp):
    """A second instant model (height ramp), so the viewer shows four panes: GT, two models, difference."""

    name = "bench-height"

    def predict(self, points, *, text=None, image=None, boxes=None, knowledge=None, seed=0):
        z = np.asarray(points, dtype=np.float64)[:, 2]
        return ((z - z.min()) / (np.ptp(z) + 1e-12)).astype(np.float32)


def height(**kwargs):
    return HeightRamp()


# --- fixtures --------------------------------------------------------------------------------------------
def make_laso(root: Path, *, num_points: int, shapes: int = 4, seed: int = 0) -> None:
    """A LASO train split (``anno_train.pkl``, ``objects_train.pkl``, the question csv) written with plain pickle."""
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    affs = ("grasp", "contain")
    ids = [rng.bytes(16).hex() for _ in range(shapes)]
    objects = {sid: (rng.standard_normal((num_points, 3)) * 0.3).astype(np.float32) for sid in ids}
    anno = []
    for aff in affs:
        for sid in ids:
            mask = rng.random(num_points, dtype=np.float32)
            mask[mask < 0.6] = 0.0
            anno.append({"shape_id": sid, "class": "mug", "affordance": aff, "mask": mask})
    with open(root / "anno_train.pkl", "wb") as f:
        pickle.dump(anno, f, protocol=4)
    with open(root / "objects_train.pkl", "wb") as f:
        pickle.dump(objects, f, protocol=4)
    with open(root / "Affordance-Question.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["Object", "Affordance"] + [f"Question{k}" for k in range(15)])
        for aff in affs:
            w.writerow(["Mug", aff] + [f"Where would you {aff} the mug? ({k})" for k in range(15)])


def _missing() -> str | None:
    if not CHROMIUM.exists():
        return f"needs Debian Chromium at {CHROMIUM} (or $AFFVIZ_CHROMIUM)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "needs the playwright package (pip install playwright; no `playwright install`)"
    return None


def _open_tab(browser, url: str):
    page = browser.new_page(viewport=VIEWPORT)
    page.set_default_timeout(60_000)
    page.goto(url + "/?fixedDpr=1")
    page.wait_for_selector("canvas")
    toast = page.locator("#webgl-software-rendering")
    try:
        toast.wait_for(state="visible", timeout=5000)
        toast.locator("button").click()
    except Exception:  # noqa: BLE001 — hardware GL: no toast
        pass
    page.get_by_text(re.compile(r"Sample 1 of \d+")).first.wait_for()
    return page


# --- (a) switching sample, server side -------------------------------------------------------------------
def _wait_answered(session, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not session.answers:
        if time.monotonic() > deadline:
            raise RuntimeError("the model never answered")
        time.sleep(0.01)


def _switch_times(browser, num_points: int, repeat: int) -> list[float]:
    from affviz.app.server import App, start_server
    from affviz.formats import open_dataset

    tmp = Path(tempfile.mkdtemp(prefix="affviz-bench-viewer-"))
    server = None
    try:
        make_laso(tmp / "laso", num_points=num_points)
        app = App(open_dataset(tmp / "laso"), [MODEL])
        with contextlib.redirect_stdout(sys.stderr):  # viser's banner: stdout is for the results (--json)
            server, sessions = start_server(app, host="127.0.0.1", port=0)
        page = _open_tab(browser, f"http://localhost:{server.get_port()}")
        session = next(iter(sessions.values()))
        out = []
        for i in range(repeat + 2):  # two warm-up switches
            _wait_answered(session)
            time.sleep(0.3)  # let the tab draw the answer, as a user would look at it
            t = time.perf_counter()
            session.step(+1)
            ms = (time.perf_counter() - t) * 1e3
            if i >= 2:
                out.append(ms)
        _wait_answered(session)
        page.close()
        return out
    finally:
        if server is not None:
            with contextlib.redirect_stdout(sys.stderr):
                server.stop()
        shutil.rmtree(tmp, ignore_errors=True)


# --- (c) orbit: a camera update -> the pane frames moved -------------------------------------------------
def _orbit_latencies(browser, drags: int) -> list[float]:
    """Orbit a 4-pane view by dragging in the browser; per camera message the server received, the time from its
    arrival (viser stamps it) to the pane frames' new poses being queued to the tab (``Panes.latencies``). The
    network hop back and the browser's next frame are not in it (about one frame, 16 ms at 60 Hz)."""
    from affviz.app.server import App, start_server
    from affviz.formats import open_dataset

    tmp = Path(tempfile.mkdtemp(prefix="affviz-bench-viewer-"))
    server = None
    try:
        make_laso(tmp / "laso", num_points=2048)
        app = App(open_dataset(tmp / "laso"), [MODEL, "affviz.benchmarks.viewer:height"])
        with contextlib.redirect_stdout(sys.stderr):
            server, sessions = start_server(app, host="127.0.0.1", port=0)
        page = _open_tab(browser, f"http://localhost:{server.get_port()}")
        session = next(iter(sessions.values()))
        _wait_answered(session)
        deadline = time.monotonic() + 60
        while len(session.panes.order) != 4 and time.monotonic() < deadline:
            time.sleep(0.05)
        if len(session.panes.order) != 4:
            raise RuntimeError(f"expected 4 panes, got {session.panes.order}")
        session.panes.latencies.clear()
        m = page.mouse
        for k in range(drags):
            x, y = 300, 260
            m.move(x, y)
            m.down()
            for j in range(1, 11):
                m.move(x + (40 if k % 2 else -40) * j / 2, y + 8 * j * (1 if k % 4 < 2 else -1))
                time.sleep(0.03)
            m.up()
        time.sleep(0.5)
        out = list(session.panes.latencies)
        page.close()
        if not out:
            raise RuntimeError("no camera update reached the panes")
        return out
    finally:
        if server is not None:
            with contextlib.redirect_stdout(sys.stderr):
                server.stop()
        shutil.rmtree(tmp, ignore_errors=True)


# --- (b) question -> recoloured pane, in the browser -----------------------------------------------------
class _Screencast:
    """The tab's compositor frames with their swap times (CDP ``Page.startScreencast``): a frame comes whenever the
    page repaints, stamped by the browser, so a change is timed to the frame, without polling screenshots."""

    def __init__(self, page):
        self.frames: list[tuple[float, str]] = []   # (epoch seconds, base64 JPEG)
        self._cdp = page.context.new_cdp_session(page)
        self._cdp.on("Page.screencastFrame", self._on_frame)
        self._cdp.send("Page.startScreencast", {"format": "jpeg", "quality": 90, "everyNthFrame": 1})

    def _on_frame(self, params) -> None:
        self.frames.append((params["metadata"]["timestamp"], params["data"]))
        self._cdp.send("Page.screencastFrameAck", {"sessionId": params["sessionId"]})

    def stop(self) -> None:
        self._cdp.send("Page.stopScreencast")


def _pixels(data: str, width: int) -> np.ndarray:
    import base64

    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB")).astype(np.int16)
    return img[: VIEWPORT["height"] - 70, :width]


def _changed(a: np.ndarray, b: np.ndarray) -> int:
    return int((np.abs(a - b).max(axis=2) > 40).sum())  # JPEG frames: a generous tolerance


def serve_fixture(root: Path, model: str = MODEL) -> tuple[subprocess.Popen, str]:
    """Start the real `affviz serve` on a dataset folder; return the process and its URL (its output kept drained)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "affviz", "serve", str(root), "--port", "0", "--model", model],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    for line in proc.stdout:  # viser prints its own banner first
        m = re.search(r"affviz: serving .* at (http://localhost:\d+)", line)
        if m:
            threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()  # keep the pipe drained
            return proc, m.group(1)
    raise RuntimeError("`affviz serve` printed no URL")


def _roundtrips(browser, repeat: int) -> list[float]:
    tmp = Path(tempfile.mkdtemp(prefix="affviz-bench-viewer-"))
    proc = None
    try:
        make_laso(tmp / "laso", num_points=2048)
        proc, url = serve_fixture(tmp / "laso")
        page = _open_tab(browser, url)
        # The click's time, on the page's clock (epoch ms), as the button receives it.
        page.evaluate("document.addEventListener('click', () => { window.__clickT = performance.timeOrigin + "
                      "performance.now(); }, true)")
        width = int(page.get_by_role("button", name="Next sample", exact=True).bounding_box()["x"]) - 30
        field = page.locator("xpath=//label[normalize-space()='Question']/following::input[1]")
        ground = page.get_by_role("button", name="Ground", exact=True)
        cast = _Screencast(page)
        page.wait_for_timeout(1500)
        asked = field.input_value()
        trips = []
        for k in range(repeat + 1):  # one warm-up
            q = next(f"Which part would you hold? ({k}.{j})" for j in range(100)
                     if ramp_axis(f"Which part would you hold? ({k}.{j})") != ramp_axis(asked))
            field.fill(q)
            page.wait_for_function("([el, v]) => el.value === v", arg=[field.element_handle(), q])
            # viser throttles GUI updates (50 ms, latest message wins): let the text go out before the click,
            # or the click replaces it; then let the page settle.
            page.evaluate("() => new Promise(r => setTimeout(r, 120))")
            page.wait_for_timeout(400)
            if not cast.frames:
                raise RuntimeError("the screencast sent no frame")
            before = _pixels(cast.frames[-1][1], width)
            drawn = int((np.abs(before - before[0, 0]).max(axis=2) > 12).sum())
            seen = len(cast.frames)
            ground.click()
            t_click = page.evaluate("window.__clickT") / 1e3
            deadline, hit = time.monotonic() + 30, None
            while hit is None:
                page.wait_for_timeout(30)
                for ts, data in cast.frames[seen:]:
                    if ts >= t_click and _changed(before, _pixels(data, width)) >= max(100, drawn // 8):
                        hit = ts
                        break
                seen = len(cast.frames)
                if time.monotonic() > deadline:
                    raise RuntimeError("the pane never changed")
            if k:
                trips.append((hit - t_click) * 1e3)
            asked = q
        cast.stop()
        return trips
    finally:
        if proc is not None and proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=10)
        shutil.rmtree(tmp, ignore_errors=True)


@benchmark("viewer")
def viewer(*, quick: bool = False) -> list[Result]:
    reason = _missing()
    if reason:
        print(f"viewer: skipped: {reason}", file=sys.stderr)
        return []
    from playwright.sync_api import sync_playwright

    switches, trips = (8, 5) if quick else (20, 10)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            small = _switch_times(browser, 2048, switches)
            large = _switch_times(browser, 100_000, switches)
            orbit = _orbit_latencies(browser, 6 if quick else 20)
            rt = _roundtrips(browser, trips)
        finally:
            browser.close()
    return [
        Result("viewer/switch-2048", "ms", small, target="<= 30 ms p50", extra={"points": 2048, "panes": 3}),
        Result("viewer/switch-100k", "ms", large, target="<= 150 ms p50", extra={"points": 100_000, "panes": 3}),
        Result("viewer/question-roundtrip", "ms", rt, extra={"points": 2048, "panes": 3}),
        Result("viewer/orbit-to-frames", "ms", orbit,
               extra={"points": 2048, "panes": 4, "updates": len(orbit),
                      "measured": "camera message arrival -> pane poses queued"}),
    ]
