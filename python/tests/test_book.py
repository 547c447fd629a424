"""The book's Python examples run: every ```python block of docs/src/*.md and
README.md (CONTRIBUTING.md, "Examples in the book are tests").

A page's blocks run in order in one namespace, so a later block may use what
an earlier one defined, in a temporary folder that links every top-level
entry of the repository (paths read as from the repository root; what a block
writes lands in the temporary folder). ```python,no-run blocks (a server, Ray,
gymnasium) are skipped; their first line says why (``# no-run: ...``).
"""

import os
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
PAGES = sorted((ROOT / "docs" / "src").glob("*.md")) + [ROOT / "README.md"]
FENCE = re.compile(r"^(\s*)(`{3,})(.*)$")


def blocks(path):
    """``(line, language, attributes, source)`` of each fenced block of a page."""
    out = []
    lines = path.read_text(encoding="utf-8").splitlines()
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, ticks, info = len(m.group(1)), m.group(2), m.group(3).strip()
        parts = [p for p in re.split(r"[,\s]+", info) if p]
        lang, attrs = (parts[0], parts[1:]) if parts else ("", [])
        start = i + 1
        body = []
        i += 1
        while i < len(lines):
            c = FENCE.match(lines[i])
            if c and len(c.group(2)) >= len(ticks) and not c.group(3).strip():
                break
            line = lines[i]
            body.append(line[min(indent, len(line) - len(line.lstrip(" "))):])
            i += 1
        else:
            raise AssertionError(f"{path}:{start}: a fence that is never closed")
        out.append((start, lang, attrs, "\n".join(body) + "\n"))
        i += 1
    return out


def python_pages():
    return [p for p in PAGES if any(lang == "python" for _, lang, _, _ in blocks(p))]


@pytest.fixture
def scratch(tmp_path, monkeypatch):
    for entry in ROOT.iterdir():
        if entry.name in (".git", "target", "runs"):
            continue
        os.symlink(entry, tmp_path / entry.name)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_the_book_has_python_examples():
    assert len(python_pages()) >= 2, "no ```python blocks found: is the parser right?"


def test_no_run_blocks_say_why():
    for page in python_pages():
        for line, lang, attrs, source in blocks(page):
            if lang == "python" and "no-run" in attrs:
                first = source.lstrip("\n").splitlines()[0].strip() if source.strip() else ""
                assert first.startswith("# no-run:") and first[len("# no-run:"):].strip(), (
                    f"{page.relative_to(ROOT)}:{line}: a no-run block's first line says why: `# no-run: <reason>`"
                )


@pytest.mark.parametrize("page", python_pages(), ids=lambda p: str(p.relative_to(ROOT)))
def test_python_blocks_run(page, scratch):
    namespace = {"__name__": "__book__"}
    ran = 0
    for line, lang, attrs, source in blocks(page):
        if lang != "python" or "no-run" in attrs:
            continue
        name = f"{page.relative_to(ROOT)}:{line}"
        try:
            exec(compile(source, name, "exec"), namespace)
        except Exception as e:
            raise AssertionError(f"the ```python block at {name} failed: {type(e).__name__}: {e}") from e
        ran += 1
    assert ran > 0 or all("no-run" in a for _, lang, a, _ in blocks(page) if lang == "python")
