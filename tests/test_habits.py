"""The test suite's own habits: limits on waits are hang guards from tests/hang.py, and the markers are sound."""
from __future__ import annotations

import ast
from pathlib import Path
from types import SimpleNamespace

from tests import conftest

TESTS = Path(__file__).parent

# Short limits that are probes, not waits for something that must happen: (file, line text) -> why.
PROBES = {
    ("tests/test_default_models.py", 'return subprocess.run([exe, "-n", "true"], capture_output=True, timeout=10)'):
        "checks whether a sandbox tool works at all",
    ("tests/e2e/browser.py", 'notes.first.locator("button").click(timeout=1000)'):
        "one try of a retry loop bounded by BROWSER_HANG_S (a message may close by itself meanwhile)",
    ("tests/e2e/browser.py", 'toast.wait_for(state="visible", timeout=5000)'):
        "a toast that only software WebGL shows: no toast is a pass",
    ("tests/test_serve.py", 'with urllib.request.urlopen(f"http://127.0.0.1:{m.group(1)}/", timeout=5) as r:'):
        "one try of a retry loop bounded by HANG_S",
    ("tests/fixtures/security.py", "self.proc.wait(timeout=10)"): "teardown: terminate, then kill",
    ("tests/fixtures/security.py", "self._pump.join(timeout=5)"): "teardown of a daemon reader thread",
    ("tests/e2e/browser.py", "self.proc.wait(timeout=10)"): "teardown: terminate, then kill",
    ("tests/e2e/browser.py", "self._pump.join(timeout=5)"): "teardown of a daemon reader thread",
}


def literal_timeouts() -> list[tuple[str, int, str]]:
    """Every ``timeout=<number>`` / ``open_timeout=<number>`` argument in the tests: (file, line, its text)."""
    found = []
    for path in sorted(TESTS.rglob("*.py")):
        text = path.read_text(encoding="utf-8")
        lines = text.splitlines()
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.keyword) and node.arg in ("timeout", "open_timeout") \
                    and isinstance(node.value, ast.Constant) and isinstance(node.value.value, (int, float)):
                rel = path.relative_to(TESTS.parent).as_posix()
                found.append((rel, node.value.lineno, lines[node.value.lineno - 1].strip()))
    return found


def test_waits_use_the_hang_limits_not_literal_seconds():
    unexplained = [(f, n, line) for f, n, line in literal_timeouts()
                   if not any(f == pf and line.startswith(pl) for pf, pl in PROBES)]
    assert not unexplained, ("a literal limit on a wait: use tests.hang.HANG_S / BROWSER_HANG_MS (a hang guard, "
                             f"not a speed check), or list it in PROBES with why: {unexplained}")


def test_every_probe_listed_still_exists():
    present = {(f, line) for f, _, line in literal_timeouts()}
    missing = [k for k in PROBES if not any(f == k[0] and line.startswith(k[1]) for f, line in present)]
    assert not missing, missing


def test_slow_list_names_existing_tests():
    assert conftest.SLOW and not conftest._stale(TESTS.parent)


def test_browser_tests_are_marked_e2e_and_slow_and_the_listed_ones_slow():
    class Item:
        def __init__(self, path: Path, nodeid: str):
            self.path, self.nodeid, self.marks = path, nodeid, []

        def add_marker(self, mark) -> None:
            self.marks.append(mark.name)

    slow = sorted(conftest.SLOW)[0]
    items = [Item(TESTS / "e2e" / "test_panes.py", "tests/e2e/test_panes.py::test_anything"),
             Item(TESTS.parent / slow.split("::")[0], slow + "[a-parameter]"),
             Item(TESTS / "test_store.py", "tests/test_store.py::test_anything")]
    conftest.pytest_collection_modifyitems(SimpleNamespace(rootpath=TESTS.parent), items)
    assert [i.marks for i in items] == [["e2e", "slow"], ["slow"], []]   # `-m "not slow"` is the fast loop
