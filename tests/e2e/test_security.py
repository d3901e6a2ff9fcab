"""Trust in real Chromium (issue 10, items 6, 7, 9): another site's page gets nothing from the app's websocket,
the token beyond loopback works in a browser (the page's websocket carries it as a cookie), hostile names in a
dataset and in the Author field show literally and run nothing (panel, conflict and recover dialogs), and an upload
bomb is refused in the page. Only 127.0.0.1 is connected to.
"""
from __future__ import annotations

import http.server
import tempfile
import threading
import time
from pathlib import Path

import pytest

from tests.e2e.browser import AffvizPage, AffvizServer
from tests.hang import BROWSER_HANG_MS
from tests.e2e.conftest import QUESTION_MODEL
from tests.fixtures.security import XSS_FRAME, XSS_IMG, ServeProcess, build_xss_dataset

SHOTS = Path(tempfile.gettempdir()) / "affviz-security"   # screenshots of the hostile-name pages, to look at
AUTHOR = '<iframe srcdoc="<script>parent.__xss=3</script>"></iframe>'


def no_script_ran(page) -> None:
    assert page.evaluate("() => window.__xss === undefined"), "a script from a dataset or user string ran"
    # ... and no element of the hostile strings was created (an <img src=x> or <iframe> in the panel).
    assert page.locator("img[src='x']").count() == 0
    assert page.locator("iframe[srcdoc]").count() == 0


@pytest.fixture
def foreign_site():
    """A page served by another server on this machine (another origin), that opens ``ws://127.0.0.1:PORT``."""
    root = Path(tempfile.mkdtemp(prefix="affviz-foreign-"))
    (root / "index.html").write_text(
        "<!doctype html><title>foreign</title><script>"
        "window.frames_ = 0; window.opened_ = false; window.closed_ = false;"
        "window.probe = (port, proto) => { const ws = new WebSocket('ws://127.0.0.1:' + port, [proto]);"
        " ws.binaryType = 'arraybuffer'; ws.onopen = () => { window.opened_ = true; };"
        " ws.onmessage = () => { window.frames_ += 1; }; ws.onclose = () => { window.closed_ = true; }; };"
        "</script>")

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def __init__(self, *a, **kw):
            super().__init__(*a, directory=str(root), **kw)

        def log_message(self, *a):
            pass

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Quiet)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}/index.html"
    httpd.shutdown()


def test_a_page_of_another_origin_gets_no_frames(browser, laso_server, open_page, foreign_site):
    """A page on another origin opened the app's websocket in Chromium and received its frames."""
    import viser

    port = int(laso_server.url.rsplit(":", 1)[1])
    proto = f"viser-v{viser.__version__}"
    ctx = browser.new_context()
    try:
        page = ctx.new_page()
        page.goto(foreign_site)
        page.evaluate("([p, s]) => window.probe(p, s)", [port, proto])
        page.wait_for_function("() => window.closed_ || window.frames_ > 0", timeout=BROWSER_HANG_MS)
        time.sleep(1.0)
        assert page.evaluate("() => [window.opened_, window.frames_]") == [False, 0]
    finally:
        ctx.close()
    # The same probe from the app's own page does get frames: the test can see them.
    own = open_page(laso_server)
    own.page.evaluate("""([p, s]) => { window.frames_ = 0; const ws = new WebSocket('ws://127.0.0.1:' + p, [s]);
                           ws.onmessage = () => { window.frames_ += 1; }; window.ws_ = ws; }""", [port, proto])
    own.page.wait_for_function("() => window.frames_ > 0", timeout=BROWSER_HANG_MS)
    own.page.evaluate("() => window.ws_.close()")


def test_beyond_loopback_the_browser_needs_the_printed_address(browser, laso_dir):
    """``--host 0.0.0.0``: the page opened with the printed ``?token=`` works (its websocket carries the token as
    a cookie); without it the page is refused and nothing else is served."""
    srv = ServeProcess(laso_dir, "--model", QUESTION_MODEL, "--host", "0.0.0.0", "--read-only")
    ctx = browser.new_context(viewport={"width": 1280, "height": 640})
    try:
        page = ctx.new_page()
        r = page.goto(f"{srv.url}/?fixedDpr=1")
        assert r.status == 403 and "token" in page.content()
        page.goto(f"{srv.url}/?token={srv.token}&fixedDpr=1")
        page.wait_for_selector("canvas")
        # the websocket is up and driving the page
        page.get_by_text("Sample 1 of").first.wait_for(timeout=BROWSER_HANG_MS)
        # A reload without the token in the address works from the cookie.
        page.goto(f"{srv.url}/?fixedDpr=1")
        page.get_by_text("Sample 1 of").first.wait_for(timeout=BROWSER_HANG_MS)
        # Another browser (no cookie) that only knows the address is refused.
        other = browser.new_context()
        p2 = other.new_page()
        assert p2.goto(f"{srv.url}/").status == 403
        other.close()
        assert srv.alive()
    finally:
        ctx.close()
        srv.stop()


