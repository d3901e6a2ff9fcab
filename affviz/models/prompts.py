"""Text prompts of the Point Cloud Affordance Highlighter: the paper's three strategies as an editable template table.

What the paper gives (§4.2-4.4, §5.3) — three strategies, with these exact prompts:

* **basic** — "A 3D render of a gray Knife with highlighted cut regions." (knife / cut), "A 3D render of a gray door
  with highlighted {affordance_type} regions." (door / openable, pushable, pull), "A 3D render of a gray
  {shape_class} with highlighted contain regions." (bottle, vase, bowl / contain);
* **action** — "A 3D render indicating the parts of the gray knife that can be used to cut.", "... of the gray
  {shape_class} that can be used to contain.", and for the LiDAR chair "... of the gray chair that can be used to
  sit.";
* **affordance-specific** — written per affordance: *cut* "A 3D render of a gray knife with highlighted regions
  showing the sharp blade edge and cutting tip, emphasizing the main cutting surface and pointed end.", *openable*
  "A 3D render of a gray door with highlighted hinge regions and handle areas that enable opening movement.",
  *pushable* "... with highlighted flat surface regions designed for pushing.", *pull* "... with highlighted regions
  showing handles, grip spots, or edges used for pulling.", *contain* "A 3D render of a gray {shape_class}
  highlighting the internal cavity or surface regions designed for containing objects.".

What affviz chose:

* Templates take ``{shape}`` (the object class, lower case, ``_`` as space), ``{affordance}`` (the affordance's word
  as 3D AffordanceNet spells its labels — "openable", "pushable", "pull", "cut", which is what the paper's door
  prompts put in ``{affordance_type}``) and ``{verb}`` (the canonical affviz name, a verb: "open", "cut", "sit").
  With these, every prompt above comes out word for word (the paper's one capital "Knife" is lower case here: CLIP's
  tokenizer lower-cases anyway). The affordance-specific prompts of the door and the knife name their object; the
  table writes ``{shape}`` there, so they read exactly as the paper's for ``door`` / ``knife``.
* The paper writes affordance-specific prompts only for cut, open, push, pull and contain. For other affordances
  that strategy has no template (:meth:`PromptTable.strategies` leaves it out; asking for it raises with the row to
  add) — affviz does not invent them. ``wrap_grasp`` -> verb "wrap-grasp" and ``lay`` -> "lay on" are our choices.
* The user edits the table with a JSON or CSV file (:func:`load_prompt_table`; its rows replace or add to the
  defaults, :func:`write_prompt_table` writes the defaults as a starting point). CSV: a header
  ``affordance,strategy,template``, one row per template; ``affordance`` ``*`` is the default for every affordance;
  strategy ``verb`` / ``word`` sets an affordance's ``{verb}`` / ``{affordance}``. JSON: ``{"templates": {"*":
  {"basic": ...}, "cut": {"affordance_specific": ...}}, "verbs": {...}, "words": {...}}``. Affordance names are
  matched through :func:`affviz.core.affordances.canonical` ("openable" is "open"); unknown names (a user's own
  question, e.g. "hang") are used as written.
"""
from __future__ import annotations

import csv
import io
import json
import os
import string
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from affviz.core.affordances import canonical
from affviz.core.errors import AffvizError

__all__ = ["STRATEGIES", "PLACEHOLDERS", "PromptTable", "default_prompt_table", "load_prompt_table",
           "write_prompt_table", "make_prompt"]

STRATEGIES = ("basic", "action", "affordance_specific")
PLACEHOLDERS = frozenset({"shape", "affordance", "verb"})
ANY = "*"
_STRATEGY_ALIASES = {"affordance-specific": "affordance_specific", "specific": "affordance_specific",
                     "affordance specific": "affordance_specific"}

_PAPER_TEMPLATES: dict[tuple[str, str], str] = {
    (ANY, "basic"): "A 3D render of a gray {shape} with highlighted {affordance} regions.",
    (ANY, "action"): "A 3D render indicating the parts of the gray {shape} that can be used to {verb}.",
    ("cut", "affordance_specific"): "A 3D render of a gray {shape} with highlighted regions showing the sharp blade "
                                    "edge and cutting tip, emphasizing the main cutting surface and pointed end.",
    ("open", "affordance_specific"): "A 3D render of a gray {shape} with highlighted hinge regions and handle areas "
                                     "that enable opening movement.",
    ("push", "affordance_specific"): "A 3D render of a gray {shape} with highlighted flat surface regions designed "
                                     "for pushing.",
    ("pull", "affordance_specific"): "A 3D render of a gray {shape} with highlighted regions showing handles, grip "
                                     "spots, or edges used for pulling.",
    ("contain", "affordance_specific"): "A 3D render of a gray {shape} highlighting the internal cavity or surface "
                                        "regions designed for containing objects.",
}
# {affordance}: 3D AffordanceNet's label spelling where it differs from the canonical name (the paper's door prompts).
_WORDS = {"open": "openable", "push": "pushable", "sit": "sittable", "lay": "layable", "pour": "pourable"}
# {verb}: the canonical name unless it does not read as "can be used to VERB" (our choice).
_VERBS = {"wrap_grasp": "wrap-grasp", "lay": "lay on"}


