"""Trust (issue 10, items 5-9): what a visitor of the page, or a planted file, can make affviz do.

Server tests drive a real ``affviz serve`` subprocess on 127.0.0.1 with a raw websocket client (the ``websockets``
package viser uses), the way a script or a hostile page would; nothing but 127.0.0.1 is connected to. Browser
counterparts (cross-origin page, escaped names in real Chromium, uploads) are in ``tests/e2e/test_security.py``.
"""
from __future__ import annotations

import http.client
import io
import json
import os
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.fixtures import laso as fx_laso
from tests.fixtures.security import REPO, RawClient, ServeProcess
from tests.hang import HANG_S

FROM_TEXT = "(folder or module:factory below)"
QUESTION_MODEL = "tests.plugin_models:question"


# --- fixtures ------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def laso_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sec") / "laso"
    fx_laso.make_laso(root)
    return root


@pytest.fixture(scope="module")
def saved_predictions(laso_dir, tmp_path_factory) -> Path:
    """``affviz predict`` of the question model on the LASO fixture, in a folder of its own: ``allowed/saved``."""
    out = tmp_path_factory.mktemp("allowed") / "saved"
    r = subprocess.run([sys.executable, "-m", "affviz", "predict", str(laso_dir), "--model", QUESTION_MODEL,
                        "--out", str(out)], capture_output=True, text=True, timeout=HANG_S, cwd=REPO)
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def plain_server(laso_dir):
    """``affviz serve LASO --read-only`` on 127.0.0.1 with no option about models or tokens (the default)."""
    srv = ServeProcess(laso_dir, "--model", QUESTION_MODEL, "--read-only")
    yield srv
    srv.stop()


def connect(srv: ServeProcess, **kw) -> RawClient:
    c = RawClient(srv.port, **kw)
    c.send_camera()
    return c


def wait_until(condition: Callable[[], bool], said: Callable[[], str]) -> None:
    """Poll ``condition`` until it holds; after ``HANG_S`` (a hang guard, not a timing check) fail with ``said()``."""
    deadline = time.monotonic() + HANG_S
    while not condition():
        assert time.monotonic() < deadline, said()
        time.sleep(0.05)


def markdown_of(m: dict) -> str:
    """The markdown text a message creates or sets ("" for any other message)."""
    if m.get("type") == "GuiMarkdownMessage":
        return str((m.get("props") or {}).get("_markdown", ""))
    if m.get("type") == "GuiUpdateMessage":
        return str((m.get("updates") or {}).get("_markdown", ""))
    return ""


def wait_for_markdown(c: RawClient, *words: str) -> str:
    """The first markdown text the server sent (so far, or before ``HANG_S``: a hang guard) holding all ``words``."""
    return markdown_of(c.wait_for(lambda m: all(w in markdown_of(m) for w in words), timeout=HANG_S))


def wait_for_tab(c: RawClient) -> None:
    """Until the tab has drawn its first sample (its facts say "labelled:"): it does so last, after every widget's
    callback is in place, so a click sent from here on is heard (a widget is sent before its callback is set)."""
    wait_for_markdown(c, "labelled:")


def add_model_from_page(c: RawClient, choice: str, text: str) -> None:
    wait_for_tab(c)
    # One connection's messages are applied in order: the values are set before the click is handled.
    c.set_value(c.widget("GuiDropdownMessage", "Model"), choice)   # a raw client may send any value
    c.set_value(c.widget("GuiTextMessage", "Checkpoint / folder"), text)
    c.click(c.widget("GuiButtonMessage", "Add model"))


def next_notification(c: RawClient, before: int, *, timeout: float = HANG_S) -> tuple[str, str]:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        notes = c.notifications()
        if len(notes) > before:
            return notes[before]
        c.pump(0.5)
    raise AssertionError(f"no message in the page within {timeout:.0f} s: {c.notifications()}")


