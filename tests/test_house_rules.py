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