def _key(affordance: str) -> str:
    name = str(affordance).strip()
    if name == ANY:
        return ANY
    return canonical(name) or name.lower()


def _strategy(name: str, *, file=None, entry=None) -> str:
    key = str(name).strip().lower()
    key = _STRATEGY_ALIASES.get(key, key)
    if key not in STRATEGIES:
        raise AffvizError(f"unknown prompt strategy {name!r}", file=file, entry=entry,
                          fix=f"use one of {', '.join(STRATEGIES)}")
    return key


def _check_template(template: object, *, file=None, entry=None) -> str:
    if not isinstance(template, str) or not template.strip():
        raise AffvizError("the prompt template is empty", file=file, entry=entry,
                          fix="write the prompt, e.g. 'A 3D render of a gray {shape} with highlighted {affordance} "
                              "regions.'")
    try:
        fields = [f for _, f, _, _ in string.Formatter().parse(template) if f is not None]
    except ValueError as exc:
        raise AffvizError(f"the prompt template has unbalanced braces ({exc})", file=file, entry=entry,
                          fix="write {shape}, {affordance} or {verb}; a literal brace is {{ or }}") from exc
    bad = [f for f in fields if f not in PLACEHOLDERS]
    if bad:
        raise AffvizError(f"the prompt template uses unknown placeholder(s) {', '.join('{' + b + '}' for b in bad)}",
                          file=file, entry=entry, fix="use only {shape}, {affordance} and {verb}")
    return template.strip()


@dataclass(frozen=True)
class PromptTable:
    """Templates per (affordance or ``*``, strategy), and the ``{affordance}`` words and ``{verb}`` verbs."""

    templates: Mapping[tuple[str, str], str]
    words: Mapping[str, str] = field(default_factory=dict)
    verbs: Mapping[str, str] = field(default_factory=dict)

    def template(self, affordance: str, strategy: str) -> str:
        key, strat = _key(affordance), _strategy(strategy)
        found = self.templates.get((key, strat)) or self.templates.get((ANY, strat))
        if found is None:
            raise AffvizError(f"no {strat} prompt for the affordance {key!r} (the paper writes affordance-specific "
                              f"prompts only for {', '.join(sorted(a for a, s in _PAPER_TEMPLATES if a != ANY))})",
                              fix=f"choose another strategy ({', '.join(self.strategies(key)) or 'none'}) or add the "
                                  f"row '{key},{strat},A 3D render of a gray {{shape}} ...' to a prompt file "
                                  "(--prompts FILE)")
        return found

    def strategies(self, affordance: str) -> list[str]:
        """The strategies that have a template for ``affordance``, in the paper's order."""
        key = _key(affordance)
        return [s for s in STRATEGIES if (key, s) in self.templates or (ANY, s) in self.templates]

    def word(self, affordance: str) -> str:
        key = _key(affordance)
        return self.words.get(key, key.replace("_", " "))

    def verb(self, affordance: str) -> str:
        key = _key(affordance)
        return self.verbs.get(key, key.replace("_", " "))

    def prompt(self, affordance: str, shape: str | None, strategy: str = "basic") -> str:
        """The prompt for ``affordance`` on an object of class ``shape`` (None or empty: "object")."""
        if not str(affordance).strip() or str(affordance).strip() == ANY:
            raise AffvizError("no affordance given for the prompt", fix="name the affordance to highlight, e.g. cut")
        shape_text = " ".join(str(shape or "").replace("_", " ").split()).lower() or "object"
        return self.template(affordance, strategy).format(shape=shape_text, affordance=self.word(affordance),
                                                          verb=self.verb(affordance))

    def rows(self) -> list[tuple[str, str, str]]:
        """``(affordance, strategy, text)`` for every entry, ``verb`` / ``word`` rows included (the CSV layout)."""
        out = [(a, s, t) for (a, s), t in sorted(self.templates.items(),
                                                   key=lambda kv: (kv[0][0] != ANY, kv[0][0],
                                                                   STRATEGIES.index(kv[0][1])))]
        out += [(a, "word", w) for a, w in sorted(self.words.items())]
        out += [(a, "verb", v) for a, v in sorted(self.verbs.items())]
        return out


def default_prompt_table() -> PromptTable:
    """The paper's templates (see the module docstring)."""
    return PromptTable(dict(_PAPER_TEMPLATES), dict(_WORDS), dict(_VERBS))


def make_prompt(affordance: str, shape: str | None, strategy: str = "basic", table: PromptTable | None = None) -> str:
    """Shorthand for ``(table or default_prompt_table()).prompt(affordance, shape, strategy)``."""
    return (table or default_prompt_table()).prompt(affordance, shape, strategy)


