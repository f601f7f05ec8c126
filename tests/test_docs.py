"""The repository documents itself: references in the code resolve to headings in ``docs/``.

Docstrings cite sections of the methods ("METHODS A3", "METHODS D", "METHODS B1/B2",
"METHODS A5, D, E") and of the design (the "DESIGN" marker followed by a colon or a section
sign and a topic). These tests check, from the files alone (nothing is imported, so they
run whatever state the package is in):

(a) every METHODS id names a heading of ``docs/methods.md`` whose text starts with that id;
(b) every DESIGN topic names a heading of ``docs/architecture.md`` or ``docs/store.md`` that
    contains its words (or is listed in :data:`DESIGN_ALIASES`);
(c) every relative link in ``docs/*.md``, ``README.md`` and ``runbooks/*.md`` points to an
    existing file, and an anchor in it to an existing heading.
"""
from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"
METHODS_DOC = DOCS / "methods.md"
DESIGN_DOCS = (DOCS / "architecture.md", DOCS / "store.md")

#: File types scanned for references (the code, its docs, configs that carry comments).
SCANNED_SUFFIXES = {".py", ".md", ".toml", ".ipynb", ".yaml", ".yml"}
#: Folders never scanned when the repository is walked without git.
EXCLUDED_DIRS = {".venv", "venv", ".git", "__pycache__", ".pytest_cache", "build", "dist",
                 "node_modules", "store"}

#: Links to these pages are not exempt from the check (every page now exists); kept as an
#: empty set so a page written later can be listed while it is drafted.
PENDING_DOCS: set[str] = set()

#: Every section of the methods, as the docstrings number them. docs/methods.md must have a
#: heading for each (G, H and I are planned systems, A6 a planned stage).
METHOD_SECTIONS = (
    "A", "A1", "A2", "A3", "A4", "A5", "A6",
    "B", "B1", "B2", "B3", "B4", "B5", "B6",   # B6 (support surface) is the code's, not METHODS.md's
    "C", "D", "E",
    "G", "G1", "G2", "G3", "G4", "G5",
    "H", "H1", "H2", "H3", "H4", "H5",
    "I", "I1", "I2", "I3", "I4", "I5",
)

#: DESIGN topics too vague to match by their words (one common word, or words the heading
#: does not contain), pinned to the heading they mean: (document, exact heading text). Every
#: other topic must find all its words in one heading; the only form in the code today,
#: "identity, seeds", does (architecture.md "Identity, seeds and caching").
DESIGN_ALIASES: dict[str, tuple[str, str]] = {
    "layout": ("architecture.md", "Layout"),
    "store": ("store.md", "The store"),
}

_ID = r"[A-I]\d*(?:\.\d+)?\b"
#: "METHODS A2", "METHODS B1/B2", "METHODS A5, D, E", "METHODS A5 and E", "METHODS G3–G5".
METHODS_RE = re.compile(rf"\bMETHODS\s+({_ID}(?:\s*(?:,|/|&|\band\b|–|-)\s*{_ID})*)")
_ID_RE = re.compile(_ID)
#: "DESIGN: identity, seeds", "DESIGN §Store": the topic runs to the end of the clause.
DESIGN_RE = re.compile(r"\bDESIGN(?:[ \t]*:|[ \t]*§)[ \t]*([^)\]\n.;:\"'`]+)")

_HEADING_RE = re.compile(r"^ {0,3}(#{1,6})[ \t]+(.*?)[ \t]*#*[ \t]*$")
_FENCE_RE = re.compile(r"^ {0,3}(```|~~~)")
_LINK_RE = re.compile(r"!?\[(?:[^\]\\]|\\.)*\]\(\s*<?([^)\s>]+)>?(?:\s+[\"'(][^)]*)?\s*\)")
_REFDEF_RE = re.compile(r"^ {0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$")
_CODE_SPAN_RE = re.compile(r"(`+).+?\1")


# --- helpers ---------------------------------------------------------------------------------


