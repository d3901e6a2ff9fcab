"""How long a test waits before it calls something hung.

Wall-clock limits in these tests are there to end a hang, never to check speed (speed is measured by
``affviz bench``, not asserted by tests): a passing run never comes near them, even on a loaded 2-core CI machine,
where a ``timeout=300`` once failed a test that was only slow. Use ``HANG_S`` for a subprocess, a wait on a process,
thread or server, and a polling loop that waits for something that must happen.
"""
from __future__ import annotations

#: Seconds after which a subprocess or a wait is taken to have hung (generous on purpose).
HANG_S = 1800.0

#: The same for one wait in a browser test (a widget, a toast, a still view): shorter than ``HANG_S`` because a
#: broken page makes every later wait of its test run to the limit, yet six times the 30 s that flaked under load.
BROWSER_HANG_S = 180.0
BROWSER_HANG_MS = int(BROWSER_HANG_S * 1000)  # Playwright takes milliseconds
