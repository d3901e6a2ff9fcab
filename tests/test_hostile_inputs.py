"""The hostile-input corpus (``tests/hostile``), one parametrised test: every bad file, in every format.

Each case asserts that
(a) affviz says what is wrong: a clear ``AffvizError`` subclass, or a ``Problem`` listed by ``ds.problems`` and by
    ``affviz info`` (``describe``), whose message names the offending file (and entry, where there is one);
    ``affviz eval`` skips a task it cannot score with the reason, naming the task;
(b) the server stays up: the dataset is served by a real viser server (``App`` + ``start_server``) with a real
    websocket client; its tab is shown every sample and every interaction image (the code the browser's buttons
    run), no callback fails unexpectedly, and the server still answers HTTP;
(c) nothing is written: every file under the dataset folder (and a prediction folder) keeps its bytes and mtime,
    and no ``.affviz/`` appears.
"""
from __future__ import annotations

import hashlib
import os
import threading
import time
import tracemalloc
import urllib.request
from pathlib import Path

import pytest

import affviz
from affviz.core.errors import AffvizError, FormatError
from tests.hostile import CASES, Built, Case, Expect
from tests.hang import HANG_S


def snapshot(roots: list[Path]) -> dict:
    """Every file and folder under ``roots`` (hidden ones too): size, mtime and a digest of the bytes."""
    out = {}
    for root in roots:
        for folder, _dirs, files in os.walk(root):
            out[str(Path(folder))] = "dir"
            for name in files:
                p = Path(folder) / name
                st = p.stat()
                digest = None
                if st.st_size <= 32 * 2**20:   # a sparse 256 MB prediction file keeps size + mtime only
                    digest = hashlib.sha256(p.read_bytes()).hexdigest()
                out[str(p)] = (st.st_size, st.st_mtime_ns, digest)
    return out


def names(e: Expect, file, entry, message: str) -> bool:
    """Whether a report (file, entry, message) is the one ``e`` asks for."""
    return ((not e.file or (file is not None and str(file).endswith(e.file)))
            and (e.entry is None or (entry is not None and e.entry in str(entry)))
            and e.words in message)


def check_open_error(e: Expect, exc: AffvizError) -> None:
    assert isinstance(exc, e.error), f"{type(exc).__name__}: {exc}"
    assert names(e, exc.file, exc.entry, str(exc)), str(exc)
    assert e.file in str(exc)


def check_problem(e: Expect, ds, info: dict) -> None:
    listed = [p for p in ds.problems if names(e, p.file, p.entry, p.message)]
    assert listed, f"no problem naming {e.file} {e.entry or ''} '{e.words}' in:\n" + \
        "\n".join(str(p) for p in ds.problems)
    assert e.file in str(listed[0]) and (e.entry is None or e.entry in str(listed[0]))
    assert any(names(e, p["file"], p["entry"], p["message"]) for p in info["problems"]), info["problems"]


def check_read(e: Expect, ds) -> None:
    with pytest.raises(FormatError) as err:
        ds.sample(e.sample)
    assert names(e, err.value.file, err.value.entry, str(err.value)), str(err.value)
    assert e.file in str(err.value)


def open_model(model):
    from affviz.models.registry import open_model as registry_open

    return registry_open(str(model)) if isinstance(model, Path) else model


def check_skip(e: Expect, ds, built: Built) -> None:
    from affviz.evaluation import evaluate, protocol_seeds

    model = open_model(built.model)
    tracemalloc.start()
    try:
        ev = evaluate(ds, model, split=built.split, seeds=protocol_seeds(ds.format), progress=False)
        peak = tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()
    reasons = {s["task"]: s["reason"] for s in ev.skipped}
    assert e.task in reasons, f"{e.task} was not skipped (skipped: {reasons})"
    assert e.words in reasons[e.task] and e.file in reasons[e.task], reasons[e.task]
    assert e.task in reasons[e.task] or e.file, reasons[e.task]     # the record names the task; a model's reason too
    assert e.task not in {r["task"] for r in ev.rows}
    if e.max_peak_mb is not None:
        assert peak < e.max_peak_mb, f"evaluating allocated {peak:.0f} MB: the bad file was read whole"


def check_model_error(e: Expect, built: Built) -> None:
    with pytest.raises(AffvizError) as err:
        open_model(built.model)
    assert names(e, err.value.file, err.value.entry, str(err.value)), str(err.value)


def check_box(e: Expect, ds) -> None:
    if e.task is not None:
        image = next(t.image for t in ds.tasks() if t.id == e.task)
    else:
        image = ds.sample(e.sample).images[e.image]
    assert getattr(image, f"{e.which}_box") == e.value


