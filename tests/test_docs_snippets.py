"""Every ```python block in docs/*.md and README.md runs as written.

Each block is executed on its own, in a fresh namespace, from the repository root (so
``configs/…`` paths resolve), headless (matplotlib's Agg backend), with ``tempfile``
pointed at the test's own directory. A block that needs
real hardware or a browser is skipped when the line before its fence is
``<!-- no-test -->`` (or ``<!-- no-test: why -->``); the doc says why next to it.
"""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
NO_TEST = re.compile(r"^<!--\s*no-test\b\s*:?\s*(.*?)\s*-->$")


def python_blocks(path: Path) -> list[tuple[int, str, str | None]]:
    """(line of the opening fence, code, no-test reason or None) for each ```python block."""
    lines = path.read_text(encoding="utf-8").splitlines()
    blocks = []
    i = 0
    while i < len(lines):
        if lines[i].strip() == "```python":
            start = i
            j = i + 1
            while j < len(lines) and lines[j].strip() != "```":
                j += 1
            assert j < len(lines), f"{path.name}:{start + 1}: unclosed ```python block"
            prev = next((ln.strip() for ln in reversed(lines[:start]) if ln.strip()), "")
            m = NO_TEST.match(prev)
            skip = (m.group(1) or "marked no-test") if m else None
            blocks.append((start + 1, "\n".join(lines[start + 1:j]) + "\n", skip))
            i = j
        i += 1
    return blocks


CASES = [
    pytest.param(path, line, code, skip, id=f"{path.relative_to(ROOT)}:{line}")
    for path in DOCS
    for line, code, skip in python_blocks(path)
]


def test_the_docs_have_python_snippets():
    assert len(CASES) >= 5
    assert sum(skip is None for *_, skip in (c.values for c in CASES)) >= 5


@pytest.mark.parametrize("path, line, code, skip", CASES)
def test_snippet_runs(path, line, code, skip, monkeypatch, tmp_path):
    if skip is not None:
        pytest.skip(f"no-test: {skip}")
    monkeypatch.chdir(ROOT)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # a snippet's temp files go here
    name = f"{path.relative_to(ROOT)}:{line}"
    # compile under the doc's name and line numbers, so a traceback points into the doc
    compiled = compile("\n" * line + code, name, "exec")
    exec(compiled, {"__name__": "__doc_snippet__"})