def refusal(srv: ServeProcess, **kw) -> int:
    """The HTTP status that refused a websocket handshake (0 when it opened)."""
    from websockets.exceptions import InvalidStatus

    try:
        c = RawClient(srv.port, **kw)
    except InvalidStatus as exc:
        return exc.response.status_code
    c.close()
    return 0


# --- item 5: "Add a model" -----------------------------------------------------------------------------------------
def test_add_a_model_from_the_page_runs_no_code_and_tells_nothing_about_paths(plain_server, tmp_path):
    """Typing ``os:abort`` killed the server (also --read-only); a typed path told whether a file exists."""
    srv = plain_server
    c = connect(srv)
    n = len(c.notifications())
    add_model_from_page(c, FROM_TEXT, "os:abort")
    title, body = next_notification(c, n)
    assert refusal(srv) == 0, srv.output[-2000:]   # a new websocket still opens: the server did not abort
    assert srv.alive(), srv.output[-2000:]
    assert title.startswith("Cannot") and "off on this server" in body and "--allow-model-code" in body, body
    # Paths: a file that exists, one that does not, a folder — outside any allowed folder all read the same, and
    # the message names none of them.
    real = tmp_path / "real.pt"
    real.write_bytes(b"not a checkpoint")
    answers = []
    for choice, text in (("pointrefer", str(real)), ("pointrefer", str(tmp_path / "missing.pt")),
                         ("pointrefer", str(tmp_path)), (FROM_TEXT, str(tmp_path)), (FROM_TEXT, "/etc")):
        n = len(c.notifications())
        add_model_from_page(c, choice, text)
        answers.append(next_notification(c, n)[1])
    assert all("off on this server" in a for a in answers), answers
    assert len({a.replace("prediction folder", "checkpoint") for a in answers}) == 1, answers
    for a in answers:
        assert str(tmp_path) not in a and "/etc" not in a and "exist" not in a and "folder, not" not in a, a
    assert srv.alive()
    c.close()


def test_the_operator_allows_folders_and_code_explicitly(laso_dir, saved_predictions, tmp_path):
    """--allow-add-model DIR: prediction folders (and checkpoints) inside DIR only; module:factory only with
    --allow-model-code; errors never show a server path outside the allowed folders."""
    allowed = saved_predictions.parent
    outside = tmp_path / "outside"
    shutil.copytree(saved_predictions, outside)
    (allowed / "escape").unlink(missing_ok=True)
    (allowed / "escape").symlink_to(outside, target_is_directory=True)
    srv = ServeProcess(laso_dir, "--model", QUESTION_MODEL, "--allow-add-model", str(allowed))
    try:
        c = connect(srv)
        # Inside: added (relative to the allowed folder).
        n = len(c.notifications())
        add_model_from_page(c, FROM_TEXT, "saved")
        assert next_notification(c, n)[0] == "Model added"
        # Outside, by absolute path, by ../ and through a symlink: refused alike, naming no server path.
        for text in (str(outside), "../outside", f"{allowed.name}/../../outside", "escape"):
            n = len(c.notifications())
            add_model_from_page(c, FROM_TEXT, text)
            title, body = next_notification(c, n)
            assert title.startswith("Cannot") and "not inside a folder this server allows" in body, (text, body)
            assert str(tmp_path) not in body and str(allowed) not in body, body
        # Inside but missing: said so, by the folder's name only.
        n = len(c.notifications())
        add_model_from_page(c, "pointrefer", "nope.pt")
        body = next_notification(c, n)[1]
        assert f"{allowed.name}/nope.pt was not found" in body and str(allowed.parent) not in body, body
        # Code is still off.
        n = len(c.notifications())
        add_model_from_page(c, FROM_TEXT, "tests.plugin_models:height")
        assert "module:factory" in next_notification(c, n)[1]
        assert srv.alive()
        c.close()
    finally:
        srv.stop()
    code = ServeProcess(laso_dir, "--model", QUESTION_MODEL, "--allow-model-code")
    try:
        c = connect(code)
        n = len(c.notifications())
        add_model_from_page(c, FROM_TEXT, "tests.plugin_models:height")
        assert next_notification(c, n)[0] == "Model added"
        c.close()
    finally:
        code.stop()