# --- (b) the server stays up -----------------------------------------------------------------------------------------
def serve_every_sample(ds) -> None:
    """Serve ``ds``, connect one tab over a real websocket, show it every sample and image, then ask for the page."""
    import msgspec
    import viser
    from viser import _messages
    from websockets.sync.client import connect

    from affviz.app.server import App, start_server

    app = App(ds, [])
    server, sessions = start_server(app, port=0)
    ws = None
    try:
        port = server.get_port()
        ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None,
                     open_timeout=HANG_S)

        def pump() -> None:      # read everything the server sends, as a browser would
            try:
                for _ in ws:
                    pass
            except Exception:  # noqa: BLE001 — closed at the end of the test
                pass

        threading.Thread(target=pump, daemon=True).start()
        # viser counts a client as connected once it reports its camera
        ws.send(msgspec.msgpack.encode(_messages.ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 3.0), fov=1.0, near=0.01, far=100.0, image_height=480,
            image_width=640, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 1.0, 0.0)).as_serializable_dict()))
        deadline = time.monotonic() + HANG_S  # a hang guard
        while not sessions and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sessions, "the tab never got a session (its first sample failed?)"
        session = next(iter(sessions.values()))
        unexpected: list[str] = []
        notify = session.notify

        def watch(title, body, **kw):
            if title == "Unexpected error":
                unexpected.append(body)
            notify(title, body, **kw)

        session.notify = watch

        def show(sid: str) -> None:
            session.ids, session.index = [sid], 0
            session.show_sample()
            for option in list(session.ask.images.options):
                session.ask.images.value = option
                session.ask.on_pick_image()

        for sid in ds.ids:
            session.guarded(lambda sid=sid: show(sid))()
        assert not unexpected, unexpected
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=HANG_S) as r:
            assert r.status == 200 and b"<html" in r.read(4000).lower()
    finally:
        if ws is not None:
            ws.close()
        server.stop()


# --- the test --------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_hostile_input(case: Case, tmp_path, capfd):
    from affviz.formats.summary import describe

    built = case.build(tmp_path)
    watched = [built.dataset, *built.watch]
    before = snapshot(watched)
    kinds = {e.kind for e in built.expect}
    try:
        ds = affviz.open_dataset(built.dataset)
    except AffvizError as exc:
        assert "open" in kinds, f"the dataset did not open: {type(exc).__name__}: {exc}"
        for e in built.expect:
            check_open_error(e, exc)
        ds = None
    if ds is not None:
        assert "open" not in kinds, "the dataset opened"
        with ds:
            info = describe(ds)                      # what `affviz info` prints
            checks = {"problem": lambda e: check_problem(e, ds, info), "read": lambda e: check_read(e, ds),
                      "skip": lambda e: check_skip(e, ds, built), "model": lambda e: check_model_error(e, built),
                      "box": lambda e: check_box(e, ds)}
            for e in built.expect:
                checks[e.kind](e)
            serve_every_sample(ds)
    assert snapshot(watched) == before, "a file changed"
    assert not (built.dataset / ".affviz").exists()
    err = capfd.readouterr().err
    assert "Traceback" not in err, err


# --- the checked .npy reader reads back exactly what numpy wrote ------------------------------------------------------
@pytest.mark.parametrize("version", [(1, 0), (2, 0), (3, 0)])
def test_checked_npy_reader_reads_what_numpy_wrote(tmp_path, version):
    import numpy as np

    from affviz.core.arrays import read_npy, read_npz_member

    rng = np.random.default_rng(0)
    arrays = {"f4": rng.random((2048, 4)).astype("<f4"), "f8_big": rng.random((7, 3)).astype(">f8"),
              "fortran": np.asfortranarray(rng.random((5, 6))), "i2": np.arange(10, dtype="<i2"),
              "bool": rng.random(9) > 0.5, "empty": np.zeros((0, 3), np.float32), "scalar": np.float64(2.5)}
    for key, a in arrays.items():
        with open(tmp_path / f"{key}.npy", "wb") as f:
            np.lib.format.write_array(f, np.asanyarray(a), version=version)
        got = read_npy(tmp_path / f"{key}.npy")
        assert got.dtype == np.asarray(a).dtype and got.shape == np.shape(a) and np.array_equal(got, a)
        assert got.flags.writeable
    np.savez_compressed(tmp_path / "all.npz", **arrays)
    with np.load(tmp_path / "all.npz") as z:
        for key, a in arrays.items():
            assert np.array_equal(read_npz_member(z, key, name=tmp_path / "all.npz"), a)
    with pytest.raises(FormatError, match=r"all\.npz\['nope'\]|has no array 'nope'"):
        with np.load(tmp_path / "all.npz") as z:
            read_npz_member(z, "nope", name=tmp_path / "all.npz")
