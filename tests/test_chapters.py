"""Every chapter in _toc.yml executes top to bottom with APR_BUDGET=smoke."""

from pathlib import Path

import pytest

from apr_small.booktools.run_chapter import execute
from apr_small.booktools.toc import toc_chapters, toc_files

ROOT = Path(__file__).resolve().parents[1]
CHAPTERS = [p.relative_to(ROOT).with_suffix("").as_posix() for p in toc_chapters(ROOT)]


def test_toc_lists_only_existing_files():
    for f in toc_files(ROOT):
        assert any((ROOT / f).with_suffix(s).exists() for s in (".md", ".ipynb")), f


def test_chapters_are_listed():
    assert CHAPTERS, "no chapter in _toc.yml"


@pytest.mark.chapter
@pytest.mark.parametrize("chapter", CHAPTERS)
def test_chapter_executes_in_smoke_mode(chapter, monkeypatch, tmp_path):
    monkeypatch.setenv("APR_BUDGET", "smoke")
    execute((ROOT / chapter).with_suffix(".md"), tmp_path, timeout=300)
