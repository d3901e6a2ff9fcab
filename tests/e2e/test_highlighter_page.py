"""The Point Cloud Affordance Highlighter in the browser (issue 15): pick it, watch its pane change while the
progress advances, press Stop, save the answer as a prediction.

The real ``affviz serve`` process serves a tiny native dataset written here (two mugs of 2048 surface points, the
handle labelled ``grasp``) with ``--model tests.highlighter_plugins:slow`` (the real highlighter factory, 400 steps
of 64 px renders, reporting every 2 steps) and a random-weight CLIP folder (``AFFVIZ_CLIP``, from
:func:`affviz.benchmarks.fixtures.write_clip_folder`). Random CLIP weights drive every point towards "highlighted";
at the panel's learning rate 1e-5 (one of the paper's grid values) that drift is slow enough to watch: the pane's
mean redness grows while the status's step number grows. Stop leaves ``stopped at step N`` (N < 400) and the colours
stay put; Save as prediction writes ``<dataset>/.affviz/predictions/highlighter/<task id>.npy``, read back with
plain numpy. Screenshots are kept in the temp folder (``affviz-e2e-highlighter-*.png``).
"""
from __future__ import annotations

import json
import re
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.e2e.browser import FAILURE_PNG, AffvizPage, Box, changed, drawn, drawn_count, find_panes
from tests.e2e.test_editing import current
from tests.hang import BROWSER_HANG_MS, BROWSER_HANG_S

SLOW = "tests.highlighter_plugins:slow"
STEPS = 400                       # the slow plugin's steps
N_POINTS = 2048
SHOTS = Path(tempfile.gettempdir())
GT, HIGHLIGHTER = 0, 1            # pane order: ground truth, the highlighter (then its difference)
STATUS = re.compile(r"\bstep \d+|^done")
RUNNING = re.compile(r"\bstep (\d+)/(\d+)")
STOPPED = re.compile(r"stopped at step (\d+)")
WATCH_STEPS = 30                  # how many steps apart the two reads of a running pane are taken (at least)
REDDER = 6.0                      # how much the pane's mean redness (0 … 255) must grow between them


