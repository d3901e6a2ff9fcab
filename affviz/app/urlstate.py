"""The view in the page's address: ``?sample=…&aff=…&split=…&model=…&diff=1``, so a reload or a shared link opens it.

Reading: viser 1.1's page opens its websocket without the page's query string, so each tab's page reports the
address it was opened with (a GET of ``access.PAGE_REPORT_PATH`` with a per-tab secret, answered by the access
guard).
Writing: viser's Html widget sets ``innerHTML``; an ``<img>`` that fails to load runs its ``onerror`` handler, which
rewrites the address with ``history.replaceState``. The handler's code is one constant string; the values travel as
JSON in a ``data-`` attribute (HTML-escaped) and are read with ``JSON.parse``, so no sample id or affordance name,
whatever characters it holds, can become code. Parameters this module does not own (``token``, ``fixedDpr``) stay.
"""
from __future__ import annotations

import html
import json
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING
from urllib.parse import parse_qs

if TYPE_CHECKING:
    from affviz.app.executor import TabExecutor
    from affviz.app.server import App

KEYS = ("sample", "aff", "split", "class", "model", "diff", "argmax")
MAX_VALUE = 400          # longer values in a typed address are dropped, not shown or looked up

# Runs in the page. ``this`` is the <img>; ``report`` asks the server to read the address, ``pairs`` rewrites it.
# Inside an inline handler bare names resolve on the element and the document first (``URL`` is document.URL,
# a string), hence ``window.``. viser's client rewrites the address when it connects, percent-decoding every value
# (``a%26b`` becomes ``a&b``), so the first report of a page reads the address it was opened with (its navigation
# entry) and a later one (a reconnect) the last address written here (``window.__affvizView``); a '#' that
# rewrite made of a value is dropped. Every report of one tab carries the address read at its first report
# (``window.__affvizOpened[report]``): reports travel on parallel connections, and the one the server takes (the
# first to arrive) must not be an address this tab wrote since, or the view would jump back to it.
_HANDLER = (
    "this.onerror=null;var v=JSON.parse(this.getAttribute('data-affviz'));"
    "if(v.report){var o=window.__affvizOpened=window.__affvizOpened||{};"
    "if(!(v.report in o)){var n=window.performance.getEntriesByType('navigation')[0];"
    "o[v.report]=new window.URL(window.__affvizView||(n&&n.name)||window.location.href).search;}"
    "window.fetch(v.report+encodeURIComponent(o[v.report]),{credentials:'same-origin'}).catch(function(){});}"
    "if(v.pairs){var u=new window.URL(window.location.href);v.keys.forEach(function(k){u.searchParams.delete(k);});"
    "v.pairs.forEach(function(p){u.searchParams.append(p[0],p[1]);});u.hash='';"
    "window.__affvizView=u.toString();window.history.replaceState(window.history.state,'',u.toString());}"
)


def read_view(query: str) -> dict[str, list[str]]:
    """The view parameters of a page's query string (``?`` optional): {key: values}; other keys and over-long or
    control-character values are left out."""
    try:
        parsed = parse_qs(query.lstrip("?"), keep_blank_values=True, max_num_fields=100)
    except ValueError:
        return {}
    view = {}
    for key in KEYS:
        values = [v for v in parsed.get(key, []) if len(v) <= MAX_VALUE and v.isprintable()]
        if values:
            view[key] = values
    return view


def page_html(*, pairs: list[tuple[str, str]] | None = None, report: str | None = None) -> str:
    """The hidden widget's content: report the address to ``report`` and/or replace the view parameters with
    ``pairs``."""
    data = json.dumps({"keys": KEYS, "pairs": pairs, "report": report}, ensure_ascii=True)
    return (f'<img src="data:," alt="" hidden data-affviz="{html.escape(data, quote=True)}" '
            f'onerror="{html.escape(_HANDLER, quote=True)}">')


class PageUrl:
    """One tab's address: restores the view the page reports it was opened with, and keeps the address in step.

    The tab shows its default view at once (a client without a page, such as a script, never reports); when the
    page reports an address with a view, ``restore(view)`` shows that view, on the tab's executor. Until the report
    has come, every widget update asks for it again, so a page that drew several updates at once still sends it.
    """

    def __init__(self, gui, app: App, restore: Callable[[dict[str, list[str]]], None], executor: TabExecutor):
        self._app = app
        self._restore = restore
        self._executor = executor
        self._lock = threading.RLock()   # restoring writes the address
        self._written: list[tuple[str, str]] | None = None
        self._reported = False
        self._tab = app.expect_page_report(self._on_report)
        from affviz.app.access import PAGE_REPORT_PATH

        self._report_url = f"{PAGE_REPORT_PATH}?tab={self._tab}&q="
        self.widget = gui.add_html(page_html(report=self._report_url), order=1e9)

    def _on_report(self, query: str) -> None:
        """Runs on viser's event loop: restoring reads files and draws, so it goes to the tab's executor."""
        self._reported = True
        if not self._executor.stopping:
            self._executor.submit(self._apply, query)

    def _apply(self, query: str) -> None:
        """Runs on the tab's executor."""
        with self._lock:
            self._written = None
            self._restore(read_view(query))

    def write(self, pairs: list[tuple[str, str]]) -> None:
        """Put the view into the page's address (nothing is sent when it is already there)."""
        with self._lock:
            if pairs == self._written:
                return
            self._written = list(pairs)
            self.widget.content = page_html(pairs=self._written,
                                            report=None if self._reported else self._report_url)

    def close(self) -> None:
        self._app.forget_page_report(self._tab)
