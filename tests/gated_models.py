"""A plugin model (``tests.gated_models:gated``) whose loading waits until a test sets ``GATE``: the server tests
use it to see what the page shows while a model is still loading."""
import threading

import numpy as np

from tests.hang import HANG_S

GATE = threading.Event()


class GatedModel:
    """Scores each point by its normalised height (as ``tests.plugin_models:height``), once it has loaded."""

    name = "gated"
    inputs = frozenset({"text"})

    def predict(self, points, *, text=None, image=None, boxes=None, knowledge=None, seed=0):
        z = np.asarray(points, dtype=np.float64)[:, 2]
        return ((z - z.min()) / (np.ptp(z) + 1e-12)).astype(np.float32)


def gated(**kwargs):
    if not GATE.wait(HANG_S):
        raise RuntimeError("the test never let the gated model load")
    return GatedModel()
