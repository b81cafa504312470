"""Rules the code and the docs keep so that a newcomer can read them: short functions, docs
pages of a readable size, and no pickle anywhere a shared file is read or written."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).parent.parent
SOURCES = sorted([*ROOT.glob("packages/*/src/**/*.py"), *ROOT.glob("apps/*/src/**/*.py")])
MAX_FUNCTION_LINES = 80
MAX_DOCS_PAGE_BYTES = 25_000
# The guide to getting strong, different teams: a manual with one table of expected results;
# what was tried lives in docs/findings.md.
MAX_REPERTOIRE_GUIDE_BYTES = 15_000


def test_the_sources_are_found():
    assert len(SOURCES) > 40 and any(p.name == "growth.py" for p in SOURCES)


def test_no_function_is_longer_than_80_lines():
    long = [f"{path.relative_to(ROOT)}:{node.lineno} {node.name} "
            f"({node.end_lineno - node.lineno + 1} lines)"
            for path in SOURCES for node in ast.walk(ast.parse(path.read_text()))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES]
    assert not long, "split these functions:\n" + "\n".join(long)


def test_docs_pages_stay_readable():
    pages = sorted((ROOT / "docs").glob("*.md"))
    assert len(pages) >= 5
    big = [f"{p.name}: {p.stat().st_size:,} bytes" for p in pages
           if p.stat().st_size > MAX_DOCS_PAGE_BYTES]
    assert not big, f"over {MAX_DOCS_PAGE_BYTES:,} bytes: {big}"
    assert (ROOT / "docs" / "repertoire.md").stat().st_size <= MAX_REPERTOIRE_GUIDE_BYTES


def test_nothing_loads_or_writes_pickles():
    """Files users share must not be able to run code when they are read."""
    uses = [f"{p.relative_to(ROOT)}:{i}" for p in SOURCES
            for i, line in enumerate(p.read_text().splitlines(), 1)
            if re.search(r"\b(import (c?pickle|dill|joblib)|(c?pickle|dill|joblib)\.(load|dump)"
                         r"|allow_pickle\s*=\s*True)", line)]
    assert not uses, uses


def _slug(heading: str) -> str:
    """The anchor a Markdown renderer such as GitHub's gives a heading: lower case, the
    punctuation dropped, spaces as hyphens."""
    return re.sub(r"[^a-z0-9 _-]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    seen: dict[str, int] = {}
    anchors = set()
    in_code = False
    for line in page.read_text().splitlines():
        if line.startswith("```"):
            in_code = not in_code
        match = None if in_code else re.match(r"#+ (.*)", line)
        if match:
            slug = _slug(match.group(1))
            anchors.add(slug if slug not in seen else f"{slug}-{seen[slug]}")
            seen[slug] = seen.get(slug, 0) + 1
    return anchors


def test_links_between_the_docs_reach_their_pages_and_sections():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    broken, checked = [], 0
    for page in pages:
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            if "://" in target or target.startswith("mailto:"):
                continue
            path, _, anchor = target.partition("#")
            linked = page if not path else (page.parent / path)
            checked += 1
            if not linked.exists():
                broken.append(f"{page.name}: {target} (no such file)")
            elif anchor and linked.suffix == ".md" and anchor not in _anchors(linked):
                broken.append(f"{page.name}: {target} (no such section)")
    assert checked > 30
    assert not broken, "broken links:\n" + "\n".join(broken)
