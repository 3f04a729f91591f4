"""Every ```python block of README.md, docs/*.md and domains/README.md runs.

The blocks of one file run in order in one namespace (a later block may use what an
earlier one defined), in a temporary working folder.  A block is left out only when the
line before it says why: ``<!-- not-run: reason -->``, or ``<!-- requires: module, ... -->``
(skipped where a module is not installed, e.g. imitation outside .venv-peers).
"""

from __future__ import annotations

import importlib.util
import os
import re
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FILES = sorted({ROOT / "README.md", ROOT / "domains" / "README.md",
                *(ROOT / "docs").glob("*.md")})
_MARK = re.compile(r"<!--\s*(not-run|requires):\s*(.*?)\s*-->")


def python_blocks(path: Path) -> list[tuple[int, str, tuple[str, str] | None]]:
    """``(line, code, mark)`` per python block; ``mark`` from the line before it."""
    lines = path.read_text().splitlines()
    out, i = [], 0
    while i < len(lines):
        if lines[i].strip() == "```python":
            start = i + 1
            j = start
            while j < len(lines) and lines[j].strip() != "```":
                j += 1
            assert j < len(lines), f"{path.name}:{i + 1}: unterminated code block"
            prev = next((x for x in reversed(lines[:i]) if x.strip()), "")
            m = _MARK.search(prev)
            out.append((start + 1, "\n".join(lines[start:j]) + "\n",
                        (m.group(1), m.group(2)) if m else None))
            i = j
        i += 1
    return out


def test_the_block_parser():
    blocks = python_blocks(ROOT / "README.md")
    assert len(blocks) >= 4
    assert all(mark is None or mark[1] for _, _, mark in blocks), "a mark without a reason"


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_python_blocks_run(path, tmp_path, monkeypatch):
    blocks = python_blocks(path)
    if not blocks:
        pytest.skip("no python blocks")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    namespace: dict = {"__name__": "__docs__"}
    skipped = []
    for line, code, mark in blocks:
        where = f"{path.relative_to(ROOT)}:{line}"
        if mark is not None and mark[0] == "not-run":
            skipped.append(f"{where} ({mark[1]})")
            continue
        if mark is not None:
            missing = [m.strip() for m in mark[1].split(",")
                       if importlib.util.find_spec(m.strip()) is None]
            if missing:
                skipped.append(f"{where} (needs {', '.join(missing)})")
                continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            exec(compile(code, where, "exec"), namespace)  # noqa: S102
    if skipped:
        print("not run:", "; ".join(skipped), file=os.sys.stderr)