def _repo_files() -> list[Path]:
    """Tracked and untracked (not ignored) files, or a walk of the tree without git."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                             cwd=REPO, capture_output=True, check=True, timeout=60).stdout
        files = [REPO / os.fsdecode(p) for p in out.split(b"\0") if p]
    except (OSError, subprocess.SubprocessError):
        files = []
        for root, dirs, names in os.walk(REPO):
            dirs[:] = [d for d in dirs if d not in EXCLUDED_DIRS and not d.endswith(".egg-info")]
            files += [Path(root) / n for n in names]
    # the index may still list files a refactor in progress has moved away
    return sorted({p for p in files if p.is_file()})


def _scanned_files() -> list[Path]:
    me = Path(__file__).resolve()
    # this file describes the reference forms themselves, so it is not scanned
    return [p for p in _repo_files()
            if p.suffix in SCANNED_SUFFIXES and p.resolve() != me
            and not any(part in EXCLUDED_DIRS for part in p.relative_to(REPO).parts)]


def _text(path: Path) -> str:
    return path.read_text(encoding="utf-8", errors="replace")


def _content_lines(text: str):
    """(line number, line) outside fenced code blocks."""
    fence = None
    for n, line in enumerate(text.splitlines(), 1):
        m = _FENCE_RE.match(line)
        if m:
            fence = None if fence == m.group(1) else (fence or m.group(1))
            continue
        if fence is None:
            yield n, line


def headings(text: str) -> list[str]:
    """Text of every ATX heading outside code blocks, in order."""
    return [m.group(2) for _, line in _content_lines(text) if (m := _HEADING_RE.match(line))]


def slug(heading: str) -> str:
    """GitHub's anchor of a heading (before de-duplication)."""
    s = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link keeps its text
    s = s.replace("`", "").strip().lower()
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def anchors(text: str) -> set[str]:
    """Every anchor GitHub generates for the headings of a page (duplicates get -1, -2, …)."""
    seen: dict[str, int] = {}
    out = set()
    for h in headings(text):
        base = slug(h)
        k = seen.get(base, 0)
        out.add(base if k == 0 else f"{base}-{k}")
        seen[base] = k + 1
    return out


def method_ids(match_text: str) -> list[str]:
    """The section ids of one METHODS reference ("A5, D, E" -> A5, D, E)."""
    return _ID_RE.findall(match_text)


def method_heading_for(section: str, heads: list[str]) -> str | None:
    """The heading whose text starts with the section id (not a longer id: A1 is not A10)."""
    pat = re.compile(re.escape(section) + r"(?![\w.])")
    return next((h for h in heads if pat.match(h)), None)


def design_terms(topic: str) -> list[str]:
    """The words a DESIGN topic must find in one heading: "identity, seeds" -> identity, seeds."""
    parts = re.split(r",|&|\band\b", topic.lower())
    return [p.strip() for p in parts if p.strip()]


def design_heading_for(topic: str, heads: dict[str, list[str]]) -> str | None:
    """``doc#heading`` the topic resolves to, by alias or by words, else None."""
    key = " ".join(topic.lower().split())
    if key in DESIGN_ALIASES:
        doc, h = DESIGN_ALIASES[key]
        return f"{doc}#{h}" if h in heads.get(doc, []) else None
    terms = design_terms(topic)
    for doc, hs in heads.items():
        for h in hs:
            if terms and all(t in h.lower() for t in terms):
                return f"{doc}#{h}"
    return None


def _where(path: Path, text: str, pos: int) -> str:
    return f"{path.relative_to(REPO)}:{text.count(chr(10), 0, pos) + 1}"


def methods_references() -> list[tuple[str, str]]:
    """(where, section id) of every METHODS reference in the repository."""
    out = []
    for path in _scanned_files():
        text = _text(path)
        for m in METHODS_RE.finditer(text):
            out += [(_where(path, text, m.start()), s) for s in method_ids(m.group(1))]
    return out


def design_references() -> list[tuple[str, str]]:
    """(where, topic) of every DESIGN reference in the repository."""
    out = []
    for path in _scanned_files():
        text = _text(path)
        for m in DESIGN_RE.finditer(text):
            topic = " ".join(m.group(1).split())
            if topic:
                out.append((_where(path, text, m.start()), topic))
    return out


def links(path: Path) -> list[tuple[int, str]]:
    """(line, target) of every inline link, image and reference definition of a page,
    outside code blocks and code spans."""
    out = []
    for n, line in _content_lines(_text(path)):
        if (m := _REFDEF_RE.match(line)):
            out.append((n, m.group(1)))
            continue
        bare = _CODE_SPAN_RE.sub("", line)
        out += [(n, m.group(1)) for m in _LINK_RE.finditer(bare)]
    return out


def link_problem(page: Path, target: str) -> str | None:
    """Why a relative link of ``page`` is broken, or None (external links are not checked)."""
    if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target) or target.startswith("//"):
        return None  # http:, https:, mailto:, … : not a file of this repository
    file_part, _, fragment = target.partition("#")
    dest = page if not file_part else (page.parent / file_part)
    if file_part and Path(file_part).name in PENDING_DOCS:
        return None  # see PENDING_DOCS
    if not dest.exists():
        return f"{file_part} does not exist"
    try:
        rel = dest.resolve().relative_to(REPO.resolve())
    except ValueError:
        return f"{file_part} lies outside the repository"
    if fragment and dest.is_file() and dest.suffix == ".md" and fragment not in anchors(_text(dest)):
        return f"{rel} has no heading with the anchor #{fragment}"
    return None


def _link_pages() -> list[Path]:
    pages = sorted(DOCS.glob("*.md")) + [REPO / "README.md"] + sorted((REPO / "runbooks").glob("*.md"))
    return [p for p in pages if p.is_file()]


