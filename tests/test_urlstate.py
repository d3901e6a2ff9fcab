"""The view in the page's address: what is read from a query string, and the widget that writes it (no injection)."""
from __future__ import annotations

import json
from html.parser import HTMLParser

from affviz.app.urlstate import MAX_VALUE, page_html, read_view

HOSTILE = ['"><script>alert(1)</script>', "'; alert(2); '", "</script><img src=x onerror=alert(3)>", "a&b=c#d",
           "\u2028\u2029", "&quot;&#39;"]


class _Tags(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags: list[tuple[str, dict]] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))


def _parse(markup: str) -> list[tuple[str, dict]]:
    p = _Tags()
    p.feed(markup)
    p.close()
    return p.tags


def test_read_view_keeps_only_the_view_keys_and_sane_values():
    view = read_view("?token=secret&sample=mug%201&aff=grasp&model=a&model=&diff=1&other=x&split="
                     + "x" * (MAX_VALUE + 1) + "&class=%00bad")
    assert view == {"sample": ["mug 1"], "aff": ["grasp"], "model": ["a", ""], "diff": ["1"]}
    assert read_view("") == {}
    assert read_view("&" * 500) == {}   # too many fields: nothing, no error


def test_the_widget_carries_hostile_values_as_data_only():
    pairs = [("sample", v) for v in HOSTILE] + [("aff", v) for v in HOSTILE]
    markup = page_html(pairs=pairs)
    tags = _parse(markup)
    assert [t for t, _ in tags] == ["img"], markup   # one element: nothing broke out of the attribute
    attrs = tags[0][1]
    assert set(attrs) == {"src", "alt", "hidden", "data-affviz", "onerror"}
    assert json.loads(attrs["data-affviz"])["pairs"] == [list(p) for p in pairs]
    # The handler is the same constant code whatever the values.
    assert attrs["onerror"] == _parse(page_html(pairs=[("sample", "mug")]))[0][1]["onerror"]
    assert "\u2028" not in markup and "<script" not in markup