def test_page_models_policy_decides_without_looking_outside(tmp_path):
    from affviz.app.server import PageModels
    from affviz.core.errors import AffvizError

    inside = tmp_path / "ckpt"
    inside.mkdir()
    (inside / "a.pt").write_bytes(b"x")
    none = PageModels()
    assert none.resolve("default-text") == "default-text"          # registered models: always
    for spec in ("os:abort", "pointrefer=/etc/passwd", "/etc", "default-text=" + str(inside / "a.pt")):
        with pytest.raises(AffvizError, match="off on this server"):
            none.resolve(spec)
    some = PageModels([inside])
    assert some.resolve("pointrefer=a.pt") == f"pointrefer={inside / 'a.pt'}"
    assert some.resolve(f"pointrefer={inside / 'a.pt'}") == f"pointrefer={inside / 'a.pt'}"
    msgs = set()
    for spec in ("pointrefer=/etc/passwd", "pointrefer=/no/such/file", "pointrefer=../../etc/passwd"):
        with pytest.raises(AffvizError) as e:
            some.resolve(spec)
        msgs.add(str(e.value))
    assert len(msgs) == 1 and "/etc" not in msgs.pop()
    with pytest.raises(AffvizError, match="module:factory"):
        some.resolve("os:abort")
    assert PageModels(code=True).resolve("tests.plugin_models:height") == "tests.plugin_models:height"


# --- item 6: Origin, Host, token, author -----------------------------------------------------------------------------
def test_a_websocket_from_another_origin_gets_nothing(plain_server):
    """A raw websocket with ``Origin: http://evil.example`` drove the server."""
    srv = plain_server
    port = srv.port
    assert refusal(srv, origin="http://evil.example") == 403
    assert refusal(srv, origin=f"http://evil.example:{port}") == 403
    assert refusal(srv, origin=f"http://127.0.0.1:{port + 1}") == 403      # another server of this machine
    assert refusal(srv, origin="null") == 403
    # DNS rebinding: the attacker's name for 127.0.0.1, in Host and Origin alike.
    assert refusal(srv, origin=f"http://evil.example:{port}", host="evil.example") == 403
    assert refusal(srv, host="evil.example") == 403
    assert refusal(srv, headers={"Host": f"127.0.0.1:{port}"}) == 403                 # two Host headers
    # The page's own origin (either loopback name), and programs sending no Origin, are served.
    for origin in (f"http://127.0.0.1:{port}", f"http://localhost:{port}", None):
        c = RawClient(port, origin=origin, host="localhost" if origin and "localhost" in origin else None)
        c.send_camera()
        c.widget("GuiButtonMessage", "Add model", timeout=HANG_S)
        c.close()
    # The page itself is not served to a rebinding name either.
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=HANG_S)
    conn.request("GET", "/", headers={"Host": f"evil.example:{port}"})
    assert conn.getresponse().status == 403
    conn.close()
    assert srv.alive()


def http_get(port: int, path: str, headers: dict | None = None) -> tuple[int, dict, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=HANG_S)
    conn.request("GET", path, headers=headers or {})
    r = conn.getresponse()
    body = r.read()
    conn.close()
    return r.status, dict(r.getheaders()), body


