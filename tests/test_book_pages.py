"""The book's pages, read from their sources (nothing is executed): what a reader sees on every
page holds for every chapter.

* the table of contents lists every chapter notebook and page of ``book/``, and only those;
* every chapter opens with an "In this chapter" box and ends its text with "What we found";
* no code line a reader can see is longer than 80 characters (cells tagged ``remove-input`` or
  ``remove-cell`` are not shown);
* every glued name a chapter pastes is glued by that chapter, or by the chapter a cross-document
  paste (``chapter.ipynb::name``) names;
* every ``{term}`` names a term of the glossary;
* every cell has an id (nbformat 4.5).
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
BOOK = ROOT / "book"
CHAPTERS = sorted(BOOK.glob("[0-9][0-9]_*.ipynb"))
PAGES = sorted(BOOK.glob("*.md"))
HIDDEN = {"remove-input", "remove-cell"}
MAX_LINE = 80
CLOSING = "15_what_we_found"

GLUE_ROLE = re.compile(r"\{glue(?::[a-z]*)?\}`([^`]+)`")
GLUE_CALL = re.compile(r"""\bglue\(\s*(?:f?["'])([^"']+)["']""")
TERM_ROLE = re.compile(r"\{term\}`([^`]+)`")
STRING = re.compile(r"""["']([A-Za-z_][A-Za-z0-9_]*)["']""")


def _cells(path: Path) -> list[dict]:
    return json.loads(path.read_text(encoding="utf-8"))["cells"]


def _text(cell: dict) -> str:
    return "".join(cell["source"])


def _toc_files() -> list[str]:
    return re.findall(r"file:\s*(\S+)", (ROOT / "_toc.yml").read_text(encoding="utf-8"))


def _glossary_terms() -> set[str]:
    text = (BOOK / "glossary.md").read_text(encoding="utf-8")
    block = text.split("```{glossary}", 1)[1].split("```", 1)[0]
    return {line.strip().lower() for line in block.splitlines() if line.strip() and not line.startswith(" ")}


def _glued(path: Path) -> set[str]:
    """The names a notebook may glue: the names of its ``glue`` calls (f-string names as
    patterns) and every string literal of its code (a chapter may glue a table of names)."""
    names = set()
    for cell in _cells(path):
        if cell["cell_type"] == "code":
            names.update(GLUE_CALL.findall(_text(cell)))
            names.update(STRING.findall(_text(cell)))
    return names


def _matches(name: str, glued: set[str]) -> bool:
    if name in glued:
        return True
    patterns = [re.sub(r"\\\{[^}]*\\\}", ".+", re.escape(g)) for g in glued if "{" in g]
    return any(re.fullmatch(pattern, name) for pattern in patterns)


def test_the_table_of_contents_lists_every_page():
    listed = _toc_files()
    assert len(listed) == len(set(listed))
    present = sorted(f"book/{p.stem}" for p in CHAPTERS + PAGES if p.stem != "intro")
    assert sorted(listed) == present
    assert "root: book/intro" in (ROOT / "_toc.yml").read_text(encoding="utf-8")


@pytest.mark.parametrize("path", CHAPTERS, ids=lambda p: p.stem)
def test_a_chapter_opens_with_its_objectives_and_ends_with_its_findings(path):
    markdown = [_text(c) for c in _cells(path) if c["cell_type"] == "markdown"]
    assert markdown[0].startswith("# "), "a chapter's first cell is its title"
    opening = "\n".join(markdown[:3])
    assert ":::{admonition} In this chapter" in opening, "the objectives box stands at the top"
    if path.stem != CLOSING:        # the closing chapter is every chapter's findings
        assert any(re.search(r"^## What we found\s*$", text, re.M) for text in markdown)


@pytest.mark.parametrize("path", CHAPTERS, ids=lambda p: p.stem)
def test_no_visible_code_line_is_longer_than_80(path):
    long = []
    for index, cell in enumerate(_cells(path)):
        tags = set(cell.get("metadata", {}).get("tags", []))
        if cell["cell_type"] != "code" or tags & HIDDEN:
            continue
        long += [f"cell {index}: {line}" for line in _text(cell).splitlines() if len(line) > MAX_LINE]
    assert not long, "\n".join(long)


@pytest.mark.parametrize("path", CHAPTERS, ids=lambda p: p.stem)
def test_every_pasted_name_is_glued(path):
    own = _glued(path)
    missing = []
    for cell in _cells(path):
        if cell["cell_type"] != "markdown":
            continue
        for role in GLUE_ROLE.findall(_text(cell)):
            target, _, rest = role.rpartition("::") if "::" in role else ("", "", role)
            name = rest.split(":", 1)[0]
            glued = _glued(BOOK / target) if target else own
            if not _matches(name, glued):
                missing.append(role)
    assert not missing, f"pasted but not glued: {missing}"


@pytest.mark.parametrize("path", CHAPTERS + PAGES, ids=lambda p: p.stem)
def test_every_term_is_in_the_glossary(path):
    terms = _glossary_terms()
    if path.suffix == ".md":
        text = path.read_text(encoding="utf-8")
    else:
        text = "\n".join(_text(c) for c in _cells(path))
    used = {re.sub(r".*<(.+)>$", r"\1", " ".join(role.split())).strip().lower() for role in TERM_ROLE.findall(text)}
    assert used <= terms, f"not in the glossary: {sorted(used - terms)}"


@pytest.mark.parametrize("path", CHAPTERS, ids=lambda p: p.stem)
def test_every_cell_has_an_id(path):
    ids = [cell.get("id") for cell in _cells(path)]
    assert all(ids) and len(ids) == len(set(ids))
