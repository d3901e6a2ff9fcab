"""Putting dataset- and user-supplied text into the page: escaped, and without the server's filesystem in it.

viser renders ``add_markdown`` content (panel text, tables, modal bodies) as Markdown **with raw HTML**: a class
name like ``<iframe srcdoc="<script>…">`` would run in every tab that shows it. Every string that comes from a
dataset (sample ids, class, affordance and split names, questions), from a visitor (the Author field, typed specs,
search text) or from a model (its name) goes through :func:`md_escape` (or :func:`md_code`) before it is placed in
Markdown. Notification titles and bodies, modal titles, dropdown options, text values and 3D labels are shown by
viser as plain text and must *not* be escaped (they would show ``&lt;``).
"""
from __future__ import annotations

import os
import re
import string

__all__ = ["md_escape", "md_code", "scrub_paths", "clean_name"]

_ENTITIES = {"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;"}
_PUNCT = frozenset(string.punctuation) - set(_ENTITIES)


def md_escape(text: object) -> str:
    """``text`` as Markdown that shows exactly these characters: no HTML, no emphasis, links, code, math or tables.

    ``<``, ``>``, ``&`` and ``"`` become character references, every other ASCII punctuation mark is backslash-
    escaped (CommonMark allows that for all of them), line breaks become spaces (one inline run: no headings,
    lists or table rows can start).
    """
    out = []
    for ch in str(text):
        if ch in _ENTITIES:
            out.append(_ENTITIES[ch])
        elif ch in _PUNCT:
            out.append("\\" + ch)
        elif ch in "\r\n\t\v\f\x85\u2028\u2029":
            out.append(" ")
        elif ord(ch) < 32 or ord(ch) == 127:
            continue  # other control characters: dropped
        else:
            out.append(ch)
    return "".join(out)


def md_code(text: object) -> str:
    """``text`` escaped and shown in a monospace font (for ids); safe in table cells too."""
    return f"<code>{md_escape(text)}</code>"


def clean_name(text: object, *, limit: int = 80) -> str:
    """A typed name for the journal: one line, no parentheses (the connection is recorded in them), at most
    ``limit`` characters."""
    s = re.sub(r"[\x00-\x1f\x7f()\[\]·]", " ", str(text))
    return " ".join(s.split())[:limit].strip()


# An absolute POSIX path: "/" not preceded by a word character, ".", ":", "/" or "~" (so "AUC / aIoU", "a/b",
# "N/A" and "http://" are left alone), followed by at least one non-space character.
_ABS_PATH = re.compile(r"(?<![\w.:/~\\-])/(?=[^\s/])[^\s'\"`,;()\[\]{}<>|]*")


def scrub_paths(text: object, known: dict[str, str] | None = None) -> str:
    """``text`` with the server's filesystem left out, for a message shown in the page.

    ``known``: {absolute folder: what to call it in the page} (the dataset's root → its name, the folders the
    operator allowed models from → the names given on the command line); any other absolute path becomes ``…``.
    """
    s = str(text)
    for folder, shown in sorted((known or {}).items(), key=lambda kv: -len(kv[0])):
        folder = folder.rstrip(os.sep) or os.sep
        s = re.sub(re.escape(folder) + r"(?=[/\s'\"`,;:()\]]|$)", _literally(shown), s)
    return _ABS_PATH.sub("…", s)


def _literally(text: str):
    """A ``re.sub`` replacement that inserts ``text`` as it is (a replacement string would read its backslashes)."""
    return lambda _match: text