def test_beyond_loopback_the_page_and_websocket_need_the_token(laso_dir):
    """``--host 0.0.0.0`` served anyone. Bound to all addresses (connecting through 127.0.0.1 only), every request
    needs the printed token: in the address, as a header, or as the cookie the page then gets."""
    srv = ServeProcess(laso_dir, "--model", QUESTION_MODEL, "--host", "0.0.0.0", "--read-only")
    try:
        token = srv.token
        assert token and len(token) >= 32, srv.output
        wait_until(lambda: f"http://localhost:{srv.port}/?token={token}" in srv.output,   # the line after the address
                   lambda: srv.output)
        # The websocket: refused without the token or with a wrong one, also from the page's own origin.
        assert refusal(srv) == 403
        assert refusal(srv, token="wrong") == 403
        assert refusal(srv, token=token[:-1]) == 403
        assert refusal(srv, origin=f"http://127.0.0.1:{srv.port}") == 403
        c = RawClient(srv.port, token=token, origin=f"http://127.0.0.1:{srv.port}")
        c.send_camera()
        c.widget("GuiButtonMessage", "Add model")
        c.close()
        c = RawClient(srv.port, headers={"Authorization": f"token {token}"})
        c.close()
        # The page: refused without, served with the token, which also sets the cookie the websocket then carries.
        status, _, body = http_get(srv.port, "/")
        assert status == 403 and b"token" in body
        status, headers, body = http_get(srv.port, f"/?token={token}")
        assert status == 200 and b"<html" in body[:2000].lower()
        cookie = headers["Set-Cookie"].split(";")[0]
        assert token in cookie and "HttpOnly" in headers["Set-Cookie"]
        assert http_get(srv.port, "/", {"Cookie": cookie})[0] == 200
        assert http_get(srv.port, "/", {"Cookie": cookie.replace(token, "x" * len(token))})[0] == 403
        c = RawClient(srv.port, headers={"Cookie": cookie})
        c.close()
        assert srv.alive()
    finally:
        srv.stop()


def test_a_token_set_by_the_operator_is_needed_on_loopback_too(laso_dir):
    srv = ServeProcess(laso_dir, "--model", QUESTION_MODEL, "--read-only", env={"AFFVIZ_TOKEN": "s3cret-token-1"})
    try:
        assert srv.token == "s3cret-token-1"
        assert refusal(srv) == 403
        assert refusal(srv, token="s3cret-token-1") == 0
    finally:
        srv.stop()


def test_the_author_field_cannot_impersonate(tmp_path):
    """The journal recorded whatever was typed as Author; now the connection is recorded with it."""
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    srv = ServeProcess(root, "--model", QUESTION_MODEL)
    try:
        c = connect(srv)
        wait_for_tab(c)
        c.set_value(c.widget("GuiTextMessage", "Author"), "ana (via 10.9.9.9, tab 99)")
        c.set_value(c.widget("GuiCheckboxMessage", "Edit labels"), True)
        wait_for_markdown(c, "Editing", "as **ana ")           # the status: editing, under the typed name
        c.click(c.widget("GuiButtonMessage", "Smooth"))
        wait_for_markdown(c, "Editing", "unsaved change")       # the smoothing is an edit
        c.click(c.widget("GuiButtonMessage", "Save"))
        import affviz

        deadline = time.monotonic() + HANG_S  # a hang guard
        edits = []
        while not edits and time.monotonic() < deadline:
            c.pump(0.5)
            edits = [e for e in affviz.open_dataset(root).history() if e.tool]
        assert edits, srv.output[-3000:]
        author = edits[-1].author
        assert author.startswith("ana ") and author.endswith(")") and "(via 127.0.0.1, tab " in author, author
        assert "(via 10.9.9.9" not in author   # what was typed cannot pose as the recorded connection
        c.close()
    finally:
        srv.stop()