# --- the dataset -------------------------------------------------------------------------------------------
def _mug(seed: int, n: int = N_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Surface points of a mug (an open cylinder, its bottom and a handle on +x), off-centre like a scan, and the
    handle's mask."""
    rng = np.random.default_rng(seed)
    n_handle, n_bottom = n // 6, n // 8
    n_side = n - n_handle - n_bottom
    t = rng.uniform(0, 2 * np.pi, n_side)
    side = np.stack([0.4 * np.cos(t), 0.4 * np.sin(t), rng.uniform(0, 1.0, n_side)], axis=1)
    r, t = 0.4 * np.sqrt(rng.uniform(0, 1, n_bottom)), rng.uniform(0, 2 * np.pi, n_bottom)
    bottom = np.stack([r * np.cos(t), r * np.sin(t), np.zeros(n_bottom)], axis=1)
    a, b = rng.uniform(-np.pi / 2, np.pi / 2, n_handle), rng.uniform(0, 2 * np.pi, n_handle)
    ring = 0.28 + 0.05 * np.cos(b)
    handle = np.stack([0.4 + ring * np.cos(a), 0.05 * np.sin(b), 0.5 + ring * np.sin(a)], axis=1)
    pts = np.concatenate([side, bottom, handle]) * (1.0 + 0.1 * seed) + [0.8, -0.3, 0.2]
    mask = np.zeros(n, np.float32)
    mask[n_side + n_bottom:] = 1.0
    return pts.astype(np.float32), mask


def write_mugs(root: Path) -> dict[str, np.ndarray]:
    """A native (``affviz.json``) dataset of two mugs labelled ``grasp`` (the handle) and ``contain`` (the rim);
    returns {sample id: points}."""
    (root / "points").mkdir(parents=True)
    (root / "labels").mkdir()
    samples, points = [], {}
    for i in range(2):
        sid = f"mug{i}"
        pts, handle = _mug(i)
        rim = (pts[:, 2] > pts[:, 2].max() - 0.1).astype(np.float32)
        np.save(root / f"points/{sid}.npy", pts)
        np.savez(root / f"labels/{sid}.npz", grasp=handle, contain=rim)
        samples.append({"id": sid, "class": "mug", "split": "test", "points": f"points/{sid}.npy",
                        "labels": f"labels/{sid}.npz"})
        points[sid] = pts
    (root / "affviz.json").write_text(json.dumps({"format": "affviz", "version": 1,
                                                  "affordances": ["grasp", "contain"], "samples": samples}))
    return points


# --- reading the page --------------------------------------------------------------------------------------
def keep(img: np.ndarray, name: str) -> Path:
    path = SHOTS / f"affviz-e2e-highlighter-{name}.png"
    Image.fromarray(img).save(path)
    return path


def status(page: AffvizPage) -> str:
    """The Highlighter folder's status line (``step 40/400 · loss … · CLIP … · 12 s``, ``stopped at step N``)."""
    return page.page.locator("p", has_text=STATUS).first.inner_text().strip()


def step_of(text: str) -> int | None:
    m = RUNNING.search(text)
    return int(m.group(1)) if m else None


def stopped_at(text: str) -> int:
    m = STOPPED.search(text)
    assert m is not None, f"the status is {text!r}, not 'stopped at step N'"
    return int(m.group(1))


def bar(page: AffvizPage) -> float:
    """The Highlighter folder's progress bar, in percent."""
    return float(page.page.locator(".mantine-Progress-section").first.get_attribute("aria-valuenow") or "nan")


def redness(img: np.ndarray, box: Box) -> float:
    """Mean of ``R - (G + B) / 2`` over the drawn, non-text pixels of ``box``: 255 p on the grey-red map."""
    p = box.of(img).astype(np.float64)
    own = box.of(drawn(img)) & (p.max(axis=2) >= 110)
    return float((p[..., 0] - (p[..., 1] + p[..., 2]) / 2)[own].mean()) if own.any() else float("nan")


def recoloured(a: np.ndarray, b: np.ndarray, box: Box, *, tol: int = 8) -> int:
    """Pixels of ``box`` whose colour moved by more than ``tol`` (any channel) from ``a`` to ``b``: a finer
    :func:`~tests.e2e.browser.changed`, for the small steps of a slow drift."""
    d = np.abs(box.of(a).astype(np.int16) - box.of(b).astype(np.int16)).max(axis=2)
    return int((d > tol).sum())


def read_running(page: AffvizPage) -> tuple[int, np.ndarray, Box, float]:
    """While a run goes: (its step, a screenshot taken at or after it, the highlighter pane's box, its redness).
    Waits until the pane is drawn (three panes: ground truth, highlighter, difference)."""
    deadline = time.monotonic() + BROWSER_HANG_S
    while True:
        step = step_of(status(page))
        img = page.shot()
        boxes = find_panes(img)
        if step is not None and len(boxes) == 3:
            return step, img, boxes[HIGHLIGHTER], redness(img, boxes[HIGHLIGHTER])
        if time.monotonic() > deadline:
            Image.fromarray(img).save(FAILURE_PNG)
            raise AssertionError(f"no running highlighter pane: status {status(page)!r}, panes {boxes} "
                                 f"(screenshot: {FAILURE_PNG})\n{page.server.output[-3000:]}")
        time.sleep(0.1)


def open_highlighter(page: AffvizPage) -> None:
    """Open the Highlighter folder (if it is closed) and wait for its Highlight button."""
    page.page.get_by_text("Highlighter", exact=True).first.wait_for(timeout=BROWSER_HANG_MS)
    if not page.button("Highlight").is_visible():
        page.page.get_by_text("Highlighter", exact=True).first.click()
    page.button("Highlight").wait_for(timeout=BROWSER_HANG_MS)


# --- the test ----------------------------------------------------------------------------------------------
def test_highlight_watch_stop_and_save_as_prediction(tmp_path, clip_folder, monkeypatch, serve, open_page):
    root = tmp_path / "mugs"
    points = write_mugs(root)
    monkeypatch.setenv("AFFVIZ_CLIP", str(clip_folder))          # the server process inherits it
    monkeypatch.setenv("OMP_NUM_THREADS", "1")                # its torch: one thread (a shared 2-core machine)
    page = open_page(serve(root, models=(SLOW,)))
    sid, aff = current(page)
    assert aff == "grasp"
    open_highlighter(page)
    page.page.screenshot(path=str(SHOTS / "affviz-e2e-highlighter-opened.png"))   # where the folder first shows
    # The panel offers the paper's prompt strategies and starts from the loaded model's parameters.
    assert page.options("Prompt") == ["basic", "action", "affordance_specific", "question"]
    page.page.keyboard.press("Escape")
    assert page.field("Steps").input_value() == str(STEPS)
    page.page.get_by_text(re.compile(r"gray mug with highlighted grasp regions")).first.wait_for()
    assert page.button("Stop").is_disabled()
    page.type_into("Learning rate", "0.00001")
    before = page.wait_stable()
    keep(before, "before")
    # Not run when a sample is shown: its pane is the plain grey object ("press Highlight …"), the difference empty.
    grey = find_panes(before)
    assert len(grey) == 2 and redness(before, grey[HIGHLIGHTER]) < 5, grey

    page.click("Highlight")
    # Two reads of the running pane: its colours change while the step number (and the bar) grow.
    s1, img1, box1, red1 = read_running(page)
    bar1 = bar(page)
    keep(img1, "running-1")
    assert page.button("Stop").is_enabled() and page.button("Save as prediction").is_disabled()
    deadline = time.monotonic() + BROWSER_HANG_S
    while True:
        s2, img2, box2, red2 = read_running(page)
        if s2 >= s1 + WATCH_STEPS and red2 - red1 >= REDDER:
            break
        assert s2 < STEPS, f"the run ended before it was stopped: {status(page)!r}"
        if time.monotonic() > deadline:
            keep(img2, "running-2")
            raise AssertionError(f"the pane's redness went {red1:.1f} → {red2:.1f} from step {s1} to {s2}\n"
                                 f"{page.server.output[-3000:]}")
        time.sleep(0.2)
    bar2 = bar(page)
    keep(img2, "running-2")
    assert s1 < s2 < STEPS
    assert bar2 > bar1, (bar1, bar2)
    assert box1 == box2, (box1, box2)       # the same pane, not moved: its points recoloured
    assert recoloured(img1, img2, box2) > drawn_count(img2, box2) // 2
    print(f"watched: step {s1} → {s2}, redness {red1:.1f} → {red2:.1f}, bar {bar1:.1f} → {bar2:.1f} %")

    # Stop: the status says where it stopped, the colours stay put, Stop is off again.
    page.click("Stop")
    stopped = page.page.locator("p", has_text=STOPPED).first
    stopped.wait_for(timeout=BROWSER_HANG_MS)
    n = stopped_at(stopped.inner_text())
    assert s2 <= n < STEPS, (s2, n)
    page.page.wait_for_function("el => el.disabled", arg=page.button("Stop").element_handle(),
                                timeout=BROWSER_HANG_MS)
    after = page.wait_stable()
    time.sleep(2.0)    # a run that had not stopped would take ~20 more steps (10 recolours) meanwhile
    later = page.shot()
    keep(later, "stopped")
    panes = find_panes(later)
    assert len(panes) == 3, panes
    assert changed(after, later) == 0
    assert stopped_at(status(page)) == n
    assert bar(page) == pytest.approx(100 * n / STEPS, abs=1.0)
    assert redness(later, panes[HIGHLIGHTER]) >= red2 - 1.0     # the answer is the stopped run's
    page.page.screenshot(path=str(SHOTS / "affviz-e2e-highlighter-page.png"))   # with the panel: status on screen?

    # Save as prediction: the answer as the task's .npy (its length is the sample's point count).
    page.click("Save as prediction")
    page.notification("Saved as prediction").wait_for(timeout=BROWSER_HANG_MS)   # the .npy and its manifest
    saved = root / ".affviz" / "predictions" / "highlighter" / sid / f"{aff}.npy"
    assert saved.is_file(), f"{saved} was not written\n{page.server.output[-3000:]}"
    values = np.load(saved)
    assert values.shape == (len(points[sid]),) == (N_POINTS,)
    assert values.dtype == np.float32 and np.isfinite(values).all()
    assert 0.0 <= values.min() and values.max() <= 1.0
    # The saved answer is the one drawn: the pane's redness is 255 x the mean probability on the grey-red map.
    assert abs(255 * float(values.mean()) - redness(later, panes[HIGHLIGHTER])) < 15
    # Its manifest says how it was made: the prompt, the seed and the steps done.
    manifest = json.loads((saved.parents[1] / "affviz-predictions.json").read_text())
    entry = manifest["entries"][f"{sid}/{aff}"]
    assert entry["steps_done"] == n and entry["stopped"] is True and entry["seed"] == 0
    assert entry["prompt"] == "A 3D render of a gray mug with highlighted grasp regions."
    assert entry["config"]["lr"] == pytest.approx(1e-5)
    print(f"stopped at step {n}; saved mean {values.mean():.3f}, pane redness {redness(later, panes[HIGHLIGHTER]):.1f}")
