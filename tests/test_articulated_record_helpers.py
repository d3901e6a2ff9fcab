"""Functions that tests/test_articulated_record.py runs in spawned worker processes: kept in a module that imports
nothing heavy, so a worker starts in a fraction of a second. No tests here."""
from __future__ import annotations

import os


def die_at_trial_1(task):
    """A worker's trial that crashes the process, as a segfault in the engine would."""
    if task[2] == 1:
        os._exit(11)
    return {"trial": task[2]}, None
