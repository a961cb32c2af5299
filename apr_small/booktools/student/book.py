"""The book as the student edition and the grader read it: its chapters, scanned for their
numbered exercises, equations and theorems, and its citations."""

from __future__ import annotations

from pathlib import Path

from ..toc import toc_chapters
from .chapter import Chapter, scan
from .plain import citations_from_bibtex

__all__ = ["book_chapters", "book_citations"]


def book_chapters(root: Path) -> dict[str, Chapter]:
    """Every chapter of the TOC, scanned for its numbered exercises, equations and theorems."""
    import jupytext

    return {md.stem: scan(jupytext.read(md), md) for md in toc_chapters(root)}


def book_citations(root: Path) -> dict[str, tuple[str, str]]:
    """``key -> (authors, year)`` from the bibliography files named in ``_config.yml``."""
    import yaml

    config = yaml.safe_load((Path(root) / "_config.yml").read_text())
    out = {}
    for bib in config.get("bibtex_bibfiles", []):
        out.update(citations_from_bibtex(Path(root) / bib))
    return out
