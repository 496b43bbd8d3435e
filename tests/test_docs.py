"""The project's documents: the code cites only what is in the repository.

Docstrings and comments of ``ecu/``, ``plant/``, ``bus_tools/`` (and the DBC's comments) cite the
paper's equation numbers and the pages under ``docs/``, never an issue number or a document
outside the repository (a tracker's issues and a session's notes are gone for the next reader).
Every ``*.md`` a docstring names, and every relative link of the README and ``docs/*.md``,
exists.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CODE_DIRS = ("ecu", "plant", "bus_tools")
REFERENCING_DIRS = (*CODE_DIRS, "tests", "examples")

# an issue: "issue 3", "issues #12", "#12" (not a colour "#444444" in quotes, not "%#06x"),
# a tracker URL, or "the ... issue" / "its issue's" as a source of facts
ISSUE_PATTERNS = (
    re.compile(r"\bissues?\s*#?\d+", re.IGNORECASE),
    re.compile(r"(?<![\w\"'&%/#])#\d{1,5}\b"),
    re.compile(r"\b(?:issues|pull)/\d+"),
    re.compile(r"\b(?:the|its|this)\s+(?:[\w-]+\s+)?issue(?:'s)?\b", re.IGNORECASE),
)
# a document outside the repository: a path that climbs out of it ("../", but not the
# "/proc/.../" of a path pattern), the session's shared folder, the paper's extracted text and
# the design notes that live there
OUTSIDE_PATTERNS = (
    re.compile(r"(?<![.\w])\.\./"),
    re.compile(r"/work/"),
    re.compile(r"\bshared/"),
    re.compile(r"\bseed/"),
    re.compile(r"\bDESIGN\.md\b"),
    re.compile(r"\bEQUATIONS\.md\b"),
)
MD_REFERENCE = re.compile(r"(?<![\w/.-])((?:[\w-]+/)*[\w-]+\.md)\b")
MD_LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def _files(dirs, suffix=".py"):
    for name in dirs:
        yield from sorted((ROOT / name).rglob(f"*{suffix}"))


def _hits(patterns, paths):
    hits = []
    for path in paths:
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for pattern in patterns:
                match = pattern.search(line)
                if match:
                    hits.append(f"{path.relative_to(ROOT)}:{number}: {match.group(0)!r} in "
                                f"{line.strip()[:90]!r}")
    return hits


def _code_files():
    return [*_files(CODE_DIRS), ROOT / "dbc" / "moose_hil.dbc"]


def test_the_scan_sees_the_code():
    files = _code_files()
    assert len(files) > 30 and all(path.is_file() for path in files)


def test_no_issue_is_cited():
    hits = _hits(ISSUE_PATTERNS, _code_files())
    assert not hits, ("cite docs/*.md and the paper's equation numbers instead of issues:\n"
                      + "\n".join(hits))


def test_no_document_outside_the_repository_is_cited():
    hits = _hits(OUTSIDE_PATTERNS, _code_files())
    assert not hits, ("cite docs/*.md instead of documents outside the repository:\n"
                      + "\n".join(hits))


def _md_exists(reference: str) -> bool:
    if "/" in reference:
        return (ROOT / reference).is_file()
    return (ROOT / reference).is_file() or (ROOT / "docs" / reference).is_file()


def test_every_cited_document_exists():
    missing = []
    for path in _files(REFERENCING_DIRS):
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for reference in MD_REFERENCE.findall(line):
                if not _md_exists(reference):
                    missing.append(f"{path.relative_to(ROOT)}:{number}: {reference}")
    assert not missing, "documents cited but not in the repository:\n" + "\n".join(missing)


@pytest.mark.parametrize("name", ["model.md", "controller.md", "bus.md", "campaign.md"])
def test_the_documents_are_there_and_linked_from_the_readme(name):
    assert (ROOT / "docs" / name).is_file()
    assert f"(docs/{name})" in (ROOT / "README.md").read_text(encoding="utf-8")


def test_the_documents_links_resolve():
    broken = []
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in MD_LINK.findall(page.read_text(encoding="utf-8")):
            if "://" in target or target.startswith("mailto:"):
                continue
            if not (page.parent / target).exists():
                broken.append(f"{page.relative_to(ROOT)}: {target}")
    assert not broken, "broken links:\n" + "\n".join(broken)


def test_the_documents_cite_nothing_outside_the_repository():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    hits = _hits(OUTSIDE_PATTERNS, pages)
    assert not hits, "\n".join(hits)
