"""Check the built HTML book for TeX that escaped the maths: ``python -m apr_small.booktools.html_check DIR``.

The ``-W`` Sphinx build is silent when MyST reads part of an equation as text. The typical
case: inside inline maths ``$...$`` that spans lines, a line that begins with ``+ \\frac``
or ``- \\tfrac`` starts a Markdown list item, so the HTML shows ``<li><p>\\tfrac{2}{x}
\\operatorname{tr}...`` as plain text. This module parses every ``*.html`` file under a
folder with the standard library's :class:`html.parser.HTMLParser` and reports

* every paragraph ``<p>`` or list item ``<li>`` whose own text (outside maths and code)
  starts with a backslash command (``\\frac``, ``\\operatorname``, ...);
* every TeX maths command of :data:`TEX_COMMANDS` in such text anywhere else.

Text inside MathJax's maths (an element of class ``math``; not ``mathjax_ignore``, which
myst-nb puts on every section), ``<code>``, ``<pre>``, ``<kbd>``, ``<samp>``, ``<script>``,
``<style>`` and ``<textarea>`` is not checked.
The Makefile's ``book`` target runs it after the build; it exits with status 1 and one line
per problem (file, line, text) when it finds any.
"""

from __future__ import annotations

import argparse
import re
import sys
from dataclasses import dataclass
from html.parser import HTMLParser
from pathlib import Path

__all__ = ["TexLeak", "TEX_COMMANDS", "find_tex_leaks", "check_tree", "main"]

#: maths commands that never belong in prose (our choice of list; extend it as needed)
TEX_COMMANDS = ("frac", "tfrac", "dfrac", "operatorname", "mathbf", "mathrm", "mathcal", "mathbb",
                "lVert", "rVert", "left", "right", "sqrt", "sum", "int", "cdot", "times", "partial",
                "begin", "end", "text", "top", "otimes", "hat", "bar")

_LEADING = re.compile(r"^\s*\\[A-Za-z]+")
_ANYWHERE = re.compile(r"\\(?:" + "|".join(TEX_COMMANDS) + r")(?![A-Za-z])")
_SKIP_TAGS = {"code", "pre", "kbd", "samp", "script", "style", "textarea"}
_VOID_TAGS = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source",
              "track", "wbr"}
_CHECKED = {"p", "li"}


@dataclass(frozen=True)
class TexLeak:
    """One paragraph or list item with TeX outside the maths: where, and its text."""

    path: str
    line: int
    tag: str
    text: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: <{self.tag}> shows TeX outside maths: {self.text[:100]!r}"


class _Parser(HTMLParser):
    def __init__(self, path: str):
        super().__init__(convert_charrefs=True)
        self.path = path
        self.stack: list[tuple[str, bool]] = []       # (tag, starts a skipped region)
        self.skipping = 0
        self.blocks: list[tuple[str, int, list[str]]] = []  # open <p>/<li>: tag, line, own text
        self.leaks: list[TexLeak] = []

    def handle_starttag(self, tag, attrs):
        if tag in _VOID_TAGS:
            return
        classes = (dict(attrs).get("class") or "").split()
        skip = tag in _SKIP_TAGS or "math" in classes  # Sphinx: class="math notranslate nohighlight"
        self.stack.append((tag, skip))
        self.skipping += skip
        if tag in _CHECKED and not self.skipping:
            self.blocks.append((tag, self.getpos()[0], []))

    def handle_startendtag(self, tag, attrs):
        pass  # <br/>, <img .../>: no text

    def handle_endtag(self, tag):
        if not any(t == tag for t, _ in self.stack):
            return  # a stray end tag
        while self.stack:
            t, skip = self.stack.pop()
            self.skipping -= skip
            if t in _CHECKED and self.blocks and self.blocks[-1][0] == t and not self.skipping:
                self._check(*self.blocks.pop())
            if t == tag:
                break

    def handle_data(self, data):
        if self.blocks and not self.skipping:
            self.blocks[-1][2].append(data)

    def close(self):
        super().close()
        while self.blocks:
            self._check(*self.blocks.pop())

    def _check(self, tag: str, line: int, parts: list[str]) -> None:
        text = " ".join("".join(parts).split())
        if _LEADING.match(text) or _ANYWHERE.search(text):
            self.leaks.append(TexLeak(self.path, line, tag, text))


def find_tex_leaks(html: str, path: str = "<string>") -> list[TexLeak]:
    """The :class:`TexLeak` of one HTML document (a string), in document order of their ends."""
    parser = _Parser(path)
    parser.feed(html)
    parser.close()
    return sorted(parser.leaks, key=lambda leak: leak.line)


def check_tree(root: str | Path) -> tuple[int, list[TexLeak]]:
    """``(number of pages, leaks)`` of every ``*.html`` file under ``root`` (a folder).

    A missing folder raises ``FileNotFoundError`` naming it; a folder without HTML pages
    raises ``ValueError`` (a check of nothing must not pass).
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"html_check: no folder {root} (build the book first: make book)")
    pages = sorted(p for p in root.rglob("*.html") if "_static" not in p.parts)
    if not pages:
        raise ValueError(f"html_check: {root} holds no .html page")
    leaks = []
    for page in pages:
        leaks += find_tex_leaks(page.read_text(encoding="utf-8", errors="replace"), str(page.relative_to(root)))
    return len(pages), leaks


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m apr_small.booktools.html_check", description=__doc__.splitlines()[0])
    parser.add_argument("root", nargs="?", default="_build/html", help="the built HTML book (default: _build/html)")
    args = parser.parse_args(argv)
    n, leaks = check_tree(args.root)
    for leak in leaks:
        print(leak)
    if leaks:
        print(f"html_check: {len(leaks)} paragraph(s) or list item(s) in {n} pages show TeX outside maths "
              "(a line of inline maths that starts with '+', '-' or '*' is read as a list item: "
              "reflow it or use display maths)", file=sys.stderr)
        return 1
    print(f"html_check: {n} pages, no TeX outside maths")
    return 0


if __name__ == "__main__":
    sys.exit(main())
