"""No tracked file cites an issue by its number; commit messages may, nothing else.

A newcomer reading the code or the docs cannot look an issue number up, so a
comment, docstring or document says what the code does and why instead. Every
text file ``git ls-files`` lists is read (binary files, files that are not
UTF-8 text and ``frontend/vendor/`` are left out) and each line matching
:data:`CITATION` is named as ``path:line``. Run by ``make lint``.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SKIPPED_PREFIXES = ("frontend/vendor/",)
# The word, optionally plural, then a number: with a space, '-', '_', '#' or 'no.' between.
CITATION = re.compile(r"\bissues?[\s_-]*(?:#|no\.?\s*)?\d+", re.IGNORECASE)
_WORD = "iss" + "ue"          # spelled apart so that the examples below do not cite anything


def _tracked_files() -> list[str]:
    if shutil.which("git") is None:
        pytest.skip("git is not installed: the tracked files cannot be listed")
    listed = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, timeout=30)
    if listed.returncode != 0:
        pytest.skip(f"{ROOT} is not a git checkout: {listed.stderr.decode(errors='replace').strip()}")
    return [name for name in listed.stdout.decode().split("\0")
            if name and not name.startswith(SKIPPED_PREFIXES)]


def _text(path: Path) -> str | None:
    """The file's text, or None for a binary, non-UTF-8 or missing file."""
    try:
        data = path.read_bytes()
    except (FileNotFoundError, IsADirectoryError, PermissionError):
        return None                 # deleted in the work tree, or a submodule
    if b"\0" in data[:8192]:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


@pytest.mark.parametrize("line", [
    f"see {_WORD} 12", f"({_WORD.title()} #5)", f"{_WORD}s 12 and 13", f"{_WORD}-13",
    f"{_WORD.upper()}16's review", f"{_WORD} no. 4", f"{_WORD}#7",
])
def test_the_pattern_finds_a_citation(line):
    assert CITATION.search(line)


@pytest.mark.parametrize("line", [
    "color: var(--muted, #666);", "El Centro array #9, 180", "the token the backend issued 12 s ago",
    f"the {_WORD}'s bound", "tissue 4", "calibration stop 99", "RC pier #2",
])
def test_the_pattern_leaves_ordinary_text_alone(line):
    assert not CITATION.search(line)


def test_no_tracked_file_cites_an_issue_number():
    found = []
    for name in _tracked_files():
        text = _text(ROOT / name)
        if text is None or not CITATION.search(text):
            continue
        found += [f"{name}:{number}: {line.strip()}"
                  for number, line in enumerate(text.splitlines(), start=1) if CITATION.search(line)]
    assert not found, ("say what the code does instead of citing an issue number:\n"
                       + "\n".join(found))