def test_hostile_names_show_literally_and_run_nothing(browser, tmp_path):
    """Class names, sample ids and Author names rendered as raw HTML; a script ran in another tab's conflict and
    recover dialogs."""
    SHOTS.mkdir(exist_ok=True)
    root = tmp_path / "xss"
    info = build_xss_dataset(root)
    server = AffvizServer(root, [QUESTION_MODEL])
    pages: list[AffvizPage] = []

    def tab() -> AffvizPage:
        p = AffvizPage(browser, server)
        pages.append(p)
        return p

    try:
        a = tab()
        facts = a.sample_text()
        assert info["class"] in facts and info["sample"] in facts, facts    # shown as the characters they are
        no_script_ran(a.page)
        a.page.screenshot(path=str(SHOTS / "xss-sample-1.png"))
        a.click("Next sample")
        a.wait_sample_text(r"Sample 2 of 2")
        assert XSS_FRAME in a.sample_text()
        time.sleep(1.0)
        no_script_ran(a.page)
        a.page.screenshot(path=str(SHOTS / "xss-sample-2.png"))
        a.click("Previous sample")
        a.wait_sample_text(r"Sample 1 of 2")

        # Tab A leaves a draft by a hostile author and goes away: tab B is offered it back.
        a.set_checkbox("Edit labels", True)
        a.page.get_by_text("Click: dab").wait_for()
        a.type_into("Author", AUTHOR)
        a.click("Smooth")
        a.page.get_by_text("unsaved change").first.wait_for(timeout=BROWSER_HANG_MS)
        a.let_gui_send()
        time.sleep(0.5)
        a.close()
        pages.remove(a)
        b = tab()
        d = b.page.get_by_role("dialog").filter(has_text="Recover")
        d.wait_for(timeout=BROWSER_HANG_MS)
        time.sleep(1.0)
        assert AUTHOR in d.inner_text() and "(via 127.0.0.1, tab" in d.inner_text(), d.inner_text()
        no_script_ran(b.page)
        b.page.screenshot(path=str(SHOTS / "xss-recover-dialog.png"))
        d.get_by_role("button", name="Discard them").click()
        d.wait_for(state="detached", timeout=BROWSER_HANG_MS)

        # B edits; C (the hostile author) saves first; B's save is refused in a dialog naming C.
        b.set_checkbox("Edit labels", True)
        b.page.get_by_text("Click: dab").wait_for()
        b.click("Smooth")
        b.page.get_by_text("unsaved change").first.wait_for(timeout=BROWSER_HANG_MS)
        c = tab()
        c.set_checkbox("Edit labels", True)
        c.page.get_by_text("Click: dab").wait_for()
        c.type_into("Author", AUTHOR)
        c.click("Binarise at threshold")
        c.page.get_by_text("unsaved change").first.wait_for(timeout=BROWSER_HANG_MS)
        c.click("Save")
        c.page.get_by_text("all saved").first.wait_for(timeout=BROWSER_HANG_MS)
        b.dismiss_notifications()
        b.click("Save")
        d = b.page.get_by_role("dialog").filter(has_text="Saved by someone else")
        d.wait_for(timeout=BROWSER_HANG_MS)
        time.sleep(1.0)
        assert AUTHOR in d.inner_text(), d.inner_text()
        no_script_ran(b.page)
        no_script_ran(c.page)
        b.page.screenshot(path=str(SHOTS / "xss-conflict-dialog.png"))
        d.get_by_role("button", name="Cancel").click()
        assert server.alive()
        assert not server.tracebacks(), server.tracebacks()
        assert XSS_IMG  # (the class name checked above)
    finally:
        for p in pages:
            p.close()
        server.stop()


def test_an_upload_bomb_is_refused_in_the_page(laso_server, open_page):
    """A 12000 x 12000 PNG (140 KB) is refused by its header, with its name; the server stays up; nothing changes."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.new("L", (12000, 12000)).save(buf, format="PNG", optimize=True)
    page = open_page(laso_server)
    page.dismiss_notifications()
    page.upload("Upload image", name="bomb.png", content=buf.getvalue())
    note = page.notification("Cannot do that")
    note.wait_for(timeout=BROWSER_HANG_MS)
    text = note.inner_text()
    assert "bomb.png" in text and "12000 x 12000" in text and "50 Mpixel" in text, text
    assert "(uploaded image)" not in page.page.content()   # nothing was taken in
    # Too many bytes: dropped as the browser announces it; the page's upload message does not hang.
    page.dismiss_notifications()
    page.upload("Upload image", name="huge.jpg", content=b"\xff\xd8" + bytes(25 * 2**20))
    note = page.notification("Cannot do that").filter(has_text="huge.jpg")
    note.wait_for(timeout=BROWSER_HANG_MS)
    assert "huge.jpg" in note.inner_text() and "limit is 20 MB" in note.inner_text()
    page.dismiss_notifications()
    assert laso_server.alive()