def test_the_access_guard_rules():
    from affviz.app.access import AccessGuard

    class H(dict):
        def get(self, k, default=None):
            return next((v for kk, v in self.items() if kk.lower() == k.lower()), default)

    loop = AccessGuard("127.0.0.1", None)
    ok = lambda g, path="/", **h: g.decide(path=path, headers=H(h), port=8080).ok  # noqa: E731
    assert ok(loop, Host="127.0.0.1:8080", Origin="http://127.0.0.1:8080")
    assert ok(loop, Host="localhost:8080", Origin="http://127.0.0.1:8080")
    assert ok(loop, Host="[::1]:8080", Origin="http://[::1]:8080")
    assert ok(loop, Host="localhost:9000", Origin="http://localhost:9000")        # an ssh tunnel's port
    assert ok(loop, Host="127.0.0.1:8080")                                           # a program
    assert not ok(loop, Host="127.0.0.1:8080", Origin="http://127.0.0.1:8081")
    assert not ok(loop, Host="127.0.0.1:8080", Origin="https://evil.example")
    assert not ok(loop, Host="evil.example:8080", Origin="http://evil.example:8080")
    assert not ok(loop, Host="127.0.0.1:8080", Origin="null")
    wide = AccessGuard("0.0.0.0", "t" * 43)
    assert not ok(wide, Host="box:8080", Origin="http://box:8080")
    assert ok(wide, "/?token=" + "t" * 43, Host="box:8080", Origin="http://box:8080")
    assert not ok(wide, "/?token=" + "t" * 43, Host="box:8080", Origin="http://evil.example")
    assert ok(wide, Host="box:8080", Authorization="Bearer " + "t" * 43)
    assert ok(wide, Host="box:8080", Cookie=f"a=b; affviz-token-8080={'t' * 43}")
    assert not ok(wide, Host="box:8080", Cookie=f"affviz-token-8081={'t' * 43}")
    with pytest.raises(ValueError):
        AccessGuard("0.0.0.0", None)


def test_the_viser_internals_affviz_relies_on_are_there():
    """Fails loudly when a viser release moves what affviz.app.access hooks (then fix access.py, not this test)."""
    import inspect

    import viser
    import viser.infra._infra as infra
    from viser import _gui_api, _messages

    from affviz.app import access

    assert viser.__version__.startswith("1.1."), viser.__version__
    src = inspect.getsource(infra.WebsockServer._background_worker)
    assert "websockets.asyncio.server.serve(" in src and "process_request=" in src
    assert "self._live_connections[client_id] = connection" in inspect.getsource(infra.WebsockServer)
    assert "_current_file_upload_states" in inspect.getsource(_gui_api.GuiApi)
    assert {"size_bytes", "filename", "transfer_uuid"} <= set(_messages.FileTransferStartUpload.__annotations__)
    assert "transferred_bytes" in inspect.getsource(_gui_api.GuiApi._handle_file_transfer_part)
    # And the hook is really installed: a server started through it refuses a foreign origin.
    guard = access.AccessGuard("127.0.0.1", None)
    server = access.start_guarded(guard, host="127.0.0.1", port=0, verbose=False)
    try:
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        with pytest.raises(InvalidStatus):
            connect(f"ws://127.0.0.1:{server.get_port()}", origin="http://evil.example", open_timeout=HANG_S)
        import websockets.asyncio.server as ws_server

        assert ws_server.serve.__module__ == "websockets.asyncio.server"   # restored after start
    finally:
        server.stop()


# --- item 7: names are escaped -------------------------------------------------------------------------------------
def test_names_reach_the_markdown_escaped(tmp_path):
    """Class names, sample ids and affordance names went into the panel's Markdown as raw HTML."""
    from tests.fixtures.security import XSS_FRAME, XSS_IMG, build_xss_dataset

    info = build_xss_dataset(tmp_path / "xss")
    srv = ServeProcess(tmp_path / "xss", "--model", QUESTION_MODEL)
    try:
        c = connect(srv)
        c.wait_for(lambda m: m.get("type") == "GuiUpdateMessage" and "Sample **1 of" in
                   str((m.get("updates") or {}).get("_markdown", "")))
        md = "\n".join(c.markdown())
        assert "<img" not in md and "<iframe" not in md and "<b>" not in md, md
        assert "&lt;img src\\=x onerror\\=&quot;window\\.\\_\\_xss\\=1&quot;&gt;" in md
        assert info["class"] == XSS_IMG and XSS_FRAME
        c.close()
    finally:
        srv.stop()


