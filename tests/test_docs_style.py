"""The docs are a reference: README.md and docs/*.md give each number with its date, CPU and
commit in short tables, and how a number changed goes to CHANGELOG.md; this checks both."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_CELL_WORDS = 60
BANNED = re.compile(r"\bsession|\bfiler\b", re.I)


def _doc_files() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "CHANGELOG.md"]


def _where(path: Path, line_number: int) -> str:
    shown = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path.name
    return f"{shown}:{line_number}"


def _numbered_lines(path: Path) -> list[tuple[int, str]]:
    return list(enumerate(path.read_text(encoding="utf-8").splitlines(), start=1))


def _table_cells(line: str) -> list[str]:
    """The `|`-separated cells of a markdown table row."""
    return line.strip().strip("|").split("|")


def banned_words(path: Path) -> list[str]:
    """file:line and the words that tell the docs' history instead of the project."""
    return [
        f"{_where(path, number)}: {[match.group(0) for match in BANNED.finditer(line)]}"
        for number, line in _numbered_lines(path)
        if BANNED.search(line)
    ]


def long_cells(path: Path, limit: int = MAX_CELL_WORDS) -> list[str]:
    """file:line, the word count and the start of every table cell over `limit` words."""
    found = []
    for number, line in _numbered_lines(path):
        if not line.startswith("|"):
            continue
        for cell in _table_cells(line):
            words = len(cell.split())
            if words > limit:
                found.append(f"{_where(path, number)}: {words} words: {cell.strip()[:80]}…")
    return found


@pytest.mark.parametrize("path", _doc_files(), ids=lambda path: path.name)
def test_no_history_words(path: Path) -> None:
    problems = banned_words(path)
    assert not problems, "say the date and commit instead:\n" + "\n".join(problems)


@pytest.mark.parametrize("path", _doc_files(), ids=lambda path: path.name)
def test_table_cells_are_short(path: Path) -> None:
    problems = long_cells(path)
    assert not problems, (
        f"cells over {MAX_CELL_WORDS} words (older values go to CHANGELOG.md):\n"
        + "\n".join(problems)
    )


def test_the_checks_find_what_they_look_for(tmp_path: Path) -> None:
    sample = tmp_path / "sample.md"
    sample.write_text("the twelfth Session measured\n| a | " + "word " * 61 + "|\nprofiler\n")
    assert banned_words(sample) == ["sample.md:1: ['Session']"]
    assert [problem.split(": ")[:2] for problem in long_cells(sample)] == [
        ["sample.md:2", "61 words"]
    ]