# --- (a) METHODS references --------------------------------------------------------------------


def test_methods_doc_has_every_section_once():
    heads = headings(_text(METHODS_DOC))
    missing = [s for s in METHOD_SECTIONS if method_heading_for(s, heads) is None]
    assert not missing, f"docs/methods.md has no heading for sections {missing}"
    ids = [m.group(0) for h in heads if (m := re.match(rf"{_ID}(?![\w.])", h))]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    assert not dup, f"docs/methods.md has several headings for sections {dup}"


def test_methods_references_resolve():
    refs = methods_references()
    assert len(refs) >= 50, f"found only {len(refs)} METHODS references: is the scan broken?"
    heads = headings(_text(METHODS_DOC))
    bad = [f"{where}: METHODS {s}" for where, s in refs if method_heading_for(s, heads) is None]
    assert not bad, "METHODS references without a heading in docs/methods.md:\n" + "\n".join(bad)


# --- (b) DESIGN references ---------------------------------------------------------------------


def _design_heads() -> dict[str, list[str]]:
    return {p.name: headings(_text(p)) for p in DESIGN_DOCS}


def test_design_aliases_name_existing_headings():
    heads = _design_heads()
    bad = [f"{form!r} -> {doc}#{h}" for form, (doc, h) in DESIGN_ALIASES.items()
           if h not in heads.get(doc, [])]
    assert not bad, "DESIGN_ALIASES name headings that do not exist:\n" + "\n".join(bad)


def test_design_references_resolve():
    # the scan itself is checked by the METHODS count above and by the checker test below;
    # the code may well cite no DESIGN topic at all
    refs = design_references()
    heads = _design_heads()
    bad = [f"{where}: DESIGN: {topic}" for where, topic in refs
           if design_heading_for(topic, heads) is None]
    assert not bad, ("DESIGN references without a heading in docs/architecture.md or "
                     "docs/store.md holding their words (or an entry of DESIGN_ALIASES):\n"
                     + "\n".join(bad))


# --- (c) links ---------------------------------------------------------------------------------


@pytest.mark.parametrize("page", _link_pages(), ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_resolve(page):
    bad = [f"{page.relative_to(REPO)}:{n}: ({target}) {why}" for n, target in links(page)
           if (why := link_problem(page, target)) is not None]
    assert not bad, "broken links:\n" + "\n".join(bad)


# --- the checkers themselves can fail ------------------------------------------------------------


def test_checkers_reject_what_they_should():
    heads = ["Methods", "A Labels", "A1 Object preparation", "A10 Something", "D Forest"]
    assert method_ids("A5, D, E") == ["A5", "D", "E"]
    assert method_ids("B1/B2") == ["B1", "B2"]
    assert [m.group(1) for m in METHODS_RE.finditer("(METHODS C, Each; METHODS A2's rule)")] \
        == ["C", "A2"]
    assert method_heading_for("A1", heads) == "A1 Object preparation"
    assert method_heading_for("A", heads) == "A Labels"
    assert method_heading_for("A2", heads) is None
    assert method_heading_for("E", heads) is None
    assert method_heading_for("A1.2", heads) is None

    dh = {"architecture.md": ["Layout", "Identity, seeds and caching"], "store.md": ["The store"]}
    assert [m.group(1) for m in DESIGN_RE.finditer("(DESIGN: identity, seeds). DESIGN §Store.")] \
        == ["identity, seeds", "Store"]
    assert design_heading_for("identity, seeds", dh) == "architecture.md#Identity, seeds and caching"
    assert design_heading_for("identity, locks", dh) is None
    assert design_heading_for("Store", dh) == "store.md#The store"

    page = DOCS / "README.md"
    assert link_problem(page, "no-such-page.md") is not None
    assert link_problem(page, "methods.md#no-such-heading") is not None
    assert link_problem(page, "methods.md#a2-antipodal-sampling") is None
    assert link_problem(page, "dag.md") is None
    assert link_problem(page, "dag-of-another-project.md") is not None
    assert link_problem(page, "https://example.org/x.md") is None
    assert slug("A3 Robustness label (probability of force closure)") \
        == "a3-robustness-label-probability-of-force-closure"
    assert slug("current.json, the commit point") == "currentjson-the-commit-point"


def test_dag_page_matches_the_declarations():
    """docs/dag.md is generated from the stage declarations; a new or changed stage must
    regenerate it (``graspforge dag --output docs/dag.md``)."""
    from graspforge.pipeline.dag import dag_markdown
    from graspforge.pipeline.registry import stages

    page = (DOCS / "dag.md").read_text()
    assert page == dag_markdown(), "docs/dag.md is stale: run graspforge dag --output docs/dag.md"
    for name in stages():  # every stage is drawn and listed
        assert f"| `{name}` |" in page and f"{name}" in page.split("```")[1]
