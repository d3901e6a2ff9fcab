"""A PIAD release in the browser: interaction images with their boxes, picking one, and uploads good and bad.

The model is ``tests.plugin_models:colour``: a ramp along the axis of the image's dominant colour, and the fixture's
images are plain red, green or blue, so another picture visibly recolours the model pane. Panes, left to right:
ground truth, the model, the model − GT difference.
"""
from __future__ import annotations

import re

import numpy as np

from tests.e2e.browser import changed, drawn_count, element_pixels, image_bytes, load_rgb
from tests.hang import BROWSER_HANG_MS
from tests.plugin_models import image_ramp

GT, MODEL, DIFF = 0, 1, 2


def shown_image(page, by_name):
    """The fixture file behind the "Interaction image" dropdown's current choice."""
    label = page.field("Interaction image").input_value()
    return by_name[label.rsplit(" · ", 1)[1]]


def image_panel(page):
    return page.page.locator("xpath=//p[normalize-space()='image']/following::img[1]")


def test_piad_shows_panes_and_the_interaction_image_with_its_boxes(piad_server, piad_dir, open_page):
    _, by_name = piad_dir
    page = open_page(piad_server)
    img, boxes = page.wait_panes(3, red_in=(GT, MODEL))
    # The class's images for this affordance are listed, this affordance first.
    options = page.options("Interaction image")
    page.page.keyboard.press("Escape")
    assert options and all(re.match(r"\d+\. \w+ · Img_\w+\.jpg$", o) for o in options), options
    aff = page.field("Affordance").input_value()
    assert options[0].split(" · ")[0].split(". ")[1] == aff.replace("_", "")
    # The picture is shown with the subject (blue) and object (orange) boxes drawn on it.
    pic = element_pixels(image_panel(page)).astype(int)
    r, g, b = pic[..., 0], pic[..., 1], pic[..., 2]
    orange = (r > 200) & (g > 100) & (g < 180) & (b < 70)
    blue = (b > 200) & (r < 90) & (g > 80) & (g < 160)
    assert orange.sum() > 30 and blue.sum() > 30
    colour = load_rgb(shown_image(page, by_name)).reshape(-1, 3).mean(axis=0)
    assert (np.abs(pic.reshape(-1, 3) - colour).max(axis=1) < 40).sum() > 100   # and the picture itself


def test_picking_an_interaction_image_recolours_the_model_pane(piad_server, piad_dir, open_page):
    _, by_name = piad_dir
    page = open_page(piad_server)
    before, boxes = page.wait_panes(3, red_in=(GT, MODEL))
    current = image_ramp(load_rgb(shown_image(page, by_name)))
    options = page.options("Interaction image")
    pick = next(o for o in options if image_ramp(load_rgb(by_name[o.rsplit(" · ", 1)[1]])) != current)
    page.choose("Interaction image", pick)
    after = page.wait_change(before, boxes[MODEL], min_pixels=drawn_count(before, boxes[MODEL]) // 4)
    assert changed(before, after, boxes[GT]) == 0


def test_bad_uploads_show_an_error_and_the_page_keeps_working(piad_server, piad_dir, open_page):
    _, by_name = piad_dir
    page = open_page(piad_server)
    before, boxes = page.wait_panes(3, red_in=(GT, MODEL))
    shown = shown_image(page, by_name)

    # Not an image.
    page.upload("Upload image", name="notes.png", content=b"these are my notes, not a picture\n" * 50)
    page.notification("Cannot do that").filter(has_text="notes.png").filter(has_text="is not an image").wait_for()
    page.dismiss_notifications()
    # Over 20 MB (a real PNG header, so only its size is wrong).
    big = image_bytes((0, 0, 255)) + bytes(21 * 2**20)
    page.upload("Upload image", name="huge.png", content=big)
    refused = page.notification("Cannot do that").filter(has_text="huge.png").filter(has_text="20 MB")
    refused.wait_for(timeout=BROWSER_HANG_MS)
    page.dismiss_notifications()
    # Nothing changed: the same picture is chosen and the panes are as they were.
    assert shown_image(page, by_name) == shown
    now = page.wait_stable()
    assert all(changed(before, now, box) == 0 for box in boxes)

    # The page still works: a good upload of another colour is answered.
    current = image_ramp(load_rgb(shown))
    colour = next(c for c in [(230, 30, 30), (30, 210, 30), (30, 30, 230)] if image_ramp(np.array([c])) != current)
    page.upload("Upload image", name="mine.png", content=image_bytes(colour))
    after = page.wait_change(before, boxes[MODEL], min_pixels=drawn_count(before, boxes[MODEL]) // 4)
    assert changed(before, after, boxes[GT]) == 0
    assert page.field("Interaction image").input_value() == "(uploaded image)"
