"""`affviz serve` runs a real viser server, prints its URL, serves the page and stops cleanly on Ctrl+C."""
import re
import signal
import subprocess
import sys
import time
import urllib.request

from tests.fixtures import laso as fx_laso
from tests.hang import HANG_S


def test_serve_prints_url_serves_page_and_stops_on_ctrl_c(tmp_path):
    fx_laso.make_laso(tmp_path / "laso")
    proc = subprocess.Popen([sys.executable, "-m", "affviz", "serve", str(tmp_path / "laso"), "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        m = None
        for line in proc.stdout:  # viser prints its own banner first
            m = re.search(r"affviz: serving .* at http://localhost:(\d+)", line)
            if m:
                break
        assert m, proc.stderr.read()
        deadline = time.monotonic() + HANG_S  # a hang guard
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{m.group(1)}/", timeout=5) as r:
                    assert r.status == 200 and b"<html" in r.read(2000).lower()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=HANG_S)
        assert proc.returncode == 0, err
        assert "stopped" in out
    finally:
        if proc.poll() is None:
            proc.kill()


def test_the_page_opens_while_a_model_loads_and_its_pane_says_so(tmp_path):
    """``App`` used to build every model before the server started (a slow model kept the page shut); now the
    model loads in the background: the page opens, its box and pane say it is loading, then it answers."""
    import threading

    from affviz.app.server import App, start_server
    from affviz.formats import open_dataset
    from tests import gated_models
    from tests.fixtures.security import RawClient

    hang = HANG_S   # only a hung server (or an App() that waits for its models) takes this long
    fx_laso.make_laso(tmp_path / "laso")
    ds = open_dataset(tmp_path / "laso")
    made: list = []
    built = threading.Event()
    threading.Thread(target=lambda: (made.append(App(ds, ["tests.gated_models:gated"])), built.set()),
                     daemon=True).start()
    try:
        assert built.wait(hang), "App() waited for the model to load"
        app = made[0]
        assert not app.models and [s.spec for s in app.loading_models()] == ["tests.gated_models:gated"]
        server, _ = start_server(app, port=0)
    finally:
        if not built.is_set():
            gated_models.GATE.set()   # let the blocked constructor end
    client = None
    try:
        client = RawClient(server.get_port())
        client.send_camera()
        box = client.widget("GuiCheckboxMessage", "tests.gated_models:gated (loading …)", timeout=hang)
        client.wait_for(lambda m: m.get("type") == "LabelMessage"
                        and "loading the model" in str((m.get("props") or {}).get("text", "")), timeout=hang)
        gated_models.GATE.set()
        assert app.wait_for_models(hang)
        assert list(app.models) == ["gated"] and not app.loading_models()
        # The same box becomes the model's own, and the model answers (its latency in the Ask status).
        client.wait_for(lambda m: m.get("type") == "GuiUpdateMessage" and m.get("uuid") == box
                        and (m.get("updates") or {}).get("label") == "gated", timeout=hang)
        client.wait_for(lambda m: m.get("type") in ("GuiMarkdownMessage", "GuiUpdateMessage")
                        and re.search(r"\*\*gated\*\*: \d+ ms", str(m)), timeout=hang)
    finally:
        gated_models.GATE.set()
        if client is not None:
            client.close()
        server.stop()


def test_a_tabs_handlers_run_for_the_visitor_not_for_its_own_assignments():
    """The tab tells its own widget assignments (restoring an address, filling a list) from a visitor's: viser
    calls the callbacks of a value assigned in Python at once with ``event.client`` None (viser 1.1,
    ``_GuiInputHandle.value``), and ``Tab.guarded`` drops those (it used to need a ``_building`` flag)."""
    from types import SimpleNamespace

    import viser

    from affviz.app.tab import Tab

    server = viser.ViserServer(port=0, verbose=False)
    try:
        box = server.gui.add_checkbox("Show mesh", False)
        raw, handled = [], []
        box.on_update(lambda event: raw.append(event.client))
        tab = SimpleNamespace(notify=lambda *a, **k: None, _building=False)
        box.on_update(Tab.guarded(tab, lambda event: handled.append(event)))
        box.value = True                              # an assignment made in Python
        assert raw == [None] and handled == []        # viser's side of the rule, and the tab's
        visitor = SimpleNamespace(client=object(), client_id=1, target=box)   # what viser passes for a browser
        Tab.guarded(tab, lambda event: handled.append(event))(visitor)
        assert handled == [visitor]
    finally:
        server.stop()