def test_md_escape_leaves_no_markup():
    from affviz.app.text import md_code, md_escape, scrub_paths

    for hostile in ('<img src=x onerror="x()">', "<script>x()</script>", "[a](javascript:x())", "**b** _i_",
                    "`code`", "| a | b |", "$x$", "{1+1}", "line\n# heading", "&lt;", "a\\<b>"):
        out = md_escape(hostile)
        assert "<" not in out and ">" not in out and "\n" not in out
        # Every markup character is escaped: backslash before punctuation, character references for HTML's.
        unescaped = [ch for i, ch in enumerate(out) if ch in "*_`[]()|${}#!" and (i == 0 or out[i - 1] != "\\")]
        assert not unescaped, (hostile, out)
        assert md_code(hostile).startswith("<code>") and "<" not in md_code(hostile)[6:-7]
    assert scrub_paths("/srv/data/laso/anno.pkl: bad; also /home/ana/x.pt", {"/srv/data/laso": "laso"}) == \
        "laso/anno.pkl: bad; also …"


# --- item 8: resume snapshots are not unpickled ----------------------------------------------------------------------
class _Payload:
    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))   # full unpickling would create the marker file


def test_a_planted_resume_snapshot_is_refused_and_does_not_run(tmp_path):
    """``affviz train --resume`` unpickled the snapshot fully: a planted file ran code."""
    import torch

    from tests.test_default_models import TINY, _tiny_dataset

    ds = _tiny_dataset(tmp_path / "data")
    out = tmp_path / "weights"
    out.mkdir()
    marker = tmp_path / "pwned"
    snapshot = out / ".default-text.resume.pt"
    torch.save({"run": _Payload(str(marker)), "model": {}}, snapshot)
    r = subprocess.run([sys.executable, "-m", "affviz", "train", "default-text", "--dataset", str(ds), "--out",
                        str(out), "--epochs", "1", "--batch", "4", "--threads", "1", "--config", json.dumps(TINY),
                        "--quiet", "--no-eval", "--resume"], capture_output=True, text=True, timeout=HANG_S, cwd=REPO)
    assert not marker.exists(), "the planted snapshot ran code"
    assert r.returncode == 2, r.stderr[-3000:]
    assert ".default-text.resume.pt" in r.stderr and "refusing the resume snapshot" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    assert not (out / "default-text.pt").exists()     # nothing trained over it


def test_load_resume_snapshot_reads_a_real_snapshot(tmp_path):
    import torch

    from affviz.models.training import load_resume_snapshot

    rng = np.random.default_rng(3)
    rng.random(5)
    net = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(net.parameters())
    net(torch.ones(1, 3)).sum().backward()
    opt.step()
    state = {"run": {"name": "x", "objects": ["a"], "config": {"d": 32}}, "model": net.state_dict(),
             "optimizer": opt.state_dict(), "step": 1, "epoch": 0, "ema": None, "losses": [0.5], "seconds": 1.0,
             "numpy_rng": rng.bit_generator.state, "generator": torch.Generator().get_state(),
             "torch_rng": torch.get_rng_state()}
    torch.save(state, tmp_path / "s.pt")
    back = load_resume_snapshot(tmp_path / "s.pt")
    assert back["numpy_rng"] == state["numpy_rng"] and back["run"] == state["run"]
    torch.optim.AdamW(net.parameters()).load_state_dict(back["optimizer"])


