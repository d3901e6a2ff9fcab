"""Any registered model or prediction folder can be a pane: given on the command line or added from the page."""
from __future__ import annotations

import subprocess
import sys

import pytest

from tests.e2e.browser import AffvizServer, drawn_count, reddish
from tests.hang import BROWSER_HANG_MS, BROWSER_HANG_S, HANG_S
from tests.e2e.conftest import QUESTION_MODEL


@pytest.fixture(scope="module")
def saved_height(laso_dir, tmp_path_factory):
    """``affviz predict`` of the height model on the LASO fixture: a prediction folder."""
    out = tmp_path_factory.mktemp("pred") / "height-saved"
    r = subprocess.run([sys.executable, "-m", "affviz", "predict", str(laso_dir), "--model",
                        "tests.plugin_models:height", "--out", str(out)],
                       capture_output=True, text=True, timeout=HANG_S)
    assert r.returncode == 0, r.stderr
    return out


def test_prediction_folder_on_the_command_line_is_a_pane(start_server, laso_dir, saved_height, open_page):
    server = start_server(laso_dir, [str(saved_height)])
    page = open_page(server)
    img, boxes = page.wait_panes(3, red_in=(0, 1))      # GT, the saved predictions, their difference
    assert reddish(img, boxes[1]) > drawn_count(img, boxes[1]) // 10
    page.page.get_by_text("height-saved").first.wait_for()
    # Browsing on: the next sample's saved prediction is shown too.
    page.click("Next sample")
    page.wait_sample_text(r"Sample 2 of \d+")
    img2, boxes2 = page.wait_panes(3, red_in=(0, 1))
    assert reddish(img2, boxes2[1]) > 0


@pytest.fixture
def allowing_server(laso_dir, saved_height):
    """A server that lets the page add prediction folders from the one holding ``saved_height``."""
    server = AffvizServer(laso_dir, [QUESTION_MODEL], extra_args=("--allow-add-model", str(saved_height.parent)))
    yield server
    server.stop()


def test_models_added_from_the_page_become_panes(allowing_server, saved_height, open_page):
    server = allowing_server
    page = open_page(server)
    page.wait_panes(3, red_in=(0, 1))                    # GT, question model, difference
    page.page.get_by_text("Add a model", exact=True).click()
    assert "(folder or module:factory below)" in page.options("Model")
    page.choose("Model", "(folder or module:factory below)")
    page.type_into("Checkpoint / folder", str(saved_height))
    page.click("Add model")
    page.notification("Model added").wait_for(timeout=BROWSER_HANG_MS)
    page.dismiss_notifications()
    img, boxes = page.wait_panes(4, red_in=(0, 1, 2), timeout=BROWSER_HANG_S)
    assert reddish(img, boxes[2]) > drawn_count(img, boxes[2]) // 10
    # A registered model by name: the built-in question model of affviz itself.
    options = page.options("Model")
    assert "default-text" in options and "default-image" in options
    page.choose("Model", "default-text")
    page.type_into("Checkpoint / folder", "")
    page.click("Add model")
    page.notification("Model added").wait_for(timeout=BROWSER_HANG_MS)
    page.dismiss_notifications()
    page.wait_panes(5, timeout=BROWSER_HANG_S)
    # A second tab of the same server offers the added models too.
    other = open_page(server)
    other.wait_panes(5)
