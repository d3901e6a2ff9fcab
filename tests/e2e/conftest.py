"""Browser tests: the real ``affviz serve`` process, driven by Debian Chromium through Playwright.

Every test here is skipped, with the reason, when Chromium (``/usr/bin/chromium``, or ``$AFFVIZ_CHROMIUM``) or the
Playwright package is missing; CI installs both.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from PIL import Image

from tests.e2e.browser import CHROMIUM, CHROMIUM_ARGS, AffvizPage, AffvizServer
from tests.fixtures import laso as fx_laso
from tests.fixtures import piad as fx_piad

QUESTION_MODEL = "tests.plugin_models:question"
COLOUR_MODEL = "tests.plugin_models:colour"
# PIAD's interaction images are recoloured so the colour model (axis = dominant channel) answers differently.
PRIMARIES = [(225, 40, 40), (40, 200, 40), (40, 60, 225)]


def _missing() -> str | None:
    if not CHROMIUM.exists():
        return f"browser tests need Debian Chromium at {CHROMIUM} (apt-get install chromium; or set AFFVIZ_CHROMIUM)"
    if importlib.util.find_spec("playwright") is None:
        return "browser tests need the playwright package (pip install -e .[test]); no `playwright install` needed"
    return None


@pytest.fixture(scope="session", autouse=True)
def _browser_available():
    reason = _missing()
    if reason:
        pytest.skip(reason)


@pytest.fixture(scope="session")
def browser(_browser_available):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="session")
def laso_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("e2e") / "laso"
    fx_laso.make_laso(root)
    return root


@pytest.fixture(scope="session")
def piad_dir(tmp_path_factory) -> tuple[Path, dict[str, Path]]:
    """A PIAD release whose images are plain red, green and blue (in list order); also {image file name: path}."""
    fx = fx_piad.build_piad(tmp_path_factory.mktemp("e2e") / "piad")
    by_name = {}
    for paths in fx.images.values():
        for k, path in enumerate(paths):
            Image.new("RGB", (32, 24), PRIMARIES[k % 3]).save(path, format="JPEG", quality=95)
            by_name[path.name] = path
    return fx.root, by_name


@pytest.fixture(scope="session")
def start_server():
    """``start_server(dataset, models)``: a running ``affviz serve`` (one per dataset and models, for the session)."""
    running: dict[tuple, AffvizServer] = {}

    def start(dataset: Path, models: list[str]) -> AffvizServer:
        key = (str(dataset), tuple(models))
        if key not in running or not running[key].alive():
            running[key] = AffvizServer(dataset, models)
        return running[key]

    yield start
    for s in running.values():
        s.stop()


@pytest.fixture
def laso_server(start_server, laso_dir) -> AffvizServer:
    return start_server(laso_dir, [QUESTION_MODEL])


@pytest.fixture
def piad_server(start_server, piad_dir) -> AffvizServer:
    return start_server(piad_dir[0], [COLOUR_MODEL])


@pytest.fixture
def open_page(browser):
    """``open_page(server, panes=3)``: a fresh tab, toast closed, first sample shown (with ``panes`` panes drawn).

    After the test every server it used must still be running, with no traceback printed during the test."""
    pages: list[AffvizPage] = []
    servers: dict[int, tuple[AffvizServer, int]] = {}

    def open_(server: AffvizServer, **kw) -> AffvizPage:
        servers.setdefault(id(server), (server, len(server.tracebacks())))
        page = AffvizPage(browser, server, **kw)
        pages.append(page)
        return page

    yield open_
    for p in pages:
        p.close()
    for server, before in servers.values():
        assert server.alive(), f"the server stopped:\n{server.output[-3000:]}"
        new = server.tracebacks()[before:]
        assert not new, "the server printed a traceback:\n" + "\n".join(new)


@pytest.fixture
def serve():
    """``serve(root, *args, models=(QUESTION_MODEL,))``: an ``affviz serve`` of the test's own, stopped after the test
    (no traceback allowed)."""
    running: list[AffvizServer] = []

    def start(root: Path, *args: str, models=(QUESTION_MODEL,)) -> AffvizServer:
        s = AffvizServer(root, list(models), extra_args=tuple(args))
        running.append(s)
        return s

    yield start
    for s in running:
        tracebacks = s.tracebacks()
        s.stop()
        assert not tracebacks, "the server printed a traceback:\n" + "\n".join(tracebacks)