# --- item 9: decompression bombs -------------------------------------------------------------------------------------
def bomb_png(side: int = 12000) -> bytes:
    buf = io.BytesIO()
    Image.new("L", (side, side)).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def upload(c: RawClient, name: str, content: bytes, *, declared: int | None = None, parts: int = 1) -> None:
    button = c.widget("GuiUploadButtonMessage", "Upload image")
    transfer = uuid.uuid4().hex
    size = len(content) if declared is None else declared
    c.send({"type": "FileTransferStartUpload", "source_component_uuid": button, "transfer_uuid": transfer,
            "filename": name, "mime_type": "image/png", "part_count": parts, "size_bytes": size})
    step = -(-len(content) // parts)
    for i in range(parts):
        c.send({"type": "FileTransferPart", "source_component_uuid": button, "transfer_uuid": transfer,
                "part_index": i, "content": content[i * step:(i + 1) * step]})


def test_image_bombs_are_refused_before_decoding(tmp_path):
    """A 12000 x 12000 PNG upload took the server from 380 MB to 1.9 GB. Now: refused by its header, the file
    named, the server up, its memory flat; uploads beyond 20 MB are dropped as they arrive; a dataset's own image
    goes through the same check."""
    from tests.fixtures.native import cloud, soft

    root = tmp_path / "bombs"
    (root / "images").mkdir(parents=True)
    np.save(root / "a.npy", cloud(1))
    np.savez(root / "a.npz", grasp=soft(2))
    (root / "images" / "huge.png").write_bytes(bomb_png())
    (root / "affviz.json").write_text(json.dumps({
        "format": "affviz", "version": 1,
        "samples": [{"id": "mug_1", "class": "mug", "split": "test", "points": "a.npy", "labels": "a.npz"}],
        "images": [{"path": "images/huge.png", "class": "mug", "affordance": "grasp"}]}))
    srv = ServeProcess(root, "--model", "tests.plugin_models:colour")
    try:
        c = connect(srv)
        # The dataset's image, shown for the first sample: refused by its header, named (by the dataset's name).
        title, body = next_notification(c, 0)
        assert title == "Cannot read the image", (title, body)
        assert "bombs/images/huge.png" in body and "12000 x 12000" in body and "50 Mpixel" in body, body
        assert str(tmp_path) not in body
        base = srv.rss_peak_mb()
        n = len(c.notifications())
        upload(c, "bomb.png", bomb_png())
        title, body = next_notification(c, n)
        assert "bomb.png" in body and "144.0 Mpixel" in body and "not decoded" in body, body
        # Announced as 200 MB (and sent in 1 MB parts): dropped at once, whatever arrives after.
        n = len(c.notifications())
        upload(c, "big.jpg", os.urandom(3 * 2**20), declared=200 * 2**20, parts=3)
        title, body = next_notification(c, n)
        assert "big.jpg" in body and "limit is 20 MB" in body, body
        # Lying about the size: dropped once the parts pass the limit.
        n = len(c.notifications())
        upload(c, "liar.png", os.urandom(24 * 2**20), declared=1000, parts=24)
        title, body = next_notification(c, n)
        assert "liar.png" in body and "limit is 20 MB" in body, body
        c.pump(2.0)
        assert srv.alive(), srv.output[-3000:]
        grown = srv.rss_peak_mb() - base
        assert grown < 150, f"the server's peak memory grew by {grown:.0f} MB"
        # The server still answers.
        c2 = connect(srv)
        c2.widget("GuiButtonMessage", "Add model")
        c2.close()
        c.close()
    finally:
        srv.stop()


def test_read_image_checks_pixels_before_decoding(tmp_path):
    from affviz.core.errors import FormatError
    from affviz.core.images import read_image

    with pytest.raises(FormatError, match=r"bomb\.png: the image is 12000 x 12000 pixels \(144\.0 Mpixel\)"):
        read_image(bomb_png(), name="bomb.png")
    with pytest.raises(FormatError, match="x.png: is not an image"):
        read_image(b"GIF89a nope", name="x.png")
    p = tmp_path / "ok.png"
    Image.new("RGB", (40, 30), (200, 10, 10)).save(p)
    img = read_image(p)
    assert img.shape == (30, 40, 3) and img.dtype == np.uint8 and tuple(img[0, 0]) == (200, 10, 10)
    with pytest.raises(FormatError, match=str(p)):
        read_image(p, max_pixels=100)