def _merge(base: PromptTable, rows: list[tuple[str, str, object, object]], file: Path) -> PromptTable:
    templates, words, verbs = dict(base.templates), dict(base.words), dict(base.verbs)
    for affordance, strategy, text, entry in rows:
        if not isinstance(affordance, str) or not affordance.strip():
            raise AffvizError("the affordance is empty", file=file, entry=entry,
                              fix="name an affordance (e.g. cut) or * for every affordance")
        key = _key(affordance)
        kind = str(strategy).strip().lower()
        if kind in ("verb", "word"):
            if key == ANY or not isinstance(text, str) or not text.strip():
                raise AffvizError(f"a {kind} row needs an affordance (not *) and a non-empty {kind}", file=file,
                                  entry=entry, fix=f"e.g. 'lay,{kind},lie on'")
            (verbs if kind == "verb" else words)[key] = " ".join(text.split())
            continue
        strat = _strategy(kind, file=file, entry=entry)
        templates[(key, strat)] = _check_template(text, file=file, entry=entry)
    return PromptTable(templates, words, verbs)


def load_prompt_table(path: str | os.PathLike | None = None, base: PromptTable | None = None) -> PromptTable:
    """The default table (or ``base``) with the rows of the user's JSON or CSV file at ``path`` on top.

    ``path`` None: the defaults. Raises :class:`AffvizError` naming the file, the entry and the fix.
    """
    table = base or default_prompt_table()
    if path is None or str(path) == "":
        return table
    file = Path(path).expanduser()
    if not file.is_file():
        raise AffvizError("the prompt file does not exist" if not file.exists() else "the prompt file is not a file",
                          file=file, fix="give a .json or .csv prompt file (affviz can write the defaults as one)")
    try:
        text = file.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise AffvizError(f"the prompt file cannot be read ({exc})", file=file, fix="save it as UTF-8 text") from exc
    suffix = file.suffix.lower()
    rows: list[tuple[str, str, object, object]] = []
    if suffix == ".json":
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise AffvizError(f"the prompt file is not valid JSON ({exc})", file=file,
                              fix='write {"templates": {"*": {"basic": "A 3D render of ..."}}}') from exc
        if not isinstance(data, dict) or not set(data) <= {"templates", "verbs", "words"}:
            raise AffvizError("the prompt file must be a JSON object with keys templates, verbs and/or words",
                              file=file, fix='e.g. {"templates": {"cut": {"affordance_specific": "..."}}, '
                                             '"verbs": {"lay": "lie on"}}')
        templates = data.get("templates", {})
        if not isinstance(templates, dict):
            raise AffvizError("'templates' must map affordance -> {strategy: template}", file=file,
                              entry="templates", fix='e.g. {"*": {"basic": "..."}}')
        for aff, per in templates.items():
            if not isinstance(per, dict):
                raise AffvizError("must map strategy -> template", file=file, entry=f"templates.{aff}",
                                  fix='e.g. {"basic": "A 3D render of a gray {shape} ..."}')
            rows += [(aff, strat, tpl, f"templates.{aff}.{strat}") for strat, tpl in per.items()]
        for kind in ("verbs", "words"):
            extra = data.get(kind, {})
            if not isinstance(extra, dict):
                raise AffvizError(f"'{kind}' must map affordance -> text", file=file, entry=kind)
            rows += [(aff, kind[:-1], val, f"{kind}.{aff}") for aff, val in extra.items()]
    elif suffix == ".csv":
        reader = csv.reader(io.StringIO(text))
        header = [h.strip().lower() for h in next(reader, [])]
        if header != ["affordance", "strategy", "template"]:
            raise AffvizError("the prompt CSV needs the header affordance,strategy,template", file=file, entry="line 1",
                              fix="write 'affordance,strategy,template' as its first line")
        for line_no, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != 3:
                raise AffvizError(f"expected 3 columns, got {len(row)}", file=file, entry=f"line {line_no}",
                                  fix="quote a template that contains a comma: \"A 3D render ..., ...\"")
            rows.append((row[0], row[1], row[2], f"line {line_no}"))
    else:
        raise AffvizError(f"unknown prompt file type {file.suffix or '(none)'}", file=file,
                          fix="use a .json or .csv file")
    return _merge(table, rows, file)


def write_prompt_table(path: str | os.PathLike, table: PromptTable | None = None) -> Path:
    """Write ``table`` (default: the paper's) as ``.json`` or ``.csv`` for the user to edit; returns the path."""
    table = table or default_prompt_table()
    file = Path(path)
    suffix = file.suffix.lower()
    if suffix == ".json":
        templates: dict[str, dict[str, str]] = {}
        for (aff, strat), tpl in table.templates.items():
            templates.setdefault(aff, {})[strat] = tpl
        data = {"templates": templates, "verbs": dict(table.verbs), "words": dict(table.words)}
        file.write_text(json.dumps(data, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
    elif suffix == ".csv":
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(["affordance", "strategy", "template"])
        writer.writerows(table.rows())
        file.write_text(buf.getvalue(), encoding="utf-8")
    else:
        raise AffvizError(f"unknown prompt file type {file.suffix or '(none)'}", file=file,
                          fix="use a .json or .csv file")
    return file
