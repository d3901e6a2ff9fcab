"""The specs live in docs/: no file cites one outside the repository, and every citation and link lands somewhere."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"
SOURCES = sorted(p for folder in ("affviz", "tests", "benchmarks", "examples", "scripts", "docs")
                 for p in (REPO / folder).rglob("*") if p.suffix in (".py", ".md"))
SOURCES = [p for p in SOURCES if p != Path(__file__).resolve()] + [REPO / "README.md", REPO / "pyproject.toml"]
# "docs/formats.md §6", "formats.md §2", "[docs/models.md](docs/models.md) §4"
CITATION = re.compile(r"(?:docs/)?\b([a-z][a-z-]*)\.md(?:\]\([^)]*\))?\s*§(\d+)")
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def headings(path: Path) -> list[str]:
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)   # a '#' in a code block is no heading
    return [m.group(1) for m in re.finditer(r"^#{1,6} (.+)$", text, re.M)]


def test_no_file_cites_a_spec_outside_the_repository():
    stale = [f"{p.relative_to(REPO)}:{i}" for p in SOURCES for i, line in enumerate(p.read_text().splitlines(), 1)
             if "../shared" in line or re.search(r"\b(FORMATS|MODELS)\.md", line)]
    assert not stale, f"cite docs/formats.md or docs/models.md instead: {stale}"


def test_every_section_citation_names_a_numbered_section():
    cited = [(p, doc, int(n)) for p in SOURCES for doc, n in CITATION.findall(p.read_text())]
    assert len({doc for _, doc, _ in cited}) >= 2   # both specs are cited
    for path, doc, number in cited:
        target = DOCS / f"{doc}.md"
        assert target.is_file(), f"{path.relative_to(REPO)} cites {doc}.md, which is not in docs/"
        assert any(h.startswith(f"{number}. ") for h in headings(target)), \
            f"{path.relative_to(REPO)} cites {doc}.md §{number}: no heading '{number}. ...' there"


def test_the_names_listed_in_formats_md_are_the_readers_own():
    from affviz.core.affordances import ALIASES, CANONICAL
    from affviz.formats import affordancenet, laso, piad, piadv2

    text = " ".join((DOCS / "formats.md").read_text().split())   # line breaks inside a list are spaces
    for name, names in [("LASO classes", laso.CLASSES), ("LASO affordances", laso.AFFORDANCES),
                        ("PIAD score columns", piad.COLUMNS), ("PIAD seen classes", piad.SEEN_CLASSES),
                        ("PIADv2 affordances", piadv2.AFFORDANCES), ("PIADv2 objects", piadv2.OBJECTS),
                        ("3D AffordanceNet label names", affordancenet.LABEL_NAMES),
                        ("the canonical names' extras", CANONICAL[len(laso.AFFORDANCES):])]:
        assert ", ".join(names) in text, f"docs/formats.md does not list the {name} as the code has them: {names}"
    names_section = text.split("## 5. Affordance names", 1)[1].split("## 6.", 1)[0]
    for spelling, canonical in ALIASES.items():
        assert spelling in names_section and canonical in names_section, f"§5 does not map {spelling} -> {canonical}"
    for aff, classes in laso.UNSEEN_TRAIN_DROPS.items():
        assert f"{aff}: {', '.join(classes)}" in text, f"LASO's unseen drops of {aff!r} differ from the code's"


@pytest.mark.parametrize("page", [REPO / "README.md", *sorted(DOCS.glob("*.md"))], ids=lambda p: p.name)
def test_relative_links_and_anchors_resolve(page):
    for target in LINK.findall(re.sub(r"```.*?```", "", page.read_text(), flags=re.S)):
        if re.match(r"[a-z]+:", target):
            continue   # http(s), mailto
        file_part, _, anchor = target.partition("#")
        linked = (page.parent / file_part).resolve() if file_part else page
        assert linked.exists(), f"{page.name} links to {target}, which does not exist"
        if anchor:
            assert anchor in {slug(h) for h in headings(linked)}, f"{page.name}: no heading #{anchor} in {linked.name}"
