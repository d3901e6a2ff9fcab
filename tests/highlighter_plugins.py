"""Highlighter plugins for the tests (``--model tests.highlighter_plugins:quick``): the real ``highlighter`` factory
with a CLIP from ``$AFFVIZ_CLIP`` (a random-weight folder the test wrote, see
:func:`affviz.benchmarks.fixtures.write_clip_folder`) and a few small steps, so a whole run takes seconds."""
from __future__ import annotations

from affviz.models.highlighter import create


def quick(checkpoint=None, **options):
    """The highlighter with 6 steps at 64 x 64 pixels, 2 views x 1 augmentation, reporting every 2 steps."""
    options = {"steps": 6, "size": 64, "views": 2, "augs": 1, "report_every": 2, **options}
    return create(checkpoint, **options)


def slow(checkpoint=None, **options):
    """The highlighter with 400 steps at 64 x 64 pixels, reporting every 2: a run a browser test can watch and stop."""
    options = {"steps": 400, "size": 64, "views": 2, "augs": 1, "report_every": 2, **options}
    return create(checkpoint, **options)
